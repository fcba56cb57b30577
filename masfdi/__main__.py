"""``python -m masfdi``: the command line."""
from masfdi.cli import console_main

if __name__ == "__main__":
    console_main()
