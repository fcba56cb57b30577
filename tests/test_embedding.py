"""The network as a part of someone else's system (docs/embedding.md): the SSP's system interface,
the observers-only network, the one FMU.

The observers-only replay is driven by a small Jacobi master written here on fmpy's SSP reader and
FMU2Slave, independent of masfdi's own master: what an SSP importer does with the archive."""
from __future__ import annotations

import json
import re
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from masfdi.build_fmus.interface import read_interface
from masfdi.build_fmus.ssp import SSD_NAME, check_ssp, export_ssp
from masfdi.cli import main
from masfdi.orchestrator.master import run_network

STOP = 25.0  # covers the first fault of the actuator scenario, [10, 20) s
THRESHOLDS = {1: 0.05, 2: 0.05, 3: 0.05, 4: 0.05}


@pytest.fixture(scope="module")
def network(built_network):
    return built_network("actuator", THRESHOLDS)


@pytest.fixture(scope="module")
def run(network):
    """The masfdi master's run of the full network: every output, every step."""
    return run_network(network, stop_time=STOP)


def _system(ssp: Path):
    from fmpy.ssp.ssd import read_ssd

    ssd = read_ssd(str(ssp), validate=True)
    return ssd.system


def _system_connectors(ssp: Path) -> dict[str, tuple[str, str]]:
    """name -> (kind, type) of the system's own connectors, read from the XML (fmpy keeps no types)."""
    from xml.etree import ElementTree as ET

    ns = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription"}
    root = ET.fromstring(zipfile.ZipFile(ssp).read(SSD_NAME))
    return {c.get("name"): (c.get("kind"), c[0].tag.rsplit("}", 1)[1])
            for c in root.findall("ssd:System/ssd:Connectors/ssd:Connector", ns)}


def _observer_columns(network: Path) -> dict[str, tuple[str, str]]:
    """system output name -> (component, variable), from the interface."""
    return {p.name: p.ends[0] for p in read_interface(network) if p.kind == "output"}


# --------------------------------------------------------------------------- the SSP's interface

@pytest.mark.parametrize("observers_only", [False, True])
def test_ssp_is_valid_and_every_system_connector_is_connected(network, tmp_path, observers_only):
    ssp = export_ssp(network, tmp_path / "n.ssp", observers_only=observers_only, interface=True)
    assert check_ssp(ssp) == []
    system = _system(ssp)  # fmpy's SSP 1.0 schema validation raises on any violation
    kinds = _system_connectors(ssp)
    assert list(kinds) == [c.name for c in system.connectors]
    net = json.loads((network / "network.json").read_text())
    observers = {c["agent"]: c for c in net["components"] if c["role"] == "observer"}
    # Outputs: per observer its decision, and J and flag per neighbour and channel.
    expected = {}
    for i, comp in observers.items():
        members = [int(j) for j in json.loads(zipfile.ZipFile(network / comp["fmu"]).read(
            "resources/observer.json"))["members"]]
        expected[f"agent{i}.decision"] = ("output", "Integer")
        for j in members[1:]:
            for k in (1, 2):
                expected[f"agent{i}.neighbor{j}.J[{k}]"] = ("output", "Real")
                expected[f"agent{i}.neighbor{j}.flag[{k}]"] = ("output", "Real")
    if observers_only:
        for i in observers:
            expected.update({f"agent{i}.y[1]": ("input", "Real"), f"agent{i}.y[2]": ("input", "Real"),
                             f"agent{i}.u[1]": ("input", "Real")})
    else:  # the plants' disturbances, which no component feeds (read only while internal_noise is false)
        expected.update({f"agent{i}.d[1]": ("input", "Real") for i in observers})
    assert kinds == expected
    # Each system output is fed by exactly the observer output it names; each input feeds every
    # observer input of that agent's signal.
    boundary = [c for c in system.connections if c.startElement is None or c.endElement is None]
    fed = {}
    for c in boundary:
        if c.endElement is None:
            assert c.endConnector not in fed
            fed[c.endConnector] = (c.startElement, c.startConnector)
        else:
            fed.setdefault(c.startConnector, set()).add((c.endElement, c.endConnector))
    assert set(fed) == set(expected)
    for name, src in fed.items():
        if expected[name][0] == "output":
            agent, rest = name.split(".", 1)
            comp, var = src
            assert comp == f"{agent}_observer"
            if rest == "decision":
                assert var == "decision"
            else:
                j, what = rest.split(".")  # neighbor{j}, J[k] / flag[k]
                members = [int(x) for x in json.loads(zipfile.ZipFile(network / f"{comp}.fmu").read(
                    "resources/observer.json"))["members"]]
                block = members[1:].index(int(j[len("neighbor"):]))
                k = int(what.split("[")[1][:-1])
                assert var == f"{what.split('[')[0]}[{block * 2 + k}]"
        elif name.endswith(".d[1]"):
            assert src == {(f"{name.split('.')[0]}_plant", "d[1]")}
        else:
            agent, signal = name.split(".")
            j = agent[len("agent"):]
            readers = {c["name"] for c in observers.values()
                       if any(v == f"{signal[0]}{j}{signal[1:]}" for v in _inputs(network / c["fmu"]))}
            assert src == {(r, f"{signal[0]}{j}{signal[1:]}") for r in readers} and readers
    components = {e.name for e in system.elements}
    assert components == ({f"agent{i}_observer" for i in observers} if observers_only
                          else {c["name"] for c in net["components"]})


