"""The worked example of docs/fmi-tools.md: one observer FMU driven by fmpy.simulate_fmu from a results CSV
reproduces the co-simulation exactly."""
import sys
from pathlib import Path

import numpy as np

from masfdi.network import run_parameters
from masfdi.orchestrator.master import run_network

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from replay_observer import replay  # noqa: E402


def test_replaying_recorded_measurements_reproduces_the_observer(built_network, paper_design, tmp_path):
    design = paper_design("actuator")
    net = built_network("actuator")
    thresholds = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.0094}
    csv_path = tmp_path / "results.csv"
    cosim = run_network(net, stop_time=35.0, parameters=run_parameters(design, seed=3, thresholds=thresholds),
                        csv_path=csv_path)
    out = replay(csv_path, net, agent=4, threshold=thresholds[4])
    assert len(out) == len(cosim.time)
    for name in ("J[1]", "J[2]", "r[1]", "xhat[3]", "decision"):
        np.testing.assert_array_equal(out[name], cosim.signals[f"agent4_observer.{name}"], err_msg=name)
    assert set(np.unique(out["decision"])) >= {1, 4}  # it isolated f1 and f4 on its own inputs


def test_replay_refuses_the_combined_results_file(tmp_path):
    import subprocess
    combined = tmp_path / "results.csv"
    combined.write_text("scenario,time,agent4_plant.y[1]\nactuator,0.0,1.0\n")
    script = Path(__file__).resolve().parents[1] / "examples" / "replay_observer.py"
    proc = subprocess.run([sys.executable, str(script), str(combined), str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 1 and "not 'time'" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "results.csv of one scenario" in proc.stdout
