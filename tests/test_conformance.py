"""The conformance kit (FMI Cross-Check layout) and the checker of an importer's results."""
import csv
import re

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.cross_check.validate_vendor_repo import validate_repo, validate_test_fmu
from fmpy.util import read_ref_opt_file

from masfdi import __version__
from masfdi.cli import main
from masfdi.conformance.kit import MAX_FILE_BYTES, export_kit
from masfdi.conformance.check import DEFAULT_ATOL, DEFAULT_RTOL, check_result
from masfdi.errors import ConformanceError
from masfdi.orchestrator.libcosim_engine import run_libcosim, write_csv

# The thresholds of README's actuator run (calibrated on 5 fault-free runs); the calibration itself
# is exercised through the command line below, on one agent.
THRESHOLDS = {1: 0.0221, 2: 0.0200, 3: 0.0223, 4: 0.0104}  # calibrated by masfdi run (README)
ROLES = ("stimulus", "plant", "observer")


@pytest.fixture(scope="module")
def kit(paper_design, tmp_path_factory):
    root = tmp_path_factory.mktemp("kit")
    return export_kit(paper_design("actuator"), root, thresholds=THRESHOLDS)


def _model_dir(kit, name):
    return kit.root / "fmus" / "2.0" / "cs" / "linux64" / "masfdi" / __version__ / name


def _read(path):
    return np.genfromtxt(path, delimiter=",", names=True, deletechars="")


def _write(path, table):
    with open(path, "w", newline="") as fh:
        fh.write(",".join(f'"{n}"' for n in table.dtype.names) + "\n")
        for row in table:
            fh.write(",".join(repr(float(v)) for v in row) + "\n")
    return path


def _replay(kit, name, inputs=None):
    """What an importer does with a model folder: simulate_fmu with _in.csv and the _ref.opt settings."""
    d = _model_dir(kit, name)
    opt = read_ref_opt_file(str(d / f"{name}_ref.opt"))
    if inputs is None and (d / f"{name}_in.csv").exists():
        inputs = _read(d / f"{name}_in.csv")
    outputs = list(_read(d / f"{name}_ref.csv").dtype.names[1:])
    return simulate_fmu(str(d / f"{name}.fmu"), start_time=opt["StartTime"], stop_time=opt["StopTime"],
                        step_size=opt["StepSize"], output_interval=opt["StepSize"], input=inputs, output=outputs)


@pytest.mark.slow
def test_the_tree_passes_fmpys_cross_check_validation_for_every_model(kit):
    names = [f"agent{i}_{role}" for i in (1, 2, 3, 4) for role in ROLES]
    assert sorted(m.name for m in kit.models) == sorted(names)
    for name in names:
        d = _model_dir(kit, name)
        assert validate_test_fmu(str(d)) == [], name
        files = {p.name for p in d.iterdir()}
        expected = {f"{name}.fmu", f"{name}_ref.csv", f"{name}_ref.opt", "ReadMe.txt", "LICENSE.txt"}
        if not name.endswith("_stimulus"):  # the stimulus has no inputs
            expected.add(f"{name}_in.csv")
        assert files == expected, name
        for p in d.iterdir():
            assert p.stat().st_size <= (10e6 if p.suffix == ".fmu" else MAX_FILE_BYTES), p
        with open(d / f"{name}_ref.csv") as fh:
            header = fh.readline().rstrip("\n")
        assert header.startswith('"time",') and not header.endswith(",")
        assert len(header.split(",")) - 1 <= 10  # the rules recommend at most 10 variables
        opt = read_ref_opt_file(str(d / f"{name}_ref.opt"))
        assert (opt["StartTime"], opt["StopTime"], opt["StepSize"]) == (0.0, kit.stop_time, 0.01)
        assert (opt["RelTol"], opt["AbsTol"]) == (DEFAULT_RTOL, DEFAULT_ATOL)
        assert "MIT License" in (d / "LICENSE.txt").read_text()
    fmu_count, result_count, problems = validate_repo(str(kit.root))
    assert (fmu_count, result_count, problems) == (12, 0, [])  # the network entry is outside fmus/


