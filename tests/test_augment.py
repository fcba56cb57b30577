"""masfdi augment on a user's system made only of third-party FMUs (tests/user_system.py: the paper
network's plants as Modelica Reference StateSpace FMUs, each in a loop with a StateSpace controller,
wired in an SSP written by hand): the faults isolated, checked from the per-step decisions of the
augmented archive run as it is; the user's components, bindings and wiring unchanged in it; and what
the engines that are not masfdi's do with it."""
from __future__ import annotations

import ctypes
import sys
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

import user_system
from masfdi.build_fmus.ssp import NS, SSD_NAME, check_ssp, network_from_ssp
from masfdi.cli import main
from masfdi.orchestrator.master import run_network

STEP = 0.01
FAULTS = ((1, 3.0, 6.0), (4, 7.0, 10.0), (3, 11.0, 14.0))   # tests/user_system.py AUGMENT_TOML
AGENTS = (1, 2, 3, 4)


@pytest.fixture(scope="module")
def system(plant_fmu, tmp_path_factory):
    folder = tmp_path_factory.mktemp("system")
    ssp = user_system.write_system(plant_fmu("StateSpace"), folder / "plants.ssp")
    (folder / "plants.toml").write_text(user_system.AUGMENT_TOML, encoding="utf-8")
    return ssp


@pytest.fixture(scope="module")
def augmented(system, tmp_path_factory):
    from masfdi.jobs.augment import augment

    out = tmp_path_factory.mktemp("augmented")
    report = augment(system, out, injectors=True, seeds=1, log=lambda line: None)
    return out, report


@pytest.fixture(scope="module")
def archive_run(augmented, tmp_path_factory):
    """The augmented archive as it is, in masfdi's master: its own bindings and default experiment."""
    out, _ = augmented
    return run_network(network_from_ssp(out / "system.ssp", tmp_path_factory.mktemp("replay")))


def assert_isolated(t, named: dict, faults, within: float = 1.5):
    """Every fault named by every agent within ``within`` s of its start and in >= 90 % of the steps from
    then to its end; nobody named before the first fault (after the transient) or long after the last."""
    for faulty, start, stop in faults:
        during = (t >= start - 1e-9) & (t < stop - 1e-9)
        for i, decisions in named.items():
            hit = np.flatnonzero(decisions[during] == faulty)
            assert hit.size, (faulty, i)
            first = hit[0]
            assert np.mean(decisions[during][first:] == faulty) >= 0.9, (faulty, i)
            assert first * STEP < within, (faulty, i, first * STEP)
    quiet = ((t >= 2.0) & (t < faults[0][1])) | (t >= faults[-1][2] + 0.6)
    for i, decisions in named.items():
        assert not np.any(decisions[quiet]), i


def _ssd(path: Path) -> ET.Element:
    with zipfile.ZipFile(path) as zf:
        return ET.fromstring(zf.read(SSD_NAME))


def _tree(el: ET.Element):
    """An element as its tag, attributes, text and children: what it says, not how it is indented."""
    return el.tag, sorted(el.attrib.items()), (el.text or "").strip(), [_tree(c) for c in el]


def _q(tag: str) -> str:
    return f"{{{NS['ssd']}}}{tag}"


@pytest.mark.slow
def test_every_fault_is_isolated_in_the_per_step_decisions_of_the_augmented_archive(augmented, archive_run):
    out, report = augmented
    assert check_ssp(out / "system.ssp") == []
    t = archive_run.time
    named = {i: archive_run.signals[f"agent{i}_observer.decision"] for i in AGENTS}
    # the archive as delivered decides as the fault run of augment did, step for step
    for i in AGENTS:
        assert np.array_equal(named[i], report["results"].signals[f"agent{i}_observer.decision"]), i
    assert_isolated(t, named, FAULTS)
    assert report["isolated"] == {"count": 12, "of": 12}
    # the plant check drove each plant FMU against its linearised model: the Reference FMU's forward Euler
    for i in AGENTS:
        check = report["agents"][str(i)]["plant_check"]
        assert check["verdict"] == "ok" and 0 < check["largest_mismatch"] < 0.01, (i, check["largest_mismatch"])


