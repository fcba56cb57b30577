"""Plants that masfdi did not build: the spec's [agents.plant] mapping, its one-line errors, the plant
check, linearize, and runs on third-party FMUs (the Reference FMUs' StateSpace, the SatPlant test plant,
masfdi's own plant FMU taken as a foreign one).

The expected numbers come from elsewhere: the matrices an FMU was configured with (linearize), the
analytic Jacobian of the Van der Pol oscillator, the generated network's own run (bit for bit), the
paper's block patterns.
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

from masfdi.errors import LinearizeError, PlantCheckError, SpecError
from masfdi.model.spec import default_spec, dumps_toml, load_spec, parse_spec, spec_to_dict

PAPER = spec_to_dict(default_spec())


def statespace_agent(a: dict, fmu: str, *, zero_x0: bool = True) -> dict:
    """Agent ``a`` of the paper with its plant replaced by the Reference StateSpace FMU.

    FMU inputs [u, d] in the actuator scenario (the fault adds to u), [u, d, fs1, fs2] in the sensor
    scenario (D = [0, Dd, I]): the inputs with a non-zero B column come first and m = r there, which
    keeps clear of StateSpace's j < r defect (tests/reference_fmus/README.md). x0 = 0: StateSpace
    ignores x0."""
    a = json.loads(json.dumps(a))
    A, B, C, Bd, Dd = (np.array(a[k]) for k in ("A", "B", "C", "Bd", "Dd"))
    n = A.shape[0]
    if zero_x0:
        a["x0"] = [0.0] * n
    a["plant"] = {"fmu": fmu, "u": ["u[1]"], "d": ["u[2]"], "y": "y",
                  "start": {"m": 2, "n": n, "r": 2, "A": A.tolist(), "B": np.hstack([B, Bd]).tolist(), "C": C.tolist(),
                            "D": np.zeros((2, 2)).tolist()},
                  "sensor": {"f": ["u[3]", "u[4]"],
                             "start": {"m": 4, "B": np.hstack([B, Bd, np.zeros((n, 2))]).tolist(),
                                       "D": np.hstack([np.zeros((2, 1)), Dd, np.eye(2)]).tolist()}}}
    return a


def write_spec(folder: Path, data: dict, name: str = "net.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    data = {k: v for k, v in data.items() if k != "name"}
    (folder / name).write_text(dumps_toml(data), encoding="utf-8")
    return folder / name


def statespace_network(folder: Path, fmu: Path, agents=(1, 2, 3, 4), **kw) -> Path:
    (folder / "plants").mkdir(parents=True, exist_ok=True)
    shutil.copy(fmu, folder / "plants" / "StateSpace.fmu")
    data = json.loads(json.dumps(PAPER))
    data["agents"] = [statespace_agent(a, "plants/StateSpace.fmu", **kw) if a["id"] in agents else a
                      for a in data["agents"]]
    return write_spec(folder, data)


def short_paper() -> dict:
    """The paper's network with 20 s runs, each scenario's three faults on [8, 10), [11, 13) and [14, 16) s:
    for the tests of a pipeline on a plant FMU whose assertions need no 80 s runs."""
    data = json.loads(json.dumps(PAPER))
    data["simulation"]["stop_time"] = 20.0
    data["evaluation"]["tail"] = 2.0
    for k, f in enumerate(data["faults"]):
        f["start"], f["stop"] = (8.0, 10.0) if k % 3 == 0 else (11.0, 13.0) if k % 3 == 1 else (14.0, 16.0)
    return data


def plain(data: dict) -> dict:
    """``data`` with residual_offset = "none" stated: on a plant FMU the default "auto" is the offset model, and
    a test that compares with masfdi's own plants (where "auto" is "none") or reads the thresholds that cover the
    model error needs the plain calibration."""
    return {**data, "evaluation": {**data["evaluation"], "residual_offset": "none"}}


def one_agent(folder: Path, fmu: Path, plant: dict, agent: int = 1, *, base: dict = PAPER, **changes) -> Path:
    """The paper network (or ``base``) with agent ``agent``'s plant table ``plant`` (fmu relative to the spec)."""
    folder.mkdir(parents=True, exist_ok=True)
    name = fmu.stem.split("-")[0] + ".fmu"   # the cached build's name without its content hash
    shutil.copy(fmu, folder / name)
    data = json.loads(json.dumps(base))
    for a in data["agents"]:
        if a["id"] == agent:
            a.update(changes)
            a["plant"] = {"fmu": name, **plant}
    return write_spec(folder, data)


def masfdi(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "masfdi", *map(str, args)], capture_output=True, text=True, cwd=cwd)


# ---------------------------------------------------------------------------- the spec and its mapping

def test_plant_table_round_trips_and_resolves_per_scenario(plant_fmu, tmp_path):
    from masfdi.plants.mapping import resolve_plants
    spec = load_spec(statespace_network(tmp_path, plant_fmu("StateSpace"), agents=(1,)))
    a = spec.agent(1)
    assert a.plant.fmu == str((tmp_path / "plants" / "StateSpace.fmu").resolve())
    back = parse_spec(spec_to_dict(spec), spec.source)
    assert back.agent(1).plant == a.plant
    act = resolve_plants(spec.for_scenario("actuator"))[1]
    assert act.channels == {"u": ["u[1]"], "f": ["u[1]"], "d": ["u[2]"]}   # the actuator fault adds to u
    assert act.inputs == ["u[1]", "u[2]"] and act.feeds == [[("u", 0), ("f", 0)], [("d", 0)]]
    assert act.outputs == ["y[1]", "y[2]"] and act.start["m"] == 2
    sen = resolve_plants(spec.for_scenario("sensor"))[1]
    assert sen.channels["f"] == ["u[3]", "u[4]"] and sen.start["m"] == 4 and sen.start["n"] == 2
    assert spec.for_scenario("sensor").external == (1,)


def _problems(spec_path, scenario="actuator"):
    from masfdi.plants.mapping import resolve_plants
    with pytest.raises(SpecError) as err:
        resolve_plants(load_spec(spec_path).for_scenario(scenario))
    return err.value.problems


