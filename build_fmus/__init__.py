"""Design -> FMUs (+ network.json): ``build_network(design, out_dir, thresholds=...)``; SSP export."""
from .builder import BuildError, build_network

__all__ = ["BuildError", "build_network"]
