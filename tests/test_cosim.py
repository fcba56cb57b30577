"""masfdi cosim: a built network or an SSP archive run as it is, in either engine."""
import json
import shutil

import numpy as np
import pytest

from masfdi.build_fmus.ssp import export_ssp
from masfdi.cli import main
from masfdi.jobs.cosim import cosimulate, parse_assignment
from masfdi.errors import InputError

THRESHOLDS = {1: 0.0221, 2: 0.0200, 3: 0.0223, 4: 0.0104}  # calibrated by masfdi run (README)


@pytest.fixture(scope="module")
def network_with_thresholds(built_network):
    return built_network("actuator", THRESHOLDS)


@pytest.mark.slow
def test_a_network_folder_with_thresholds_isolates_as_built(network_with_thresholds, tmp_path):
    run = cosimulate(network_with_thresholds, tmp_path / "o", stop_time=25.0, parameters={})
    assert json.loads((tmp_path / "o" / "status.json").read_text()) == {"state": "complete"}
    decisions = json.loads((tmp_path / "o" / "decisions.json").read_text())
    assert decisions == run.decisions and set(decisions) == {f"agent{i}_observer" for i in (1, 2, 3, 4)}
    for spans in decisions.values():   # f1 on [10, 20): every observer names agent 1, and only then
        assert [s["names"] for s in spans] == [1]
        assert 10.0 < spans[0]["start"] < 11.0 and 20.0 < spans[0]["stop"] < 25.0
    header = (tmp_path / "o" / "results.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time" and len(header) == 112


@pytest.mark.slow
def test_an_archive_runs_the_same_in_both_engines_and_set_overrides_a_binding(network_with_thresholds, tmp_path):
    ssp = export_ssp(network_with_thresholds, tmp_path / "net.ssp", parameters={"agent1_plant": {"noise_seed": 3}})
    record = ["agent1_observer.J[1]", "agent4_observer.decision"]
    a = cosimulate(ssp, tmp_path / "a", stop_time=12.0, record=record, engine="fmpy")
    b = cosimulate(ssp, tmp_path / "b", stop_time=12.0, record=record, engine="libcosim")
    assert sorted(a.results.signals) == sorted(record)
    for name in record:
        assert np.array_equal(a.results.signals[name], b.results.signals[name]), name
    c = cosimulate(ssp, tmp_path / "c", stop_time=12.0, record=record, parameters={"agent1_plant": {"noise_seed": 4}})
    assert not np.array_equal(a.results.signals["agent1_observer.J[1]"], c.results.signals["agent1_observer.J[1]"])


@pytest.mark.parametrize("text", ["agent1_observer.J_th", "J_th=0.1", "agent1_observer.=1", "agent1_observer.J_th="])
def test_bad_assignments(text):
    with pytest.raises(InputError, match="expected instance.variable=value"):
        parse_assignment(text)


def test_assignments_keep_the_value_text_for_the_variables_own_type():
    assert parse_assignment("agent1_plant.noise_seed=7") == ("agent1_plant", "noise_seed", "7")
    assert parse_assignment("agent1_observer.J_th = 0.05") == ("agent1_observer", "J_th", "0.05")


def test_cli_cosim_errors_are_one_line(network_with_thresholds, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    for argv, words in [(["cosim", "notes.txt", "--out", "o"], "notes.txt: (source): is neither a network folder"),
                        (["cosim", "missing", "--out", "o"], "missing: (source): no such file or folder"),
                        (["cosim", str(network_with_thresholds), "--record", "agent1_observer.nope", "--out", "o"],
                         "--record: agent1_observer.nope: agent1_observer has no output 'nope'"),
                        (["cosim", str(network_with_thresholds), "--set", "agent9_plant.noise_seed=1", "--out", "o"],
                         "--set: agent9_plant.noise_seed: no component agent9_plant in the network")]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
    with pytest.raises(InputError, match="record: nope.x: no component nope"):
        cosimulate(network_with_thresholds, tmp_path / "x", record=["nope.x"])


# ---------------------------------------------------------------------------- wrong inputs (issue 24)
# Each through the command line: exit 2, one line on stderr, and the output folder exactly as it was.

def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} \
        if folder.exists() else None


def _refused(argv, out, capsys, words, code=2):
    """``masfdi argv`` exits ``code`` with one stderr line holding every one of ``words``, and
    ``out`` is byte for byte what it was (or still absent)."""
    before = _snapshot(out)
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for w in words:
        assert w in err[0], (w, err[0])
    assert _snapshot(out) == before
    return err[0]


@pytest.fixture
def earlier_run(tmp_path):
    """An output folder that holds an earlier run's files, which a refused run must leave alone."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "status.json").write_text('{"state": "complete"}')
    (out / "results.csv").write_text("time,x\n0.0,1.0\n")
    return out


def _truncated_copy(network, tmp_path, name, keep=1 / 3):
    net = tmp_path / "net"
    shutil.copytree(network, net)
    blob = (net / f"{name}.fmu").read_bytes()
    (net / f"{name}.fmu").write_bytes(blob[: int(len(blob) * keep)])
    return net


@pytest.mark.parametrize("broken", ["agent1_stimulus", "agent2_observer"])  # the first FMU read; an observer
def test_a_truncated_fmu_is_named_by_its_own_component(network_with_thresholds, tmp_path, capsys, earlier_run, broken):
    net = _truncated_copy(network_with_thresholds, tmp_path, broken)
    line = _refused(["cosim", str(net), "--out", str(earlier_run)], earlier_run, capsys,
                    [f"{net / broken}.fmu: {broken}: is not a readable FMU"])
    others = {f"agent{i}_{r}" for i in (1, 2, 3, 4) for r in ("stimulus", "plant", "observer")} - {broken}
    assert not any(f"{o}:" in line for o in others), line
    # and the same in the libcosim engine, into a folder that does not exist yet
    _refused(["cosim", str(net), "--engine", "libcosim", "--out", str(tmp_path / "new")], tmp_path / "new", capsys,
             [f"{broken}.fmu: {broken}: is not a readable FMU"])


def test_a_truncated_or_damaged_archive_is_refused_in_one_line(network_with_thresholds, tmp_path, capsys,
                                                               earlier_run):
    import zipfile
    ssp = export_ssp(network_with_thresholds, tmp_path / "net.ssp")
    blob = ssp.read_bytes()
    (tmp_path / "cut.ssp").write_bytes(blob[: len(blob) // 2])       # truncated: no zip directory left
    _refused(["cosim", str(tmp_path / "cut.ssp"), "--out", str(earlier_run)], earlier_run, capsys,
             ["cut.ssp: (source): is not a zip archive"])
    (tmp_path / "hole.ssp").write_bytes(blob[: len(blob) // 2] + blob[-4000:])  # the directory, half the data
    _refused(["cosim", str(tmp_path / "hole.ssp"), "--out", str(earlier_run)], earlier_run, capsys,
             ["hole.ssp: is a damaged or truncated zip archive"])
    with zipfile.ZipFile(ssp) as zf:   # the system description's compressed bytes damaged
        info = zf.getinfo("SystemStructure.ssd")
    damaged = bytearray(blob)
    first = info.header_offset + 30 + len(info.filename) + 40
    damaged[first:first + 200] = bytes(b ^ 0x5A for b in damaged[first:first + 200])
    (tmp_path / "flip.ssp").write_bytes(bytes(damaged))
    _refused(["cosim", str(tmp_path / "flip.ssp"), "--out", str(earlier_run)], earlier_run, capsys,
             ["flip.ssp: is a damaged", "zip archive"])


@pytest.mark.parametrize("assignment, words", [
    ("agent1_plant.noise_seed=4294967297", ["--set: agent1_plant.noise_seed: is an Integer (32-bit): 4294967297 "
                                            "is outside -2147483648..2147483647"]),
    ("agent1_plant.noise_seed=1.5", ["--set: agent1_plant.noise_seed: is an Integer: 1.5 is not a whole number"]),
    ("agent1_observer.J_th=nan", ["--set: agent1_observer.J_th: is a Real: nan is not a finite number"]),
    ("agent1_observer.J_th=high", ["--set: agent1_observer.J_th: is a Real: high is not a number"]),
    ("agent1_plant.internal_noise=maybe", ["--set: agent1_plant.internal_noise: is a Boolean: maybe is not true"]),
    ("agent1_observer.bogus=1", ["--set: agent1_observer.bogus: no such variable in agent1_observer", "J_th"]),
    # the name before fault amplitudes became one vector per episode (a comma split other tools' CSV headers)
    ("agent1_stimulus.fault_amplitude[1,1]=2", ["--set: agent1_stimulus.fault_amplitude[1,1]: no such variable in "
                                                 "agent1_stimulus: it is fault_amplitude_1[1] now"]),
    ("agent1_observer.decision=1", ["--set: agent1_observer.decision: is an output"]),
    ("agent1_plant.noise_seed=-1", ["--set: agent1_plant.noise_seed: -1 is below its declared min = 0"]),
    ("agent1_observer.J_th=-1", ["--set: agent1_observer.J_th: -1 is below its declared min = 0"]),   # ran, exit 0
    ("agent1_observer.t_skip=-3", ["--set: agent1_observer.t_skip: -3 is below its declared min = 0"]),
    ("agent1_observer.window=1e9", ["--set: agent1_observer.window: 1e+09 s is longer than the run"]),
    ("agent1_observer.confirm_time=0.123", ["--set: agent1_observer.confirm_time: confirm_time (0.123 s) is not "
                                            "a whole multiple of the step size (0.01 s)"]),
])
def test_a_set_value_is_typed_by_its_variable(network_with_thresholds, capsys, earlier_run, assignment, words):
    _refused(["cosim", str(network_with_thresholds), "--set", assignment, "--out", str(earlier_run)], earlier_run,
             capsys, words)


@pytest.mark.parametrize("options, words", [
    # the second --set of a variable silently won; "a,,b" dropped an item
    (["--set", "agent1_observer.J_th=0.1", "--set", "agent1_observer.J_th=0.2"],
     ["--set: agent1_observer.J_th=0.2: sets agent1_observer.J_th a second time"]),
    (["--record", "agent1_observer.J[1],,agent1_observer.decision"], ["--record: ", "has an empty item"]),
])
def test_an_option_given_ambiguously_is_refused(network_with_thresholds, capsys, earlier_run, options, words):
    _refused(["cosim", str(network_with_thresholds), *options, "--out", str(earlier_run)], earlier_run, capsys, words)


def test_a_stored_network_with_the_old_fault_amplitude_name_is_refused_naming_the_new(
        network_with_thresholds, tmp_path, capsys, earlier_run):
    import shutil

    stored = tmp_path / "net"
    shutil.copytree(network_with_thresholds, stored)
    net = json.loads((stored / "network.json").read_text())
    net["parameters"]["agent1_stimulus"] = {"fault_amplitude[1,1]": 0.0}
    (stored / "network.json").write_text(json.dumps(net))
    _refused(["cosim", str(stored), "--out", str(earlier_run)], earlier_run, capsys,
             [f"{stored / 'network.json'}: parameters.agent1_stimulus.fault_amplitude[1,1]: no such variable in "
              "agent1_stimulus: it is fault_amplitude_1[1] now"])
    # the numpy reference, which reads the same parameters
    from masfdi.engines.reference import numpy_arguments
    from masfdi.errors import InputError

    class Design:  # numpy_arguments reads the spec only
        from masfdi.model.spec import default_spec
        spec = default_spec().for_scenario("actuator")
    with pytest.raises(InputError, match=r"fault_amplitude\[1,1\]: no such variable \(renamed: fault_amplitude_1\[1\]\)"):
        numpy_arguments(Design, {"agent1_stimulus": {"fault_amplitude[1,1]": 1.0}})
    assert numpy_arguments(Design, {"agent1_stimulus": {"fault_amplitude_1[1]": 2.5}})["fault_amplitudes"][0][0] == 2.5


@pytest.mark.slow
def test_a_set_value_of_the_right_type_reaches_the_fmu(network_with_thresholds, tmp_path, capsys):
    """The same text typed by the variable: 3 and 3.0 are the same Integer seed, 4 another."""
    def j(tag, seed):
        out = tmp_path / tag
        assert main(["cosim", str(network_with_thresholds), "--stop", "2", "--record", "agent1_observer.J[1]",
                     "--set", f"agent1_plant.noise_seed={seed}", "--out", str(out)]) == 0
        return (out / "results.csv").read_text()
    three = j("a", "3")
    assert j("b", "3.0") == three and j("c", "4") != three
    capsys.readouterr()


@pytest.mark.parametrize("args, words", [
    (["--stop", "12.005"], ["--stop: 12.005: 12.005 s is not a whole number of steps of 0.01 s; the nearest that "
                            "are: 12 s and 12.01 s"]),
    (["--step", "0.003"], ["--step: 0.003: the network's stop time: 80 s is not a whole number of steps of 0.003 s; "
                           "the nearest that are: 79.998 s and 80.001 s"]),
    (["--step", "2", "--stop", "10"], ["--step: 2: agent1_plant.noise_correlation_time", "whole multiple"]),
    (["--step", "nan"], ["--step: nan: must be a positive number of seconds"]),
    (["--stop", "0.001"], ["--stop: 0.001: 0.001 s is shorter than one step (0.01 s)"]),
])
def test_a_stop_or_step_off_the_grid_is_refused_before_any_step(network_with_thresholds, capsys, earlier_run,
                                                                 args, words):
    line = _refused(["cosim", str(network_with_thresholds), *args, "--out", str(earlier_run)], earlier_run, capsys,
                    words)
    assert "run_network" not in line


def test_a_spec_stop_time_off_the_grid_names_the_nearest(tmp_path, capsys, earlier_run):
    from importlib import resources
    text = resources.files("masfdi").joinpath("data/paper.toml").read_text(encoding="utf-8")
    assert "stop_time = 80.0" in text
    spec = tmp_path / "spec.toml"
    spec.write_text(text.replace("stop_time = 80.0", "stop_time = 80.005"), encoding="utf-8")
    _refused(["run", str(spec), "--out", str(earlier_run)], earlier_run, capsys,
             ["spec.toml: simulation.stop_time: 80.005 s is not a whole number of steps of 0.01 s; the nearest that are: "
              "80 s and 80.01 s"])
    spec.write_text(text.replace("stop_time = 80.0", "stop_time = 80.01"), encoding="utf-8")
    from masfdi.model.spec import load_spec
    assert load_spec(spec).simulation.stop_time == 80.01   # on the grid: taken


def test_a_bad_binding_in_network_json_is_refused_before_anything_runs(network_with_thresholds, tmp_path, capsys,
                                                                         earlier_run):
    net = tmp_path / "net"
    shutil.copytree(network_with_thresholds, net)
    spec = json.loads((net / "network.json").read_text())
    spec["parameters"]["agent2_plant"] = {"noise_seed": 2 ** 32 + 1}
    (net / "network.json").write_text(json.dumps(spec))
    _refused(["cosim", str(net), "--out", str(earlier_run)], earlier_run, capsys,
             [f"{net / 'network.json'}: parameters.agent2_plant.noise_seed: is an Integer (32-bit): 4294967297"])


def _rezipped(network, tmp_path, name, edit):
    """A copy of ``network`` whose ``name``.fmu is rewritten member by member: ``edit(member, data)``
    gives the new data, or None to leave the member out."""
    import zipfile
    net = tmp_path / "net"
    shutil.copytree(network, net)
    fmu = net / f"{name}.fmu"
    with zipfile.ZipFile(fmu) as zin:
        members = [(i, zin.read(i.filename)) for i in zin.infolist()]
    with zipfile.ZipFile(fmu, "w") as zout:
        for info, data in members:
            data = edit(info.filename, data)
            if data is not None:
                zout.writestr(info, data)
    return net


@pytest.mark.parametrize("edit, words", [
    (lambda m, d: d[: len(d) // 3] if m.startswith("binaries/linux64/") else d,   # loading it dies of SIGBUS
     "agent2_observer: has a truncated binary (binaries/linux64/agent2_observer.so"),
    (lambda m, d: None if m == "resources/masfdi_observer.py" else d,             # pythonfmu then segfaults
     "agent2_observer: is a pythonfmu FMU without its slave module"),
    (lambda m, d: None if m.startswith("binaries/linux64/") else d,
     "agent2_observer: has no binary for this platform"),
])
def test_an_fmu_that_would_crash_the_process_is_refused_first(network_with_thresholds, tmp_path, capsys,
                                                               earlier_run, edit, words):
    net = _rezipped(network_with_thresholds, tmp_path, "agent2_observer", edit)
    for engine in ("fmpy", "libcosim"):
        _refused(["cosim", str(net), "--engine", engine, "--out", str(earlier_run)], earlier_run, capsys,
                 [f"{net / 'agent2_observer.fmu'}: {words}"])
