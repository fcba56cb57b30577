"""The engines a run of a network goes through (fmpy, libcosim, the numpy reference, the batched engine), in one registry."""