def test_every_mapping_problem_is_one_line_naming_file_and_field(plant_fmu, tmp_path):
    ss = plant_fmu("StateSpace")
    base = statespace_agent(PAPER["agents"][0], "StateSpace.fmu")["plant"]
    plant = {**base, "u": ["x"], "d": ["u[7]"], "y": ["y[1]", "u[1]"],
             "start": {**base["start"], "m": 2.5, "A": [1.0], "zz": 1, "x0": 3.0}}
    plant.pop("fmu")
    path = one_agent(tmp_path, ss, plant)
    problems = _problems(path)
    src = str(path)
    assert problems == [
        f"{src}: agents[0].plant.start.m: is of type UInt64: give whole numbers",
        f"{src}: agents[0].plant.start.A: needs 4 value(s) (shape 2x2 with the structural parameters given), got 1",
        f"{src}: agents[0].plant.start.zz: no variable 'zz' in StateSpace.fmu",
        f"{src}: agents[0].plant.start.x0: is an array of 2 (2): give a list",
        f"{src}: agents[0].plant.u: 'x' is a local of the FMU, not an input",
        f"{src}: agents[0].plant.d: 'u[7]' is outside u, which has shape 2 in StateSpace.fmu",
        f"{src}: agents[0].plant.y: 'u[1]' is an input of the FMU, not an output",
    ]


def test_size_and_fault_mapping_problems(plant_fmu, tmp_path):
    base = statespace_agent(PAPER["agents"][0], "StateSpace.fmu")["plant"]
    plant = {k: v for k, v in base.items() if k not in ("fmu", "sensor")}
    path = one_agent(tmp_path, plant_fmu("StateSpace"), {**plant, "u": "u", "y": ["y[1]", "y[1]"]})
    problems = _problems(path)
    assert problems[0].endswith("agents[0].plant.u: maps 2 FMU input(s) (u[1], u[2]) but the agent's model has 1 u "
                                "channel(s)")
    assert problems[1].endswith("agents[0].plant.y: maps the FMU output y[1] to more than one output channel")
    # the sensor scenario's faults have no FMU input when no f is mapped
    path = one_agent(tmp_path / "s", plant_fmu("StateSpace"), plant)
    assert _problems(path, "sensor") == [f"{path}: agents[0].plant.f: missing: the fault of agent 1 on [10, 20) s "
                                         "(scenario sensor) needs FMU inputs to enter the plant"]


def test_wrong_type_missing_file_other_platform_and_model_exchange_only(plant_fmu, built_network, tmp_path):
    observer = built_network("actuator") / "agent1_observer.fmu"   # a co-simulation FMU with an Integer output
    path = one_agent(tmp_path / "a", observer, {"u": ["y1[1]"], "y": ["decision", "J[1]"]})
    assert _problems(path)[0].endswith("agents[0].plant.y: 'decision' has type Integer; masfdi exchanges real values "
                                       "(Real)")
    path = one_agent(tmp_path / "b", observer, {"u": ["y1[1]"], "y": ["J[1]", "J[2]"]})
    (tmp_path / "b" / observer.name).unlink()
    assert _problems(path) == [f"{path}: agents[0].plant.fmu: {(tmp_path / 'b' / observer.name).resolve()}: "
                               "no such file"]
    # the same FMU with its binaries for another platform only; and one with model exchange only
    ss = plant_fmu("StateSpace")
    other, me_only = tmp_path / "c" / "Other.fmu", tmp_path / "c" / "MEOnly.fmu"
    other.parent.mkdir()
    with zipfile.ZipFile(ss) as zin, zipfile.ZipFile(other, "w") as zo, zipfile.ZipFile(me_only, "w") as zm:
        for item in zin.namelist():
            data = zin.read(item)
            zo.writestr(item.replace("x86_64-linux", "aarch64-darwin"), data)
            if item == "modelDescription.xml":
                text = data.decode()
                start = text.index("<CoSimulation")
                data = (text[:start] + text[text.index("/>", start) + 2:]).encode()
            zm.writestr(item, data)
    plant = {k: v for k, v in statespace_agent(PAPER["agents"][0], "x")["plant"].items() if k != "fmu"}
    path = one_agent(tmp_path / "d", other, plant)
    assert _problems(path) == [f"{path}: agents[0].plant.fmu: Other.fmu has no binary for this platform "
                               "(x86_64-linux); it has: aarch64-darwin"]
    path = one_agent(tmp_path / "e", me_only, plant)
    assert _problems(path) == [f"{path}: agents[0].plant.fmu: MEOnly.fmu is a model-exchange-only FMU (FMI 3.0); "
                               "masfdi co-simulates plants: export it with a co-simulation interface, or take its "
                               "matrices with masfdi linearize"]


@pytest.mark.slow
def test_cli_says_mapping_problems_in_one_line_each_exit_2_nothing_written(plant_fmu, tmp_path):
    plant = {k: v for k, v in statespace_agent(PAPER["agents"][0], "x")["plant"].items() if k != "fmu"}
    path = one_agent(tmp_path, plant_fmu("StateSpace"), {**plant, "u": ["nope"]})
    done = masfdi("run", path, "--out", tmp_path / "out", "--no-plots")
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [f"masfdi: error: {path}: agents[0].plant.u: no variable 'nope' in "
                                                "StateSpace.fmu"]
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_engines_and_exports_that_cannot_take_the_plant_say_so_before_any_work(plant_fmu, tmp_path):
    path = statespace_network(tmp_path, plant_fmu("StateSpace"), agents=(2,))
    for args, text in (
            (("run", path, "--engine", "libcosim"), "agents[1].plant.fmu: agent 2's plant is an FMI 3.0 FMU; the libcosim "
                                                    "engine takes FMI 2.0 FMUs only: use --engine fmpy"),
            (("campaign", path, "--engine", "numpy"), "agents[1].plant.fmu: agents [2] run on plant FMUs, which the numpy "
                                                      "engine cannot run (it simulates the spec's matrices): "
                                                      "use --engine fmpy or libcosim"),
            (("ssp", path, "--no-thresholds"), "agents[1].plant.fmu: agent 2's plant is an FMI 3.0 FMU; the SSP export "
                                               "takes FMI 2.0 FMUs only: use --engine fmpy (masfdi run then writes no "
                                               "network.ssp)")):
        out = tmp_path / f"out_{args[0]}"
        target = [out / "x.ssp"] if args[0] == "ssp" else [out]
        done = masfdi(*args, "--out", *target)
        assert done.returncode == 2, done.stderr
        assert done.stderr.strip().splitlines() == [f"masfdi: error: {path}: {text}"]
        assert not out.exists()


