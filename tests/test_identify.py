"""masfdi identify and ``[agents.plant] identify = true``: a model from experiments on a co-simulation-only FMU.

The FMUs are third-party (the Reference FMUs' StateSpace, FMI 3.0) or written on their framework (SatPlant,
FMI 2.0), with the model-exchange element removed from their model description. The expected numbers come
from elsewhere: both integrate with forward Euler at 1 ms, so over a step of 10 ms the FMU is exactly the
sampled system Φ = (I + 10⁻³ A)¹⁰, Γ = Σ (I + 10⁻³ A)ᵏ 10⁻³ B of the matrices it was configured with, and its
DC gain is -C A⁻¹ B; the identified model must reproduce those, whatever its state basis.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

from masfdi.errors import IdentifyError, SpecError
from masfdi.model.spec import default_spec, dumps_toml, parse_spec, spec_to_dict
from masfdi.runtime import zoh

PAPER = spec_to_dict(default_spec())
AGENT4 = next(a for a in PAPER["agents"] if a["id"] == 4)
A4, B4, C4, BD4 = (np.array(AGENT4[k]) for k in ("A", "B", "C", "Bd"))
START4 = {"m": 2, "n": 3, "r": 2, "A": A4.tolist(), "B": np.hstack([B4, BD4]).tolist(), "C": C4.tolist(),
          "D": np.zeros((2, 2)).tolist()}
EULER, H = 1e-3, 0.01


def without(fmu: Path, out: Path, element: str = "ModelExchange") -> Path:
    """``fmu`` with ``element`` (an interface) removed from its model description."""
    with zipfile.ZipFile(fmu) as zin, zipfile.ZipFile(out, "w") as zo:
        for item in zin.namelist():
            data = zin.read(item)
            if item == "modelDescription.xml":
                text = data.decode()
                start = text.index(f"<{element}")
                data = (text[:start] + text[text.index("/>", start) + 2:]).encode()
            zo.writestr(item, data)
    return out


@pytest.fixture(scope="module")
def statespace_cs(plant_fmu, tmp_path_factory):
    return without(plant_fmu("StateSpace"), tmp_path_factory.mktemp("cs") / "StateSpaceCS.fmu")


def euler_sampled(A, B, h=H, step=EULER):
    """The FMU over one communication step: forward Euler at its fixed 1 ms step."""
    E = np.eye(A.shape[0]) + step * A
    k = int(round(h / step))
    return np.linalg.matrix_power(E, k), sum(np.linalg.matrix_power(E, j) for j in range(k)) @ (step * B)


def markov(A, B, C, count=30):
    """C Φᵏ Γ, k < count, of the zero-order hold at H: the sampled impulse response, basis-free."""
    Phi, Gam = zoh(A, B, H)
    return np.array([C @ np.linalg.matrix_power(Phi, k) @ Gam for k in range(count)])


@pytest.mark.slow
def test_identify_recovers_the_reference_statespace_from_co_simulation_alone(statespace_cs):
    from masfdi.plants.identify import identify
    idn = identify(statespace_cs, u=["u[1]"], d=["u[2]"], y=["y"], start=START4, inputs={"u[1]": -1.0},
                   duration=1.5, max_order=5)
    assert idn.fmi == 3 and idn.order == 3
    assert "order 3 (largest gap of the singular values" in idn.method
    assert idn.singular_values[2] > 1e6 * idn.singular_values[3]
    m = idn.matrices
    Phi, Gam = euler_sampled(A4, np.hstack([B4, BD4]))
    want = np.log(np.linalg.eigvals(np.eye(3) + EULER * A4)) / EULER   # the FMU's modes, in continuous time
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(m["A"]).real), np.sort(want.real), rtol=1e-6)
    for key, col in (("B", 0), ("Bd", 1)):
        dc = -m["C"] @ np.linalg.solve(m["A"], m[key])
        np.testing.assert_allclose(dc.ravel(), (-C4 @ np.linalg.solve(A4, np.hstack([B4, BD4])[:, [col]])).ravel(),
                                   rtol=1e-6, err_msg=key)
        Phi_id, Gam_id = zoh(m["A"], m[key], H)
        got = [m["C"] @ np.linalg.matrix_power(Phi_id, k) @ Gam_id for k in range(30)]
        exact = [C4 @ np.linalg.matrix_power(Phi, k) @ Gam[:, [col]] for k in range(30)]
        np.testing.assert_allclose(np.ravel(got), np.ravel(exact), atol=1e-8 * np.max(np.abs(exact)), err_msg=key)
    np.testing.assert_array_equal(m["Df"], np.zeros((2, 1)))
    assert np.max(np.abs(m["Dd"])) == 0.0
    np.testing.assert_array_equal(idn.x0, np.zeros(3))   # StateSpace starts at rest
    assert [(p.input, p.output) for p in idn.pairs] == [("u[1]", "y[1]"), ("u[1]", "y[2]"), ("d[1]", "y[1]"),
                                                        ("d[1]", "y[2]")]
    assert all(p.reacts and p.error < 1e-8 and p.fit > 99.999 for p in idn.pairs)
    assert idn.largest_error < 1e-8


@pytest.mark.slow
def test_identify_an_fmi2_fmu_and_its_feedthrough_of_d(plant_fmu, tmp_path):
    """SatPlant (FMI 2.0), co-simulation only, far from saturation: two of its four states driven and seen."""
    from masfdi.plants.identify import identify
    fmu = without(plant_fmu("SatPlant"), tmp_path / "SatCS.fmu")
    A, B, Bd, C = np.array([[-1.0, 0.5], [0.0, -2.0]]), np.array([1.0, 0.5]), np.array([0.2, 1.0]), np.eye(2)
    start = {f"A[{i + 1},{j + 1}]": A[i, j] for i in range(2) for j in range(2)}
    start.update({f"B[{i + 1}]": B[i] for i in range(2)} | {f"Bd[{i + 1}]": Bd[i] for i in range(2)})
    start.update({f"C[{i + 1},{j + 1}]": C[i, j] for i in range(2) for j in range(2)})
    idn = identify(fmu, u=["u"], d=["d"], f=["fs[1]", "fs[2]"], y=["y[1]", "y[2]"], start=start, duration=1.0,
                   max_order=4)
    assert idn.fmi == 2 and idn.order == 2
    m = idn.matrices
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(m["A"]).real),
                               np.sort(np.log(np.linalg.eigvals(np.eye(2) + EULER * A)).real / EULER), rtol=1e-6)
    for key, b in (("B", B), ("Bd", Bd)):
        np.testing.assert_allclose((-m["C"] @ np.linalg.solve(m["A"], m[key])).ravel(),
                                   -C @ np.linalg.solve(A, b), rtol=1e-6, err_msg=key)
    np.testing.assert_allclose(m["Df"], np.eye(2), atol=1e-8)        # the sensor-fault inputs add to y
    np.testing.assert_allclose(m["Bf"], np.zeros((2, 2)), atol=1e-8)
    assert all(p.error < 1e-8 for p in idn.pairs if p.reacts)
    silent = [(p.input, p.output) for p in idn.pairs if not p.reacts]
    assert silent == [("f[1]", "y[2]"), ("f[2]", "y[1]")] and all(p.error < 1e-8 for p in idn.pairs)
    again = identify(fmu, u=["u"], d=["d"], f=["fs[1]", "fs[2]"], y=["y[1]", "y[2]"], start=start, duration=1.0,
                     max_order=4)
    assert again.toml() == idn.toml()   # same FMU, settings and seed: the same model, bit for bit
    # saturating at 0.5 while u = 0.2 moves by 0.4: no linear model fits, and the held-out error says so
    clipped = identify(fmu, u=["u"], d=["d"], y=["y[1]", "y[2]"], start={**start, "u_max": 0.5}, inputs={"u": 0.2},
                       amplitude=0.4, duration=1.0, max_order=4)
    worst = max(p.error for p in clipped.pairs if p.input == "u[1]")
    assert worst > 0.1 and clipped.largest_error == worst
    assert any(n.startswith(f"on held-out data the model misses the FMU's response by up to {worst:.2g}")
               for n in clipped.notes)


def one_line(err) -> str:
    text = str(err.value)
    assert "\n" not in text and "Traceback" not in text
    return text


def test_identify_refuses_what_fixes_no_model_in_one_line(plant_fmu, statespace_cs, tmp_path):
    from masfdi.plants.identify import identify
    vdp = plant_fmu("VanDerPol2")
    with pytest.raises(IdentifyError) as err:
        identify(vdp)
    assert one_line(err) == (f"{vdp}: u: {vdp.name} has no real input: there is nothing to excite, so no model can be "
                             "identified from it (and it cannot stand for an agent's plant, which masfdi drives through "
                             "its u inputs)")
    me_only = without(plant_fmu("SatPlant"), tmp_path / "MEOnly.fmu", "CoSimulation")
    with pytest.raises(IdentifyError, match=r"MEOnly.fmu: \(FMU\): MEOnly.fmu has no co-simulation interface"):
        identify(me_only)
    # StateSpace sums B u over the first r inputs: with r = 2 its third input moves nothing
    ignored = {**START4, "m": 3, "B": np.hstack([B4, BD4, np.ones((3, 1))]).tolist(), "D": np.zeros((2, 3)).tolist()}
    with pytest.raises(IdentifyError) as err:
        identify(statespace_cs, u=["u[3]"], y=["y"], start=ignored, duration=0.6, max_order=2)
    assert one_line(err).endswith("y: no output (y[1], y[2]) reacts to any mapped input (u[3]): the experiments fix "
                                  "no model; map the outputs the inputs drive")
    with pytest.raises(IdentifyError) as err:
        identify(statespace_cs, u=["u[1]"], y=["y"], start=START4, duration=1.0)
    assert one_line(err).startswith("--duration: 1: is 100 steps of 0.01 s; identifying up to order 10 needs at least "
                                    "220 steps per experiment")
    with pytest.raises(IdentifyError, match=r"^--order: 11: must be a whole number from 1 to --max-order \(10\)$"):
        identify(statespace_cs, u=["u[1]"], y=["y"], start=START4, order=11)
    with pytest.raises(IdentifyError, match=r"^--amplitude: u\[1\]=0: must be a positive number"):
        identify(statespace_cs, u=["u[1]"], y=["y"], start=START4, amplitude=0.0)
    with pytest.raises(IdentifyError, match=r"start.r: 7 is outside the range r declares, \[0, 5\]"):
        identify(statespace_cs, start={**START4, "r": 7})
    with pytest.raises(IdentifyError) as err:
        identify(statespace_cs, u=["u[1]"], y=["y"], start={**START4, "m": 3}, duration=0.6, max_order=2)
    assert one_line(err) == f"{statespace_cs}: start.B: needs 9 value(s), got 6"
    with pytest.raises(IdentifyError) as err:
        identify(statespace_cs, u=["u"], y=["y"], start={"m": 1, "n": 1, "r": 1, "A": [[-1.0]], "B": [[1.0]],
                                                         "C": [[1.0]], "D": [[0.5]]}, duration=0.6, max_order=2)
    assert one_line(err).startswith(f"{statespace_cs}: y: the outputs depend directly on u (identified feedthrough "
                                    "[[0.5]], largest output response 0.6409)")
    # an FMU that fails: the published StateSpace refuses its structural parameters, and says so
    upstream = without(plant_fmu("StateSpace-upstream"), tmp_path / "Upstream.fmu")
    with pytest.raises(IdentifyError) as err:
        identify(upstream, u=["u[1]"], y=["y"], start=START4, duration=0.6, max_order=2)
    assert "(FMU): failed in an experiment:" in one_line(err) and "Expected nValues >= 2 but was 1." in str(err.value)


def masfdi(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "masfdi", *map(str, args)], capture_output=True, text=True, cwd=cwd)


@pytest.mark.slow
def test_identify_cli_writes_the_toml_the_spec_reads(statespace_cs, tmp_path):
    out = tmp_path / "agent.toml"
    sets = [arg for k, v in START4.items() for arg in ("--set", f"{k}={json.dumps(v)}")]
    done = masfdi("identify", statespace_cs, "--u", "u[1]", "--d", "u[2]", "--y", "y", *sets, "--duration", "3",
                  "--input", "u[1]=-1", "--out", out)
    assert done.returncode == 0, done.stderr
    assert "identified StateSpaceCS.fmu (FMI 3.0, co-simulation): order 3, 1 u, 0 f, 1 d, 2 y" in done.stderr
    text = out.read_text()
    assert "# held-out relative error per (input, output) pair" in text and "u[1] (u[1]) -> y[1] (y[1])" in text
    data = json.loads(json.dumps(PAPER))
    table = tomllib.loads(text)["agents"][0]
    data["agents"] = [a if a["id"] != 4 else {**table, "id": 4, "neighbors": a["neighbors"], "u": a["u"]}
                      for a in data["agents"]]
    spec = parse_spec(data, str(tmp_path / "net.toml"))
    a = spec.agent(4)
    np.testing.assert_allclose(markov(a.A, a.B, a.C), markov(A4, B4, C4), rtol=0, atol=2e-3 * np.abs(markov(A4, B4, C4)).max())
    assert a.plant.identify is False and a.plant.d == ("u[2]",)
    bad = masfdi("identify", statespace_cs, "--step", "-1")
    assert bad.returncode == 2 and bad.stderr.strip() == ("masfdi: error: --step: -1: must be a positive number of "
                                                          "seconds, e.g. 0.01")


def identified_network(folder: Path, fmu: Path, base: dict) -> Path:
    """``base`` with agent 4 on the co-simulation-only StateSpace, its matrices and x0 left to identify."""
    sys.path.insert(0, str(Path(__file__).parent))
    try:
        from test_external_plants import statespace_agent
    finally:
        sys.path.pop(0)
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(fmu, folder / fmu.name)
    data = json.loads(json.dumps(base))
    for k, a in enumerate(data["agents"]):
        if a["id"] == 4:
            a = statespace_agent(a, fmu.name)
            data["agents"][k] = {key: v for key, v in a.items() if key not in ("A", "B", "C", "Bf", "Bd", "Df", "Dd",
                                                                               "x0")}
            data["agents"][k]["plant"]["identify"] = True
    path = folder / "net.toml"
    path.write_text(dumps_toml({k: v for k, v in data.items() if k != "name"}), encoding="utf-8")
    return path


@pytest.mark.slow
def test_spec_option_identify_takes_each_scenario_from_experiments_on_the_fmu(statespace_cs, tmp_path):
    from masfdi.plants import load_spec as load_with_plants
    path = identified_network(tmp_path, statespace_cs, PAPER)
    spec = load_with_plants(path)
    a = spec.agent(4)
    np.testing.assert_allclose(markov(a.A, a.B, a.C), markov(A4, B4, C4), atol=2e-3 * np.abs(markov(A4, B4, C4)).max())
    assert a.plant.linearized.startswith("identified from the operating point, inputs u[1] = -1, u[2] = 0; subspace "
                                         "identification (PO-MOESP)")
    assert "held-out relative error u[1]->y[1]" in a.plant.linearized
    sensor = spec.for_scenario("sensor").agent(4)   # the sensor table's FMU: D_d = (0.15, 0.3) and D_f = I
    np.testing.assert_allclose(sensor.Dd.ravel(), np.array(AGENT4["Dd"]).ravel(), atol=1e-8)
    np.testing.assert_array_equal(sensor.Df, np.eye(2))
    assert sensor.plant.linearized.startswith("identified with scenario sensor's start values")
    data = tomllib.loads(path.read_text())
    data["agents"][3]["x0"] = [0.0, 0.0, 0.0]
    with pytest.raises(SpecError, match=r"agents\[3\]\.x0: given, but plant.identify = true fits x0 to the FMU's own"):
        load_with_plants(_write(tmp_path / "x0.toml", data))
    data["agents"][3].pop("x0")
    data["agents"][3]["plant"]["linearize"] = True
    with pytest.raises(SpecError, match=r"agents\[3\]\.plant\.identify: true, and so is linearize"):
        load_with_plants(_write(tmp_path / "both.toml", data))
    data["agents"][3]["plant"].pop("linearize")
    data["simulation"]["stop_time"] = 1.0
    data["evaluation"].update(t_skip=0.5, window=0.2, confirm_time=0.1)
    data["faults"] = []
    with pytest.raises(SpecError) as err:
        load_with_plants(_write(tmp_path / "short.toml", data))
    assert one_line(err).startswith(f"{tmp_path / 'short.toml'}: agents[3].plant.identify: cannot identify "
                                    "StateSpaceCS.fmu: with experiments of 1 s (the shorter of 10 s and "
                                    "simulation.stop_time) at simulation.step: is 100 steps of 0.01 s")


def _write(path: Path, data: dict) -> Path:
    path.write_text(dumps_toml(data), encoding="utf-8")
    return path


@pytest.mark.slow
def test_run_on_an_identified_plant_passes_the_plant_check_and_isolates(statespace_cs, tmp_path):
    """Agent 4's matrices and x0 identified from the co-simulation-only StateSpace (the sensor scenario: its own
    table, D_d and the sensor faults' identity in the FMU); 20 s runs with the faults of agents 1 and 4."""
    data = json.loads(json.dumps(PAPER))
    data["simulation"]["stop_time"] = 20.0
    data["evaluation"]["tail"] = 2.0
    data["faults"] = [{**f, "start": 6.0 if f["agent"] == 1 else 13.0, "stop": 11.0 if f["agent"] == 1 else 18.0}
                      for f in data["faults"] if f["agent"] in (1, 4)]
    path = identified_network(tmp_path, statespace_cs, data)
    out = tmp_path / "out"
    done = masfdi("run", path, "--scenario", "sensor", "--seeds", "1", "--no-plots", "--backend", "native", "--out", out)
    assert done.returncode == 0, done.stderr[-3000:]
    report, = json.loads((out / "report.json").read_text())
    assert report["all_isolated"], report["not_isolated"]
    assert report["plant_check"]["4"]["verdict"] == "ok" and report["plant_check"]["4"]["largest_mismatch"] < 1e-6
    assert report["external_plants"]["4"]["design_model"].startswith("identified with scenario sensor's start values")
    identified = report["external_plants"]["4"]["identification"]   # the model error, for a bound to use
    assert identified["order"] == 3 and len(identified["held_out"]) == 2 * (1 + 1 + 2)   # (u, d, f1, f2) x (y1, y2)
    assert 0 < identified["largest_error"] < 1e-6
    assert "== scenario sensor (engine fmpy): isolated: 8 of 8 (agent, episode) pairs" in done.stdout
    assert (f"agent 4 StateSpaceCS.fmu (FMI 3.0), design model identified (order 3, held-out error up to "
            f"{identified['largest_error']:.2g}), plant check ok") in done.stdout
