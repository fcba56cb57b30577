"""Model error measured by the plant check ([agents.uncertainty] from = "plant check") and given as a set of models
([agents.uncertainty] models): the spec fields, the check's steady-state measurements against a saturating plant
worked out by hand, the prediction from measurements against a simulated perturbed network (calibrated and run
on it), and the model set's prediction against the measured one."""
from __future__ import annotations

import json
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from masfdi.campaign.runner import run_campaign
from masfdi.design.uncertainty import MeasuredPlant, measured_offsets, measured_report, steady_output
from masfdi.model.spec import SpecError, default_spec, dumps_toml, load_spec, parse_spec, spec_to_dict
from masfdi.report.html import _model_error
from masfdi.report.summary import print_model_error

from test_external_plants import PAPER, one_agent, sat_plant, statespace_agent, write_spec
from test_uncertainty import _loop_offset


def test_spec_field_round_trips_and_bad_values_are_one_line(plant_fmu, tmp_path):
    path = one_agent(tmp_path, plant_fmu("SatPlant"), sat_plant(PAPER["agents"][0], 0.08, tolerance=5.0),
                     uncertainty={"from": "plant check"})
    spec = load_spec(path)
    assert [a.uncertainty_from for a in spec.agents] == ["plant check", None, None, None]
    assert spec.agents[0].uncertainty is None
    assert spec_to_dict(spec)["agents"][0]["uncertainty"] == {"from": "plant check"}
    data = tomllib.loads(path.read_text())
    for value, agent, message in [
            ({"from": "bench"}, 0, "agents\\[0\\].uncertainty.from: must be one of 'plant check', got 'bench'"),
            ({"from": "plant check", "relative": 0.1}, 0, "agents\\[0\\].uncertainty.from: given with relative"),
            ({"from": "plant check"}, 1, "agents\\[1\\].uncertainty.from: .* the agent has none"),
            ({}, 0, "agents\\[0\\].uncertainty.relative: missing: give relative = .* from = .* or models")]:
        trial = json.loads(json.dumps(data))
        trial["agents"][agent]["uncertainty"] = value
        with pytest.raises(SpecError, match=message):
            parse_spec(trial, str(path))
    trial = json.loads(json.dumps(data))
    trial["agents"][2]["uncertainty"] = {"relative": 0.1}
    with pytest.raises(SpecError, match="agents\\[2\\].uncertainty.relative: agents\\[0\\] gives from and this agent "
                                        "relative"):
        parse_spec(trial, str(path))


def test_plant_check_measures_the_saturated_operating_point_and_the_clipped_fault(plant_fmu, tmp_path):
    """Agent 1 (u = 0.1) on SatPlant clipping at 0.08; its listed actuator fault is -0.25. At steady state the
    plant's output is G u_clipped with G = -C A⁻¹ B, so the measured offset is G (0.08 - 0.1) and the fault's
    response G (-0.08 - 0.08) (the fault drives u to -0.15, clipped at -0.08), not the model's G (-0.25)."""
    from masfdi.plants.check import plant_check
    from masfdi.plants.mapping import resolve_plants
    path = one_agent(tmp_path, plant_fmu("SatPlant"), sat_plant(PAPER["agents"][0], 0.08, tolerance=5.0),
                     uncertainty={"from": "plant check"})
    spec = load_spec(path).for_scenario("actuator")
    checks = plant_check(spec, resolve_plants(spec))
    a = spec.agent(1)
    G = -a.C @ np.linalg.solve(a.A, a.B[:, 0])
    st = checks[1].to_json()["steady_state"]
    assert np.allclose(st["output_offset"], G * (0.08 - 0.1), rtol=1e-3, atol=1e-6)
    (fault,) = st["faults"]
    assert spec.faults[fault["fault"]].agent == 1 and fault["amplitude"] == [-0.25]
    assert np.allclose(fault["response"], G * (-0.16), rtol=1e-3, atol=1e-6)
    assert np.allclose(fault["model_response"], G * (-0.25), rtol=1e-3, atol=1e-6)
    assert len(checks[1].pairs) == 3 * 2   # the per-channel comparison is the check's as before