# ---------------------------------------------------------------------------- the plant check

def _check(path, scenario="actuator"):
    from masfdi.plants.check import plant_check
    from masfdi.plants.mapping import resolve_plants
    spec = load_spec(path).for_scenario(scenario)
    return plant_check(spec, resolve_plants(spec))


def test_plant_check_passes_the_reference_statespace_and_measures_its_euler_error(plant_fmu, tmp_path):
    checks = _check(statespace_network(tmp_path, plant_fmu("StateSpace")))
    assert sorted(checks) == [1, 2, 3, 4]
    for c in checks.values():
        assert c.verdict == "ok" and len(c.pairs) == 3 * 2 and not c.unchecked
        # forward Euler at 1 ms against the exact ZOH: small, but not zero
        assert 1e-5 < c.largest_mismatch < c.warn


def test_plant_check_refuses_an_fmu_that_ignores_a_mapped_input(plant_fmu, tmp_path):
    """StateSpace with m = 3 inputs and r = 2 outputs ignores u[3] in der(x): mapped to d, refused."""
    a = PAPER["agents"][0]
    A, B, C, Bd = (np.array(a[k]) for k in ("A", "B", "C", "Bd"))
    plant = {"u": ["u[1]"], "d": ["u[3]"], "y": "y",
             "start": {"m": 3, "n": 2, "r": 2, "A": A.tolist(), "B": np.hstack([B, np.zeros((2, 1)), Bd]).tolist(),
                       "C": C.tolist(), "D": np.zeros((2, 3)).tolist()}}
    path = one_agent(tmp_path, plant_fmu("StateSpace"), plant, x0=[0.0, 0.0])
    with pytest.raises(PlantCheckError) as err:
        _check(path)
    assert err.value.problems == [
        f"{path}: agents[0].plant: plant check (scenario actuator): agent 1: d[1] (FMU input u[3]) -> y[{o}] (FMU output y[{o}]): the FMU "
        f"does not react (response 0, the model's {err.value.checks[1].pairs[4 + o - 1].model_response:.3g}): an input "
        "the FMU ignores, or a mapping to the wrong variable" for o in (1, 2)]
    assert err.value.checks[1].pairs[4].fmu_response == 0.0


def test_plant_check_refuses_a_mapping_to_the_wrong_output(plant_fmu, tmp_path):
    plant = statespace_agent(PAPER["agents"][0], "x")["plant"]
    plant = {**{k: v for k, v in plant.items() if k != "fmu"}, "y": ["y[2]", "y[1]"]}
    path = one_agent(tmp_path, plant_fmu("StateSpace"), plant, x0=[0.0, 0.0])
    with pytest.raises(PlantCheckError) as err:
        _check(path)
    check = err.value.checks[1]
    assert check.verdict == "refused"
    bad = [p for p in check.pairs if p.verdict == "refuse"]
    assert {p.output for p in bad} == {"y[1]", "y[2]"} and all(p.mismatch > 0.5 for p in bad)
    pairs = [line for line in err.value.problems if "->" in line]
    assert len(pairs) == 6 and all("relative mismatch" in line and "> tolerance 0.1" in line for line in pairs)
    assert "u[1] (FMU input u[1]) -> y[1] (FMU output y[2]): relative mismatch 0.997" in pairs[0]


def test_plant_check_refuses_a_plant_started_elsewhere_than_x0_and_says_where_it_starts(plant_fmu, tmp_path):
    """The paper's x0 = (0.4, 0.4), the FMU given no initial state: the operating-point row refuses it, after a
    line saying where the FMU's states are after initialisation."""
    path = statespace_network(tmp_path, plant_fmu("StateSpace"), agents=(1,), zero_x0=False)
    with pytest.raises(PlantCheckError) as err:
        _check(path)
    head = f"{path}: agents[0].plant: plant check (scenario actuator): agent 1: "
    assert err.value.problems[:2] == [
        f"{head}the FMU's states (x) are [0, 0] after initialisation, the design model's x0 is [0.4, 0.4]: if they are "
        "the same states, give the FMU its initial state in [agents.plant.start]",
        f"{head}operating point: y[1] differs by {err.value.checks[1].operating_point['mismatch']['y[1]']:.3g} "
        "(relative; tolerance 0.1)"]


@pytest.mark.parametrize("x0, verdict", [(0.4, "refused"), (1e-4, "warn")])
def test_plant_check_says_that_statespace_ignores_its_x0_even_where_the_operating_point_passes(plant_fmu, tmp_path,
                                                                                                x0, verdict):
    """start.x0 set to the agent's x0: StateSpace keeps the parameter and starts at x = 0. At x0 = 1e-4 the
    operating-point row is below even the warning level; the read-back still names x0."""
    plant = {k: v for k, v in statespace_agent(PAPER["agents"][0], "x")["plant"].items() if k != "fmu"}
    plant["start"]["x0"] = [x0, x0]
    path = one_agent(tmp_path, plant_fmu("StateSpace"), plant, x0=[x0, x0])
    said = (f"start.x0 = [{x0:g}, {x0:g}] is ignored: the FMU's states (x) are [0, 0] after initialisation, not these "
            f"values, so it does not start where the design model does (x0 = [{x0:g}, {x0:g}])")
    if verdict == "refused":
        with pytest.raises(PlantCheckError) as err:
            _check(path)
        assert err.value.problems[0] == f"{path}: agents[0].plant: plant check (scenario actuator): agent 1: {said}"
        return
    check = _check(path)[1]
    assert max(check.operating_point["mismatch"].values()) < check.warn
    assert check.verdict == "warn" and check.warnings == [said] and check.to_json()["start_findings"] == [said]


