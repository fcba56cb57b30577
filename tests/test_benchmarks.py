"""Every benchmark script still runs: each in a smoke mode (tiny stop time, one repeat), through its own
command line, as a user would start it. Nothing here looks at timings (those are the scripts' job)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
SMOKE = {
    "batch_throughput.py": ["--runs", "4", "--stop", "6", "--reference-runs", "1", "--c-runs", "2"],
    "campaign_memory.py": ["--seeds", "1", "--amplitudes", "1", "--workers", "1"],
    "campaign_throughput.py": ["--cases", "2", "--batch-cases", "6", "--stop", "9", "--engines", "batch,fmpy"],
    "cosim_scale.py": ["--sizes", "4", "--stop", "0.5", "--workers", "1", "--repeat", "1"],
    "cosim_throughput.py": ["--repeat", "1", "--stop", "0.5"],
    "design_scaling.py": ["--sizes", "4", "--central-max-states", "0"],
    "false_alarm_calibration.py": ["--calibration", "2", "--validation", "2", "--stop-time", "6", "--workers", "1",
                                   "--rules", "margin", "--scenarios", "actuator"],
    "model_error.py": ["--seeds", "1", "--scenarios", "actuator", "--rows", "2", "--workers", "1",
                       "--stop", "26", "--absorb", "none,both", "--operating", "step", "--step-time", "22"],
    "isolation_quality.py": ["--networks", "1", "--designs", "L0", "--cal-seeds", "1", "--cal-stop", "6",
                             "--workers", "1", "--rules"],
}
LIBRARIES = {"networks.py"}  # imported by the scripts, not run


def test_every_benchmark_script_has_a_smoke_mode():
    scripts = {p.name for p in BENCHMARKS.glob("*.py")}
    assert scripts - LIBRARIES == set(SMOKE), "a benchmark without a smoke run here (or one that is gone)"


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SMOKE))
def test_benchmark_runs_and_prints_a_table(script, tmp_path):
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    done = subprocess.run([sys.executable, str(BENCHMARKS / script), *SMOKE[script]], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"{script} failed:\n{done.stderr[-3000:]}"
    assert "|" in done.stdout, f"{script} printed no table:\n{done.stdout[-2000:]}"
