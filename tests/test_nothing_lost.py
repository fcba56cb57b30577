"""Nothing lost on a refusal: an output folder is one transaction (masfdi.files.OutputFolders), and an
output that is one of the command's inputs is refused before anything is written.

Each case goes through the command line: exit 2, one line on stderr, and the folder byte-identical
to before (every file's bytes and mode, every folder, compared as a snapshot)."""
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from masfdi import cli
from masfdi.errors import SpecError
from masfdi.files import OutputFolders


def masfdi(*args, cwd):
    return subprocess.run([sys.executable, "-m", "masfdi", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


def snapshot(root: Path) -> dict:
    """Every entry under ``root``: relative path -> (mode, bytes) of files, mode of folders."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = (st.st_mode, p.read_bytes() if p.is_file() else None)
    return out


def earlier_run(folder: Path) -> None:
    """A folder as a complete earlier `masfdi run` leaves it (the bytes stand for its outputs)."""
    for rel in ("report.json", "results.csv", "report.html", "status.json", "actuator/report.json",
                "actuator/results.csv", "actuator/design.json", "actuator/network.ssp", "actuator/status.json",
                "actuator/fmus/agent1_plant.fmu", "actuator/fmus/network.json", "sensor/report.json",
                "notes.txt"):
        p = folder / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(f"earlier {rel}\n".encode())
    (folder / "actuator" / "report.json").chmod(0o600)


def paper_toml() -> str:
    return resources.files("masfdi").joinpath("data/paper.toml").read_text(encoding="utf-8")


def one_line_refusal(r, *words):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("masfdi: error: "), r.stderr
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def test_a_refused_run_leaves_an_earlier_run_exactly_as_it_was(tmp_path):
    """The issue's example: a spec whose relative model is not detectable, over a complete earlier run."""
    spec = tmp_path / "undetectable.toml"
    text = paper_toml()
    undetectable = ("A  = [[-1.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, 0.05]]\nB  = [[1.0], [0.0], [1.0]]\n"
                    "C  = [[1.0, 0.2, 0.0], [0.3, 1.0, 0.0]]")
    agent4 = ("A  = [[-1.0, 0.0, 0.05], [0.0, -3.6, 0.0], [-2.0, -10.0, -13.0]]\nB  = [[1.0], [0.0], [1.0]]\n"
              "C  = [[0.7, 0.5, 0.1], [0.5, 0.1, 0.1]]")
    assert agent4 in text
    spec.write_text(text.replace(agent4, undetectable))
    out = tmp_path / "out"
    earlier_run(out)
    before = snapshot(out)
    r = masfdi("run", spec, "--out", out, "--seeds", 2, "--scenario", "actuator", cwd=tmp_path)
    one_line_refusal(r, "not detectable", str(spec))
    assert snapshot(out) == before


def test_a_refusal_found_during_the_run_restores_every_folder(tmp_path, monkeypatch, capsys):
    """A refusal raised after the folders were taken (here by the calibration, as a rate target that its
    runs cannot meet would be): the previous outputs are put back, the ones written removed."""
    out = tmp_path / "out"
    earlier_run(out)
    before = snapshot(out)
    from masfdi.jobs import workflow

    def refuse(design, *a, **k):
        assert (out / "actuator" / "fmus").is_dir()   # the run had started writing
        raise SpecError("spec.toml", "evaluation.false_alarm_rate", "cannot be met on these runs")

    monkeypatch.setattr(workflow, "calibrate", refuse)
    assert cli.main(["run", "--out", str(out), "--seeds", "2", "--scenario", "actuator", "--no-plots"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "masfdi: error: spec.toml: evaluation.false_alarm_rate: cannot be met on these runs"
    assert snapshot(out) == before
    assert not [p for p in out.rglob(".masfdi-previous.*")]


def test_a_run_into_a_new_folder_that_is_refused_leaves_no_folder(tmp_path, monkeypatch):
    from masfdi.jobs import workflow
    monkeypatch.setattr(workflow, "calibrate", lambda *a, **k: (_ for _ in ()).throw(
        SpecError("spec.toml", "seeds", "refused late")))
    out = tmp_path / "new" / "deeper"
    assert cli.main(["run", "--out", str(out), "--seeds", "2", "--scenario", "sensor", "--no-plots"]) == 2
    assert not (tmp_path / "new").exists()


def test_output_folders_drop_the_previous_outputs_on_failure_and_keep_other_files(tmp_path):
    """A failure (not a refusal) leaves no earlier report beside the failed run's own files; files the
    command does not write stay; a leftover of a process that no longer runs is removed."""
    folder = tmp_path / "f"
    earlier_run(folder)
    dead = folder / f"{OutputFolders.PREFIX}999999999"
    dead.mkdir()
    (dead / "report.json").write_text("lost to a SIGKILL")
    with pytest.raises(RuntimeError):
        with OutputFolders([(folder, ("report.json", "results.csv", "status.json"))]):
            (folder / "status.json").write_text("failed")
            raise RuntimeError("disk full")
    assert not (folder / "report.json").exists() and not (folder / "results.csv").exists()
    assert (folder / "status.json").read_text() == "failed"
    assert (folder / "notes.txt").read_text() == "earlier notes.txt\n"
    assert not dead.exists()
    assert not list(folder.glob(f"{OutputFolders.PREFIX}*"))


@pytest.mark.slow
def test_design_save_onto_its_own_spec_is_refused(tmp_path):
    """The issue's example: `design spec.toml --save spec.toml` replaced the spec with design JSON."""
    spec = tmp_path / "spec.toml"
    spec.write_text(paper_toml())
    before = snapshot(tmp_path)
    r = masfdi("design", spec, "--save", spec, cwd=tmp_path)
    one_line_refusal(r, "--save", "the spec", "an input of this command")
    assert snapshot(tmp_path) == before
    # the same file by another path (a link to it) is the same input
    os.symlink(spec, tmp_path / "link.toml")
    before = snapshot(tmp_path)
    r = masfdi("design", "link.toml", "--save", "spec.toml", cwd=tmp_path)
    one_line_refusal(r, "--save")
    assert snapshot(tmp_path) == before


@pytest.mark.slow
def test_ssp_outputs_onto_their_inputs_are_refused(tmp_path):
    """`ssp --design d.json --out d.json` replaced the design with a zip; the same with
    --thresholds-from report.json --out report.json, and with the spec."""
    design = tmp_path / "d.json"
    r = masfdi("design", "--save", design, "--scenario", "sensor", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    report = tmp_path / "report.json"
    report.write_text('{"scenario": "sensor", "thresholds": {"1": 0.1, "2": 0.1, "3": 0.1, "4": 0.1}}')
    (tmp_path / "spec.toml").write_text(paper_toml())
    before = snapshot(tmp_path)
    for args, words in ((("ssp", "--design", design, "--out", design, "--no-thresholds"), ("--design",)),
                        (("ssp", "--design", design, "--thresholds-from", report, "--out", report),
                         ("--thresholds-from",)),
                        (("ssp", tmp_path / "spec.toml", "--out", tmp_path / "spec.toml", "--no-thresholds"),
                         ("the spec",))):
        r = masfdi(*args, cwd=tmp_path)
        one_line_refusal(r, *words, "an input of this command")
        assert snapshot(tmp_path) == before


# --------------------------------------------------------------------------- accepted although meaningless

def spec_with(tmp_path: Path, old: str, new: str, name: str = "spec.toml") -> Path:
    text = paper_toml()
    assert old in text
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old, new, words", [
    ("threshold_margin = 1.2", "threshold_margin = 0.5", ("evaluation.threshold_margin", "false alarms")),
    ("threshold_margin = 1.2", "threshold_margin = 0.999", ("evaluation.threshold_margin", "at least 1")),
    ("power = 0.001", "power = 1e300", ("disturbance.power", "overflow")),
])
@pytest.mark.slow
def test_specs_that_cannot_be_meant_are_refused_before_any_work(tmp_path, old, new, words):
    spec = spec_with(tmp_path, old, new)
    r = masfdi("run", spec, "--out", tmp_path / "out", cwd=tmp_path)
    one_line_refusal(r, *words, str(spec))
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_contradictory_options_are_refused(tmp_path):
    design = tmp_path / "d.json"
    assert masfdi("design", "--save", design, "--scenario", "sensor", cwd=tmp_path).returncode == 0
    report = tmp_path / "r.json"
    report.write_text('{"scenario": "sensor", "thresholds": {"1": 0.1, "2": 0.1, "3": 0.1, "4": 0.1}}')
    spec = spec_with(tmp_path, "seed = 1", "seed = 2")
    before = snapshot(tmp_path)
    r = masfdi("ssp", "--design", design, "--thresholds-from", report, "--no-thresholds", "--out", tmp_path / "a.ssp",
               cwd=tmp_path)
    one_line_refusal(r, "--no-thresholds", "contradicts --thresholds-from")
    r = masfdi("build", spec, "--design", design, "--out", tmp_path / "net", cwd=tmp_path)
    one_line_refusal(r, "given with --design", "give one of them")
    r = masfdi("campaign", spec, "--design", design, "--out", tmp_path / "camp", cwd=tmp_path)
    one_line_refusal(r, "given with --design")
    assert snapshot(tmp_path) == before


@pytest.mark.slow
def test_campaign_amplitudes_that_overflow_are_refused_before_any_work(tmp_path):
    for amplitudes in ("1e300", "1,1e13"):
        r = masfdi("campaign", "--amplitudes", amplitudes, "--out", tmp_path / "camp", "--workers", 1, cwd=tmp_path)
        one_line_refusal(r, "--amplitudes", "overflow")
        assert not (tmp_path / "camp").exists()


@pytest.mark.slow
def test_two_connections_into_one_input_are_refused(tmp_path):
    import json
    net = tmp_path / "net"
    r = masfdi("build", "--scenario", "sensor", "--out", net, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    network = json.loads((net / "network.json").read_text())
    first = network["connections"][0]
    other = next(c for c in network["connections"] if c["to"] != first["to"])
    network["connections"].append({"from": other["from"], "to": first["to"]})
    (net / "network.json").write_text(json.dumps(network))
    r = masfdi("cosim", net, "--out", tmp_path / "res", "--stop", 1, cwd=tmp_path)
    line = one_line_refusal(r, "network.json", f"connections[{len(network['connections']) - 1}]", "fed by connections[0]")
    assert ".".join(first["to"]) in line
    assert not (tmp_path / "res").exists()


def test_a_confirm_time_no_fault_outlasts_is_warned(tmp_path):
    """Legal (a detection-only study) but no fault can be isolated: warned per fault it outlasts (the report
    and the summary carry these lines: tests/test_report_html.py)."""
    from masfdi.model.spec import load_spec, purpose_warnings
    assert purpose_warnings(load_spec(None).for_scenario("actuator")) == purpose_warnings(load_spec(None).for_scenario("sensor")) == []
    spec = load_spec(spec_with(tmp_path, "confirm_time = 0.2", "confirm_time = 10.0")).for_scenario("actuator")
    lines = purpose_warnings(spec)
    assert len(lines) == len(spec.faults) == 3
    assert all("evaluation.confirm_time" in w and "no agent can name this fault" in w for w in lines)
    spec = load_spec(spec_with(tmp_path, "confirm_time = 0.2", "confirm_time = 9.99", "b.toml")).for_scenario("sensor")
    assert purpose_warnings(spec) == []


def test_overlapping_faults_and_a_fault_past_the_run_are_warned(tmp_path):
    from masfdi.model.spec import load_spec, purpose_warnings
    spec = load_spec(spec_with(tmp_path, "stop = 20.0", "stop = 35.0")).for_scenario("actuator")
    (line,) = purpose_warnings(spec)
    assert "faults[1]: overlaps faults[0] on [30, 35) s" in line
    spec = load_spec(spec_with(tmp_path, "stop = 70.0", "stop = 95.0", "b.toml")).for_scenario("actuator")
    (line,) = purpose_warnings(spec)
    assert line.startswith("faults[2].stop: 95 s is after simulation.stop_time (80 s)") and "[60, 80) s only" in line
    # a campaign runs each fault in a case of its own: they cannot overlap there
    spec = load_spec(spec_with(tmp_path, "stop = 20.0", "stop = 35.0", "c.toml")).for_scenario("actuator")
    assert purpose_warnings(spec, one_run=False) == []