def test_plant_check_says_when_the_fmu_refuses_its_structural_parameters(plant_fmu, tmp_path):
    path = statespace_network(tmp_path, plant_fmu("StateSpace-upstream"), agents=(1,))
    with pytest.raises(PlantCheckError) as err:
        _check(path)
    assert len(err.value.problems) == 1
    assert err.value.problems[0].startswith(f"{path}: agents[0].plant: plant check (scenario actuator): the FMU failed: agent1_plant: "
                                            "fmi3SetUInt64 at t = 0 s returned error; it said: ")
    assert err.value.problems[0].endswith("Expected nValues >= 2 but was 1.")


# ---------------------------------------------------------------------------- linearize

def test_linearize_statespace_model_exchange_returns_its_matrices(plant_fmu):
    from masfdi.plants.linearize import linearize
    a = PAPER["agents"][2]   # four states
    A, B, C, Bd, Dd = (np.array(a[k]) for k in ("A", "B", "C", "Bd", "Dd"))
    start = {"m": 4, "n": 4, "r": 2, "A": A.tolist(), "B": np.hstack([B, Bd, np.zeros((4, 2))]).tolist(),
             "C": C.tolist(), "D": np.hstack([np.zeros((2, 1)), Dd, np.eye(2)]).tolist()}
    lin = linearize(plant_fmu("StateSpace"), u=["u[1]"], d=["u[2]"], f=["u[3]", "u[4]"], y=["y"], start=start,
                    inputs={"u[1]": 0.3})
    want = {"A": A, "B": B, "C": C, "Bf": np.zeros((4, 2)), "Bd": Bd, "Df": np.eye(2), "Dd": Dd}
    for key, value in want.items():
        np.testing.assert_allclose(lin.matrices[key], value, rtol=0, atol=1e-6, err_msg=key)
    assert "finite differences" in lin.method and "no directional derivatives" in lin.method
    assert lin.inputs["u[1]"] == 0.3 and lin.states == ["x[1]", "x[2]", "x[3]", "x[4]"]
    # the TOML it writes is a spec's agent table with the same numbers
    table = tomllib.loads(lin.toml(start))["agents"][0]
    for key, value in want.items():
        np.testing.assert_allclose(table[key], value, rtol=0, atol=1e-6)
    assert table["plant"]["start"]["m"] == 4 and table["plant"]["f"] == ["u[3]", "u[4]"]


@pytest.mark.parametrize("fmi", [2, 3])
def test_linearize_van_der_pol_at_a_point_against_its_jacobian(plant_fmu, fmi):
    """The FMU's directional derivatives of its outputs (its states) with respect to its states are 0 where
    they should be 1: masfdi does not use them, says so, and finite differences give the true Jacobian.
    FMI 3.0 too: its providesDirectionalDerivatives (plural) is read from the model description."""
    from masfdi.orchestrator.fmi import describe
    from masfdi.plants.linearize import linearize
    assert describe(plant_fmu(f"VanDerPol{fmi}")).directional_derivatives
    assert not describe(plant_fmu("StateSpace")).directional_derivatives
    mu, x = 1.5, (0.5, -0.8)
    lin = linearize(plant_fmu(f"VanDerPol{fmi}"), start={"mu": mu}, states=list(x))
    J = np.array([[0.0, 1.0], [-2 * mu * x[0] * x[1] - 1, mu * (1 - x[0] ** 2)]])
    np.testing.assert_allclose(lin.matrices["A"], J, atol=1e-6)
    np.testing.assert_allclose(lin.matrices["C"], np.eye(2), atol=1e-6)
    assert "directional derivatives disagree with them (d x0 / d x0: 0 against 1)" in lin.method
    assert lin.offsets["x'"] == pytest.approx([0.0, mu * (1 - x[0] ** 2) * x[1] - x[0] - J[1] @ x])


def test_linearize_uses_directional_derivatives_that_agree(plant_fmu):
    from masfdi.plants.linearize import linearize
    start = {"A[1,1]": -5.0, "A[1,2]": 0.05, "A[2,2]": -13.0, "B[1]": 1.0, "Bd[1]": 0.2, "C[1,1]": 3.0, "C[2,2]": 0.1,
             "Dd[2]": 0.2}
    lin = linearize(plant_fmu("SatPlant"), u=["u"], d=["d"], f=["fs[1]", "fs[2]"], y=["y[1]", "y[2]"], start=start)
    assert lin.method.startswith("the FMU's directional derivatives (central finite differences agree")
    assert lin.matrices["A"][0, 1] == 0.05 and lin.matrices["B"][0, 0] == 1.0 and lin.matrices["Dd"][1, 0] == 0.2
    np.testing.assert_array_equal(lin.matrices["Df"], np.eye(2))


def test_linearize_refuses_cs_only_and_feedthrough_in_one_line(plant_fmu, tmp_path):
    from masfdi.plants.linearize import linearize
    cs_only = tmp_path / "CSOnly.fmu"
    with zipfile.ZipFile(plant_fmu("SatPlant")) as zin, zipfile.ZipFile(cs_only, "w") as zo:
        for item in zin.namelist():
            data = zin.read(item)
            if item == "modelDescription.xml":
                text = data.decode()
                start = text.index("<ModelExchange")
                data = (text[:start] + text[text.index("/>", start) + 2:]).encode()
            zo.writestr(item, data)
    with pytest.raises(LinearizeError) as err:
        linearize(cs_only)
    assert str(err.value) == (f"{cs_only}: (FMU): CSOnly.fmu has no model-exchange interface (co-simulation only): it "
                              "exposes no states to differentiate; take a model from experiments on it with masfdi identify, "
                              "or give the agent's matrices by hand (A, B, C, Bf, Bd, Df, Dd in the spec) and let the "
                              "plant check compare them with the FMU")
    with pytest.raises(LinearizeError, match=r"y: the outputs depend directly on u"):
        linearize(plant_fmu("StateSpace"), u=["u"], y=["y"], start={"m": 1, "n": 1, "r": 1, "A": [[-1.0]],
                                                                    "B": [[1.0]], "C": [[1.0]], "D": [[0.5]]})


