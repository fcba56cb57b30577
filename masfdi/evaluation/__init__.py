"""From recorded runs to verdicts: per-run maxima, thresholds and their false-alarm rates, fault patterns, episode metrics and the calibration."""
