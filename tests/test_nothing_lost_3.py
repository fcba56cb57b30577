"""Nothing lost, round three (issue 33): inputs that outputs destroyed, answers that were silently wrong,
and tracebacks for user mistakes. Each case goes through the command line (``masfdi.cli.main``): exit 2,
one line ``masfdi: error: file: field: problem``, no traceback, and the folders byte-identical after a
refusal (every entry's type, mode, bytes and link target)."""
from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

import pytest

from masfdi import cli
from masfdi.model.spec import default_spec, dumps_toml, spec_to_dict

PAPER = spec_to_dict(default_spec())


def tree(root: Path) -> dict:
    """Every entry under ``root``: a link's target, a file's mode and bytes, a folder's mode."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        if p.is_symlink():
            out[str(p.relative_to(root))] = ("link", os.readlink(p))
        else:
            out[str(p.relative_to(root))] = (st.st_mode, p.read_bytes() if p.is_file() else None)
    return out


def refused(capsys, argv: list, *words) -> str:
    """``masfdi argv`` exits 2 with one line holding ``words``; returns the line."""
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if not line.startswith("masfdi: warning")]
    assert code == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("masfdi: error: "), err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def spec_with_plant(folder: Path, fmu: str, agent: int = 1, name: str = "p.toml", **plant) -> Path:
    """The paper's spec whose agent ``agent`` runs on the masfdi plant FMU at ``fmu`` (relative to the spec):
    a plant FMU of the user's that maps onto the agent's model one to one."""
    data = json.loads(json.dumps(PAPER))
    data.pop("name", None)
    for a in data["agents"]:
        if a["id"] == agent:
            a["plant"] = {"fmu": fmu, "u": ["u[1]"], "f": ["f[1]"], "d": ["d[1]"],
                          "y": [f"y[{k + 1}]" for k in range(len(a["C"]))], "start": {"internal_noise": False},
                          **plant}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(dumps_toml(data), encoding="utf-8")
    return folder / name


@pytest.fixture
def network(built_network, tmp_path) -> Path:
    """A copy of the built paper network (actuator scenario), the tests' to change."""
    return Path(shutil.copytree(built_network("actuator"), tmp_path / "net"))


def loop(folder: Path, name: str = "loop") -> Path:
    """A symbolic link that leads back to itself through another."""
    os.symlink(folder / f"{name}.b", folder / name)
    os.symlink(folder / name, folder / f"{name}.b")
    return folder / name


# --------------------------------------------------------------------------- tracebacks for user mistakes

@pytest.mark.parametrize("fmu, words", [
    ("loop", ("symbolic link loop",)),
    ("loop/plant.fmu", ("symbolic link loop",)),
    ("~nosuchuser-masfdi/plant.fmu", ("~nosuchuser-masfdi, which names no user's home folder",)),
    ("plant\0.fmu", ("NUL byte",)),
    ("folder.fmu", ("is a folder, not an FMU file",)),
])
def test_a_plant_path_that_names_no_file_is_refused_in_one_line(tmp_path, capsys, fmu, words):
    loop(tmp_path)
    (tmp_path / "folder.fmu").mkdir()
    spec = spec_with_plant(tmp_path, fmu)
    before = tree(tmp_path)
    refused(capsys, ["build", spec, "--out", tmp_path / "out"], f"{spec}: agents[0].plant.fmu: ", *words)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("argv", [
    ["run", "--out", "{loop}", "--seeds", "1"],
    ["build", "--out", "{loop}"],
    ["build", "--out", "{loop}/sub"],
    ["design", "{spec}", "--save", "{loop}"],
    ["design", "--save", "{loop}"],
    ["fmu", "{net}", "--no-thresholds", "--out", "{loop}"],
])
def test_an_output_path_that_is_a_link_loop_is_refused_and_left_alone(tmp_path, capsys, network, argv):
    """It was a RuntimeError from Path.resolve (with an input to compare), or the loop was replaced by
    the output (design --save without one)."""
    link = loop(tmp_path)
    spec = tmp_path / "spec.toml"
    spec.write_text(dumps_toml({k: v for k, v in PAPER.items() if k != "name"}))
    before = tree(tmp_path)
    argv = [a.format(loop=link, spec=spec, net=network) for a in argv]
    option = argv[argv.index("--save") if "--save" in argv else argv.index("--out")]
    refused(capsys, argv, f"{option}: leads into a symbolic link loop")
    assert tree(tmp_path) == before