def test_linearize_quotes_the_fmu_and_refuses_values_outside_their_declared_range(plant_fmu, tmp_path):
    from masfdi.plants.linearize import linearize
    with pytest.raises(LinearizeError) as err:   # upstream StateSpace refuses every structural parameter
        linearize(plant_fmu("StateSpace-upstream"), start={"m": 2})
    assert str(err.value).endswith("cannot be instantiated and initialised (fmi3SetUInt64 failed with status 3 "
                                   "(error).); it said: [error] Expected nValues >= 2 but was 1.")
    ss = plant_fmu("StateSpace")
    done = masfdi("linearize", ss, "--set", "m=9")   # m declares max = 5
    assert done.returncode == 2
    assert done.stderr.splitlines() == [f"masfdi: error: {ss}: start.m: 9 is outside the range m declares, [0, 5]"]
    base = statespace_agent(PAPER["agents"][0], "StateSpace.fmu")["plant"]
    plant = {k: v for k, v in base.items() if k != "fmu"}
    plant["start"] = {**plant["start"], "r": 7}
    path = one_agent(tmp_path, ss, plant)
    assert f"{path}: agents[0].plant.start.r: 7 is outside the range r declares, [0, 5] in StateSpace.fmu" in \
        _problems(path)


def test_linearize_cli_writes_the_toml_the_spec_reads(plant_fmu, tmp_path):
    path = statespace_network(tmp_path, plant_fmu("StateSpace"), agents=(4,))
    done = masfdi("linearize", path, "--agent", "4", "--scenario", "sensor", "--out", tmp_path / "agent4.toml")
    assert done.returncode == 0, done.stderr
    assert "linearized StateSpace.fmu (FMI 3.0): 3 states, 1 u, 2 f, 1 d, 2 y; central finite differences" in done.stderr
    table = tomllib.loads((tmp_path / "agent4.toml").read_text())["agents"][0]
    a = PAPER["agents"][3]
    for key in ("A", "B", "C", "Bd", "Dd"):
        np.testing.assert_allclose(table[key], a[key], atol=1e-6)
    np.testing.assert_allclose(table["Df"], np.eye(2), atol=1e-6)
    done = masfdi("linearize", plant_fmu("StateSpace"), "--set", "nope=1")
    assert done.returncode == 2 and done.stderr.strip().endswith("start.nope: no variable 'nope' in "
                                                                 f"{plant_fmu('StateSpace').name}")


def test_linearize_says_when_the_fmu_has_no_input_and_writes_a_table_the_spec_takes(plant_fmu, tmp_path):
    """Van der Pol has no input: no plant table (one without u is refused by every command that runs it),
    said in one warning line; the agent table with the matrices reads as a spec's agent."""
    vdp = plant_fmu("VanDerPol2")
    done = masfdi("linearize", vdp, "--out", tmp_path / "vdp.toml")
    assert done.returncode == 0, done.stderr
    warnings = [line for line in done.stderr.splitlines() if line.startswith("masfdi: warning:")]
    assert warnings == [f"masfdi: warning: {vdp}: u: {vdp.name} has no real input, so it cannot stand for an agent's "
                        "plant (masfdi drives each control channel into an FMU input): the table has no "
                        "[agents.plant], B = 0, and masfdi builds this agent's plant from the matrices"]
    table = tomllib.loads((tmp_path / "vdp.toml").read_text())["agents"][0]
    assert "plant" not in table and table["B"] == [[0.0], [0.0]]
    data = json.loads(json.dumps(PAPER))
    data["agents"][0] = {**table, "id": 1, "neighbors": data["agents"][0]["neighbors"], "x0": [0.0, 0.0]}
    spec = load_spec(write_spec(tmp_path, data))
    np.testing.assert_allclose(spec.agent(1).A, [[0.0, 1.0], [-1.0, -3.0]], atol=1e-6)


# ---------------------------------------------------------------------------- runs on foreign plants

@pytest.mark.slow
def test_masfdi_plant_fmu_taken_as_a_foreign_fmu_gives_the_same_run_bit_for_bit(paper_design, built_network, tmp_path):
    """The generated plant FMU of agent 1, mapped as a user's FMU (internal noise off, d from the stimulus):
    the observers' J, flags and decisions equal those of the generated network exactly."""
    from masfdi.build_fmus.builder import build_network
    from masfdi.design.synthesis import design_network
    from masfdi.orchestrator.master import run_network
    from masfdi.plants.mapping import resolve_plants
    from masfdi.network import run_parameters
    own = built_network("actuator")
    # the plain calibration stated, as on masfdi's own plants: the two networks' observers are the same
    path = one_agent(tmp_path, own / "agent1_plant.fmu", {"u": ["u[1]"], "f": ["f[1]"], "d": ["d[1]"],
                                                          "y": ["y[1]", "y[2]"], "start": {"internal_noise": False}},
                     base=plain(PAPER))
    spec = load_spec(path).for_scenario("actuator")
    design = paper_design("actuator")
    ext = design_network(spec)
    np.testing.assert_array_equal(ext.agent(1).L, design.agent(1).L)
    net = build_network(ext, tmp_path / "fmus", plants=resolve_plants(spec))
    network = json.loads((net / "network.json").read_text())
    assert network["components"][4] == {"name": "agent1_plant", "fmu": "agent1_plant.fmu", "role": "plant", "agent": 1,
                                        "external": True, "source": str((tmp_path / "agent1_plant.fmu").resolve())}
    thresholds = {1: 0.022, 2: 0.02, 3: 0.022, 4: 0.0104}
    a = run_network(own, stop_time=25.0, parameters=run_parameters(design, seed=7, thresholds=thresholds))
    b = run_network(net, stop_time=25.0, parameters=run_parameters(ext, seed=7, thresholds=thresholds))
    observed = [k for k in a.signals if "_observer." in k]
    assert len(observed) > 40
    for k in observed:
        np.testing.assert_array_equal(a.signals[k], b.signals[k], err_msg=k)
    assert (a.signals["agent1_observer.decision"] == 1).any()   # f1 on [10, 20) s is isolated in both
    np.testing.assert_array_equal(b.signals["agent1_stimulus.plant_input[1]"], a.signals["agent1_stimulus.u[1]"])


