"""Every user mistake on the command line: one line naming the file or option, the field and the problem,
exit code 2, no traceback, and nothing left in the output folder. Checked before any work is done."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from masfdi.cli import main

GOOD_REPORT = [{"scenario": "actuator", "thresholds": {"1": 0.5, "2": 0.25, "3": 0.125, "4": 2.0}}]


def _report(tmp_path, name, data):
    (tmp_path / name).write_text(data if isinstance(data, str) else json.dumps(data))
    return name


def _thresholds(**change):
    report = json.loads(json.dumps(GOOD_REPORT))
    report[0]["thresholds"].update(change.get("set", {}))
    for key in change.get("drop", ()):
        report[0]["thresholds"].pop(key)
    return report


# (label, argv, files to create {name: content}, words in the one line)
CASES = [
    ("run --out an existing file", ["run", "--out", "afile"], {"afile": "x"}, "afile: --out: exists and is not a folder"),
    ("run --out under /proc", ["run", "--out", "/proc/masfdi-x"], {}, "--out: cannot create anything in /proc"),
    ("run --out file/sub", ["run", "--out", "afile/sub"], {"afile": "x"}, "--out: cannot be a folder: "),
    ("build --out an existing file", ["build", "--out", "afile"], {"afile": "x"}, "afile: --out: exists and is not a folder"),
    ("build --out under /proc", ["build", "--out", "/proc/masfdi-x"], {}, "--out: cannot create anything in /proc"),
    ("design --save a folder", ["design", "--save", "adir"], {"adir/": None}, "adir: --save: is a folder"),
    ("design --save under /proc", ["design", "--save", "/proc/masfdi.json"], {}, "--save: cannot create anything in /proc"),
    ("ssp --out a folder", ["ssp", "--no-thresholds", "--out", "adir"], {"adir/": None}, "adir: --out: is a folder"),
    ("ssp without thresholds", ["ssp", "--out", "n.ssp"], {}, "--thresholds-from: (missing): an archive without"),
    ("seeds too many", ["run", "--seeds", "1000000000000"], {}, "argument --seeds: must be between 1 and 10000"),
    ("seeds not a number", ["run", "--seeds", "five"], {}, "argument --seeds: expected a whole number"),
    ("thresholds: no thresholds", ["build", "--out", "o", "--thresholds-from", "r.json"],
     {"r.json": [{"scenario": "actuator"}]}, "r.json: [0].thresholds: missing"),
    ("thresholds: not numeric", ["build", "--out", "o", "--thresholds-from", "r.json"],
     {"r.json": _thresholds(set={"2": "high"})}, "r.json: [0].thresholds.2: must be a finite number > 0, got 'high'"),
    ("thresholds: NaN", ["build", "--out", "o", "--thresholds-from", "r.json"],
     {"r.json": '[{"scenario": "actuator", "thresholds": {"1": NaN, "2": 1, "3": 1, "4": 1}}]'},
     "r.json: [0].thresholds.1: must be a finite number > 0, got nan"),
    ("thresholds: negative", ["build", "--out", "o", "--thresholds-from", "r.json"],
     {"r.json": _thresholds(set={"3": -0.1})}, "[0].thresholds.3: must be a finite number > 0, got -0.1"),
    ("thresholds: unknown agent", ["build", "--out", "o", "--thresholds-from", "r.json"],
     {"r.json": _thresholds(set={"9": 0.1})}, "[0].thresholds.9: agent 9 is not in the network"),
    ("thresholds: partial", ["build", "--out", "o", "--thresholds-from", "r.json"],
     {"r.json": _thresholds(drop=("4",))}, "[0].thresholds: no threshold for agents [4]"),
    ("thresholds: a list of numbers", ["ssp", "--out", "n.ssp", "--thresholds-from", "r.json"],
     {"r.json": [1, 2]}, "r.json: [0]: must be a report object"),
    ("thresholds: other scenario", ["ssp", "--out", "n.ssp", "--thresholds-from", "r.json", "--scenario", "sensor"],
     {"r.json": GOOD_REPORT}, "r.json: scenario: no report for scenario 'sensor'"),
    ("design: binary", ["build", "--out", "o", "--design", "d.json"], {"d.json": b"\x89PNG\x00\xff"},
     "d.json: (file): is not a readable design file"),
    ("spec: bad field", ["run", "bad.toml"], {"bad.toml": "[simulation]\nstep = -1\n"}, "bad.toml: simulation.step: must be > 0"),
]


def _make(tmp_path, files):
    for name, content in files.items():
        if name.endswith("/"):
            (tmp_path / name).mkdir()
        elif isinstance(content, bytes):
            (tmp_path / name).write_bytes(content)
        else:
            _report(tmp_path, name, content)


@pytest.mark.parametrize("label, argv, files, words", CASES, ids=[c[0] for c in CASES])
def test_cli_misuse_is_one_line_exit_2_and_writes_nothing(tmp_path, monkeypatch, capsys, label, argv, files, words):
    monkeypatch.chdir(tmp_path)
    _make(tmp_path, files)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(SystemExit) as stop:  # argparse's errors leave through SystemExit(2)
        raise SystemExit(main(argv))
    err = capsys.readouterr().err
    assert stop.value.code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("masfdi: error: ") and words in lines[0], err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_run_refuses_a_bad_second_scenario_before_running_the_first(tmp_path, monkeypatch, capsys):
    spec = tmp_path / "net.toml"
    from masfdi.model.spec import default_spec, spec_to_dict
    data = spec_to_dict(default_spec())
    sensor = next(f for f in data["faults"] if f["kind"] == "sensor")
    sensor["amplitude"] = [0.1, 0.2, 0.3]   # agents have two outputs: wrong for the sensor preset only
    spec.write_text(_toml(data))
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(spec), "--out", "o", "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "faults[" in err and "has 3 entries but agent" in err and "scenario 'sensor'" in err
    assert not (tmp_path / "o").exists()


def _toml(data: dict) -> str:
    out = [f'name = "{data["name"]}"']
    for table in ("simulation", "disturbance", "evaluation", "design"):
        out.append(f"[{table}]")
        out += [f"{k} = {json.dumps(v)}" for k, v in data[table].items()]
    for key in ("agents", "faults"):
        for item in data[key]:
            out.append(f"[[{key}]]")
            out += [f"{k} = {json.dumps(v)}" for k, v in item.items()]
    return "\n".join(out) + "\n"


def test_libcosim_engine_without_libcosimpy_says_what_to_install(tmp_path):
    code = ("import sys; sys.modules['libcosimpy'] = None\n"
            "from masfdi.cli import main\n"
            "raise SystemExit(main(['run', '--engine', 'libcosim', '--out', 'o']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == ("masfdi: error: --engine: libcosim: libcosimpy is not installed: "
                                   "pip install 'masfdi[libcosim]'")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_sigterm_stops_a_run_cleanly_and_the_folder_says_so(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "masfdi", "run", "--scenario", "actuator", "--seeds", "1",
                             "--no-plots", "--out", "o"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(tmp_path)})
    status = tmp_path / "o" / "actuator" / "status.json"
    import time
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not (tmp_path / "o" / "actuator" / "fmus" / "network.json").exists():
        time.sleep(0.2)
    time.sleep(1.0)   # into the calibration runs
    proc.terminate()
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "masfdi: terminated" in err and "Traceback" not in err
    assert json.loads(status.read_text())["state"] == "interrupted"
    assert json.loads((tmp_path / "o" / "status.json").read_text())["state"] == "interrupted"
    assert not (tmp_path / "o" / "actuator" / "report.json").exists()
    leftovers = [p.name for p in Path(tmp_path).iterdir() if p.name.startswith(("masfdi_run_", "tmp"))]
    assert leftovers == [], leftovers
