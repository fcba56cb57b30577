"""masfdi: H2/H- distributed fault detection and isolation for heterogeneous multi-agent systems."""
__version__ = "0.1.0"