@pytest.mark.slow
def test_fmi2_plant_fmu_runs_in_libcosim_as_in_fmpy(plant_fmu, paper_design, tmp_path):
    """SatPlant (FMI 2.0, C) as agent 2's plant: the same network through libcosim and the fmpy master."""
    pytest.importorskip("libcosimpy")
    from masfdi.build_fmus.builder import build_network
    from masfdi.design.synthesis import design_network
    from masfdi.orchestrator.libcosim_engine import run_network_libcosim
    from masfdi.orchestrator.master import run_network
    from masfdi.plants.mapping import resolve_plants
    from masfdi.network import run_parameters
    a = PAPER["agents"][1]
    start = {"A[1,1]": a["A"][0][0], "A[2,2]": a["A"][1][1], "B[1]": a["B"][0][0], "B[2]": a["B"][1][0],
             "Bd[1]": a["Bd"][0][0], "Bd[2]": a["Bd"][1][0], "C[1,1]": a["C"][0][0], "C[2,2]": a["C"][1][1]}
    plant = {"u": "u", "d": "d", "y": ["y[1]", "y[2]"], "start": start}
    # the state's start values are FMI 2.0 locals, which SSP parameter bindings (libcosim) cannot set: refused first
    path = one_agent(tmp_path / "x0", plant_fmu("SatPlant"), {**plant, "start": {**start, "x[1]": 0.2}}, agent=2)
    done = masfdi("run", path, "--engine", "libcosim", "--out", tmp_path / "x0" / "out")
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        f"masfdi: error: {path}: agents[1].plant.start.x[1]: is a local of the FMU; the libcosim engine binds parameters "
        "and inputs only (SSP parameter bindings): use --engine fmpy"]
    path = one_agent(tmp_path, plant_fmu("SatPlant"), plant, agent=2, x0=[0.0, 0.0])
    spec = load_spec(path).for_scenario("actuator")
    design = design_network(spec)
    net = build_network(design, tmp_path / "fmus", plants=resolve_plants(spec))
    params = run_parameters(design, seed=3, thresholds={1: 0.022, 2: 0.02, 3: 0.022, 4: 0.0104})
    f = run_network(net, stop_time=12.0, parameters=params)
    g = run_network_libcosim(net, stop_time=12.0, parameters=params)
    for k in ("agent2_plant.y[1]", "agent2_plant.y[2]", "agent2_observer.J[1]", "agent1_observer.decision"):
        np.testing.assert_allclose(g.signals[k], f.signals[k], rtol=0, atol=1e-12, err_msg=k)
    assert np.ptp(f.signals["agent2_plant.y[2]"]) > 0   # the plant moves: the noise reaches it through d


@pytest.mark.slow
def test_paper_network_on_reference_statespace_plants_isolates_every_fault_in_both_scenarios(plant_fmu, tmp_path):
    path = statespace_network(tmp_path, plant_fmu("StateSpace"))
    out = tmp_path / "out"
    # native stimuli and observers beside the user's plants (their disturbance drawn in C, as in
    # test_native.py's bit-for-bit comparison): the main job as a user runs it, in a quarter of the time
    done = masfdi("run", path, "--seeds", "1", "--no-plots", "--backend", "native", "--out", out)
    assert done.returncode == 0, done.stderr[-3000:]
    reports = json.loads((out / "report.json").read_text())
    assert [r["scenario"] for r in reports] == ["actuator", "sensor"]
    for r in reports:
        assert r["all_isolated"], r["not_isolated"]
        assert r["offset_model"] == {"setting": "auto", "resolved": "affine"} and r["absorb"]["offset_gain"]
        assert sorted(r["external_plants"]) == ["1", "2", "3", "4"]
        assert all(c["verdict"] == "ok" for c in r["plant_check"].values())
        assert r["isolation_ranges"]["certified_for"].startswith("the design model (the spec's matrices); agents 1, 2, "
                                                                  "3, 4 ran on plant FMUs")
        for ep in r["episodes"]:
            for i, pattern in ep["patterns"].items():   # the paper's block patterns: a block fires or stays quiet
                assert [int(any(b)) for b in pattern] == [int(any(b)) for b in ep["paper_patterns"][i]], (ep, i)
        compared = r["fault_free_J_vs_design_model"]["agents"]
        assert all(0.5 < c["ratio"] < 2.0 for c in compared.values())
    assert (out / "report.html").read_text(encoding="utf-8").count('"auto" resolved to the offset model') == 2
    assert not (out / "actuator" / "network.ssp").exists()   # FMI 3.0 plants: no SSP archive
    assert "plant FMUs of the user's" in done.stdout and "StateSpace.fmu (FMI 3.0)" in done.stdout
    for scenario in ("actuator", "sensor"):
        assert f"== scenario {scenario} (engine fmpy): isolated: 12 of 12 (agent, episode) pairs" in done.stdout


def sat_plant(a: dict, u_max: float, tolerance: float) -> dict:
    """The SatPlant table standing for a two-state paper agent ``a``, its actuator saturating at ``u_max``."""
    A, B, C, Bd = a["A"], a["B"], a["C"], a["Bd"]
    start = {f"A[{i + 1},{j + 1}]": A[i][j] for i in range(2) for j in range(2)}
    start.update({f"B[{i + 1}]": B[i][0] for i in range(2)})
    start.update({f"Bd[{i + 1}]": Bd[i][0] for i in range(2)})
    start.update({f"C[{i + 1},{j + 1}]": C[i][j] for i in range(2) for j in range(2)})
    start.update({f"x[{i + 1}]": a["x0"][i] for i in range(2)})
    start["u_max"] = u_max
    return {"u": "u", "d": "d", "y": ["y[1]", "y[2]"], "start": start, "tolerance": tolerance}