@pytest.mark.parametrize("command", [["cosim", "{net}", "--stop", "1", "--out", "{out}"],
                                     ["fmu", "{net}", "--out", "{out}.fmu"],
                                     ["fmu", "{net}", "--no-thresholds", "--out", "{out}.fmu"]])
@pytest.mark.parametrize("damage, words", [
    (lambda n: n["connections"][0].__setitem__("from", [["agent1_stimulus"], "u[1]"]),
     ("network.json: connections[0]: expected {'from': [instance, variable]",)),
    (lambda n: n["connections"][3].__setitem__("to", "agent1_plant.u[1]"),
     ("network.json: connections[3]: expected",)),
    (lambda n: n["parameters"]["agent1_observer"].__setitem__("J_th", [0.1, 0.2]),
     ("network.json: parameters", "agent1_observer.J_th", "scalar")),
    (lambda n: n["parameters"]["agent1_observer"].__setitem__("J_th", {"value": 0.1}),
     ("network.json: parameters.agent1_observer.J_th: must be a number",)),
])
def test_a_damaged_network_json_is_refused_in_one_line(tmp_path, capsys, network, command, damage, words):
    net = json.loads((network / "network.json").read_text())
    net["parameters"]["agent1_observer"]["J_th"] = 0.05   # a threshold, so that fmu reads it
    damage(net)
    (network / "network.json").write_text(json.dumps(net))
    before = tree(tmp_path)
    refused(capsys, [a.format(net=network, out=tmp_path / "out") for a in command], *words)
    assert tree(tmp_path) == before


# --------------------------------------------------------------------------- inputs destroyed

@pytest.mark.parametrize("target", ["agent1_plant.fmu", "network.json", "agent4_observer.fmu"])
def test_fmu_out_onto_a_file_of_its_network_is_refused(tmp_path, capsys, network, target):
    """The packed FMU replaced the network's plant FMU (exit 0), or its network.json (then exit 2)."""
    before = tree(tmp_path)
    refused(capsys, ["fmu", network, "--no-thresholds", "--out", network / target],
            f"{network / target}: --out: is the network's", "an input of this command")
    assert tree(tmp_path) == before


def test_fmu_out_inside_its_network_folder_is_allowed_when_it_is_new(tmp_path, capsys, network):
    assert cli.main(["fmu", str(network), "--no-thresholds", "--out", str(network / "packed.fmu")]) == 0
    assert zipfile.is_zipfile(network / "packed.fmu")


def test_ssp_and_build_outputs_onto_a_plant_fmu_of_the_spec_are_refused(tmp_path, capsys, built_network):
    """ssp --out replaced the user's plant FMU by the archive; build --out into the plant's folder replaced
    spec/plants/agent2_plant.fmu, agent 1's plant, by agent 2's (run refused the same case already)."""
    spec_dir = tmp_path / "spec"
    (spec_dir / "plants").mkdir(parents=True)
    shutil.copy(built_network("actuator") / "agent1_plant.fmu", spec_dir / "plants" / "agent2_plant.fmu")
    spec = spec_with_plant(spec_dir, "plants/agent2_plant.fmu")
    plant = spec_dir / "plants" / "agent2_plant.fmu"
    before = tree(tmp_path)
    refused(capsys, ["ssp", spec, "--no-thresholds", "--out", plant],
            f"{plant}: --out: is agent 1's plant FMU", "an input of this command")
    assert tree(tmp_path) == before
    refused(capsys, ["build", spec, "--out", spec_dir / "plants"],
            f"{spec_dir / 'plants'}: --out: would replace {plant}, which holds agent 1's plant FMU")
    assert tree(tmp_path) == before
    # a leftover FMU of a larger network that build would remove is an output as well
    spec7 = spec_with_plant(spec_dir, "plants/agent7_plant.fmu", name="p7.toml")
    shutil.copy(plant, spec_dir / "plants" / "agent7_plant.fmu")
    before = tree(tmp_path)
    refused(capsys, ["build", spec7, "--out", spec_dir / "plants"], "agent7_plant.fmu, which holds agent 1's plant FMU")
    assert tree(tmp_path) == before