@pytest.fixture(scope="module")
def perturbed(paper_design):
    """The paper network (actuator) on plants with every entry of A, B, C off by ±10 % (seeded signs, B_f = B),
    and what the plant check would measure on them: each plant's steady-state output mismatch at the operating
    point and its steady-state response to each of its listed faults; and the prediction from those."""
    design = paper_design("actuator")
    spec = design.spec
    rng = np.random.default_rng(7)
    agents, measured = [], {}
    for a in spec.agents:
        def draw(m):
            return m * (1 + 0.1 * rng.choice([-1.0, 1.0], size=m.shape))
        A, B, C = draw(a.A), draw(a.B), draw(a.C)
        while np.linalg.eigvals(A).real.max() >= 0:
            A = draw(a.A)
        b = replace(a, A=A, B=B, C=C, Bf=B)
        agents.append(b)
        D = np.zeros((a.ny, a.nu))
        measured[a.id] = MeasuredPlant(steady_output(A, B, C, D, a.u) - steady_output(a.A, a.B, a.C, D, a.u),
                                       {n: steady_output(A, B, C, a.Df, f.vector(a.nf))
                                        for n, f in enumerate(spec.faults) if f.agent == a.id})
    return design, replace(spec, agents=tuple(agents)), measured, measured_report(design, measured, runs=3)


def test_measured_prediction_agrees_with_the_perturbed_plants_run(perturbed, tmp_path):
    """The offsets equal the closed loop's own steady state on those plants; calibrated and run on them (batched
    engine, 3 seeds), the thresholds are the predicted floors to within 15 % and every (fault, agent) pair is
    isolated in all seeds or in none, as predicted."""
    design, plants, measured, rep = perturbed
    for ad in design.agents:
        loop = _loop_offset(ad.model, ad.L, design.spec, {j: {k: getattr(plants.agent(j), k) for k in "ABC"}
                                                          for j in ad.model.members})
        assert np.allclose(measured_offsets(design.spec, ad.model, ad.L, measured), loop, rtol=1e-9, atol=1e-12)
    res = run_campaign(plants, tmp_path / "c", scenario="actuator", seeds=3, amplitudes=(1.0,), engine="batch",
                       plots=False, design=replace(design, spec=plants), workers=1)
    s = res.summary
    for i, a in rep["agents"].items():
        assert a["measured"]["threshold_floor"] == pytest.approx(s["thresholds"][i], rel=0.15)
    label = {f.agent: f"f{n + 1}" for n, f in enumerate(design.spec.faults)}
    outcome = {(p["fault_agent"], p["agent"]): p["measured"]["in_range"] for p in rep["pairs"]}
    assert 0 < sum(outcome.values()) < len(outcome)   # the perturbation loses some pairs and keeps others
    for (f, i), predicted in outcome.items():
        share = s["isolated"]["per_fault"][label[f]][str(i)]
        assert share["count"] == (share["of"] if predicted else 0), (f, i)


def test_measured_prediction_in_the_summary_and_the_page(perturbed, capsys):
    rep = json.loads(json.dumps(perturbed[3]))
    rep["agents"]["1"]["calibrated_threshold"] = 0.1
    print_model_error(rep)
    out = capsys.readouterr().out
    kept = sum(p["measured"]["in_range"] for p in rep["pairs"])
    assert f"predicted isolated on the measured plants: {kept} of {len(rep['pairs'])}" in out
    assert 'from = "plant check"' in out and "agent 1 " in out
    page = _model_error({"scenario": "actuator", "model_error": rep})
    assert "Model error measured by the plant check" in page and page.count("<tr>") == 1 + 4 + 1 + len(rep["pairs"])
    assert len(rep["warnings"]) == len(rep["pairs"]) - kept


def test_an_agent_without_listed_faults_still_measures_its_offset(plant_fmu, tmp_path):
    """Agent 2 has no listed fault, but its neighbours' residuals see its mismatch: on StateSpace with B off
    by +10 % its offset is 0.1 x the model's steady output, and no fault run is added."""
    from masfdi.plants.check import plant_check
    from masfdi.plants.mapping import resolve_plants
    import shutil
    shutil.copy(plant_fmu("StateSpace"), tmp_path / "StateSpace.fmu")
    data = json.loads(json.dumps(PAPER))
    a = statespace_agent(data["agents"][1], "StateSpace.fmu")
    a["plant"]["start"]["B"] = (np.array(a["plant"]["start"]["B"]) * [1.1, 1.0]).tolist()
    a["plant"]["tolerance"] = a["plant"]["warn"] = 1.0
    a["uncertainty"] = {"from": "plant check"}
    data["agents"][1] = a
    spec = load_spec(write_spec(tmp_path, data)).for_scenario("actuator")
    st = plant_check(spec, resolve_plants(spec))[2].steady
    b = spec.agent(2)
    assert st["faults"] == []
    assert np.allclose(st["output_offset"], 0.1 * steady_output(b.A, b.B, b.C, np.zeros((2, 1)), b.u), rtol=1e-2)


# ---------------------------------------------------------------------------- a set of models

def _with_models(spec, models: dict[int, list[dict]]):
    return replace(spec, agents=tuple(replace(a, uncertainty_models=tuple(models.get(a.id, ()))) for a in spec.agents))


