"""Controllers in the loop of a spec ([agents.controller]): the paper network's masfdi plants, each driven
by a controller FMU of the user's (the Reference StateSpace, or the FMI 2.0 SatPlant test plant), through
calibration, the fault run, network.ssp and a campaign; and the one-line refusals.

What the tests compare with comes from elsewhere: the observers' own per-step decisions, an offline
replay of each observer's estimate from the recorded plant outputs and controller outputs (with the
observer's own matrices, read from its FMU), and the archive's run in the master."""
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

import html_check

from masfdi.model.spec import default_spec, dumps_toml, load_spec, spec_to_dict
from masfdi.runtime import zoh

STEP = 0.01
FAULTS = ((1, 8.0, 12.0), (4, 15.0, 19.0), (3, 22.0, 26.0))   # the actuator faults of closed_loop()
AGENTS = (1, 2, 3, 4)
REFERENCE = {1: 0.1, 2: 0.5, 3: 1.0, 4: -1.0}   # each controller's constant part: the paper's step inputs
GAINS = (0.3, 0.2)


def statespace_controller(i: int) -> dict:
    """u_i = -0.3 y_i[1] - 0.2 y_i[2] + the paper's step input: a StateSpace with no dynamics to speak of
    (n = 1, B = C = 0), y = D u, its third input left at the FMU's own start value 3 (the reference)."""
    return {"fmu": "StateSpace.fmu", "inputs": {"u[1]": 1, "u[2]": 2}, "u": "y[1]",
            "start": {"m": 3, "n": 1, "r": 1, "A": [[-1.0]], "B": [[0.0, 0.0, 0.0]], "C": [[0.0]],
                      "D": [[-GAINS[0], -GAINS[1], REFERENCE[i] / 3.0]], "x0": [0.0]}}


def satplant_controller(i: int) -> dict:
    """u_i = -0.3 y_i[1]: the FMI 2.0 SatPlant with its default B = C = 0, so y[1] = Dd[1] d."""
    return {"fmu": "SatPlant.fmu", "inputs": {"d": 1}, "u": "y[1]", "start": {"Dd[1]": -GAINS[0], "Dd[2]": 0.0}}


def satplant_plant(a: dict) -> dict:
    """Agent ``a`` of the paper with its plant the FMI 2.0 SatPlant (4 states: the agent's A, B, B_d, C in
    the top-left, the rest decoupled at -1), u and d its inputs u and d, x0 = 0 (SatPlant's states start
    there: a start value of a state is an FMI 2.0 local, which an SSP archive cannot bind)."""
    a = json.loads(json.dumps(a))
    n = len(a["A"])
    start = {f"A[{r + 1},{c + 1}]": a["A"][r][c] for r in range(n) for c in range(n)}
    start.update({f"B[{r + 1}]": a["B"][r][0] for r in range(n)})
    start.update({f"Bd[{r + 1}]": a["Bd"][r][0] for r in range(n)})
    start.update({f"C[{k + 1},{c + 1}]": a["C"][k][c] for k in range(2) for c in range(n)})
    a["x0"] = [0.0] * n
    a["plant"] = {"fmu": "SatPlant.fmu", "u": "u", "d": "d", "y": ["y[1]", "y[2]"], "start": start}
    return a