def test_every_input_of_every_fmu_is_in_its_in_csv(kit):
    for m in kit.models:
        d = _model_dir(kit, m.name)
        md = read_model_description(str(d / f"{m.name}.fmu"))
        inputs = [v.name for v in md.modelVariables if v.causality == "input"]
        if inputs:
            assert list(_read(d / f"{m.name}_in.csv").dtype.names) == ["time"] + inputs


def test_stored_defaults_are_the_references_and_every_observer_alarms(kit):
    for i, th in THRESHOLDS.items():
        name = f"agent{i}_observer"
        d = _model_dir(kit, name)
        md = read_model_description(str(d / f"{name}.fmu"))
        assert float(next(v.start for v in md.modelVariables if v.name == "J_th")) == th
        ref = _read(d / f"{name}_ref.csv")
        J = np.column_stack([ref[n] for n in ref.dtype.names if n.startswith("J[")])
        t = ref["time"]
        fired = (J > th).any(axis=1) & (t >= 5.0)
        assert fired.any(), name
        entry = next(m for m in kit.models if m.name == name)
        assert entry.first_alarm == pytest.approx(t[np.argmax(fired)])
        assert 10.0 < entry.first_alarm < kit.stop_time  # f1 starts at 10 s
        assert set(ref["decision"].astype(int)) == {0, 1}  # every observer names agent 1
        assert f"J_th = {th!r}" in (d / "ReadMe.txt").read_text()


@pytest.mark.slow
def test_simulate_fmu_with_each_in_csv_reproduces_each_ref_csv(kit, tmp_path):
    for m in kit.models:
        out = _write(tmp_path / f"{m.name}_out.csv", _replay(kit, m.name))
        report = check_result(out, _model_dir(kit, m.name))
        assert report.passed, (m.name, [(v.name, v.max_deviation) for v in report.variables if not v.passed],
                               report.band_problem)
        assert [v.name for v in report.variables] == m.outputs


def test_an_input_shifted_by_one_step_fails_and_names_the_variables(kit, tmp_path):
    name = "agent4_observer"
    inputs = _read(_model_dir(kit, name) / f"{name}_in.csv")
    inputs["y1[1]"][1:] = inputs["y1[1]"][:-1].copy()  # what an importer with an extra step of delay feeds
    out = _write(tmp_path / "shifted.csv", _replay(kit, name, inputs))
    report = check_result(out, _model_dir(kit, name))
    assert not report.passed
    failed = {v.name for v in report.variables if not v.passed}
    assert "J[1]" in failed  # the evaluation of the block with agent 1
    assert all(v.first_exceeded > 0 for v in report.variables if not v.passed)
    assert report.band_problem is None  # the Cross-Check rules' epsilon band lets it through


@pytest.mark.slow
def test_libcosims_run_of_the_ssp_passes_the_check_and_a_shifted_column_fails(kit, tmp_path, capsys):
    nd = kit.network_dir
    assert {p.name for p in nd.iterdir()} == {"network.ssp", "results.csv", "network_ref.opt", "ReadMe.txt",
                                              "LICENSE.txt"}
    assert (nd / "results.csv").stat().st_size <= MAX_FILE_BYTES
    run = run_libcosim(nd / "network.ssp", step=kit.step, stop=kit.stop_time)
    result = write_csv(tmp_path / "libcosim.csv", run)
    assert main(["conformance", "check", str(result), "--reference", str(nd)]) == 0
    out = capsys.readouterr().out
    assert "PASSED" in out and "agent1_plant.y[1]" in out and "agent4_observer.flag[2]" in out
    with open(nd / "results.csv") as fh:
        compared = next(csv.reader(fh))[1:]
    assert len(compared) == 4 + 4 + 8 + 16  # u, f, y of four agents; 6 + 4 + 4 + 2 flags

    shifted = dict(run)
    shifted["agent1_plant.y[1]"] = np.concatenate([run["agent1_plant.y[1]"][:1], run["agent1_plant.y[1]"][:-1]])
    bad = write_csv(tmp_path / "shifted.csv", shifted)
    assert main(["conformance", "check", str(bad), "--reference", str(nd)]) == 1
    out = capsys.readouterr().out
    fails = [line.split()[0] for line in out.splitlines() if line.rstrip().endswith("FAIL")]
    assert fails == ["agent1_plant.y[1]"]
    assert "FAILED: 1 of 32" in out