def test_model_set_of_the_true_plants_predicts_as_their_measurement(perturbed):
    """Given each perturbed plant as its agent's only model, the model set's prediction is the measured one (one
    combination: the same offsets, floors and ranges); with the design model added as a second model per agent
    the floors do not fall, and a pair isolated for every combination is isolated for each all-one-model
    network."""
    from masfdi.design.uncertainty import model_set_report
    design, plants, _, rep = perturbed
    true = {a.id: [{k: getattr(a, k) for k in ("A", "B", "C", "Bf")}] for a in plants.agents}
    one = model_set_report(replace(design, spec=_with_models(design.spec, true)), runs=3)
    assert one["source"] == "model set"
    for i, a in one["agents"].items():
        assert np.allclose(a["model_set"]["offsets"], rep["agents"][i]["measured"]["offsets"], rtol=1e-9, atol=1e-12)
        assert a["model_set"]["threshold_floor"] == pytest.approx(rep["agents"][i]["measured"]["threshold_floor"], rel=1e-12)
    for p, q in zip(one["pairs"], rep["pairs"]):
        assert p["model_set"]["in_range"] == q["measured"]["in_range"]
        ends = [[np.inf if x is None else x for x in r["intervals"] for x in x] for r in (p["model_set"], q["measured"])]
        assert np.allclose(*ends, rtol=1e-9)
    nominal = {a.id: {k: getattr(a, k) for k in ("A", "B", "C", "Bf")} for a in design.spec.agents}
    both = model_set_report(replace(design, spec=_with_models(design.spec, {i: [*true[i], nominal[i]] for i in true})),
                            runs=3)
    exact = model_set_report(replace(design, spec=_with_models(design.spec, {i: [nominal[i]] for i in true})), runs=3)
    for i, a in both["agents"].items():
        assert a["model_set"]["threshold_floor"] >= max(one["agents"][i]["model_set"]["threshold_floor"],
                                                        exact["agents"][i]["model_set"]["threshold_floor"]) - 1e-12
    for b, p, q in zip(both["pairs"], one["pairs"], exact["pairs"]):
        assert not b["model_set"]["in_range"] or (p["model_set"]["in_range"] and q["model_set"]["in_range"])
    assert all(q["model_set"]["in_range"] for q in exact["pairs"])   # the design model: every listed fault
    assert len(both["warnings"]) == sum(not p["model_set"]["in_range"] for p in both["pairs"])


def test_model_set_in_the_spec_round_trips_and_bad_tables_are_one_line():
    data = spec_to_dict(default_spec())
    A2 = [[-2.2, 0.0], [0.0, -10.0]]
    data["agents"][1]["uncertainty"] = {"models": [{"A": A2}, {"B": [[0.9], [0.1]], "C": [[1.0, 0.0], [0.0, 0.12]]}]}
    spec = parse_spec(tomllib.loads(dumps_toml(data)), "net.toml")
    models = spec.agent(2).uncertainty_models
    assert len(models) == 2 and models[0]["A"].tolist() == A2 and models[0]["B"].tolist() == spec.agent(2).B.tolist()
    assert spec_to_dict(spec)["agents"][1]["uncertainty"]["models"][1]["C"] == [[1.0, 0.0], [0.0, 0.12]]
    for value, agent, message in [
            ({"models": [{"A": [[-1.0, 0.0]]}]}, 1, "agents\\[1\\].uncertainty.models\\[0\\].A: expected shape 2x2"),
            ({"models": [{"A": [[0.5, 0.0], [0.0, -1.0]]}]}, 1, "agents\\[1\\].uncertainty.models\\[0\\].A: is not stable"),
            ({"models": [{}]}, 1, "agents\\[1\\].uncertainty.models\\[0\\].A: missing: give at least one"),
            ({"models": [{"D": [[1.0]]}]}, 1, "agents\\[1\\].uncertainty.models\\[0\\].D: unknown field"),
            ({"models": []}, 1, "agents\\[1\\].uncertainty.models: must be a non-empty array of tables"),
            ({"models": [{"A": A2}], "relative": 0.1}, 1, "agents\\[1\\].uncertainty.models: given with relative")]:
        trial = json.loads(json.dumps(data))
        trial["agents"][agent]["uncertainty"] = value
        with pytest.raises(SpecError, match=message):
            parse_spec(trial, "net.toml")
    trial = json.loads(json.dumps(data))
    trial["agents"][3]["uncertainty"] = {"relative": 0.1}
    with pytest.raises(SpecError, match="agents\\[3\\].uncertainty.relative: agents\\[1\\] gives models and this agent "
                                        "relative"):
        parse_spec(trial, "net.toml")