def closed_loop(folder: Path, fmu: Path, controller=statespace_controller, changes: dict | None = None,
                plant=None) -> Path:
    """The paper network, 30 s runs, its actuator faults on FAULTS, every agent under ``controller``
    (``changes``: agent id -> entries of its controller table replaced); ``plant`` (agent table -> agent
    table): each agent's plant an FMU too, the same file as the controller's."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(fmu, folder / controller(1)["fmu"])
    data = json.loads(json.dumps(spec_to_dict(default_spec())))
    data.pop("name")
    data["simulation"]["stop_time"] = 30.0
    data["evaluation"]["tail"] = 2.0
    times = {f[0]: f[1:] for f in FAULTS}
    for f in data["faults"]:
        f["start"], f["stop"] = times[f["agent"]]
    if plant is not None:
        data["agents"] = [plant(a) for a in data["agents"]]
    for a in data["agents"]:
        a["controller"] = controller(a["id"])
        a["controller"].update((changes or {}).get(a["id"], {}))
    (folder / "net.toml").write_text(dumps_toml(data), encoding="utf-8")
    return folder / "net.toml"


def masfdi(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "masfdi", *map(str, args)], capture_output=True, text=True, cwd=cwd)


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, encoding="utf-8") as fh:
        names = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, k] for k, n in enumerate(names)}


def observer_data(network_dir: Path, i: int) -> dict:
    with zipfile.ZipFile(network_dir / f"agent{i}_observer.fmu") as zf:
        return json.loads(zf.read("resources/observer.json"))


def replay_xhat(rec: dict, obs: dict, u_of) -> np.ndarray:
    """The observer's x̂ from the recorded signals: x̂_{k+1} = Φ x̂_k + Γ [u_k; z_k] (its FMU's own law), with
    ``u_of(j)`` as member j's control input and the relative measurements from the plants' recorded y."""
    A, Bu, C, L = (np.array(obs[k], dtype=float) for k in ("A", "Bu", "C", "L"))
    Phi, Gamma = zoh(A - L @ C, np.hstack([Bu, L]), STEP)
    members, ny = obs["members"], obs["ny"]
    y = {j: np.column_stack([rec[f"agent{j}_plant.y[{k + 1}]"] for k in range(ny)]) for j in members}
    z = np.hstack([y[members[0]] - y[j] for j in members[1:]])
    u = np.column_stack([u_of(j) for j in members])
    xhat = np.zeros((len(z), A.shape[0]))
    for k in range(len(z) - 1):
        xhat[k + 1] = Phi @ xhat[k] + Gamma @ np.concatenate([u[k], z[k]])
    return xhat


# ---------------------------------------------------------------------------- calibrated and isolated in the loop

def _closed_loop_run(folder: Path, spec_path: Path, **options):
    """The actuator scenario of a closed-loop spec, one calibration seed: (its folder, report, console lines)."""
    from masfdi.jobs.workflow import run_scenario
    lines = []
    report = run_scenario(load_spec(spec_path), "actuator", folder / "out", seeds=1, plots=False, log=lines.append,
                          **options)
    return folder / "out", report, lines


def _assert_the_control_law_closes_the_loop(rec):
    """Each controller's output is its law of the plant's outputs one Jacobi step earlier, and it moves."""
    t = rec["time"]
    for i in AGENTS:
        u = rec[f"agent{i}_controller.y[1]"]
        y = [rec[f"agent{i}_plant.y[{k}]"] for k in (1, 2)]
        law = -GAINS[0] * y[0] - GAINS[1] * y[1] + REFERENCE[i]
        assert np.max(np.abs(u[1:] - law[:-1])) < 1e-12, i   # y of t_k is u of t_(k+1): one Jacobi step
        assert np.ptp(u[t > 1.0]) > 1e-3, i


def _assert_every_fault_isolated(rec, *, nobody_else: bool = False):
    """Every listed fault named by every agent within 1.5 s and in >= 90 % of the steps from then to its end
    (with ``nobody_else``: once named, no other agent named during it)."""
    t = rec["time"]
    named = {i: rec[f"agent{i}_observer.decision"] for i in AGENTS}
    for faulty, start, stop in FAULTS:
        during = (t >= start - 1e-9) & (t < stop - 1e-9)
        for i in AGENTS:
            hit = np.flatnonzero(named[i][during] == faulty)
            assert hit.size and hit[0] * STEP < 1.5, (faulty, i)
            assert np.mean(named[i][during][hit[0]:] == faulty) >= 0.9, (faulty, i)
            if nobody_else:
                after = named[i][during][hit[0]:]
                assert not np.any((after != faulty) & (after != 0)), (faulty, i)


@pytest.fixture(scope="module")
def closed_run(plant_fmu, tmp_path_factory):
    folder = tmp_path_factory.mktemp("closed")
    return _closed_loop_run(folder, closed_loop(folder, plant_fmu("StateSpace")))


@pytest.mark.slow
def test_a_closed_loop_spec_calibrates_and_isolates_every_fault_in_the_per_step_decisions(closed_run):
    out, report, lines = closed_run
    rec = read_csv(out / "results.csv")
    # the loop is closed: the controller's output moves with the plant's outputs, the stimulus's u never does
    _assert_the_control_law_closes_the_loop(rec)
    assert all(np.ptp(rec[f"agent{i}_stimulus.u[1]"]) == 0.0 for i in AGENTS)
    _assert_every_fault_isolated(rec, nobody_else=True)
    assert report["all_isolated"] and report["pairs"]["isolated"] == report["pairs"]["in_reach"] == 12
    assert sorted(report["controllers"]) == ["1", "2", "3", "4"]
    assert report["controllers"]["1"]["fmi"] == "3.0" and report["controllers"]["1"]["u"] == ["y[1]"]
    assert report["network_ssp"].startswith("not written: agents[0].controller.fmu: agent 1's controller is an FMI 3.0")
    assert not (out / "network.ssp").exists()
    assert any("agents [1, 2, 3, 4] with controller FMUs of the user's in the loop" in line for line in lines)


@pytest.mark.slow
def test_the_observers_get_the_u_the_controllers_give_the_plants(closed_run, plant_fmu):
    out, _, _ = closed_run
    net = json.loads((out / "fmus" / "network.json").read_text())
    feeds = {tuple(c["to"]): tuple(c["from"]) for c in net["connections"]}
    for i in AGENTS:
        assert feeds[(f"agent{i}_plant", "u[1]")] == (f"agent{i}_controller", "y[1]")
        comp = next(c for c in net["components"] if c["name"] == f"agent{i}_controller")
        assert comp["external"] and "role" not in comp
        assert (out / "fmus" / f"agent{i}_controller.fmu").read_bytes() == plant_fmu("StateSpace").read_bytes()
        for j in observer_data(out / "fmus", i)["members"]:
            assert feeds[(f"agent{i}_observer", f"u{j}[1]")] == (f"agent{j}_controller", "y[1]"), (i, j)
    # what the observers did with it: their recorded estimates are the replay fed with the controllers'
    # outputs, and not the one fed with the stimuli's constant u
    rec = read_csv(out / "results.csv")
    for i in AGENTS:
        obs = observer_data(out / "fmus", i)
        got = np.column_stack([rec[f"agent{i}_observer.xhat[{k + 1}]"] for k in range(len(obs["A"]))])
        fed = replay_xhat(rec, obs, lambda j: rec[f"agent{j}_controller.y[1]"])
        stimulus = replay_xhat(rec, obs, lambda j: rec[f"agent{j}_stimulus.u[1]"])
        scale = np.max(np.abs(got))
        assert np.max(np.abs(got - fed)) < 1e-9 * scale, i
        assert np.max(np.abs(got - stimulus)) > 1e-3 * scale, i


@pytest.mark.slow
def test_native_fmus_run_the_closed_loop_as_the_pythonfmu_ones(closed_run, tmp_path):
    """The same design and thresholds built with --backend native beside the same controller FMUs: every
    recorded signal equal to the pythonfmu network's to rounding, every decision identical."""
    from masfdi.build_fmus.builder import build_network
    from masfdi.design.synthesis import load_design
    from masfdi.network import run_parameters
    from masfdi.orchestrator.master import run_network
    out, report, _ = closed_run
    design = load_design(out / "design.json", "actuator")
    thresholds = {int(i): v for i, v in report["thresholds"].items()}
    native = build_network(design, tmp_path / "native", thresholds=thresholds, backend="native")
    for i in AGENTS:   # the user's controller goes in as it is, whatever the backend
        assert (native / f"agent{i}_controller.fmu").read_bytes() == (out / "fmus" / f"agent{i}_controller.fmu").read_bytes()
    params = run_parameters(design, seed=5, thresholds=thresholds)
    py = run_network(out / "fmus", stop_time=FAULTS[1][2], parameters=params)
    nat = run_network(native, stop_time=FAULTS[1][2], parameters=params)
    assert sorted(py.signals) == sorted(nat.signals)
    for k, v in py.signals.items():
        if k.endswith(("decision", "flag")) or ".flag[" in k:
            np.testing.assert_array_equal(nat.signals[k], v, err_msg=k)
        else:
            np.testing.assert_allclose(nat.signals[k], v, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(v))), err_msg=k)
    assert any(np.any(py.signals[f"agent{i}_observer.decision"] == 1) for i in AGENTS)   # a fault was named


