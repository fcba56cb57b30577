"""The fmpy master with FMI 3.0 co-simulation FMUs: arrays element by element, structural parameters in
configuration mode, FMI 2.0 and 3.0 side by side, and the refusals (model exchange only, bad parameters).

Expected values are computed independently: the Reference StateSpace co-simulation is forward Euler
at 1 ms (tests/test_reference_fmus.py), so numpy's Euler recursion of the same matrices is exact.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from masfdi.errors import CosimError, NetworkError
from masfdi.orchestrator.master import run_network


def euler(A, B, C, D, u_of_k, steps, h=0.01, sub=10, x0=None):
    A, B, C, D = (np.asarray(m, dtype=float) for m in (A, B, C, D))
    x = np.zeros(A.shape[0]) if x0 is None else np.asarray(x0, dtype=float)
    ys = [C @ x + D @ u_of_k(0)]
    for k in range(steps):
        u = u_of_k(k)
        for _ in range(sub):
            x = x + (h / sub) * (A @ x + B @ u)
        ys.append(C @ x + D @ u)
    return np.array(ys)


def _network(folder, components, connections, parameters, stop=1.0):
    folder.mkdir(parents=True, exist_ok=True)
    comps = []
    for name, fmu in components.items():
        shutil.copy(fmu, folder / f"{name}.fmu")
        comps.append({"name": name, "fmu": f"{name}.fmu", "role": "plant", "agent": len(comps) + 1})
    (folder / "network.json").write_text(json.dumps(
        {"format": "masfdi-network/1", "scenario": "as-given", "step": 0.01, "stop_time": stop, "components": comps,
         "connections": [{"from": list(a), "to": list(b)} for a, b in connections], "parameters": parameters}))
    return folder


A = [[-1.0, 0.5], [0.0, -2.0]]
B = [[1.0, 0.0], [0.5, 1.0]]
C = [[1.0, 0.0], [0.3, 1.0]]
D = [[0.0, 0.1], [0.0, 0.0]]


def _ss(A, B, C, D, u):
    A, B, C, D = (np.asarray(m, dtype=float) for m in (A, B, C, D))
    return {"m": B.shape[1], "n": A.shape[0], "r": C.shape[0], "A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
            "D": D.tolist(), "u": list(u)}


def test_statespace_runs_with_its_structural_parameters_and_array_elements(plant_fmu, tmp_path):
    net = _network(tmp_path / "net", {"ss": plant_fmu("StateSpace")}, [], {"ss": _ss(A, B, C, D, [1.0, -0.5])})
    res = run_network(net)
    assert [n for n in res.signals] == ["ss.y[1]", "ss.y[2]"]
    want = euler(A, B, C, D, lambda k: np.array([1.0, -0.5]), 100)
    got = np.column_stack([res.signals["ss.y[1]"], res.signals["ss.y[2]"]])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_fmi3_elements_connect_across_fmus_and_to_fmi2(plant_fmu, tmp_path):
    """ss1.y[2] drives ss2.u[1] (ss2.u[2] unconnected keeps its parameter value); ss2.y[1] drives the FMI 2.0
    SatPlant's u; one communication step of delay per connection (Jacobi)."""
    sat = {"A[1,1]": -3.0, "B[1]": 3.0, "C[1,1]": 1.0}
    net = _network(tmp_path / "net", {"ss1": plant_fmu("StateSpace"), "ss2": plant_fmu("StateSpace"),
                                      "sat": plant_fmu("SatPlant")},
                   [(("ss1", "y[2]"), ("ss2", "u[1]")), (("ss2", "y[1]"), ("sat", "u"))],
                   {"ss1": _ss(A, B, C, D, [1.0, 0.0]), "ss2": _ss(A, B, C, D, [0.0, 0.25]), **{"sat": sat}})
    res = run_network(net)
    y1 = euler(A, B, C, D, lambda k: np.array([1.0, 0.0]), 100)
    # ss2 sees ss1.y[2] as it was at t_k (its value after the previous step)
    y2 = euler(A, B, C, D, lambda k: np.array([y1[k, 1], 0.25]), 100)
    np.testing.assert_allclose(res.signals["ss2.y[1]"], y2[:, 0], rtol=1e-12, atol=1e-14)
    ysat = euler([[-3.0]], [[3.0]], [[1.0]], [[0.0]], lambda k: np.array([y2[k, 0]]), 100)
    np.testing.assert_allclose(res.signals["sat.y[1]"], ysat[:, 0], rtol=1e-12, atol=1e-14)