@pytest.mark.slow
def test_report_html_says_what_report_json_says(augmented):
    from html_check import Page

    out, report = augmented
    page = Page((out / "report.html").read_text(encoding="utf-8"))
    assert page.problems == []
    assert "isolated: 12 of 12 (fault, agent) pairs in reach" in page.text
    rows = page.table("faults")
    assert [(r["agent"], r["verdict"]) for r in rows] == [(i, v) for ep in report["episodes"] for i, v in ep["verdict"].items()]
    assert [r["J_th"] for r in page.table("agents")] == [f"{report['thresholds'][str(i)]:.4g}" for i in AGENTS]
    assert [r["plant check"] for r in page.table("agents")] == [
        f"ok, largest mismatch {report['agents'][str(i)]['plant_check']['largest_mismatch']:.2g}" for i in AGENTS]


@pytest.mark.slow
def test_the_users_components_bindings_and_wiring_come_back_unchanged(system, augmented):
    out, _ = augmented
    before, after = _ssd(system), _ssd(out / "system.ssp")
    elements = {c.get("name"): c for c in after.iter(_q("Component"))}
    for comp in before.iter(_q("Component")):
        kept = elements[comp.get("name")]
        assert _tree(kept) == _tree(comp), comp.get("name")
    assert set(elements) == {c.get("name") for c in before.iter(_q("Component"))} | \
        {f"agent{i}_{role}" for i in AGENTS for role in ("observer", "injector")}
    with zipfile.ZipFile(system) as a, zipfile.ZipFile(out / "system.ssp") as b:
        assert a.read("resources/StateSpace.fmu") == b.read("resources/StateSpace.fmu")

    def wires(root):
        return {tuple(c.get(k) for k in ("startElement", "startConnector", "endElement", "endConnector"))
                for c in root.iter(_q("Connection"))}
    # every wire of the user's but the controller -> plant ones, on which the injectors now sit
    cut = {(f"controller{i}", "y[1]", f"plant{i}", "u[1]") for i in AGENTS}
    assert wires(before) - wires(after) == cut
    for i in AGENTS:
        assert (f"controller{i}", "y[1]", f"agent{i}_injector", "u_in[1]") in wires(after)
        assert (f"agent{i}_injector", "u_out[1]", f"plant{i}", "u[1]") in wires(after)
    assert _tree(before.find(_q("DefaultExperiment"))) == _tree(after.find(_q("DefaultExperiment")))
    # a system connector for every decision, J and flag, each fed once
    system_connectors = {c.get("name") for c in after.find(_q("System")).find(_q("Connectors"))}
    assert {f"agent{i}.decision" for i in AGENTS} <= system_connectors
    assert "agent2.neighbor3.J[1]" in system_connectors and "agent4.neighbor1.flag[2]" in system_connectors