# ---------------------------------------------------------------------------- FMI 2.0 controllers: network.ssp, a campaign

@pytest.mark.slow
def test_fmi2_controllers_go_into_network_ssp_which_decides_as_the_run_did(plant_fmu, tmp_path):
    from masfdi.build_fmus.ssp import check_ssp, network_from_ssp
    from masfdi.orchestrator.master import run_network
    path = closed_loop(tmp_path, plant_fmu("SatPlant"), satplant_controller)
    done = masfdi("run", path, "--scenario", "actuator", "--seeds", "1", "--no-plots", "--backend", "native",
                  "--out", tmp_path / "out")
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "out" / "actuator"
    report = json.loads((out / "report.json").read_text())
    assert report["all_isolated"], report["not_isolated"]
    assert report["network_ssp"] == "written" and report["controllers"]["4"]["fmi"] == "2.0"
    assert "controller FMUs of the user's in the loop (their u to the plants and the observers): agent 1 " \
           "SatPlant.fmu (FMI 2.0)" in done.stdout
    table = html_check.read_page(out / "report.html").tables["controllers-actuator"]
    assert table[0] == ["agent", "FMU", "inputs (agent's outputs)", "u", "FMI"]
    assert table[1:] == [[str(i), "SatPlant.fmu", "d ← y[1]", "y[1]", "2.0"] for i in AGENTS]
    assert check_ssp(out / "network.ssp") == []
    replay = run_network(network_from_ssp(out / "network.ssp", tmp_path / "replay"))
    rec = read_csv(out / "results.csv")
    for i in AGENTS:
        assert np.array_equal(replay.signals[f"agent{i}_observer.decision"], rec[f"agent{i}_observer.decision"]), i
        assert np.array_equal(replay.signals[f"agent{i}_controller.y[1]"], rec[f"agent{i}_controller.y[1]"]), i