def test_the_network_readme_states_jacobi_and_what_gauss_seidel_changes(kit):
    text = (kit.network_dir / "ReadMe.txt").read_text()
    assert "Jacobi" in text and "one step of delay" in text
    lose = text.split("the delay is lost on ")[1].split(";")[0]
    keep = text.split("it is kept on ")[1].split("(")[0]
    # Observers are stepped in the order 1, 2, 3, 4: flags travel without delay only "forwards".
    assert "agent1_observer -> agent2_observer" in lose and "agent2_observer -> agent3_observer" in lose
    assert "agent2_observer -> agent1_observer" in keep and "agent4_observer -> agent1_observer" in keep
    assert "agent1_observer -> agent2_observer" not in keep


def test_check_reports_what_is_missing(kit, tmp_path):
    name = "agent2_plant"
    ref = _read(_model_dir(kit, name) / f"{name}_ref.csv")
    short = ref[ref["time"] <= 6.0][["time", "y[1]", "y[2]", "x[1]"]]
    report = check_result(_write(tmp_path / "short.csv", short), _model_dir(kit, name))
    assert not report.passed
    assert [v.name for v in report.variables if v.missing] == ["x[2]"]
    assert re.search(r"no sample at \d+ of the 1201 reference times \(first t = 6\.01 s", report.problems[0])


