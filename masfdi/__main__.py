from masfdi.cli import console_main

console_main()