def test_linearize_out_onto_the_plant_fmu_of_its_spec_is_refused(tmp_path, capsys, built_network):
    """linearize SPEC --agent 4 --out <the agent's plant FMU> replaced the FMU by TOML."""
    spec_dir = tmp_path / "spec"
    (spec_dir / "plants").mkdir(parents=True)
    fmu = spec_dir / "plants" / "plant4.fmu"
    shutil.copy(built_network("actuator") / "agent4_plant.fmu", fmu)
    spec = spec_with_plant(spec_dir, "plants/plant4.fmu", agent=4)
    before = tree(tmp_path)
    refused(capsys, ["linearize", spec, "--agent", "4", "--out", fmu],
            f"{fmu}: --out: is agent 4's plant FMU", "an input of this command")
    assert tree(tmp_path) == before


# --------------------------------------------------------------------------- silently wrong

def _same_names(ssp: Path, out: Path) -> Path:
    """``ssp`` with agent 1's and agent 2's plant and observer FMUs moved to resources/a/ and resources/b/
    under the same file names (plant.fmu, observer.fmu): a valid archive of the same network."""
    moved = {"resources/agent1_plant.fmu": "resources/a/plant.fmu", "resources/agent2_plant.fmu": "resources/b/plant.fmu",
             "resources/agent1_observer.fmu": "resources/a/observer.fmu",
             "resources/agent2_observer.fmu": "resources/b/observer.fmu"}
    with zipfile.ZipFile(ssp) as zin, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zout:
        for name in zin.namelist():
            blob = zin.read(name)
            if name == "SystemStructure.ssd":
                text = blob.decode()
                for a, b in moved.items():
                    assert f'source="{a}"' in text
                    text = text.replace(f'source="{a}"', f'source="{b}"')
                blob = text.encode()
            zout.writestr(moved.get(name, name), blob)
    return out


@pytest.mark.slow
def test_an_ssp_with_two_fmus_of_one_file_name_runs_and_packs_both(tmp_path, capsys, built_network):
    """Both were unpacked to one file: cosim ran agent 2's plant as agent 1's too (78 of 111 columns
    different, exit 0), and fmu packed that wrong network."""
    from masfdi.build_fmus.ssp import export_ssp
    ssp = export_ssp(built_network("actuator"), tmp_path / "n.ssp")
    same = _same_names(ssp, tmp_path / "same.ssp")
    for source, out in ((ssp, "c1"), (same, "c2")):
        assert cli.main(["cosim", str(source), "--stop", "2", "--out", str(tmp_path / out)]) == 0
    first, second = ((tmp_path / c / "results.csv").read_text() for c in ("c1", "c2"))
    assert first.count("\n") == 202 and second == first
    for source, out in ((ssp, "one.fmu"), (same, "two.fmu")):
        assert cli.main(["fmu", str(source), "--no-thresholds", "--out", str(tmp_path / out)]) == 0
    assert (tmp_path / "one.fmu").read_bytes() == (tmp_path / "two.fmu").read_bytes()