def _inputs(fmu: Path) -> list[str]:
    from fmpy import read_model_description

    return [v.name for v in read_model_description(str(fmu)).modelVariables if v.causality == "input"]


def test_check_ssp_finds_a_dangling_or_miswired_system_connector(network, tmp_path):
    ssp = export_ssp(network, tmp_path / "n.ssp", interface=True)
    text = zipfile.ZipFile(ssp).read(SSD_NAME).decode()

    def rewrite(name, new_text):
        out = tmp_path / name
        with zipfile.ZipFile(ssp) as zin, zipfile.ZipFile(out, "w") as zout:
            for info in zin.infolist():
                zout.writestr(info, new_text.encode() if info.filename == SSD_NAME else zin.read(info))
        return out

    cut = '<ssd:Connection startElement="agent4_observer" startConnector="decision" endConnector="agent4.decision" />'
    assert cut in text
    problems = check_ssp(rewrite("dangling.ssp", text.replace(cut, "")))
    assert problems == [f"{tmp_path / 'dangling.ssp'}: {SSD_NAME}: ssd:System connector 'agent4.decision': "
                        "connected to nothing"]
    wrong = rewrite("wrong.ssp", text.replace(cut, cut.replace('endConnector="agent4.decision"',
                                                               'endConnector="agent9.decision"')))
    assert check_ssp(wrong) == [
        f"{wrong}: {SSD_NAME}: ssd:Connection[{text[:text.index(cut)].count('<ssd:Connection ')}] "
        "agent4_observer.decision -> (system).agent9.decision: the system has no connector 'agent9.decision'",
        f"{wrong}: {SSD_NAME}: ssd:System connector 'agent4.decision': connected to nothing"]


@pytest.mark.slow
def test_libcosim_runs_the_ssp_with_its_interface(network, run, tmp_path):
    from masfdi.orchestrator.libcosim_engine import run_libcosim

    ssp = export_ssp(network, tmp_path / "n.ssp", interface=True)  # the engine drops what libcosim cannot parse
    record = [("agent4_observer", "decision"), ("agent1_observer", "J[1]"), ("agent3_observer", "flag[2]")]
    out = run_libcosim(ssp, step=0.01, stop=STOP, record=record)
    for comp, var in record:
        assert np.array_equal(out[f"{comp}.{var}"], run.signals[f"{comp}.{var}"]), (comp, var)


# --------------------------------------------------------------------------- observers only