@pytest.mark.slow
def test_a_campaign_runs_with_the_controllers_in_the_loop_and_knows_their_fmu(plant_fmu, tmp_path):
    from masfdi.campaign.runner import run_campaign
    from masfdi.errors import CampaignError
    path = closed_loop(tmp_path, plant_fmu("SatPlant"), satplant_controller)
    # native stimuli, plants and observers beside the user's controllers: the campaign path, in a fraction
    # of pythonfmu's time (test_native_fmus_run_the_closed_loop_as_the_pythonfmu_ones: the same results)
    result = run_campaign(load_spec(path), tmp_path / "camp", scenario="actuator", seeds=1, amplitudes=(1.0,),
                          workers=1, plots=False, backend="native")
    assert result.summary["engine"] == "fmpy"   # the default where controllers run: an FMU engine
    assert sorted(result.summary["controllers"]) == ["1", "2", "3", "4"]
    assert len(result.results) == 4 and all(r["status"] == "ok" for r in result.results.values())
    case = json.loads((tmp_path / "camp" / "cases" / "nofault_s1.json").read_text())
    assert case["result"]["status"] == "ok"
    with zipfile.ZipFile(tmp_path / "SatPlant.fmu", "a") as zf:   # another controller at the same path
        zf.writestr("documentation/note.txt", "rebuilt")
    with pytest.raises(CampaignError, match="belongs to a campaign with other settings"):
        run_campaign(load_spec(path), tmp_path / "camp", scenario="actuator", seeds=1, amplitudes=(1.0,), workers=1,
                     plots=False, backend="native")


