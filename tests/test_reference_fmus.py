"""The vendored Reference FMUs as they are: what they do, including the defects masfdi has to live with.

These tests talk to the FMUs through fmpy only (no masfdi code), so they state facts about the
third-party sources that the external-plant tests rely on (tests/reference_fmus/README.md):

* StateSpace (upstream) refuses to set its structural parameters; the vendored patch fixes that;
* StateSpace ignores x0: every run starts at x = 0;
* StateSpace's state equation sums B u over the first r inputs (r = outputs), not the m inputs:
  an input beyond the r-th is silently ignored in der(x), and with fewer inputs than outputs
  stale storage (B's identity start, u's start values) acts as a phantom input;
* the CS interface integrates with forward Euler at a fixed 1 ms step.
"""
from __future__ import annotations

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi3 import FMU3Slave

VR = {"m": 1, "n": 2, "r": 3, "A": 4, "B": 5, "C": 6, "D": 7, "x0": 8, "u": 9, "y": 10, "x": 11}


def _slave(path, tmp_path, messages):
    md = read_model_description(str(path))
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(path), str(tmp_path / "x")),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="probe")
    fmu.instantiate(loggingOn=True, logMessage=lambda env, status, cat, msg: messages.append(msg.decode()))
    return fmu


def _configured(path, tmp_path, m, n, r, A, B, C, D, x0=None):
    messages = []
    fmu = _slave(path, tmp_path, messages)
    fmu.enterConfigurationMode()
    fmu.setUInt64([VR["m"], VR["n"], VR["r"]], [m, n, r])
    fmu.exitConfigurationMode()
    for name, value in (("A", A), ("B", B), ("C", C), ("D", D)):
        fmu.setFloat64([VR[name]], np.asarray(value, dtype=float).ravel().tolist())
    if x0 is not None:
        fmu.setFloat64([VR["x0"]], list(map(float, x0)))
    fmu.enterInitializationMode(startTime=0.0, stopTime=100.0)
    fmu.exitInitializationMode()
    return fmu, messages


def test_upstream_statespace_refuses_its_structural_parameters(plant_fmu, tmp_path):
    messages = []
    fmu = _slave(plant_fmu("StateSpace-upstream"), tmp_path, messages)
    fmu.enterConfigurationMode()
    with pytest.raises(FMICallException, match="fmi3SetUInt64"):
        fmu.setUInt64([VR["n"]], [2])
    assert messages[-1] == "Expected nValues >= 2 but was 1."
    # the failed call leaves the instance terminated: nothing else is accepted
    with pytest.raises(FMICallException):
        fmu.exitConfigurationMode()
    fmu.freeInstance()


def test_patched_statespace_takes_its_structural_parameters(plant_fmu, tmp_path):
    A = [[-1.0, 0.5], [0.0, -2.0]]
    fmu, messages = _configured(plant_fmu("StateSpace"), tmp_path, 3, 2, 2, A, np.ones((2, 3)), np.eye(2),
                                np.zeros((2, 3)))
    assert fmu.getUInt64([VR["m"], VR["n"], VR["r"]]) == [3, 2, 2]
    assert fmu.getFloat64([VR["A"]], 4) == [-1.0, 0.5, 0.0, -2.0]
    assert len(fmu.getFloat64([VR["y"]], 2)) == 2
    fmu.terminate()
    fmu.freeInstance()


def test_statespace_ignores_x0(plant_fmu, tmp_path):
    fmu, _ = _configured(plant_fmu("StateSpace"), tmp_path, 2, 2, 2, -np.eye(2), np.zeros((2, 2)), np.eye(2),
                         np.zeros((2, 2)), x0=[1.0, -1.0])
    fmu.setFloat64([VR["u"]], [0.0, 0.0])
    assert fmu.getFloat64([VR["x0"]], 2) == [1.0, -1.0]
    assert fmu.getFloat64([VR["x"]], 2) == [0.0, 0.0]
    fmu.doStep(0.0, 0.1)
    assert fmu.getFloat64([VR["y"]], 2) == [0.0, 0.0]   # the free response of x0 = (1, -1) would not be
    fmu.freeInstance()


def test_statespace_ignores_inputs_beyond_the_number_of_outputs(plant_fmu, tmp_path):
    """m = 3 inputs, r = 2 outputs: der(x) sums B[:, j] u[j] for j < r only, so u[3] never acts."""
    A = -np.eye(2)
    B = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 3.0]])
    fmu, _ = _configured(plant_fmu("StateSpace"), tmp_path, 3, 2, 2, A, B, np.eye(2), np.zeros((2, 3)))
    fmu.setFloat64([VR["u"]], [0.0, 0.0, 1.0])
    for k in range(100):
        fmu.doStep(k * 0.1, 0.1)
    assert fmu.getFloat64([VR["y"]], 2) == [0.0, 0.0]       # the model's steady state is (2, 3)
    fmu.setFloat64([VR["u"]], [1.0, 0.0, 0.0])              # u[1] (j < r) acts as it should
    for k in range(100, 200):
        fmu.doStep(k * 0.1, 0.1)
    y = fmu.getFloat64([VR["y"]], 2)
    assert y[0] == pytest.approx(1.0, abs=1e-3) and y[1] == 0.0
    fmu.freeInstance()


def test_statespace_adds_a_phantom_input_when_it_has_more_outputs_than_inputs(plant_fmu, tmp_path):
    """m = 1 input, r = 2 outputs: der(x) also sums B[i][1] u[2] from storage the sizes leave unused:
    B keeps its identity start there and u[2] its start value 2, so x[2] is driven by a constant 2."""
    fmu, _ = _configured(plant_fmu("StateSpace"), tmp_path, 1, 2, 2, -np.eye(2), np.zeros((2, 1)), np.eye(2),
                         np.zeros((2, 1)))
    fmu.setFloat64([VR["u"]], [0.0])
    for k in range(100):
        fmu.doStep(k * 0.1, 0.1)
    y = fmu.getFloat64([VR["y"]], 2)
    assert y[0] == 0.0 and y[1] == pytest.approx(2.0, abs=1e-3)   # the model (B = 0, u = 0) stays at 0
    fmu.freeInstance()


def test_statespace_cosimulation_is_forward_euler_at_1_ms(plant_fmu, tmp_path):
    fmu, _ = _configured(plant_fmu("StateSpace"), tmp_path, 1, 1, 1, [[-13.0]], [[13.0]], [[1.0]], [[0.0]])
    fmu.setFloat64([VR["u"]], [1.0])
    fmu.doStep(0.0, 0.01)
    y = fmu.getFloat64([VR["y"]], 1)[0]
    assert y == pytest.approx(1.0 - (1.0 - 13e-3) ** 10, rel=1e-12)   # ten Euler steps of 1 ms
    assert y != pytest.approx(1.0 - np.exp(-0.13), rel=1e-3)           # not the exact response
    fmu.freeInstance()


def test_reference_model_descriptions_load(plant_fmu):
    for name, version in (("StateSpace", "3.0"), ("VanDerPol2", "2.0"), ("VanDerPol3", "3.0"), ("SatPlant", "2.0")):
        md = read_model_description(str(plant_fmu(name)))
        assert md.fmiVersion == version
        assert md.coSimulation is not None and md.modelExchange is not None
