"""FMI 3.0 native FMUs (``build_network(..., backend="native", fmi=3)``): the same model C code behind an
FMI 3.0 co-simulation layer with array variables. Validated with fmpy's FMI 3 validation, run by fmpy's
own FMI 3 importer and by the masfdi master, equal to the FMI 2.0 native network."""
from __future__ import annotations

import json

import numpy as np
import pytest

from masfdi.cli import main
from masfdi.orchestrator.master import run_network

THRESHOLDS = {1: 0.05, 2: 0.05, 3: 0.05, 4: 0.05}
STOP = 25.0


@pytest.fixture(scope="module")
def networks(paper_design, tmp_path_factory):
    from masfdi.build_fmus.builder import build_network

    root = tmp_path_factory.mktemp("fmi3")
    design = paper_design("actuator")
    return {fmi: build_network(design, root / f"fmi{fmi}", thresholds=THRESHOLDS, backend="native", fmi=fmi)
            for fmi in (2, 3)}


@pytest.mark.slow
def test_fmi3_fmus_validate_and_have_array_variables(networks):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    net = json.loads((networks[3] / "network.json").read_text())
    assert net == json.loads((networks[2] / "network.json").read_text())  # the same wiring, by element names
    for comp in net["components"]:
        fmu = networks[3] / comp["fmu"]
        assert validate_fmu(str(fmu)) == [], comp["name"]
        md3 = read_model_description(str(fmu))
        md2 = read_model_description(str(networks[2] / comp["fmu"]))
        assert md3.fmiVersion == "3.0" and md3.coSimulation.modelIdentifier == comp["name"]
        # every FMI 2.0 scalar name[i] is element i of the FMI 3.0 array name, with the same start value
        arrays = {v.name: v for v in md3.modelVariables}
        for sv in md2.modelVariables:
            base, _, index = sv.name.partition("[")
            v = arrays[base]
            assert v.causality == sv.causality
            assert {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}[sv.type] == v.type
            if index:
                dims = [int(d.start) for d in v.dimensions]
                pos = np.ravel_multi_index([int(i) - 1 for i in index[:-1].split(",")], dims)
                assert _number(str(v.start).split()[pos]) == _number(sv.start)
            else:
                assert _number(v.start) == _number(sv.start)
                assert not v.dimensions
        if comp["role"] == "observer":
            nz = len([v for v in md2.modelVariables if v.name.startswith("J[")])
            for name in ("r", "J", "flag"):
                assert [int(d.start) for d in arrays[name].dimensions] == [nz]
            assert arrays["decision"].type == "Int32" and not arrays["decision"].dimensions


def _number(text) -> float:
    text = str(text).strip().lower()
    return {"true": 1.0, "false": 0.0}.get(text) if text in ("true", "false") else float(text)


def test_fmi3_network_equals_the_fmi2_network(networks):
    r2 = run_network(networks[2], stop_time=STOP)
    r3 = run_network(networks[3], stop_time=STOP)
    assert set(r2.signals) == set(r3.signals)
    named = set()
    for name, a in r2.signals.items():
        b = r3.signals[name]
        scale = max(np.abs(a).max(), 1e-300)
        assert np.abs(a - b).max() <= 1e-12 * scale, name
        if name.endswith(".decision") or ".flag[" in name:
            assert np.array_equal(a, b), name
        if name.endswith(".decision"):
            named |= set(np.unique(a).astype(int)) - {0}
    assert named


def test_fmpy_simulates_an_fmi3_fmu_alone_as_its_fmi2_twin(networks):
    from fmpy import simulate_fmu

    out = {fmi: simulate_fmu(str(networks[fmi] / "agent1_plant.fmu"), stop_time=12.0, step_size=0.01,
                             output_interval=0.01, output=["y[1]", "y[2]"] if fmi == 2 else ["y"])
           for fmi in (2, 3)}
    y3 = np.asarray(out[3]["y"])
    assert y3.shape == (len(out[2]), 2)
    assert np.array_equal(y3[:, 0], out[2]["y[1]"]) and np.array_equal(y3[:, 1], out[2]["y[2]"])


def test_fmi3_refusals_are_errors(networks, tmp_path):
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave
    from fmpy.fmi1 import FMICallException

    fmu = networks[3] / "agent2_observer.fmu"
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(fmu), str(tmp_path / "x")),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="x")
    slave.instantiate()
    with pytest.raises(FMICallException):
        slave.terminate()  # before initialisation
    slave.reset()
    slave.enterInitializationMode(startTime=0.0)
    with pytest.raises(FMICallException):
        slave.enterInitializationMode(startTime=0.0)  # a second time
    slave.reset()
    with pytest.raises(FMICallException):
        slave.setFloat64([vr["J"]], [0.0])  # an output
    slave.reset()
    with pytest.raises(FMICallException):
        slave.setFloat64([vr["y1"]], [0.0])  # y1 has 2 elements, one value given
    slave.reset()
    slave.enterInitializationMode(startTime=0.0)
    slave.exitInitializationMode()
    with pytest.raises(FMICallException):
        slave.setFloat64([vr["window"]], [2.0])  # a fixed parameter after initialisation
    slave.reset()
    slave.enterInitializationMode(startTime=0.0)
    slave.exitInitializationMode()
    with pytest.raises(FMICallException):
        slave.doStep(0.0, 0.02)  # not the step it was built for
    slave.freeInstance()


@pytest.mark.slow
def test_fmi3_builds_are_byte_identical(paper_design, networks, tmp_path):
    from masfdi.build_fmus.builder import build_network

    again = build_network(paper_design("actuator"), tmp_path / "again", thresholds=THRESHOLDS, backend="native",
                          fmi=3)
    for f in networks[3].iterdir():
        assert (again / f.name).read_bytes() == f.read_bytes(), f.name


def test_fmi3_needs_the_native_backend_and_is_refused_where_tools_lack_it(networks, tmp_path, capsys):
    assert main(["build", "--fmi", "3", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["masfdi: error: fmi: 3: FMI 3.0 FMUs come from the native backend only (pythonfmu writes "
                   "FMI 2.0); give --backend native"]
    assert not (tmp_path / "x").exists()
    assert main(["fmu", str(networks[3]), "--out", str(tmp_path / "n.fmu")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"masfdi: error: {networks[3] / 'agent1_stimulus.fmu'}: (FMU): agent1_stimulus is an FMI 3.0 "
                   "FMU; masfdi fmu packs FMI 2.0 FMUs only (build the network with --fmi 2)"]
    assert not (tmp_path / "n.fmu").exists()
    # no archive route: one line for the network (it was one per FMU, 12), saying why
    for argv in (["cosim", str(networks[3]), "--engine", "libcosim", "--stop", "1", "--out", str(tmp_path / "c")],):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"masfdi: error: {networks[3] / 'agent1_stimulus.fmu'}: (FMU): "
                                                   "agent1_stimulus is an FMI 3.0 FMU (12 of the network's 12 are)")
        assert "SSP 1.0 connects scalars, not FMI 3.0 arrays" in err[0] and err[0].endswith("with the fmpy engine")
    assert not (tmp_path / "c").exists()