@pytest.mark.parametrize("command", ["build", "run"])
@pytest.mark.parametrize("budget", [2 ** 31, 2 ** 40, -2 ** 31 - 1])
def test_an_integer_beyond_the_fmus_32_bits_is_refused_at_the_spec(tmp_path, capsys, command, budget):
    """max_mismatched_blocks = 2^40: build wrote observer FMUs that fail fmpy's validation (not an xs:int);
    2^31: run refused it only after the design and the build, naming an FMU."""
    data = json.loads(json.dumps(PAPER))
    data.pop("name", None)
    data["evaluation"].update(decision_rule="nearest", max_mismatched_blocks=budget)
    spec = tmp_path / "spec.toml"
    spec.write_text(dumps_toml(data))
    refused(capsys, [command, spec, "--out", tmp_path / "out"],
            f"{spec}: evaluation.max_mismatched_blocks: ", "32-bit FMI Integer", str(budget))
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["build", "run"])
def test_a_start_value_for_an_output_of_the_plant_fmu_is_refused_at_the_spec(tmp_path, capsys, built_network,
                                                                          command):
    """[agents.plant.start] "y[1]" = 1.0: build wrote a network that cosim refuses; run refused it without
    the file and the field."""
    shutil.copy(built_network("actuator") / "agent1_plant.fmu", tmp_path / "plant.fmu")
    spec = spec_with_plant(tmp_path, "plant.fmu", start={"internal_noise": False, "y[1]": 1.0})
    before = tree(tmp_path)
    refused(capsys, [command, spec, "--out", tmp_path / "out"],
            f"{spec}: agents[0].plant.start.y[1]: is an output, which the FMU computes")
    assert tree(tmp_path) == before


def test_a_design_file_whose_gain_is_not_the_certified_one_is_refused(tmp_path, capsys, paper_design):
    """Agent 1's gain scaled by 1e6 (and by 1.001): build --design took it with its stale certificate."""
    from masfdi.design.synthesis import design_to_dict
    saved = design_to_dict(paper_design("actuator"))
    (tmp_path / "good.json").write_text(json.dumps(saved))
    for factor, name in ((1e6, "scaled.json"), (1.001, "nudged.json")):
        data = json.loads(json.dumps(saved))
        data["agents"][0]["gain"] = [[factor * x for x in row] for row in data["agents"][0]["gain"]]
        (tmp_path / name).write_text(json.dumps(data))
        refused(capsys, ["build", "--design", tmp_path / name, "--out", tmp_path / "out"],
                f"{tmp_path / name}: agents[0].gain: is not the gain its certificate certifies")
        assert not (tmp_path / "out").exists()
    # the file as saved loads: the check refuses the edit, not rounding
    from masfdi.design.synthesis import load_design
    assert load_design(tmp_path / "good.json").agent(1).L.tolist() == saved["agents"][0]["gain"]


@pytest.mark.parametrize("command", [["cosim", "{net}", "--stop", "1", "--out", "{out}"],
                                     ["fmu", "{net}", "--no-thresholds", "--out", "{out}.fmu"]])
@pytest.mark.parametrize("dropped, words", [
    ((["agent1_stimulus", "u[1]"], ["agent1_plant", "u[1]"]), "agent1_plant.u[1]"),
    ((["agent3_plant", "y[2]"], ["agent1_observer", "y3[2]"]), "agent1_observer.y3[2]"),
])
def test_a_network_json_that_leaves_an_input_unconnected_is_refused(tmp_path, capsys, network, command, dropped,
                                                                  words):
    """Without the stimulus -> plant u[1] connection the network ran (exit 0) on u = 0."""
    net = json.loads((network / "network.json").read_text())
    kept = [c for c in net["connections"] if (c["from"], c["to"]) != dropped]
    assert len(kept) == len(net["connections"]) - 1
    (network / "network.json").write_text(json.dumps({**net, "connections": kept}))
    before = tree(tmp_path)
    refused(capsys, [a.format(net=network, out=tmp_path / "out") for a in command],
            f"{network / 'network.json'}: connections: no connection feeds {words}")
    assert tree(tmp_path) == before


# --------------------------------------------------------------------------- the regression: conformance export

@pytest.fixture
def no_design(monkeypatch):
    """Any design fails the test: a refusal must come before any work."""
    from masfdi.design import synthesis

    def design_network(*a, **k):
        raise AssertionError("designed before the refusal")
    monkeypatch.setattr(synthesis, "design_network", design_network)