@pytest.mark.slow
def test_masfdi_fmu_refuses_the_fmi3_system_in_one_line_naming_the_archive(augmented, tmp_path, capsys):
    pytest.importorskip("fmu_manipulation_toolbox")
    out, report = augmented
    assert main(["fmu", str(out / "system.ssp"), "--out", str(tmp_path / "system.fmu")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"masfdi: error: {out / 'system.ssp'}: (FMU): plant1 is an FMI 3.0 FMU; masfdi fmu packs FMI 2.0 FMUs only "
        "(FMU Manipulation Toolbox 2.0 links whole variables, not the elements of an FMI 3.0 array)"]
    assert not (tmp_path / "system.fmu").exists()
    assert "Cannot link y[1] -> u[1]" in report["engines"]["other engines"]


@pytest.mark.slow
def test_ecos_refuses_the_fmi3_system_and_the_report_says_why(augmented, tmp_path):
    out, report = augmented
    assert "No such real property" in report["engines"]["other engines"]
    tbb = Path(sys.prefix) / "lib" / "libtbb.so.12"
    if not tbb.is_file():
        pytest.skip(f"Ecos needs tbb ({tbb} missing)")
    ctypes.CDLL(str(tbb), mode=ctypes.RTLD_GLOBAL)
    ecospy = pytest.importorskip("ecospy")
    # without the system connectors (Ecos 0.7.2 refuses connections to them, docs/fmi-tools.md)
    root = _ssd(out / "system.ssp")
    system_el = root.find(_q("System"))
    system_el.remove(system_el.find(_q("Connectors")))
    wires = system_el.find(_q("Connections"))
    for c in list(wires):
        if c.get("endElement") is None:
            wires.remove(c)
    closed = tmp_path / "closed.ssp"
    with zipfile.ZipFile(out / "system.ssp") as src, zipfile.ZipFile(closed, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, ET.tostring(root) if name == SSD_NAME else src.read(name))
    with pytest.raises(Exception, match=r"No such real property: plant\d::(y|u)\[1\]"):
        ecospy.EcosSimulation(step_size=STEP, ssp_path=str(closed))


def test_a_wrong_component_or_fault_kind_is_one_line_each_and_nothing_is_written(system, tmp_path, capsys):
    config = tmp_path / "bad.toml"
    config.write_text(user_system.AUGMENT_TOML.replace('component = "plant2"', 'component = "plant9"')
                      + '\n[[faults]]\nagent = 2\nkind = "bias"\namplitude = 1.0\nstart = 3.0\nstop = 4.0\n',
                      encoding="utf-8")
    assert main(["augment", str(system), "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith(f"masfdi: error: {config}: agents[1].component: 'plant9' is no component of plants.ssp")
    assert lines[1] == (f"masfdi: error: {config}: faults[3].kind: 'bias': expected \"actuator\" (added to the control input on "
                        "its way to the plant) or \"sensor\" (added to the measured output on its way to the "
                        "controller and the observers)")
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------- sensor faults

SENSOR_STOP = 11.0
SENSOR_FAULTS = ((1, 3.0, 6.0), (4, 7.0, 10.0))   # agent 1 actuator, agent 4 sensor
SENSOR_TOML = user_system.augment_toml(1, """
[[faults]]
agent = 4
kind = "sensor"
amplitude = 0.3
start = 7.0
stop = 10.0
""")


@pytest.fixture(scope="module")
def sensor_augmented(plant_fmu, tmp_path_factory):
    """The system, 11 s, with an actuator fault of agent 1 and a sensor fault of agent 4 (both y channels)."""
    from masfdi.jobs.augment import augment

    folder = tmp_path_factory.mktemp("sensor")
    ssp = user_system.write_system(plant_fmu("StateSpace"), folder / "s.ssp", stop=SENSOR_STOP)
    (folder / "s.toml").write_text(SENSOR_TOML, encoding="utf-8")
    report = augment(ssp, folder / "out", injectors=True, seeds=1, backend="native", log=lambda line: None)
    return ssp, folder / "out", report


@pytest.mark.slow
def test_a_sensor_fault_is_injected_on_the_plant_output_and_isolated(sensor_augmented):
    ssp, out, report = sensor_augmented
    res = report["results"]
    assert_isolated(res.time, {i: res.signals[f"agent{i}_observer.decision"] for i in AGENTS}, SENSOR_FAULTS)
    assert report["isolated"] == {"count": 8, "of": 8}
    assert [ep["kind"] for ep in report["episodes"]] == ["actuator", "sensor"]
    assert "decisions 10 ms late" in report["injection"] and "agent 4: one communication step" in report["injection"]

    def wires(root):
        return {tuple(c.get(k) for k in ("startElement", "startConnector", "endElement", "endConnector"))
                for c in root.iter(_q("Connection"))}
    before, after = wires(_ssd(ssp)), wires(_ssd(out / "system.ssp"))
    # agent 4's controller reads its y through the sensor injector, the others' controllers as before
    cut = {(f"controller{i}", "y[1]", f"plant{i}", "u[1]") for i in AGENTS} | \
          {("plant4", f"y[{k}]", "controller4", f"u[{k}]") for k in (1, 2)}
    assert before - after == cut
    for k in (1, 2):
        assert {("plant4", f"y[{k}]", "agent4_sensor", f"u_in[{k}]"),
                ("agent4_sensor", f"u_out[{k}]", "controller4", f"u[{k}]")} <= after
    # every observer reads every member's y and u from that member's sensor injector, one step late together
    for i in AGENTS:
        assert ("agent1_injector", "u_pass[1]", "agent1_sensor", "u_in[3]") in after
        observed = [w for w in after if w[2] == f"agent{i}_observer" and w[3][0] in "uy"]
        assert observed and all(w[0].endswith("_sensor") and w[1].startswith("u_out[") for w in observed), i
    elements = {c.get("name"): c for c in _ssd(out / "system.ssp").iter(_q("Component"))}
    for comp in _ssd(ssp).iter(_q("Component")):
        assert _tree(elements[comp.get("name")]) == _tree(comp), comp.get("name")


@pytest.mark.slow
def test_the_observers_behind_the_sensor_injectors_are_exact_and_one_step_late(sensor_augmented, tmp_path):
    """The written archive, 4 s, the sensor fault at zero (the actuator fault and the disturbance kept), every
    user component reading y from the plant: its observers as written (y and u through the sensor injectors)
    against the same observers reading y and u on time."""
    import copy
    import json

    from masfdi.network import NETWORK_FILE, dumps_network

    _, out, _ = sensor_augmented
    folder = network_from_ssp(out / "system.ssp", tmp_path / "n")
    late = json.loads((folder / NETWORK_FILE).read_text(encoding="utf-8"))
    feeds = {tuple(c["to"]): c["from"] for c in late["connections"]}

    def on_time(c):
        return feeds[(c["from"][0], c["from"][1].replace("u_out", "u_in"))]
    for c in late["connections"]:
        if c["from"][0].endswith("_sensor") and not c["to"][0].endswith("_observer"):
            c["from"] = on_time(c)
    direct = copy.deepcopy(late)
    for c in direct["connections"]:
        if c["from"][0].endswith("_sensor"):
            c["from"] = on_time(c)
    zero = {"agent4_sensor": {f"fault_amplitude_1[{k}]": 0.0 for k in (1, 2, 3)}}
    runs = []
    for net in (direct, late):
        (folder / NETWORK_FILE).write_text(dumps_network(net), encoding="utf-8")
        runs.append(run_network(folder, stop_time=4.0, parameters=zero))
    a, b = runs
    t = a.time[:-1]
    for i in AGENTS:
        for key in (k for k in a.signals if k.startswith(f"agent{i}_observer.J[")):
            ja, jb = a.signals[key][:-1], b.signals[key][1:]
            assert np.max(np.abs(jb - ja)[t >= 0.5]) <= 1e-12 * np.max(np.abs(ja)), key
        decided = f"agent{i}_observer.decision"
        assert np.array_equal(b.signals[decided][1:][t >= 2.0], a.signals[decided][:-1][t >= 2.0]), i
        assert np.any(a.signals[decided][:-1][t >= 3.0] == 1), i   # the actuator fault is in the window


def test_a_sensor_amplitude_per_output_of_the_wrong_length_is_one_line_before_any_work(system, tmp_path, capsys):
    config = tmp_path / "bad.toml"
    config.write_text(SENSOR_TOML.replace("amplitude = 0.3", "amplitude = [0.3, 0.1, 0.2]"), encoding="utf-8")
    assert main(["augment", str(system), "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"masfdi: error: {config}: faults[1].amplitude: has 3 entries but agent 4 has 2 measured outputs (or give "
        "one number for all)"]
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------- co-simulation-only plants

CS_STOP = 7.0
CS_FAULTS = FAULTS[:1]


@pytest.fixture(scope="module")
def cs_augmented(plant_fmu, tmp_path_factory):
    """The same system with every StateSpace co-simulation only (its ModelExchange element removed), 7 s and
    the first fault: augment identifies each plant from experiments on it."""
    from test_identify import without
    from masfdi.jobs.augment import augment

    folder = tmp_path_factory.mktemp("cs")
    ssp = user_system.write_system(without(plant_fmu("StateSpace"), folder / "StateSpaceCS.fmu"), folder / "cs.ssp",
                                   stop=CS_STOP)
    (folder / "cs.toml").write_text(user_system.augment_toml(len(CS_FAULTS)), encoding="utf-8")
    lines = []
    report = augment(ssp, folder / "out", injectors=True, seeds=1, backend="native", log=lines.append)
    return ssp, folder / "out", report, lines


@pytest.mark.slow
def test_co_simulation_only_plants_are_identified_and_their_faults_isolated(cs_augmented):
    ssp, out, report, lines = cs_augmented
    res = report["results"]
    assert_isolated(res.time, {i: res.signals[f"agent{i}_observer.decision"] for i in AGENTS}, CS_FAULTS)
    assert report["isolated"] == {"count": 4, "of": 4}
    states = {}   # the order of a minimal realisation of the user's (A, B, C): the rank of O K
    for i, p in user_system.PAPER_PLANTS.items():
        A, B, C = (np.array(p[k]) for k in "ABC")
        powers = [np.linalg.matrix_power(A, k) for k in range(len(A))]
        states[i] = np.linalg.matrix_rank(np.vstack([C @ P for P in powers]) @ np.hstack([P @ B for P in powers]))
    for i in AGENTS:
        model = report["agents"][str(i)]["model"]
        idn = model["identification"]
        assert model["taken_by"] == "identify" and idn["order"] == states[i], (i, idn["order"])
        assert 0 < idn["largest_error"] < 1e-6, (i, idn["largest_error"])
        assert f"order {states[i]} (largest gap of the singular values" in model["method"]
        said = next(line for line in lines if line.startswith(f"agent {i}: plant{i} identified (FMI 3.0"))
        assert f"order {states[i]}," in said and "held-out relative error u[1]->y[1]" in said
        check = report["agents"][str(i)]["plant_check"]
        assert check["verdict"] == "ok" and check["largest_mismatch"] < 1e-6, (i, check["largest_mismatch"])
    # the user's archive comes back with every member and component as it was
    with zipfile.ZipFile(ssp) as a, zipfile.ZipFile(out / "system.ssp") as b:
        assert all(a.read(n) == b.read(n) for n in a.namelist() if n != SSD_NAME)
    elements = {c.get("name"): c for c in _ssd(out / "system.ssp").iter(_q("Component"))}
    for comp in _ssd(ssp).iter(_q("Component")):
        assert _tree(elements[comp.get("name")]) == _tree(comp), comp.get("name")


def test_a_co_simulation_only_plant_told_to_linearize_is_one_line_naming_the_agent(plant_fmu, tmp_path, capsys):
    from test_identify import without

    ssp = user_system.write_system(without(plant_fmu("StateSpace"), tmp_path / "cs.fmu"), tmp_path / "cs.ssp")
    (tmp_path / "cs.toml").write_text(user_system.AUGMENT_TOML.replace('component = "plant1"',
                                                                       'component = "plant1"\nmodel = "linearize"'),
                                      encoding="utf-8")
    assert main(["augment", str(ssp), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"masfdi: error: {tmp_path / 'cs.toml'}: agents[0].component: plant1: StateSpace.fmu has no "
                     "model-exchange interface (co-simulation only): it exposes no states to differentiate; give "
                     'model = "identify" (or leave model out) to take it from experiments on the FMU']
    assert not (tmp_path / "out").exists()


def _given_toml(faults: int, extra: dict | None = None) -> str:
    """AUGMENT_TOML with the first ``faults`` faults and every agent's A, B, C (the paper's, the plants' own basis)."""
    text = user_system.augment_toml(faults)
    for i, p in user_system.PAPER_PLANTS.items():
        table = {**{k: p[k] for k in "ABC"}, **(extra or {}).get(i, {})}
        lines = "".join(f'\n{k} = {f"{v!r}".replace(chr(39), chr(34))}' for k, v in table.items())
        text = text.replace(f'component = "plant{i}"', f'component = "plant{i}"{lines}')
    return text


@pytest.mark.slow
def test_matrices_given_by_hand_carry_a_co_simulation_only_system(plant_fmu, tmp_path):
    """The co-simulation-only system whose identified models lose agent 4's fault (docs/from-your-system.md):
    with the plants' matrices given in their own basis, both faults of its first 11 s are isolated."""
    from test_identify import without
    from masfdi.jobs.augment import augment

    ssp = user_system.write_system(without(plant_fmu("StateSpace"), tmp_path / "StateSpaceCS.fmu"), tmp_path / "cs.ssp",
                                   stop=11.0)
    (tmp_path / "cs.toml").write_text(_given_toml(2), encoding="utf-8")
    lines = []
    report = augment(ssp, tmp_path / "out", seeds=1, backend="native", log=lines.append)
    res = report["results"]
    assert_isolated(res.time, {i: res.signals[f"agent{i}_observer.decision"] for i in AGENTS}, FAULTS[:2])
    for i in AGENTS:
        model = report["agents"][str(i)]["model"]
        assert model["taken_by"] == "given" and np.array_equal(model["A"], user_system.PAPER_PLANTS[i]["A"]), i
        assert report["agents"][str(i)]["plant_check"]["verdict"] == "ok", i
        assert any(line.startswith(f"agent {i}: plant{i}: model given by hand, {len(model['A'])} states")
                   for line in lines), i
    from html_check import Page
    page = Page((tmp_path / "out" / "report.html").read_text(encoding="utf-8"))
    assert [r["model"] for r in page.table("agents")] == ["given by hand"] * 4


@pytest.mark.parametrize("extra, problem", [
    ({1: {"B": [[1.0, 0.0], [0.0, 1.0]]}}, "agents[0].B: is 2 x 2: must be 2 x 1"),
    ({2: {"x0": [0.0]}}, "agents[1].x0: must be a list of 2 numbers"),
    ({3: {"C": [[1.0, 2.0], [3.0]]}}, "agents[2].C: rows have different or zero lengths [1, 2]"),
    ({4: {"model": "identify"}}, "agents[3].model: the agent's A, B, C are its model"),
])
def test_a_bad_matrix_given_by_hand_is_one_line(plant_fmu, tmp_path, capsys, extra, problem):
    ssp = user_system.write_system(plant_fmu("StateSpace"), tmp_path / "s.ssp")
    (tmp_path / "s.toml").write_text(_given_toml(3, extra), encoding="utf-8")
    assert main(["augment", str(ssp), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 's.toml'}: {problem}" in err[0], err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("lines, problem", [
    ('order = 0', 'agents[0].order: 0: must be a whole number >= 1'),
    ('order = 2\nmodel = "linearize"', 'agents[0].order: only meaningful with model = "identify"'),
    ('order = 2', 'agents[0].order: only meaningful for a model identified from experiments; plant1 is linearised'),
])
def test_a_bad_identification_order_is_one_line(plant_fmu, tmp_path, capsys, lines, problem):
    ssp = user_system.write_system(plant_fmu("StateSpace"), tmp_path / "s.ssp")
    (tmp_path / "s.toml").write_text(user_system.AUGMENT_TOML.replace('component = "plant1"',
                                                                      f'component = "plant1"\n{lines}'), encoding="utf-8")
    assert main(["augment", str(ssp), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 's.toml'}: {problem}" in err[0], err
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------- an FMI 2.0 system in Ecos and libcosim

@pytest.fixture(scope="module")
def fmi2_augmented(plant_fmu, tmp_path_factory):
    """The same loops from the FMI 2.0 SatPlant test plant (tests/user_system.py), augmented without the
    system connectors (Ecos 0.7.2 refuses the connections to them) and with the injectors."""
    from masfdi.jobs.augment import augment

    folder = tmp_path_factory.mktemp("fmi2")
    ssp = user_system.write_fmi2_system(plant_fmu("SatPlant"), folder / "plants.ssp")
    (folder / "plants.toml").write_text(user_system.AUGMENT_TOML, encoding="utf-8")
    report = augment(ssp, folder / "out", injectors=True, seeds=1, interface=False, log=lambda line: None)
    archive = folder / "out" / "system.ssp"
    master = run_network(network_from_ssp(archive, tmp_path_factory.mktemp("fmi2-replay")))
    return archive, report, master


@pytest.mark.slow
def test_ecos_runs_the_augmented_fmi2_archive_with_the_masters_decisions(fmi2_augmented):
    archive, report, master = fmi2_augmented
    assert report["isolated"] == {"count": 12, "of": 12}
    tbb = Path(sys.prefix) / "lib" / "libtbb.so.12"
    if not tbb.is_file():
        pytest.skip(f"Ecos needs tbb ({tbb} missing)")
    ctypes.CDLL(str(tbb), mode=ctypes.RTLD_GLOBAL)
    ecospy = pytest.importorskip("ecospy")
    steps = len(master.time) - 1
    sim = ecospy.EcosSimulation(step_size=STEP, ssp_path=str(archive))
    try:
        assert sim.init(parameter_set="user")   # the user's bindings are in their set "user"
        assert sim.get_real("plant1::A[1,1]") == -5.0
        got = {i: np.empty(steps + 1) for i in AGENTS}
        for k in range(steps + 1):
            if k:
                sim.step()
            for i in AGENTS:
                got[i][k] = sim.get_integer(f"agent{i}_observer::decision")
    finally:
        sim.terminate()
    for i in AGENTS:
        named = master.signals[f"agent{i}_observer.decision"]
        assert set(np.unique(named)) == {0, 1, 3, 4}, i
        assert np.array_equal(got[i], named), i


@pytest.mark.slow
def test_libcosim_runs_the_augmented_fmi2_archive_with_the_masters_decisions(fmi2_augmented, tmp_path):
    pytest.importorskip("libcosimpy")
    from masfdi.engines.registry import cosimulate

    archive, _, master = fmi2_augmented
    folder = network_from_ssp(archive, tmp_path / "network")
    record = [(f"agent{i}_observer", "decision") for i in AGENTS]
    run = cosimulate("libcosim", network_dir=folder, record=record)
    for key in (f"{a}.{v}" for a, v in record):
        assert np.array_equal(run.signals[key], master.signals[key]), key


@pytest.mark.slow
def test_fmu_container_of_the_augmented_fmi2_archive_decides_as_the_master(fmi2_augmented, tmp_path, capsys):
    """masfdi fmu packs the whole augmented system (the user's plants and controllers with their bindings,
    the injectors, the observers) into one FMU Container; fmpy runs it with the master's decisions and J."""
    pytest.importorskip("fmu_manipulation_toolbox")
    import fmpy
    from masfdi.build_fmus.interface import read_interface

    archive, _, master = fmi2_augmented
    fmu = tmp_path / "system.fmu"
    # the observers' calibrated thresholds are their start values in the archive: no --thresholds-from to give
    assert main(["fmu", str(archive), "--out", str(fmu)]) == 0
    # the user's inputs that their own system leaves unconnected (SatPlant's fs, the controllers' u) are not errors
    assert "is not connected" not in capsys.readouterr().err
    ports = [p for p in read_interface(network_from_ssp(archive, tmp_path / "network")) if p.kind == "output"]
    assert {p.type for p in ports} == {"Integer", "Real"}
    steps = len(master.time) - 1
    got = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=steps * STEP, step_size=STEP, output_interval=STEP,
                            output=[p.name for p in ports], logger=lambda *args: None)
    assert np.array_equal(got["time"], master.time)
    for p in ports:
        (component, variable), = p.ends
        assert np.array_equal(got[p.name], master.signals[f"{component}.{variable}"]), p.name
    assert set(np.unique(got["agent1.decision"])) == {0, 1, 3, 4}


def test_an_fmi3_array_bound_in_part_is_one_line_naming_the_element_left_out(plant_fmu, tmp_path, capsys):
    ssp = tmp_path / "part.ssp"
    ssd = user_system.system_ssd().replace('<ssv:Parameter name="A[1,2]"><ssv:Real value="0.05"/></ssv:Parameter>', "", 1)
    with zipfile.ZipFile(ssp, "w") as zf:
        zf.writestr(SSD_NAME, ssd)
        zf.write(plant_fmu("StateSpace"), "resources/StateSpace.fmu")
    (tmp_path / "part.toml").write_text(user_system.AUGMENT_TOML, encoding="utf-8")
    assert main(["augment", str(ssp), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"masfdi: error: {ssp}: plant1.A: binds 3 of the 4 elements of the FMI 3.0 array A (shape 2x2); "
        "A[1,2] is not bound: bind all of them"]
