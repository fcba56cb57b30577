"""Wrong inputs through the command line (``python -m masfdi``, as a user runs it): refused before any work,
in one line in the user's terms, exit 2, no traceback, and the folder exactly as it was. The classes of
issue 24 covered here: found late or half-written, messages in the code's words, and the wrong inputs
found by trying (empty values, a design given as the spec, a stop time between steps)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from paper_specs import PAPER, short_paper


def _spec(**change) -> str:
    """The paper's spec with ``key = value`` lines replaced (the first line of each key)."""
    text = PAPER
    for key, value in change.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, count=1, flags=re.M)
        assert n == 1, key
    return text


SHORT = short_paper()

TIME_DECREASES = "time,a\n0,1\n0.1,2\n0.05,3\n"
REFERENCE = {"ref/m_ref.csv": "time,a\n0,1\n0.1,2\n0.2,3\n",
             "ref/m_ref.opt": "StartTime, 0.0\nStopTime, 0.2\nStepSize, 0.1\nRelTol, 1e-06\nAbsTol, 1e-09\n"}


def _tree(root: Path) -> dict:
    """Every file and folder under ``root`` with its bytes: the folder "exactly as it was"."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def _masfdi(args, cwd: Path, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "masfdi", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "TMPDIR": str(cwd)})


def _write(tmp_path: Path, files: dict) -> None:
    for name, content in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


# (label, argv, files {name: text or bytes}, the words of the one line)
CASES = [
    # found late: each refused before any work (the example, then one of the same kind)
    ("campaign --out a file", ["campaign", "--out", "afile"], {"afile": "x"}, "afile: --out: exists and is not a folder"),
    ("conformance export --out a file", ["conformance", "export", "--out", "afile"], {"afile": "x"},
     "afile: --out: exists and is not a folder"),
    ("conformance export --seeds 100000", ["conformance", "export", "--seeds", "100000", "--out", "kit"], {},
     "argument --seeds: must be between 1 and 10000, got 100000"),
    ("design: 10^8 steps", ["design", "tiny.toml", "--save", "d.json"], {"tiny.toml": _spec(step="1e-6")},
     "tiny.toml: simulation.stop_time: 80000000 steps x 111 outputs need"),
    ("build: 10^8 steps", ["build", "tiny.toml", "--out", "o"], {"tiny.toml": _spec(step="1e-6")},
     "tiny.toml: simulation.stop_time: 80000000 steps x 111 outputs need"),
    # messages in the user's words
    ("conformance check: time decreases", ["conformance", "check", "r.csv", "--reference", "ref"],
     {"r.csv": TIME_DECREASES, **REFERENCE}, "r.csv: time: decreases at line 4 (0.05 after 0.1)"),
    ("spec not UTF-8", ["design", "latin.toml"], {"latin.toml": PAPER.encode() + "# café\n".encode("latin-1")},
     f"latin.toml: (file): is not UTF-8 text (byte 0xe9 on line {PAPER.count(chr(10)) + 1}); save it as UTF-8"),
    ("spec in UTF-16", ["design", "u16.toml"], {"u16.toml": PAPER.encode("utf-16")},
     "u16.toml: (file): is UTF-16 text; save it as UTF-8"),
    # tried: wrong inputs found and fixed
    ("a design file as the spec", ["build", "d.json", "--out", "o"], {"d.json": json.dumps({"format": "masfdi-design/1"})},
     "d.json: (file): is a design file (give it with --design), not a network spec (TOML)"),
    ("build --out ''", ["build", "--out", ""], {}, "--out: is empty"),
    ("run --out ''", ["run", "--out", ""], {}, "--out: is empty"),
    ("conformance export --out ''", ["conformance", "export", "--out", ""], {}, "--out: is empty"),
    ("build --design ''", ["build", "--out", "o", "--design", ""], {}, "--design: is empty"),
    ("build --thresholds-from ''", ["build", "--out", "o", "--thresholds-from", ""], {}, "--thresholds-from: is empty"),
    ("design ''", ["design", ""], {}, "an argument: is empty"),
    ("stop_time between steps", ["design", "s.toml"], {"s.toml": _spec(stop_time="80.005")},
     "s.toml: simulation.stop_time: 80.005 s is not a whole number of steps of 0.01 s"),
    # an empty item of a comma-separated option was dropped: "1,,2" ran the campaign of 1 and 2, exit 0
    ("campaign --amplitudes 1,,2", ["campaign", "--amplitudes", "1,,2", "--out", "c"], {},
     "--amplitudes: 1,,2: has an empty item"),
    ("conformance export --agents 1,4,", ["conformance", "export", "--agents", "1,4,", "--out", "kit"], {},
     "--agents: 1,4,: has an empty item"),
    ("linearize --y y1,,y2", ["linearize", "x.fmu", "--y", "y1,,y2"], {}, "--y: y1,,y2: has an empty item"),
]


@pytest.mark.slow
@pytest.mark.parametrize("label, argv, files, words", CASES, ids=[c[0] for c in CASES])
def test_a_wrong_input_is_one_line_exit_2_and_leaves_the_folder_as_it_was(tmp_path, label, argv, files, words):
    _write(tmp_path, files)
    before = _tree(tmp_path)
    done = _masfdi(argv, tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("masfdi: error: ") and words in lines[0], done.stderr
    assert "np.float64" not in lines[0] and "Traceback" not in done.stderr
    assert _tree(tmp_path) == before


@pytest.mark.slow
@pytest.mark.parametrize("out", ["kit", "new/deeper/kit"])
def test_conformance_export_refused_for_its_stop_time_creates_no_kit_folder(tmp_path, out):
    """The issue's example (a stop time before any flag) left an empty kit folder; a nested one left them all."""
    _write(tmp_path, {"short.toml": SHORT})
    before = _tree(tmp_path)
    done = _masfdi(["conformance", "export", "short.toml", "--agents", "1", "--seeds", "1", "--stop-time", "5.5",
                    "--out", out], tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("masfdi: error: --stop-time: 5.5: agent1_observer raises no "
                                                   "flag by 5.5 s"), done.stderr
    assert _tree(tmp_path) == before


@pytest.mark.slow
def test_a_spec_with_a_byte_order_mark_is_read_as_without(tmp_path):
    """The issue's example: "Invalid statement (line 1, col 1)" for a spec an editor saved with a UTF-8 BOM."""
    from masfdi.model.spec import load_spec
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + SHORT.encode())
    (tmp_path / "plain.toml").write_text(SHORT)
    done = _masfdi(["design", "bom.toml", "--save", "d.json"], tmp_path)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert "design saved to d.json" in done.stdout
    from masfdi.design.synthesis import load_design
    from masfdi.model.spec import spec_to_dict
    assert spec_to_dict(load_design(tmp_path / "d.json").spec) == \
        spec_to_dict(load_spec(tmp_path / "plain.toml").for_scenario("actuator"))