@pytest.mark.parametrize("stop, words", [
    ("1e7", ("--stop-time: 1e+07: 1000000000 steps x 111 outputs need", "GiB to record")),
    ("2000", ("--stop-time: 2000: agent1_plant_ref.csv would hold 200001 rows", "over the Cross-Check limit of 1 MB")),
    ("400", ("--stop-time: 400: ", "network/results.csv would hold 40001 rows of 33 values, at least 5.28 MB",
             "give at most 75.74 s")),
    ("60", ("/ssp/masfdi/", "/network/results.csv: size: 1.61 MB, over the Cross-Check limit of 1 MB",)),
])
def test_conformance_export_refuses_a_kit_too_long_before_any_work(tmp_path, capsys, no_design, stop, words):
    """--stop-time 1e7 grew by 250 MB/s until killed; 2000 was refused after 119 s of work, 60 after the
    design, the calibration and the reference (its results.csv is measured from the plants alone now)."""
    refused(capsys, ["conformance", "export", "--agents", "1", "--stop-time", stop, "--out", tmp_path / "kit"], *words)
    assert not list(tmp_path.iterdir())


def test_conformance_export_measures_the_references_before_building(tmp_path, monkeypatch, paper_design):
    """A stop time whose references exceed the limits, though not the bound said before designing: refused
    once the numpy reference is there, before the FMUs are built and co-simulated (which took minutes)."""
    from masfdi.conformance import kit
    from masfdi.errors import ConformanceError

    monkeypatch.setattr(kit, "build_network", lambda *a, **k: (_ for _ in ()).throw(AssertionError("built")))
    with pytest.raises(ConformanceError) as err:
        kit.export_kit(paper_design("actuator"), tmp_path / "kit", agents=[1], stop_time=60.0,
                       thresholds={1: 0.02, 2: 0.02, 3: 0.02, 4: 0.01})
    assert str(err.value).startswith(f"{tmp_path / 'kit'}/ssp/masfdi/") and "results.csv: size: " in str(err.value)
    assert "over the Cross-Check limit of 1 MB (shorten --stop-time)" in str(err.value)
    assert not list(tmp_path.iterdir())


def test_the_csv_size_is_the_length_of_the_csv_text():
    import numpy as np

    from masfdi.conformance.kit import _csv_size, _csv_text
    rng = np.random.default_rng(3)
    columns = [np.arange(7) * 0.01, rng.standard_normal(7), np.zeros(7), np.array([0, 1, 1, 4, 0, 12, 3])]
    header = ["time", "a.y[1]", "a.f[1]", "a.decision"]
    assert _csv_size(header, columns, {"a.decision"}) == len(_csv_text(header, columns, {"a.decision"}))


@pytest.mark.parametrize("argv", [["run", "{fifo}", "--out", "{out}"], ["design", "{fifo}"],
                                  ["build", "--design", "{fifo}", "--out", "{out}"]],
                         ids=["run", "design", "build-design"])
def test_a_named_pipe_given_as_an_input_file_is_refused_without_reading_it(tmp_path, capsys, argv):
    """Reading a FIFO blocks until a writer comes (for ever, here): the readers look at what the path is
    first. A regression would hang, so an alarm fails the test instead."""
    import signal
    fifo = tmp_path / "spec.toml"
    os.mkfifo(fifo)
    previous = signal.signal(signal.SIGALRM, lambda *_: pytest.fail("the command blocked on the named pipe"))
    signal.alarm(20)
    try:
        line = refused(capsys, [a.format(fifo=fifo, out=tmp_path / "out") for a in argv])
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert line == f"masfdi: error: {fifo}: (file): is a named pipe, not a file"
    assert not (tmp_path / "out").exists()


def test_a_folder_or_a_named_pipe_given_to_linearize_is_named_as_what_it_is(tmp_path, capsys):
    os.mkfifo(tmp_path / "pipe.fmu")
    assert refused(capsys, ["linearize", tmp_path]) == f"masfdi: error: {tmp_path}: (FMU): is a folder, not an FMU file"
    assert refused(capsys, ["linearize", tmp_path / "pipe.fmu"]) == (
        f"masfdi: error: {tmp_path / 'pipe.fmu'}: (FMU): is not a regular file (a named pipe or a device), not an FMU file")
