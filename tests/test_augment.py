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
    for faulty, start, stop in FAULTS:
        during = (t >= start - 1e-9) & (t < stop - 1e-9)
        for i in AGENTS:
            hit = np.flatnonzero(named[i][during] == faulty)
            assert hit.size, (faulty, i)
            first = hit[0]
            # from its first naming on, the agent names the faulty agent in >= 90 % of the steps to the end
            assert np.mean(named[i][during][first:] == faulty) >= 0.9, (faulty, i)
            assert first * STEP < 1.5, (faulty, i, first * STEP)
    # before the first fault (after the transient) and long after the last, nobody is named
    quiet = ((t >= 2.0) & (t < FAULTS[0][1])) | (t >= FAULTS[-1][2] + 0.6)
    for i in AGENTS:
        assert not np.any(named[i][quiet]), i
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


def test_a_wrong_component_or_a_sensor_fault_is_one_line_each_and_nothing_is_written(system, tmp_path, capsys):
    config = tmp_path / "bad.toml"
    config.write_text(user_system.AUGMENT_TOML.replace('component = "plant2"', 'component = "plant9"')
                      + '\n[[faults]]\nagent = 2\nkind = "sensor"\namplitude = 1.0\nstart = 3.0\nstop = 4.0\n',
                      encoding="utf-8")
    assert main(["augment", str(system), "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith(f"masfdi: error: {config}: agents[1].component: 'plant9' is no component of plants.ssp")
    assert f"{config}: faults[3].kind: 'sensor': masfdi augment injects actuator faults only" in lines[1]
    assert not (tmp_path / "out").exists()


def test_a_co_simulation_only_plant_is_refused_in_one_line_naming_the_agent(plant_fmu, tmp_path, capsys):
    """The Reference StateSpace with its model description's ModelExchange element removed."""
    import re

    with zipfile.ZipFile(plant_fmu("StateSpace")) as src, zipfile.ZipFile(tmp_path / "cs.fmu", "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "modelDescription.xml":
                data = re.sub(rb"<ModelExchange.*?(/>|</ModelExchange>)", b"", data, flags=re.S)
            dst.writestr(name, data)
    ssp = user_system.write_system(tmp_path / "cs.fmu", tmp_path / "cs.ssp")
    (tmp_path / "cs.toml").write_text(user_system.AUGMENT_TOML, encoding="utf-8")
    assert main(["augment", str(ssp), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"masfdi: error: {tmp_path / 'cs.toml'}: agents[0].component: plant1: StateSpace.fmu has no "
                     "model-exchange interface (co-simulation only): it exposes no states to differentiate; masfdi "
                     "augment takes each agent's model from its plant's model exchange interface"]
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