# ---------------------------------------------------------------------------- a controller on a plant FMU of the user's

def statespace_plant(a: dict) -> dict:
    from test_external_plants import statespace_agent
    return statespace_agent(a, "StateSpace.fmu")


@pytest.fixture(scope="module")
def fmu_loop_run(plant_fmu, tmp_path_factory):
    """Every agent's plant the Reference StateSpace ([agents.plant]) under a StateSpace controller: native
    stimuli and observers beside the user's FMUs, one calibration seed."""
    folder = tmp_path_factory.mktemp("fmu-loop")
    return _closed_loop_run(folder, closed_loop(folder, plant_fmu("StateSpace"), plant=statespace_plant),
                            backend="native")


@pytest.mark.slow
def test_a_controller_on_a_plant_fmu_calibrates_and_isolates_every_fault_in_the_per_step_decisions(fmu_loop_run):
    out, report, lines = fmu_loop_run
    rec = read_csv(out / "results.csv")
    _assert_the_control_law_closes_the_loop(rec)   # through the user's plant FMU
    _assert_every_fault_isolated(rec)
    assert report["all_isolated"] and report["pairs"]["isolated"] == report["pairs"]["in_reach"] == 12
    assert sorted(report["external_plants"]) == sorted(report["controllers"]) == ["1", "2", "3", "4"]
    assert all(c["verdict"] == "ok" for c in report["plant_check"].values())   # open loop, as for any plant FMU
    assert report["network_ssp"].startswith("not written: agents[0].plant.fmu: agent 1's plant is an FMI 3.0 FMU")
    # "auto" on plant FMUs: not the offset model, whose calibration cannot step a controller's u; said once
    why = "controllers in the loop (agents [1, 2, 3, 4])"
    assert report["offset_model"] == {"setting": "auto", "resolved": "none", "reason": why} and "absorb" not in report
    assert [line for line in lines if "residual_offset" in line] == [
        f"masfdi: note: {out.parent / 'net.toml'}: evaluation.residual_offset: 'auto' is 'none' here ({why}), so "
        "the thresholds cover the plants' model error instead of removing it"]


@pytest.mark.slow
def test_the_observers_get_the_u_the_plant_fmu_receives(fmu_loop_run):
    from masfdi.design.synthesis import load_design
    out, _, _ = fmu_loop_run
    design = load_design(out / "design.json", "actuator")
    net = json.loads((out / "fmus" / "network.json").read_text())
    feeds = {tuple(c["to"]): tuple(c["from"]) for c in net["connections"]}
    rec = read_csv(out / "results.csv")
    for i in AGENTS:
        stimulus = f"agent{i}_stimulus"
        # the controller's u reaches the plant FMU's u[1] through the stimulus, which adds the fault there ...
        assert feeds[(stimulus, "u_in[1]")] == (f"agent{i}_controller", "y[1]")
        assert feeds[(f"agent{i}_plant", "u[1]")] == (stimulus, "plant_input[1]")
        assert feeds[(f"agent{i}_controller", "u[1]")] == (f"agent{i}_plant", "y[1]")
        for j in design.agent(i).model.members:   # ... and the observers read the u it relays
            assert feeds[(f"agent{i}_observer", f"u{j}[1]")] == (f"agent{j}_stimulus", "u[1]"), (i, j)
        u, f = rec[f"{stimulus}.u[1]"], rec[f"{stimulus}.f[1]"]
        assert np.array_equal(rec[f"{stimulus}.plant_input[1]"], u + f), i   # what the plant gets: u + the fault
        assert np.array_equal(u[1:], rec[f"agent{i}_controller.y[1]"][:-1]) and u[0] == 0.0, i   # one step later
        assert np.any(f != 0.0) == (i in {fault[0] for fault in FAULTS}), i
    # the observers' recorded estimates are their law fed with that u, not with the controllers' own output
    for i in AGENTS:
        m = design.agent(i).model   # the native observers' matrices are compiled in: take them from the design
        obs = {"A": m.A, "Bu": m.Bu, "C": m.C, "L": design.agent(i).L, "members": list(m.members), "ny": m.ny}
        got = np.column_stack([rec[f"agent{i}_observer.xhat[{k + 1}]"] for k in range(len(obs["A"]))])
        relayed = replay_xhat(rec, obs, lambda j: rec[f"agent{j}_stimulus.u[1]"])
        undelayed = replay_xhat(rec, obs, lambda j: rec[f"agent{j}_controller.y[1]"])
        scale = np.max(np.abs(got))
        assert np.max(np.abs(got - relayed)) < 1e-9 * scale, i
        assert np.max(np.abs(got - undelayed)) > 1e-6 * scale, i