def _replay_ssp(ssp: Path, inputs: dict[str, np.ndarray], steps: int, h: float, workdir: Path) -> dict:
    """Jacobi co-simulation of an SSP whose system inputs are given per step (inputs[name][k] is the
    value at t_k): every component steps [t_k, t_k+1) with the values at t_k. Returns the system
    outputs at t_0..t_steps."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    system = _system(ssp)
    root = workdir / "ssp"
    with zipfile.ZipFile(ssp) as zf:
        zf.extractall(root)
    comps, variables = {}, {}
    for el in system.elements:
        md = read_model_description(str(root / el.source))
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(root / el.source), str(workdir / el.name)),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=el.name)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        variables[el.name] = {v.name: v for v in md.modelVariables}
        for binding in el.parameterBindings:
            for ps in binding.parameterValues:
                for p in ps.parameters:
                    _set(fmu, variables[el.name][p.name], p.value)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        comps[el.name] = fmu
    wires = [(c.startElement, c.startConnector, c.endElement, c.endConnector) for c in system.connections]

    def outputs():
        return {(name, v.name): _get(comps[name], v) for name in comps for v in variables[name].values()
                if v.causality == "output"}

    held = outputs()
    record = {c.name: [] for c in system.connectors if c.kind == "output"}

    def keep():
        for a, av, b, bv in wires:
            if b is None:
                record[bv].append(held[(a, av)])

    keep()
    for k in range(steps):
        for a, av, b, bv in wires:
            if b is not None:
                value = inputs[av][k] if a is None else held[(a, av)]
                _set(comps[b], variables[b][bv], value)
        for fmu in comps.values():
            fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
        held = outputs()
        keep()
    for fmu in comps.values():
        fmu.terminate()
        fmu.freeInstance()
    return {name: np.array(values) for name, values in record.items()}


def _set(fmu, var, value):
    if var.type == "Real":
        fmu.setReal([var.valueReference], [float(value)])
    elif var.type == "Integer":
        fmu.setInteger([var.valueReference], [int(value)])
    else:
        fmu.setBoolean([var.valueReference], [str(value).lower() in ("1", "true")])


def _get(fmu, var):
    if var.type == "Real":
        return fmu.getReal([var.valueReference])[0]
    if var.type == "Integer":
        return fmu.getInteger([var.valueReference])[0]
    return fmu.getBoolean([var.valueReference])[0]


@pytest.mark.slow
def test_observers_only_ssp_replayed_with_the_recorded_plant_signals_gives_the_run(network, run, tmp_path):
    ssp = export_ssp(network, tmp_path / "obs.ssp", observers_only=True)
    assert check_ssp(ssp) == []
    system = _system(ssp)
    # What the plants and stimuli gave the observers in the run: agent j's y from its plant, u from its stimulus.
    inputs = {}
    for c in system.connectors:
        if c.kind == "input":
            agent, signal = c.name.split(".")
            source = "plant" if signal.startswith("y") else "stimulus"
            inputs[c.name] = run.signals[f"{agent}_{source}.{signal}"]
    steps = len(run.time) - 1
    out = _replay_ssp(ssp, inputs, steps, 0.01, tmp_path)
    columns = _observer_columns(network)
    named = set()
    for name, values in out.items():
        comp, var = columns[name]
        recorded = run.signals[f"{comp}.{var}"]
        assert values.shape == recorded.shape
        # The same FMUs fed the same doubles: bit for bit, every step.
        assert np.array_equal(values, recorded), name
        if name.endswith(".decision"):
            named |= set(np.unique(values).astype(int)) - {0}
    assert named, "no observer named anybody in the run: the comparison would prove little"


def test_observers_only_build_writes_observers_and_the_interface(paper_design, tmp_path):
    from masfdi.build_fmus.builder import build_network

    out = build_network(paper_design("actuator"), tmp_path / "obs", thresholds=THRESHOLDS, observers_only=True)
    net = json.loads((out / "network.json").read_text())
    assert [c["role"] for c in net["components"]] == ["observer"] * 4
    assert sorted(p.name for p in out.iterdir()) == ["agent1_observer.fmu", "agent2_observer.fmu",
                                                     "agent3_observer.fmu", "agent4_observer.fmu", "network.json"]
    assert all(c["from"][0].endswith("_observer") and c["to"][0].endswith("_observer") for c in net["connections"])
    ports = read_interface(out)
    assert [p.name for p in ports if p.kind == "input"] == [f"agent{i}.{s}" for i in (1, 2, 3, 4)
                                                             for s in ("y[1]", "y[2]", "u[1]")]
    assert {p.name for p in ports if p.kind == "output"} == set(_observer_columns(out))


# --------------------------------------------------------------------------- bad input

def _nothing_written(path: Path) -> bool:
    return not path.exists()


def test_observers_only_network_refuses_to_run_alone(paper_design, tmp_path, capsys):
    from masfdi.build_fmus.builder import build_network

    obs = build_network(paper_design("actuator"), tmp_path / "obs", thresholds=THRESHOLDS, observers_only=True)
    ssp = export_ssp(obs, tmp_path / "obs.ssp")
    for source in (obs, ssp):
        capsys.readouterr()
        assert main(["cosim", str(source), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0] == (
            f"masfdi: error: {source}: components: an observers-only network: its inputs agent1.y[1], agent1.y[2], "
            "agent1.u[1], ... come from the plant side, which it does not carry; wire it into a system that has "
            "the plants (docs/embedding.md)")
        assert _nothing_written(tmp_path / "out")


def test_observers_only_ssp_refuses_plant_parameters(paper_design, tmp_path):
    from masfdi.build_fmus.builder import build_network
    from masfdi.errors import SSPError

    full = build_network(paper_design("actuator"), tmp_path / "full", thresholds=THRESHOLDS)
    with pytest.raises(SSPError) as err:
        export_ssp(full, tmp_path / "x.ssp", observers_only=True, parameters={"agent1_plant": {"noise_seed": 3}})
    assert err.value.problems == [f"{full / 'network.json'}: parameters: 'agent1_plant': an observers-only archive "
                                  "carries no plants or stimuli (their signals are its inputs)"]
    assert _nothing_written(tmp_path / "x.ssp")


def test_observers_only_build_with_an_unknown_agent_in_the_thresholds(tmp_path, capsys):
    report = tmp_path / "report.json"
    report.write_text(json.dumps({"scenario": "actuator", "thresholds": {"1": 0.1, "2": 0.1, "3": 0.1, "4": 0.1,
                                                                         "9": 0.1}}))
    design = tmp_path / "design.json"
    assert main(["design", "--save", str(design)]) == 0
    for command in (["build", "--out", str(tmp_path / "obs")], ["ssp", "--out", str(tmp_path / "obs.ssp")]):
        capsys.readouterr()
        code = main([*command, "--design", str(design), "--observers-only", "--thresholds-from", str(report)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2
        assert err == [f"masfdi: error: {report}: thresholds.9: agent 9 is not in the network (agents [1, 2, 3, 4])"]
    assert _nothing_written(tmp_path / "obs") and _nothing_written(tmp_path / "obs.ssp")


# --------------------------------------------------------------------------- one FMU

def _simulate_one_fmu(fmu: Path, stop: float, inputs=None):
    from fmpy import read_model_description, simulate_fmu

    md = read_model_description(str(fmu))
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    return simulate_fmu(str(fmu), step_size=0.01, output_interval=0.01, stop_time=stop, output=outputs,
                        input=inputs), md


def _assert_equal_to_the_run(result, md, network: Path, run):
    columns = _observer_columns(network)
    assert [v.name for v in md.modelVariables if v.causality == "output"] == list(columns)
    assert np.array_equal(result["time"], run.time)
    named = set()
    for name, (comp, var) in columns.items():
        # The container's Jacobi step is the master's: the same doubles, every step.
        assert np.array_equal(result[name], run.signals[f"{comp}.{var}"]), name
        if name.endswith(".decision"):
            named |= set(np.unique(result[name]).astype(int)) - {0}
    assert named, "no observer named anybody in the run: the comparison would prove little"


@pytest.fixture(scope="module")
def native_network(paper_design, tmp_path_factory):
    from masfdi.build_fmus.builder import build_network

    return build_network(paper_design("actuator"), tmp_path_factory.mktemp("native") / "net",
                         thresholds=THRESHOLDS, backend="native")


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["pythonfmu", "native"])
def test_one_fmu_equals_the_cosimulation_step_for_step(backend, network, run, native_network, tmp_path):
    from fmpy.validation import validate_fmu

    from masfdi.build_fmus.container import export_fmu

    net = network if backend == "pythonfmu" else native_network
    reference = run if backend == "pythonfmu" else run_network(net, stop_time=STOP)
    fmu = export_fmu(net, tmp_path / "network.fmu")
    assert validate_fmu(str(fmu)) == []
    result, md = _simulate_one_fmu(fmu, STOP)
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    # the only inputs: the plants' disturbances, which the plants ignore while they make their own noise
    assert [v.name for v in md.modelVariables if v.causality == "input"] == [f"agent{i}.d[1]" for i in (1, 2, 3, 4)]
    _assert_equal_to_the_run(result, md, net, reference)
    # the same network gives the same bytes
    assert export_fmu(net, tmp_path / "again.fmu").read_bytes() == fmu.read_bytes()


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["pythonfmu", "native"])
def test_observers_only_one_fmu_driven_with_the_recorded_plant_signals(backend, network, run, native_network,
                                                                       tmp_path):
    from fmpy.validation import validate_fmu

    from masfdi.build_fmus.container import export_fmu

    net = network if backend == "pythonfmu" else native_network
    reference = run if backend == "pythonfmu" else run_network(net, stop_time=STOP)
    fmu = export_fmu(net, tmp_path / "observers.fmu", observers_only=True)
    assert validate_fmu(str(fmu)) == []
    from fmpy import read_model_description

    inputs = [v.name for v in read_model_description(str(fmu)).modelVariables if v.causality == "input"]
    assert inputs == [f"agent{i}.{s}" for i in (1, 2, 3, 4) for s in ("y[1]", "y[2]", "u[1]")]
    signals = np.zeros(len(reference.time), dtype=[("time", float)] + [(n, float) for n in inputs])
    signals["time"] = reference.time
    for name in inputs:
        agent, signal = name.split(".")
        signals[name] = reference.signals[f"{agent}_{'plant' if signal[0] == 'y' else 'stimulus'}.{signal}"]
    result, md = _simulate_one_fmu(fmu, STOP, signals)
    _assert_equal_to_the_run(result, md, net, reference)


@pytest.mark.slow
def test_one_fmu_binds_network_parameters(network, run, tmp_path):
    """A threshold changed in network.json reaches the observer inside the FMU (start values, exact)."""
    from masfdi.build_fmus.container import export_fmu

    changed = tmp_path / "net"
    shutil.copytree(network, changed)
    net = json.loads((changed / "network.json").read_text())
    net["parameters"]["agent4_observer"]["J_th"] = 1e6  # agent 4 never alarms
    (changed / "network.json").write_text(json.dumps(net))
    result, _ = _simulate_one_fmu(export_fmu(changed, tmp_path / "n.fmu"), STOP)
    assert np.any(run.signals["agent4_observer.flag[1]"] != 0)
    assert not np.any([result[n] for n in result.dtype.names if n.startswith("agent4.") and ".flag[" in n])
    assert np.array_equal(result["agent1.neighbor2.J[1]"], run.signals["agent1_observer.J[1]"])


@pytest.mark.slow
def test_one_fmu_of_an_archive_applies_its_edited_binding(network, run, tmp_path, capsys):
    """A J_th edited in the archive's SystemStructure.ssd is the one FMU's (issue 31: a container built
    from an archive must not lose it): `masfdi fmu ARCHIVE.ssp`, agent 4's threshold raised to 1e6 there."""
    ssp = export_ssp(network, tmp_path / "net.ssp")
    edited = tmp_path / "edited.ssp"
    with zipfile.ZipFile(ssp) as zin, zipfile.ZipFile(edited, "w", zipfile.ZIP_DEFLATED) as zout:
        for name in zin.namelist():
            blob = zin.read(name)
            if name == SSD_NAME:
                text = blob.decode()
                at = text.index('name="J_th"', text.index('name="agent4_observer"'))
                value = re.compile(r'value="([^"]*)"').search(text, at)
                assert float(value.group(1)) == THRESHOLDS[4]
                blob = (text[:value.start(1)] + "1000000.0" + text[value.end(1):]).encode()
            zout.writestr(name, blob)
    before = edited.read_bytes()
    assert main(["fmu", str(edited), "--out", str(tmp_path / "n.fmu")]) == 0, capsys.readouterr().err
    assert edited.read_bytes() == before
    from fmpy import read_model_description, simulate_fmu

    from masfdi.build_fmus.container import CONTAINER_NOTE
    assert f"  note: {CONTAINER_NOTE}" in capsys.readouterr().out.splitlines()
    messages = []
    outputs = [v.name for v in read_model_description(str(tmp_path / "n.fmu")).modelVariables if v.causality == "output"]
    result = simulate_fmu(str(tmp_path / "n.fmu"), step_size=0.01, output_interval=0.01, stop_time=STOP, output=outputs,
                          logger=lambda env, name, status, category, text: messages.append((status, text)))
    # what the note says: the runtime's one message at error status, and no call failed (simulate_fmu raises then)
    assert [text for status, text in messages if status >= 3] == [b"Solver configure...."]
    assert np.any(run.signals["agent4_observer.flag[1]"] != 0)
    assert not np.any([result[n] for n in result.dtype.names if n.startswith("agent4.") and ".flag[" in n])
    assert np.array_equal(result["agent1.neighbor2.J[1]"], run.signals["agent1_observer.J[1]"])