@pytest.mark.slow
def test_a_result_csv_with_a_byte_order_mark_is_checked_as_without(tmp_path):
    _write(tmp_path, REFERENCE)
    (tmp_path / "r.csv").write_bytes(b"\xef\xbb\xbf" + REFERENCE["ref/m_ref.csv"].encode())
    done = _masfdi(["conformance", "check", "r.csv", "--reference", "ref"], tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "PASSED: all 1 variables within the tolerance" in done.stdout


def test_messages_show_numbers_as_the_user_writes_them():
    import numpy as np
    from masfdi.errors import shown
    assert [shown(x) for x in (np.float64(5.99), np.int64(3), np.bool_(False), 0.1, "x")] == \
        ["5.99", "3", "false", "0.1", "'x'"]


LINEARIZE = [  # tried: each was a traceback (exit 1) or a meaningless model (exit 0)
    ("--eps 0", ["--eps", "0"], "--eps: 0.0: must be a relative step between 0 and 1"),
    ("--eps -1", ["--eps", "-1"], "--eps: -1.0: must be a relative step between 0 and 1"),
    ("--time nan", ["--time", "nan"], "--time: nan: must be a finite number of seconds"),
    ("--states nan", ["--states", "nan,1"], "--states: nan,1.0: must be finite numbers"),
    ("--set beyond the doubles", ["--set", "mu=1e400"], "--set: mu=1e400: the value '1e400' is not finite"),
    ("--set a list on a scalar", ["--set", "mu=[1, 2]"], "start.mu: is a scalar Real, got a list of 2"),
    ("y twice", ["--y", "x0,x0"], "y: x0 is taken twice"),
    ("model not finite there", ["--states", "1e300,1e300"],
     "(FMU): its derivatives at the operating point are not finite (d der(x1) / d x0 = nan)"),
]


@pytest.mark.slow
@pytest.mark.parametrize("label, extra, words", LINEARIZE, ids=[c[0] for c in LINEARIZE])
def test_linearize_refuses_an_operating_point_or_step_that_means_nothing(tmp_path, plant_fmu, label, extra, words):
    fmu = plant_fmu("VanDerPol2")
    done = _masfdi(["linearize", str(fmu), "--out", "lin.toml", *extra], tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("masfdi: error: ") and words in lines[0], done.stderr
    assert not (tmp_path / "lin.toml").exists()


BEFORE_DESIGN = [  # tried: each was refused only after the design (13 s; 26 s for the sensor scenario)
    ("build: a partial report", ["build", "--out", "o", "--thresholds-from", "r.json"],
     "r.json: [0].thresholds: no threshold for agents [2, 3, 4]"),
    ("ssp: a partial report", ["ssp", "--out", "n.ssp", "--thresholds-from", "r.json"],
     "r.json: [0].thresholds: no threshold for agents [2, 3, 4]"),
    ("build: a report of another scenario", ["build", "--scenario", "sensor", "--out", "o", "--thresholds-from", "r.json"],
     "r.json: scenario: no report for scenario 'sensor'"),
    ("conformance export: no such agent", ["conformance", "export", "--agents", "1,9", "--out", "kit"],
     "--agents: 9: is not an agent of the network"),
    ("conformance export: stop before t_skip", ["conformance", "export", "--stop-time", "3", "--out", "kit"],
     "--stop-time: 3.0: must be a whole number of steps of 0.01 s and later than t_skip = 5 s"),
]


@pytest.mark.parametrize("label, argv, words", BEFORE_DESIGN, ids=[c[0] for c in BEFORE_DESIGN])
def test_inputs_are_checked_before_the_design(tmp_path, monkeypatch, capsys, label, argv, words):
    import masfdi.campaign.runner   # noqa: F401 - modules that bind design_network at import: bound to the real one
    import masfdi.conformance.kit  # noqa: F401
    import masfdi.design.synthesis
    import masfdi.jobs.workflow  # noqa: F401
    from masfdi.cli import main

    def no_design(*args, **kwargs):
        raise AssertionError("designed before the inputs were checked")

    monkeypatch.setattr(masfdi.design.synthesis, "design_network", no_design)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "r.json").write_text(json.dumps([{"scenario": "actuator", "thresholds": {"1": 0.1}}]))
    before = _tree(tmp_path)
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("masfdi: error: ") and words in lines[0], lines
    assert _tree(tmp_path) == before


@pytest.mark.slow
def test_a_local_cluster_says_nothing_when_port_8787_is_taken():
    """Tried: a campaign beside another Dask cluster printed "UserWarning: Port 8787 is already in use" (the
    scheduler's HTTP routes, served even without a dashboard) among its lines."""
    import socket
    import warnings
    from masfdi.executor import Executor
    holder = socket.socket()
    try:
        holder.bind(("127.0.0.1", 8787))
        holder.listen()
    except OSError:
        pass   # taken already, by another cluster: the case in question all the same
    try:
        with warnings.catch_warnings(record=True) as caught, Executor(workers=2) as ex:
            warnings.simplefilter("always")
            assert ex.map(abs, [-1, -2]) == [1, 2]
        assert not [w for w in caught if "8787" in str(w.message)], [str(w.message) for w in caught]
    finally:
        holder.close()