@pytest.mark.parametrize("content, message", [
    (None, r"bad\.csv: \(file\): no such file"),
    ('"time","y[1]"\n0.0,1\n0.01,abc\n', r"bad\.csv: line 3: column 'y\[1\]': 'abc' is not a number"),
    ('"time","y[1]"\n0.0,1\n0.02,1\n0.01,1\n', r"bad\.csv: time: decreases at line 4"),
    ('"time","y[1]"\n0.0,1,2\n', r"bad\.csv: line 2: has 3 fields, the header has 2"),
])
def test_unusable_input_is_one_line_and_exit_code_2(kit, tmp_path, capsys, content, message):
    bad = tmp_path / "bad.csv"
    if content is not None:
        bad.write_text(content)
    with pytest.raises(ConformanceError, match=message):
        check_result(bad, _model_dir(kit, "agent1_plant"))
    assert main(["conformance", "check", str(bad), "--reference", str(_model_dir(kit, "agent1_plant"))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(message, err[0])


def test_a_folder_that_is_not_a_reference_is_refused(kit, tmp_path):
    with pytest.raises(ConformanceError, match=r"needs exactly one \*_ref\.opt file, found 0"):
        check_result(kit.network_dir / "results.csv", tmp_path)
    with pytest.raises(ConformanceError, match=r"--rtol: -1.0: must be a finite number >= 0"):
        check_result(kit.network_dir / "results.csv", kit.network_dir, rtol=-1.0)


def test_export_refuses_what_cannot_give_a_kit(paper_design, tmp_path):
    design = paper_design("actuator")
    with pytest.raises(ConformanceError, match=r"--agents: 7: is not an agent of the network \(agents 1, 2, 3, 4\)"):
        export_kit(design, tmp_path, agents=[1, 7], thresholds=THRESHOLDS)
    with pytest.raises(ConformanceError, match=r"--stop-time: 3.0: must be a whole number of steps of 0.01 s and "
                                               r"later than t_skip = 5 s"):
        export_kit(design, tmp_path, stop_time=3.0, thresholds=THRESHOLDS)
    # Before the first fault nobody alarms: a reference without an alarm is refused.
    with pytest.raises(ConformanceError, match=r"agent4_observer raises no flag by 8 s"):
        export_kit(design, tmp_path, agents=[4], stop_time=8.0, thresholds=THRESHOLDS)
    assert not any(tmp_path.iterdir())  # nothing half-written
    with pytest.raises(ConformanceError, match=r"thresholds: \(agents\): no threshold for agent\(s\) 3"):
        export_kit(design, tmp_path, thresholds={1: 0.01, 2: 0.01, 4: 0.01})
    (tmp_path / "file").write_text("")
    with pytest.raises(ConformanceError, match=r"file: --out: exists and is not a folder"):
        export_kit(design, tmp_path / "file", thresholds=THRESHOLDS)


PAIR = """
name = "pair"
[simulation]
step = 0.01
stop_time = 15.0
seed = 1
[[agents]]
id = 1
neighbors = [2]
A  = [[-1.0, 0.2], [0.0, -3.0]]
B  = [[1.0], [0.0]]
C  = [[1.0, 0.0], [0.0, 1.0]]
Bf = [[1.0], [0.0]]
Bd = [[0.1], [0.1]]
Df = [[0.0], [0.0]]
Dd = [[0.1], [0.0]]
x0 = [0.1, 0.0]
u  = [0.5]
[[agents]]
id = 2
neighbors = [1]
A  = [[-2.0]]
B  = [[1.0]]
C  = [[1.0], [0.5]]
Bf = [[1.0]]
Bd = [[0.2]]
Df = [[0.0], [0.0]]
Dd = [[0.1], [0.1]]
[[faults]]
agent = 1
kind = "actuator"
amplitude = -0.25
start = 10.0
stop = 20.0
"""


@pytest.mark.slow
def test_cli_export_of_a_spec_calibrates_thresholds_that_the_fmus_carry(tmp_path, capsys):
    from masfdi.design.synthesis import design_network
    from masfdi.engines.reference import simulate
    from masfdi.model.spec import load_spec

    spec_file = tmp_path / "pair.toml"
    spec_file.write_text(PAIR)
    out = tmp_path / "kit"
    assert main(["conformance", "export", str(spec_file), "--agents", "2", "--seeds", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    d = out / "fmus" / "2.0" / "cs" / "linux64" / "masfdi" / __version__ / "agent2_observer"
    md = read_model_description(str(d / "agent2_observer.fmu"))
    stored = float(next(v.start for v in md.modelVariables if v.name == "J_th"))
    assert f"J_th,2 = {stored:.6g}" in printed
    # Independently: 1.2 x the sup over t >= t_skip of J in the fault-free runs of seeds 1001 and 1002.
    design = design_network(load_spec(spec_file).for_scenario("actuator"))
    sup = max(np.max(np.column_stack([r.signals[f"agent2_observer.J[{m}]"] for m in (1, 2)])[r.time >= 5.0])
              for r in (simulate(design, seed=s, faults=False) for s in (1001, 1002)))
    assert stored == pytest.approx(1.2 * sup, rel=1e-12)
    ref = _read(d / "agent2_observer_ref.csv")
    assert max(ref["J[1]"].max(), ref["J[2]"].max()) > stored  # it alarms on f1
    assert re.search(r"first flag at 10\.\d+ s, names nobody", printed)  # f1 at 10 s; one neighbour: ambiguous
    assert sorted(p.name for p in d.parent.iterdir()) == ["agent2_observer", "agent2_plant", "agent2_stimulus"]
    assert (out / "ssp" / "masfdi" / __version__ / "network" / "network.ssp").is_file()


def _gauss_seidel(kit, design, stop):
    """A sequential master over the kit's FMUs: each component steps with what the ones before it
    (in network.json's order) have just produced."""
    from fmpy import extract
    from fmpy.fmi2 import FMU2Slave

    from masfdi.build_fmus.builder import component_data, network_description

    net = network_description(design, component_data(design, THRESHOLDS), THRESHOLDS)
    comps = {}
    for c in net["components"]:
        path = str(_model_dir(kit, c["name"]) / c["fmu"])
        md = read_model_description(path)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                        instanceName=c["name"])
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        comps[c["name"]] = (fmu, {v.name: v.valueReference for v in md.modelVariables})
    into = {}
    for c in net["connections"]:
        into.setdefault(c["to"][0], []).append((comps[c["to"][0]][1][c["to"][1]],
                                                comps[c["from"][0]][0], comps[c["from"][0]][1][c["from"][1]]))
    with open(kit.network_dir / "results.csv") as fh:
        cols = next(csv.reader(fh))[1:]
    where = [(comps[k.split(".", 1)[0]][0], comps[k.split(".", 1)[0]][1][k.split(".", 1)[1]]) for k in cols]
    n = int(round(stop / kit.step))
    rows = np.zeros(n + 1, dtype=[("time", float)] + [(k, float) for k in cols])
    rows["time"] = np.arange(n + 1) * kit.step
    for k in range(n + 1):
        for col, (fmu, vr) in zip(cols, where):
            rows[col][k] = fmu.getReal([vr])[0]
        if k == n:
            break
        for name, (fmu, _) in comps.items():
            for vr, src, src_vr in into.get(name, []):
                fmu.setReal([vr], src.getReal([src_vr]))
            fmu.doStep(currentCommunicationPoint=k * kit.step, communicationStepSize=kit.step)
    for fmu, _ in comps.values():
        fmu.terminate()
        fmu.freeInstance()
    return rows


@pytest.mark.slow
def test_a_gauss_seidel_master_fails_the_network_check_where_the_readme_says(kit, paper_design, tmp_path):
    rows = _gauss_seidel(kit, paper_design("actuator"), kit.stop_time)
    report = check_result(_write(tmp_path / "gs.csv", rows), kit.network_dir)
    assert not report.passed and not report.problems
    first = {v.name: v.first_exceeded for v in report.variables if not v.passed}
    # stimulus -> plant loses its delay: f1's pulse (from 10 s) reaches y of agent 1 one step early.
    assert first["agent1_plant.y[1]"] == pytest.approx(10.0)
    assert "agent2_plant.y[1]" not in first  # no fault there, constant u: nothing changes
    # The observers see it earlier, and with other J: their flags switch at other times.
    assert {"agent2_observer.flag[1]", "agent4_observer.flag[1]", "agent1_observer.flag[1]"} <= set(first)
    assert min(first.values()) == pytest.approx(10.0)
    # The Cross-Check rules' epsilon band does not notice; the pointwise tolerance does.
    assert report.band_problem is None


@pytest.mark.slow
def test_the_same_design_gives_a_byte_identical_kit(kit, paper_design, tmp_path):
    again = export_kit(paper_design("actuator"), tmp_path, agents=[4], thresholds=THRESHOLDS)
    files = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert len(files) == 3 * 6 - 1 + 5  # three models (the stimulus has no _in.csv), the network folder
    for rel in files:
        assert (tmp_path / rel).read_bytes() == (kit.root / rel).read_bytes(), rel
    assert again.proof_deviation == kit.proof_deviation


def test_cli_refuses_a_bad_agent_list_before_designing(tmp_path, capsys):
    assert main(["conformance", "export", "--agents", "1,x", "--out", str(tmp_path / "kit")]) == 2
    assert capsys.readouterr().err.strip() == "masfdi: error: --agents: 1,x: must be agent ids separated by commas, e.g. 1,4"
    assert not (tmp_path / "kit").exists()


def test_no_kit_from_a_co_simulation_that_differs_from_the_reference():
    from masfdi.conformance.kit import _prove_equal
    from masfdi.errors import MasfdiError
    from masfdi.results import Results

    t = np.arange(3) * 0.01
    ref = Results(t, {"a.y[1]": np.array([0.0, 1.0, 2.0])})
    assert _prove_equal(Results(t, {"a.y[1]": np.array([0.0, 1.0, 2.0 + 5e-11])}), ref) == pytest.approx(5e-11)
    with pytest.raises(MasfdiError, match=r"differs from the numpy reference by 2e-10 in a\.y\[1\]"):
        _prove_equal(Results(t, {"a.y[1]": np.array([0.0, 1.0, 2.0 + 2e-10])}), ref)
    with pytest.raises(MasfdiError, match=r"the numpy reference does not compute a\.x\[1\]"):
        _prove_equal(Results(t, {"a.y[1]": ref.signals["a.y[1]"], "a.x[1]": t}), ref)


def test_the_sizes_measured_before_designing_are_the_kits(kit, paper_design):
    """check_export refuses an oversized kit before designing from the plants alone: the sizes it measures
    are those of the files the export writes, and the plants' signals those of the full reference."""
    from masfdi.conformance.kit import design_free_sizes
    from masfdi.engines.reference import plant_signals, simulate
    spec = paper_design("actuator").spec
    sizes = design_free_sizes(spec, [m.agent for m in kit.models if m.role == "plant"], kit.stop_time)
    assert len(sizes) == 1 + 2 * len(spec.ids)
    assert {rel: (kit.root / rel).stat().st_size for rel in sizes} == sizes
    plants = plant_signals(spec, stop_time=1.0)
    full = simulate(paper_design("actuator"), stop_time=1.0)
    assert np.array_equal(plants.time, full.time)
    assert all(np.array_equal(v, full.signals[k]) for k, v in plants.signals.items()) and len(plants.signals) > 20