def test_unpatched_statespace_failure_names_the_instance_and_says_why(plant_fmu, tmp_path):
    net = _network(tmp_path / "net", {"ss": plant_fmu("StateSpace-upstream")}, [], {"ss": _ss(A, B, C, D, [0, 0])})
    with pytest.raises(CosimError) as err:
        run_network(net)
    assert err.value.instance == "ss" and err.value.function == "fmi3SetUInt64"
    assert "Expected nValues >= 2 but was 1." in str(err.value)


def test_array_parameter_of_the_wrong_size_and_an_element_parameter_are_refused(plant_fmu, tmp_path):
    params = _ss(A, B, C, D, [0, 0])
    params["A"] = [[-1.0]]
    net = _network(tmp_path / "net", {"ss": plant_fmu("StateSpace")}, [], {"ss": params})
    with pytest.raises(NetworkError, match=r"ss\.A: needs 4 value\(s\), got 1"):
        run_network(net)
    params = {**_ss(A, B, C, D, [0, 0]), "A[1,1]": -2.0}
    net = _network(tmp_path / "net2", {"ss": plant_fmu("StateSpace")}, [], {"ss": params})
    with pytest.raises(NetworkError, match=r"ss\.A\[1,1\]: is one element of an FMI 3.0 array"):
        run_network(net)


def test_model_exchange_only_fmu_is_refused_in_one_line(plant_fmu, tmp_path):
    import zipfile
    src = plant_fmu("StateSpace")
    me_only = tmp_path / "me_only.fmu"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(me_only, "w") as zout:
        for item in zin.namelist():
            data = zin.read(item)
            if item == "modelDescription.xml":
                text = data.decode()
                start = text.index("<CoSimulation")
                data = (text[:start] + text[text.index("/>", start) + 2:]).encode()
            zout.writestr(item, data)
    net = _network(tmp_path / "net", {"ss": me_only}, [], {})
    with pytest.raises(NetworkError) as err:
        run_network(net)
    assert len(err.value.problems) == 1
    assert "model-exchange-only FMU (FMI 3.0)" in str(err.value) and "co-simulation" in str(err.value)


def test_ssp_export_and_libcosim_refuse_an_fmi3_fmu_in_one_line(plant_fmu, tmp_path):
    from masfdi.build_fmus.ssp import export_ssp
    from masfdi.errors import SSPError
    from masfdi.orchestrator.libcosim_engine import run_network_libcosim
    net = _network(tmp_path / "net", {"ss": plant_fmu("StateSpace")}, [], {"ss": _ss(A, B, C, D, [0, 0])})
    for call in (lambda: export_ssp(net, tmp_path / "x.ssp"), lambda: run_network_libcosim(net)):
        with pytest.raises(SSPError) as err:
            call()
        assert len(err.value.problems) == 1
        assert "ss is an FMI 3.0 FMU" in str(err.value) and "FMI 2.0 FMUs only" in str(err.value)
    assert not (tmp_path / "x.ssp").exists()


def test_any_fmi3_cosimulation_fmu_loads_van_der_pol_3_equals_its_fmi2_twin(plant_fmu, tmp_path):
    """Scalar FMI 3.0 variables (not only StateSpace's arrays): the Van der Pol oscillator's FMI 3.0 build
    runs exactly as its FMI 2.0 build of the same sources."""
    net = _network(tmp_path / "net", {"v3": plant_fmu("VanDerPol3"), "v2": plant_fmu("VanDerPol2")}, [],
                   {"v3": {"mu": 1.5}, "v2": {"mu": 1.5}}, stop=3.0)
    res = run_network(net)
    assert set(res.signals) == {"v3.x0", "v3.x1", "v2.x0", "v2.x1"}
    for k in ("x0", "x1"):
        np.testing.assert_array_equal(res.signals[f"v3.{k}"], res.signals[f"v2.{k}"])
    assert res.signals["v3.x0"][0] == 2.0 and np.ptp(res.signals["v3.x0"]) > 1.0   # it oscillates