@pytest.mark.slow
def test_a_campaign_on_the_fmu_loop_is_another_when_the_plant_or_the_controller_fmu_changes(fmu_loop_run):
    from masfdi.campaign.runner import _fingerprint
    from masfdi.design.synthesis import load_design
    out, report, _ = fmu_loop_run
    design = load_design(out / "design.json", "actuator")
    thresholds = {int(i): v for i, v in report["thresholds"].items()}
    fmu = Path(design.spec.agent(1).plant.fmu)
    assert fmu == Path(design.spec.agent(1).controller.fmu)   # one file for both: either change counts
    before = _fingerprint(design, "fmpy", thresholds, "native")
    original = fmu.read_bytes()
    try:
        with zipfile.ZipFile(fmu, "a") as zf:
            zf.writestr("documentation/note.txt", "rebuilt")
        assert _fingerprint(design, "fmpy", thresholds, "native") != before
    finally:
        fmu.write_bytes(original)
    assert _fingerprint(design, "fmpy", thresholds, "native") == before


@pytest.mark.slow
def test_fmi2_plant_and_controller_fmus_go_into_an_ssp_archive_that_isolates_in_master_and_libcosim(
        fmu_loop_run, plant_fmu, tmp_path, capsys):
    """The same loops from the FMI 2.0 SatPlant (plant and controller), exported by masfdi ssp with the
    thresholds calibrated on the StateSpace loops (the same design model: the plant FMUs differ by their
    integration error only), run from the archive as it is."""
    from masfdi.build_fmus.ssp import check_ssp, network_from_ssp
    from masfdi.cli import main
    from masfdi.orchestrator.master import run_network
    out, _, _ = fmu_loop_run
    path = closed_loop(tmp_path, plant_fmu("SatPlant"), satplant_controller, plant=satplant_plant)
    archive = tmp_path / "network.ssp"
    assert main(["ssp", str(path), "--scenario", "actuator", "--thresholds-from", str(out / "report.json"),
                 "--backend", "native", "--out", str(archive)]) == 0, capsys.readouterr().err
    assert check_ssp(archive) == []
    with zipfile.ZipFile(archive) as zf:
        assert zf.read("resources/agent2_plant.fmu") == zf.read("resources/agent2_controller.fmu") \
            == plant_fmu("SatPlant").read_bytes()
    network = network_from_ssp(archive, tmp_path / "network")
    master = run_network(network)
    t = master.time
    for faulty, start, stop in FAULTS:
        during = (t >= start - 1e-9) & (t < stop - 1e-9)
        for i in AGENTS:
            named = master.signals[f"agent{i}_observer.decision"][during]
            hit = np.flatnonzero(named == faulty)
            assert hit.size and np.mean(named[hit[0]:] == faulty) >= 0.9, (faulty, i)
    pytest.importorskip("libcosimpy")
    from masfdi.engines.registry import cosimulate
    record = [(f"agent{i}_observer", "decision") for i in AGENTS] + [(f"agent{i}_stimulus", "u[1]") for i in AGENTS]
    run = cosimulate("libcosim", network_dir=network, record=record)
    for key in (f"{a}.{v}" for a, v in record):
        assert np.array_equal(run.signals[key], master.signals[key]), key


# ---------------------------------------------------------------------------- refusals