@pytest.mark.slow
def test_saturating_plant_shows_its_mismatch_and_the_thresholds_cover_it(plant_fmu, tmp_path):
    """Agent 1's actuator saturates at 0.08 while its control input is 0.1: a static error the linear design
    model does not have. The plant check measures it (a warning, with the tolerance raised to accept it);
    calibrated on the real plant, the thresholds cover the residuals it causes, which the design model's
    prediction does not: the fault-free sup of J exceeds margin x the prediction, yet no validation run
    alarms. With from = "plant check" the report's model_error predicts agent 1's threshold from the check's
    measured mismatch, before the calibration."""
    from masfdi.jobs.workflow import run_scenario
    # the plain calibration stated: the test is of the thresholds that cover the mismatch, and of its prediction
    path = one_agent(tmp_path, plant_fmu("SatPlant"), sat_plant(PAPER["agents"][0], 0.08, tolerance=5.0),
                     base=plain(short_paper()), uncertainty={"from": "plant check"})
    r = run_scenario(load_spec(path), "actuator", tmp_path / "out", seeds=3, plots=False, backend="native")
    c = r["plant_check"]["1"]
    assert c["verdict"] == "warn" and c["refused"] == []
    assert c["operating_point"]["mismatch"]["y[1]"] > c["warn"]          # the static error of the saturation
    by_pair = {(q["input"], q["output"]): q for q in c["pairs"]}
    assert by_pair[("u[1]", "y[1]")]["mismatch"] > 0.5                  # the saturated actuator hardly reacts
    assert by_pair[("d[1]", "y[1]")]["mismatch"] < c["warn"]            # the disturbance path is linear
    assert any("u[1] (FMU input u) -> y[1]" in w for w in c["warnings"])
    compared = r["fault_free_J_vs_design_model"]["agents"]
    margin = r["calibration"]["threshold_margin"]
    assert compared["1"]["measured_sup_J"] > margin * compared["1"]["predicted_sup_J"]
    assert r["thresholds"]["1"] == pytest.approx(margin * compared["1"]["measured_sup_J"], rel=1e-12)
    assert r["false_alarm_runs"] == {"1": 0, "2": 0, "3": 0, "4": 0}
    assert r["network_ssp"].startswith("not written: agents[0].plant.start.x[1]: is a local of the FMU")
    assert sorted(r["external_plants"]) == ["1"]
    m = r["model_error"]
    assert m["source"] == "plant check" and m["agents"]["4"]["measured_members"] == [1]
    assert m["agents"]["1"]["measured"]["threshold_floor"] == pytest.approx(r["thresholds"]["1"], rel=0.15)
    assert m["agents"]["1"]["measured"]["threshold_floor"] > 1.5 * margin * compared["1"]["predicted_sup_J"]


@pytest.mark.slow
def test_campaign_runs_on_the_plant_fmu_and_resumes(plant_fmu, tmp_path):
    from masfdi.campaign.runner import run_campaign
    from masfdi.errors import CampaignError
    path = one_agent(tmp_path, plant_fmu("SatPlant"), sat_plant(PAPER["agents"][0], 1e300, tolerance=0.1),
                     base=short_paper())
    spec = load_spec(path)
    result = run_campaign(spec, tmp_path / "camp", scenario="actuator", seeds=1, amplitudes=(1.0,), workers=1,
                          plots=False, backend="native")
    s = result.summary
    assert sorted(s["external_plants"]) == ["1"] and s["plant_check"]["1"]["verdict"] == "ok"
    # "auto" as in masfdi run: the offset model, calibrated on the plant FMU and removed in every case
    assert s["offset_model"] == {"setting": "auto", "resolved": "affine"} and sorted(s["residual_offset"]) == [
        "1", "2", "3", "4"]
    assert all(r["status"] == "ok" for r in result.results.values())
    assert len(result.results) == 4
    # a case's agent-1 plant is the FMU: its stimulus carries the case's noise seed
    case = json.loads(next((tmp_path / "camp" / "cases").glob("nofault_s1.json")).read_text())
    assert case["result"]["status"] == "ok"
    again = run_campaign(spec, tmp_path / "camp", scenario="actuator", seeds=1, amplitudes=(1.0,), workers=1,
                         plots=False, backend="native")
    assert again.summary == s
    # another FMU at the same path (here: the same one with a file more) is another campaign
    with zipfile.ZipFile(tmp_path / "SatPlant.fmu", "a") as zf:
        zf.writestr("documentation/note.txt", "rebuilt")
    with pytest.raises(CampaignError, match="belongs to a campaign with other settings"):
        run_campaign(load_spec(path), tmp_path / "camp", scenario="actuator", seeds=1, amplitudes=(1.0,), workers=1,
                     plots=False, backend="native")


def test_spec_option_linearize_takes_the_matrices_from_the_fmu(plant_fmu, tmp_path):
    from masfdi.plants import load_spec as load_with_plants
    shutil.copy(plant_fmu("StateSpace"), tmp_path / "StateSpace.fmu")
    data = json.loads(json.dumps(PAPER))
    a = data["agents"][2]
    want = {k: np.array(a[k]) for k in ("A", "B", "C", "Bd", "Dd")}
    plant = statespace_agent(a, "StateSpace.fmu")["plant"]
    plant["start"]["D"] = np.hstack([np.zeros((2, 1)), want["Dd"]]).tolist()   # as given: D_d in the FMU
    plant.pop("sensor")
    for k in ("A", "B", "C", "Bf", "Bd", "Df", "Dd", "x0"):
        a.pop(k)
    a["plant"] = {**plant, "linearize": True}
    path = write_spec(tmp_path, data)
    spec = load_with_plants(path)
    agent = spec.agent(3)
    for k, v in want.items():
        np.testing.assert_allclose(getattr(agent, k), v, atol=1e-6, err_msg=k)
    np.testing.assert_array_equal(agent.x0, np.zeros(4))      # the FMU's initial state
    assert agent.u.tolist() == [1.0]                          # the spec's control input
    assert agent.plant.linearized.startswith("linearized at t = 0, states x[1], x[2], x[3], x[4] = [0.0, 0.0, 0.0, "
                                             "0.0], inputs u[1] = 1, u[2] = 0; central finite differences")
    # the summary and the report name where the design model came from (not "the spec's matrices")
    from masfdi.jobs.workflow import design_models
    assert design_models(spec, {3: None}) == "linearized from the FMU"
    # the design file keeps the matrices: it reads back without the FMU's help
    back = parse_spec(spec_to_dict(spec), spec.source)
    np.testing.assert_array_equal(back.agent(3).A, agent.A)
    with pytest.raises(SpecError) as err:
        load_spec(path)
    assert str(err.value) == (f"{path}: agents[2].plant.linearize: needs the FMU: read the spec with "
                              "masfdi.plants.load_spec (the command line does)")
    data["agents"][2]["A"] = want["A"].tolist()
    with pytest.raises(SpecError, match=r"agents\[2\]\.A: given, but plant.linearize = true takes the matrices"):
        load_with_plants(write_spec(tmp_path, data, "both.toml"))


