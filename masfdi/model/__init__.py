"""The network spec: the TOML file's validated dataclasses, its presets and the relative model (2) built from it."""
