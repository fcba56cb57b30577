"""The jobs the command line runs: the main job (design, build, calibrate, run, report) and a built network or SSP co-simulated as it is."""