def test_spec_option_linearize_takes_each_scenario_from_its_own_start_values(plant_fmu, tmp_path):
    """The docs' set-up: D's d column only in the sensor table. The sensor scenario's model is the FMU as that
    table configures it (D_d the paper's), so its plant check passes; the actuator's keeps the preset's D_d = 0."""
    from masfdi.plants import load_spec as load_with_plants
    shutil.copy(plant_fmu("StateSpace"), tmp_path / "StateSpace.fmu")
    data = json.loads(json.dumps(PAPER))
    a = data["agents"][3]
    want = {k: np.array(a[k]) for k in ("A", "B", "C", "Bd", "Dd")}
    a.update(statespace_agent(a, "StateSpace.fmu"))
    for k in ("A", "B", "C", "Bf", "Bd", "Df", "Dd"):
        a.pop(k)
    a["plant"]["linearize"] = True
    path = write_spec(tmp_path, data)
    spec = load_with_plants(path)
    sensor = spec.for_scenario("sensor")
    np.testing.assert_allclose(sensor.agent(4).Dd, want["Dd"], atol=1e-6)
    np.testing.assert_array_equal(sensor.agent(4).Df, np.eye(2))
    np.testing.assert_array_equal(spec.for_scenario("actuator").agent(4).Dd, np.zeros((2, 1)))
    for key in ("A", "B", "C", "Bd"):
        np.testing.assert_allclose(getattr(sensor.agent(4), key), want[key], atol=1e-6, err_msg=key)
    assert "with scenario sensor's start values" in sensor.agent(4).plant.linearized
    assert "with scenario" not in spec.for_scenario("actuator").agent(4).plant.linearized
    for scenario in ("actuator", "sensor"):
        assert _check_with_plants(path, scenario)[4].verdict == "ok"
    # a scenario table that changes the plant's size is refused, naming it
    data["agents"][3]["plant"]["sensor"]["start"]["n"] = 2
    with pytest.raises(SpecError) as err:
        load_with_plants(write_spec(tmp_path, data, "sizes.toml"))
    assert str(err.value).startswith(f"{tmp_path / 'sizes.toml'}: agents[3].plant.sensor")


def _check_with_plants(path, scenario):
    from masfdi.plants import load_spec as load_with_plants
    from masfdi.plants.check import plant_check
    from masfdi.plants.mapping import resolve_plants
    spec = load_with_plants(path).for_scenario(scenario)
    return plant_check(spec, resolve_plants(spec))


def test_plant_check_refusals_name_the_scenario(plant_fmu, tmp_path):
    data = json.loads(json.dumps(PAPER))
    a = statespace_agent(data["agents"][0], "plants/StateSpace.fmu")
    a["plant"]["sensor"]["start"]["D"] = np.hstack([np.zeros((2, 2)), np.eye(2)]).tolist()   # no d feedthrough
    data["agents"][0] = a
    (tmp_path / "plants").mkdir()
    shutil.copy(plant_fmu("StateSpace"), tmp_path / "plants" / "StateSpace.fmu")
    path = write_spec(tmp_path, data)
    assert _check(path, "actuator")[1].verdict == "ok"
    with pytest.raises(PlantCheckError) as err:
        _check(path, "sensor")
    assert err.value.problems and all(
        line.startswith(f"{path}: agents[0].plant: plant check (scenario sensor): agent 1: d[1] (FMU input u[2]) -> ")
        for line in err.value.problems)


@pytest.mark.slow
def test_numpy_reference_refuses_a_network_with_plant_fmus(plant_fmu, tmp_path):
    from masfdi.design.synthesis import design_network
    from masfdi.engines.reference import simulate
    path = statespace_network(tmp_path, plant_fmu("StateSpace"), agents=(3,))
    design = design_network(load_spec(path).for_scenario("actuator"))
    with pytest.raises(SpecError) as err:
        simulate(design, stop_time=1.0)
    assert str(err.value) == (f"{path}: agents[2].plant.fmu: agents [3] run on plant FMUs, which the numpy reference "
                              "cannot run (it simulates the spec's matrices): co-simulate them with the fmpy master "
                              "(or libcosim)")


@pytest.mark.slow
def test_cli_plant_check_refusal_exits_2_before_any_work(plant_fmu, tmp_path):
    path = statespace_network(tmp_path, plant_fmu("StateSpace"), agents=(1,), zero_x0=False)
    done = masfdi("run", path, "--out", tmp_path / "out")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert lines and all(line.startswith(f"masfdi: error: {path}: agents[0].plant: plant check (scenario actuator): agent 1: ")
                         for line in lines)
    assert any("operating point: y[1] differs by" in line for line in lines)
    assert not (tmp_path / "out").exists()


def test_an_unmapped_disturbance_is_one_warning_line_on_the_console(plant_fmu, tmp_path):
    """No d mapped: one line for the whole run (both scenarios), before the plant check, which here then
    refuses the plant (its unfed input u[2] keeps StateSpace's start value 2), so nothing long runs."""
    plant = {k: v for k, v in statespace_agent(PAPER["agents"][0], "x")["plant"].items() if k not in ("fmu", "d")}
    path = one_agent(tmp_path, plant_fmu("StateSpace"), plant, x0=[0.0, 0.0])
    done = masfdi("run", path, "--out", tmp_path / "out")
    assert done.returncode == 2
    warned = [line for line in done.stderr.splitlines() if "plant.d" in line]
    assert warned == [f"masfdi: warning: {path}: agents[0].plant.d: not mapped: agent 1's plant FMU gets none of "
                      "masfdi's disturbance, so its noise (if it makes its own) does not change with the seeds, and "
                      "the plant check does not check d"]