@pytest.mark.slow
def test_fmu_export_without_thresholds_is_refused(paper_design, tmp_path, capsys):
    from masfdi.build_fmus.builder import build_network

    bare = build_network(paper_design("actuator"), tmp_path / "bare")
    capsys.readouterr()
    assert main(["fmu", str(bare), "--out", str(tmp_path / "n.fmu")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"masfdi: error: {bare / 'network.json'}: parameters: no threshold J_th for agent1_observer, "
                   "agent2_observer, agent3_observer, agent4_observer, so the one FMU would never alarm; build the "
                   "network with --thresholds-from REPORT (a report.json of masfdi run)"]
    assert _nothing_written(tmp_path / "n.fmu")
    assert main(["fmu", str(bare), "--out", str(tmp_path / "n.fmu"), "--no-thresholds"]) == 0
    assert (tmp_path / "n.fmu").is_file()


@pytest.mark.parametrize("observers_only", [False, True])
def test_every_input_of_every_fmu_is_fed_or_exposed_and_the_tool_reports_none(network, tmp_path, observers_only):
    """FMU Manipulation Toolbox logs an error for each input of an embedded FMU that is neither linked nor
    exposed (it did for the plants' disturbance d); masfdi fmu lets the tool's errors through."""
    import logging

    from masfdi.build_fmus.container import export_fmu
    from masfdi.build_fmus.interface import read_descriptions, system_interface
    from masfdi.network import observers_only as observers_of, read_network

    net = read_network(network)
    net = observers_of(net) if observers_only else net
    descriptions = read_descriptions(network, net)
    fed = {tuple(c["to"]) for c in net["connections"]}
    exposed = {end for p in system_interface(net, descriptions) if p.kind == "input" for end in p.ends}
    inputs = {(name, v.name) for name, md in descriptions.items() for v in md.modelVariables if v.causality == "input"}
    assert inputs and inputs <= fed | exposed and not fed & exposed

    errors = []
    handler = logging.Handler(logging.ERROR)
    handler.emit = errors.append
    logging.getLogger("fmu_manipulation_toolbox").addHandler(handler)
    try:
        export_fmu(network, tmp_path / "n.fmu", observers_only=observers_only)
    finally:
        logging.getLogger("fmu_manipulation_toolbox").removeHandler(handler)
    assert [r.getMessage() for r in errors] == []