def test_the_controller_table_round_trips(plant_fmu, tmp_path):
    from masfdi.model.spec import parse_spec
    spec = load_spec(closed_loop(tmp_path, plant_fmu("StateSpace")))
    again = parse_spec(tomllib.loads(dumps_toml(spec_to_dict(spec))), source=str(tmp_path / "net.toml"))
    assert again.agent(3).controller == spec.agent(3).controller
    assert spec.agent(3).controller.inputs == (("u[1]", 1), ("u[2]", 2)) and spec.controlled == AGENTS


@pytest.mark.slow
@pytest.mark.parametrize("changes, args, line", [
    ({2: {"inputs": {"u[9]": 1}}}, (), "agents[1].controller.inputs.u[9]: "),
    ({2: {"inputs": {"y[1]": 1}}}, (), "agents[1].controller.inputs.y[1]: 'y[1]' is an output of StateSpace.fmu, "
                                       "not an input"),
    ({1: {"u": "u[1]"}}, (), "agents[0].controller.u[0]: 'u[1]' is an input of StateSpace.fmu, not an output"),
    ({1: {"inputs": {"u[1]": 3}}}, (), "agents[0].controller.inputs.u[1]: must be an output channel of the agent, "
                                       "1 to 2, got 3"),
    ({1: {"u": ["y[1]", "y[1]"]}}, (), "agents[0].controller.u: names 2 controller output(s) but the agent has 1"),
    ({1: {"start": {"K": 1.0}}}, (), "agents[0].controller.start.K: no variable 'K' in StateSpace.fmu"),
    ({}, ("--calibration-engine", "batch"), "agents[0].controller.fmu: agents [1, 2, 3, 4] have a controller FMU "
                                            "in the loop, which the batched engine cannot run"),
    ({}, ("--engine", "libcosim"), "agents[0].controller.fmu: agent 1's controller is an FMI 3.0 FMU; the libcosim "
                                   "engine takes FMI 2.0 FMUs only"),
])
def test_what_cannot_run_is_one_line_naming_the_field_and_nothing_is_written(plant_fmu, tmp_path, changes, args, line):
    if args[:2] == ("--engine", "libcosim"):
        pytest.importorskip("libcosimpy")
    path = closed_loop(tmp_path, plant_fmu("StateSpace"), changes=changes)
    done = masfdi("run", path, "--scenario", "actuator", "--seeds", "1", "--no-plots", "--out", tmp_path / "out", *args)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"masfdi: error: {path}: {line}"), lines
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_the_numpy_reference_absorbing_and_a_stepped_u_are_refused_with_controllers(plant_fmu, tmp_path):
    from masfdi.errors import SpecError
    from masfdi.jobs.workflow import check_engines
    path = closed_loop(tmp_path, plant_fmu("StateSpace"))
    spec = load_spec(path).for_scenario("actuator")
    with pytest.raises(SpecError, match=r"agents\[0\].controller.fmu: agents \[1, 2, 3, 4\] have a controller FMU in "
                                        "the loop, which the numpy engine cannot run"):
        check_engines(spec, {}, engine="numpy")
    # what steps the stimuli's u (an operating-point step, the absorbing calibration) has nothing to step here
    data = tomllib.loads(path.read_text())
    data["evaluation"]["residual_offset"] = "affine"
    absorbing = tmp_path / "absorbing.toml"
    absorbing.write_text(dumps_toml(data), encoding="utf-8")
    with pytest.raises(SpecError, match=r"evaluation.residual_offset: agents \[1, 2, 3, 4\] have a controller FMU in "
                                        "the loop, whose u the absorbing calibration cannot step"):
        check_engines(load_spec(absorbing).for_scenario("actuator"), {}, engine="fmpy")
    data["evaluation"]["residual_offset"] = "none"
    data["agents"][1]["u_step"] = {"time": 5.0, "u": [0.2]}
    stepped = tmp_path / "stepped.toml"
    stepped.write_text(dumps_toml(data), encoding="utf-8")
    with pytest.raises(SpecError, match=r"agents\[1\].u_step: the agent's u comes from its controller FMU"):
        load_spec(stepped)
