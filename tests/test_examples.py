"""The worked example of docs/fmi-tools.md: one observer FMU driven by fmpy.simulate_fmu from a results CSV
reproduces the co-simulation exactly."""
import sys
from pathlib import Path

import numpy as np

from masfdi.network import run_parameters
from masfdi.orchestrator.master import run_network

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from replay_observer import replay  # noqa: E402
import pytest


@pytest.mark.slow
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


EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.slow
def test_design_and_cosimulate_names_the_faulty_agents():
    """The API walk-through of examples/design_and_cosimulate.py: the designed gains' certified norms, then one
    in-process run in which the observers name agent 1 during f1 and agent 4 during f4."""
    import os
    import re
    import subprocess
    proc = subprocess.run([sys.executable, str(EXAMPLES / "design_and_cosimulate.py"), "--stop", "45"],
                          capture_output=True, text=True, timeout=600, env=dict(os.environ), check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    norms = re.findall(r"^  agent (\d+): H2 norm ([\d.]+), H- index ([\d.]+)$", out, re.MULTILINE)
    assert [int(a) for a, _, _ in norms] == [1, 2, 3, 4], out
    assert all(float(h2) > 0 and float(hm) > 0 for _, h2, hm in norms), out
    assert "one run, noise seed 1, 45 s:" in out, out
    # {fault label: {observer: the agents it named during the fault}}
    named: dict[str, dict[int, set[int]]] = {}
    fault = None
    for line in out.splitlines():
        head = re.match(r"^  (f\d+) on \[[\d.]+, [\d.]+\) s:$", line)
        if head:
            fault = head[1]
            named[fault] = {}
            continue
        row = re.match(r"^    agent (\d+)'s observer names (.+)$", line)
        if row:
            assert fault is not None, out
            names = set() if row[2] == "nobody" else {int(n) for n in re.findall(r"agent (\d+)", row[2])}
            named[fault][int(row[1])] = names
    assert list(named) == ["f1", "f4"], out   # the third fault, at [60, 70) s, starts after the stop
    for label, faulty in (("f1", 1), ("f4", 4)):
        assert set(named[label]) == {1, 2, 3, 4}, out
        assert any(faulty in names for names in named[label].values()), f"nobody named agent {faulty}:\n{out}"


def _submodule_imports(source: str, filename: str = "<example>") -> list[str]:
    """Where ``source`` reaches past ``import masfdi``: ``import masfdi.x``, ``from masfdi.x import ...``, or
    ``from masfdi import x`` of a name that is no public API name (a module, or something private)."""
    import ast

    import masfdi
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found += [f"{filename}:{node.lineno}: import {a.name}" for a in node.names if a.name.startswith("masfdi.")]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.startswith("masfdi."):
                found.append(f"{filename}:{node.lineno}: from {node.module} import ...")
            elif node.module == "masfdi":
                found += [f"{filename}:{node.lineno}: from masfdi import {a.name}" for a in node.names
                          if a.name not in masfdi.__all__]
    return found


def test_examples_use_the_public_api_only():
    """docs/api.md promises that the scripts in examples/ use nothing but ``import masfdi``."""
    scripts = sorted(EXAMPLES.glob("*.py"))
    assert EXAMPLES / "design_and_cosimulate.py" in scripts
    problems = [p for script in scripts for p in _submodule_imports(script.read_text(encoding="utf-8"), script.name)]
    assert not problems, "examples import masfdi's modules rather than `import masfdi`:\n" + "\n".join(problems)
    # the check catches each way around the public API (so a pass means something)
    for bad in ("import masfdi.network", "from masfdi.network import run_parameters",
                "from masfdi import workflow", "import os, masfdi.jobs.workflow as wf"):
        assert _submodule_imports(bad), bad
    assert not _submodule_imports("import masfdi\nfrom masfdi import load_spec\nimport masfdix")


def test_the_reference_system_example_writes_the_archive_augment_reads(tmp_path, capsys):
    from native_support import need_compiler
    from masfdi.build_fmus.ssp import check_ssp
    from masfdi.jobs.augment import read_config
    need_compiler()
    from reference_system import main
    assert main([str(tmp_path / "sys")]) == 0
    ssp = tmp_path / "sys" / "plants.ssp"
    assert f"next: masfdi augment {ssp} --out" in capsys.readouterr().out
    check_ssp(ssp)   # raises, naming the element, on an archive that is not well formed
    config = read_config(ssp.with_suffix(".toml"), ssp)
    assert [a["component"] for a in config["agents"]] == ["plant1", "plant2", "plant3", "plant4"]
    assert main([]) == 2 and "masfdi augment DIR/plants.ssp" in capsys.readouterr().out
