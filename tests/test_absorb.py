"""Residuals that absorb model error (masfdi.evaluation.absorb, issue 29 items 2(a) and 2(c)).

* the offset model fitted on one perturbed-plant run predicts the fault-free residual of another run of a
  different schedule (noise-free, so what is left is the model's error alone);
* a fault-free operating-point step on perturbed plants does not alarm with the calibrated offset model and
  adaptive threshold, whose thresholds are far below the plain calibration's;
* the pythonfmu observer, the native C observer and the numpy reference give the same residuals, J, flags
  and decisions with an offset model, an adaptive threshold and a u step set;
* the spec's options are refused in one line when bad; the batched engine refuses them in one line.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from masfdi.engines.registry import cosimulate
from masfdi.errors import SpecError
from masfdi.evaluation import absorb
from masfdi.evaluation.calibration import calibrate
from masfdi.model.spec import default_spec, parse_spec, spec_to_dict
from masfdi.network import component_name, run_parameters

STOP = 12.0


def perturbed(spec, error=0.1, seed=3):
    """Every agent's A, B, C with each entry off by +-error (seeded), A kept stable."""
    rng = np.random.default_rng(seed)
    agents = []
    for a in spec.agents:
        while True:
            A = a.A * (1 + error * rng.choice([-1.0, 1.0], a.A.shape))
            if np.linalg.eigvals(A).real.max() < 0:
                break
        agents.append(replace(a, A=A, B=a.B * (1 + error * rng.choice([-1.0, 1.0], a.B.shape)),
                              C=a.C * (1 + error * rng.choice([-1.0, 1.0], a.C.shape))))
    return replace(spec, agents=tuple(agents))


def with_spec(design, evaluation=None, stop=STOP, power=None, u_step=None):
    spec = design.spec
    spec = replace(spec, simulation=replace(spec.simulation, stop_time=stop),
                   evaluation=replace(spec.evaluation, **(evaluation or {})),
                   faults=tuple(f for f in spec.faults if f.start < stop))
    if power is not None:
        spec = replace(spec, disturbance=replace(spec.disturbance, power=power))
    if u_step is not None:
        spec = replace(spec, agents=tuple(replace(a, u_step=(u_step[0], u_step[1] * a.u)) for a in spec.agents))
    return replace(design, spec=spec)


def residual_runs(design, seeds):
    models = [a.model for a in design.agents]
    out = []
    for s in seeds:
        res = cosimulate("numpy", design=design, record=absorb.record(models),
                         parameters=run_parameters(design, seed=s, thresholds=None, faults=False))
        out.append(absorb.residuals(res, models, design.spec.simulation.step))
    return out


@pytest.mark.slow
def test_offset_model_predicts_the_fault_free_residual_of_a_perturbed_plant(paper_design):
    """Fitted on a stepped run, the offset model predicts the residual of a run stepped elsewhere to 10 % of
    its deterministic part: the residual's own measured maximum against the prediction's error."""
    # 24 s: each agent's calibration step has 3 s to settle before the next one's
    design = with_spec(paper_design("actuator"), {"residual_offset": "affine"}, stop=24.0, power=0.0)
    plant = replace(design, spec=perturbed(design.spec))
    stepped = absorb.calibration_design(plant)
    fitted = absorb.Fitted(stepped, residual_runs(stepped, [1]))
    other = with_spec(plant, {"residual_offset": "affine"}, stop=24.0, power=0.0, u_step=(9.3, 1.4))  # elsewhere, up
    r = residual_runs(other, [2])[0]
    h, k0 = other.spec.simulation.step, fitted.armed_from
    for ad in other.agents:
        m = ad.model
        phi = absorb.regressors(m, absorb.inputs(other.spec, m, len(r[m.agent])), h)
        measured = r[m.agent][k0:]
        predicted = phi[k0:] @ fitted.offsets[m.agent].T
        scale = np.abs(measured).max()
        assert scale > 1e-3   # model error leaves a residual to predict
        assert np.abs(measured - predicted).max() <= 0.1 * scale, m.agent


@pytest.mark.slow
def test_a_fault_free_operating_point_step_does_not_alarm(paper_design):
    """Perturbed plants (10 %), offset model and adaptive threshold calibrated on 2 runs: a fault-free run whose
    operating input steps to 1.4 u raises no flag after t_skip, at thresholds below the plain calibration's."""
    both = {"residual_offset": "affine", "adaptive_threshold": True}
    design = with_spec(paper_design("actuator"), both, stop=14.0)
    plant = replace(design, spec=perturbed(design.spec))
    cal = calibrate(plant, 2, engine="numpy", workers=1)
    plain = calibrate(with_spec(plant, {"residual_offset": "none", "adaptive_threshold": False}, stop=14.0), 2,
                      engine="numpy", workers=1)
    assert all(cal.thresholds[i] < 0.5 * plain.thresholds[i] for i in plant.spec.ids)
    run = with_spec(replace(plant, offsets=cal.offsets, slopes=cal.slopes), both, stop=14.0, u_step=(9.0, 1.4))
    res = cosimulate("numpy", design=run, parameters=run_parameters(run, seed=77, thresholds=cal.thresholds,
                                                                     faults=False))
    armed = res.time > run.spec.evaluation.t_skip + run.spec.simulation.step
    for i in run.spec.ids:
        m = run.agent(i).model
        assert not res.block(component_name(i, "observer"), "flag", m.nz)[armed].any(), i


@pytest.mark.slow
def test_pythonfmu_native_and_numpy_agree_with_offsets_slopes_and_a_step(tmp_path, paper_design):
    """Under the explain rule, whose tie-break reads each block's margin over its threshold: the margins must
    take the adaptive part of the threshold in every backend (the pythonfmu and numpy observers once did not)."""
    from native_support import need_compiler
    from masfdi.build_fmus.builder import build_network
    need_compiler()
    design = with_spec(paper_design("actuator"), evaluation={"decision_rule": "explain"}, stop=3.0, u_step=(1.5, 2.0))
    rng = np.random.default_rng(5)
    offsets = {ad.model.agent: 0.01 * rng.standard_normal((ad.model.nz, ad.model.n + sum(ad.model.input_sizes) + 1))
               for ad in design.agents}
    design = replace(design, offsets=offsets, slopes={1: 0.004, 3: 0.002},
                     spec=replace(design.spec, evaluation=replace(design.spec.evaluation, t_skip=1.0)))
    thresholds = {1: 0.01, 2: 0.012, 3: 0.011, 4: 0.009}
    params = run_parameters(design, seed=4, thresholds=thresholds)
    runs = {"numpy": cosimulate("numpy", design=design, parameters=params)}
    for backend in ("pythonfmu", "native"):
        runs[backend] = cosimulate("fmpy", network_dir=build_network(design, tmp_path / backend, backend=backend),
                                   parameters=params)
    ref = runs["numpy"]
    flags = 0
    for i in design.spec.ids:
        m = design.agent(i).model
        for name, size in (("r", m.nz), ("J", m.nz), ("flag", m.nz), ("decision", None)):
            want = ref.block(component_name(i, "observer"), name, size) if size else \
                ref.signals[f"{component_name(i, 'observer')}.decision"]
            for backend in ("pythonfmu", "native"):
                got = runs[backend].block(component_name(i, "observer"), name, size) if size else \
                    runs[backend].signals[f"{component_name(i, 'observer')}.decision"]
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()),
                                           err_msg=f"{backend} agent {i} {name}")
        flags += int(ref.block(component_name(i, "observer"), "flag", m.nz).sum())
    assert flags > 0   # the comparison saw flags raised, so the thresholds' adaptive part was exercised
    assert any(ref.signals[f"{component_name(i, 'observer')}.decision"].any() for i in design.spec.ids)
    u = ref.block(component_name(1, "stimulus"), "u", 1)[:, 0]
    assert set(np.round(u, 12)) >= {0.1, 0.2}   # the step happened


def _paper(**evaluation):
    data = spec_to_dict(default_spec())
    data["evaluation"].update(evaluation)
    if "threshold_rule" in evaluation:
        data["evaluation"].pop("threshold_margin")
    return data


@pytest.mark.parametrize("evaluation, field, problem", [
    ({"residual_offset": "quadratic"}, "evaluation.residual_offset", "unknown offset model"),
    ({"adaptive_threshold": 1}, "evaluation.adaptive_threshold", "must be true or false"),
    ({"calibration_level": 0.5}, "evaluation.calibration_level", "only meaningful with"),
    ({"residual_offset": "affine", "calibration_level": 1.0}, "evaluation.calibration_level", "must differ from 1"),
    ({"adaptive_threshold": True, "threshold_rule": "gev", "false_alarm_rate": 0.01}, "evaluation.adaptive_threshold",
     "takes threshold_rule 'margin' only"),
])
def test_bad_options_are_refused_in_one_line(evaluation, field, problem):
    with pytest.raises(SpecError) as err:
        parse_spec(_paper(**evaluation), "net.toml")
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"net.toml: {field}: ") and problem in text


def test_bad_u_step_is_refused_and_a_good_one_round_trips():
    data = _paper()
    data["agents"][0]["u_step"] = {"time": -2.0, "u": [0.2]}
    with pytest.raises(SpecError, match=r"^net.toml: agents\[0\].u_step.time: must be > 0"):
        parse_spec(data, "net.toml")
    data["agents"][0]["u_step"] = {"time": 40.0, "u": [0.2, 0.1]}
    with pytest.raises(SpecError, match=r"^net.toml: agents\[0\].u_step.u: expected 1 entries"):
        parse_spec(data, "net.toml")
    data["agents"][0]["u_step"] = {"time": 40.0, "u": [0.2]}
    data["evaluation"].update(residual_offset="affine", adaptive_threshold=True, calibration_level=0.7)
    spec = parse_spec(data, "net.toml")
    again = spec_to_dict(spec)
    assert again["agents"][0]["u_step"] == {"time": 40.0, "u": [0.2]}
    assert spec_to_dict(parse_spec(again, "net.toml")) == again
    # the paper network states none of the options: its spec dump is what it was
    assert not {"residual_offset", "adaptive_threshold", "calibration_level"} & set(spec_to_dict(default_spec())["evaluation"])
    assert "u_step" not in spec_to_dict(default_spec())["agents"][0]


def test_auto_is_the_offset_model_on_plant_fmus_and_none_with_controllers_or_masfdi_plants():
    """residual_offset = "auto" (the default): affine on a plant FMU of the user's; none with controllers in the
    loop, with the reason report.json and the console give; none on the paper network, which reports nothing
    new. Stated values keep their meaning, and the spec writer keeps "auto" (not what it resolved to)."""
    from test_controllers import statespace_controller
    from test_external_plants import PAPER, statespace_agent
    data = json.loads(json.dumps(PAPER))
    data["agents"][0] = statespace_agent(data["agents"][0], "StateSpace.fmu")
    spec = parse_spec(data, "net.toml")
    assert spec.evaluation.residual_offset == "auto" and spec.offset_model == "affine" and absorb.absorbing(spec)
    assert absorb.offset_resolution(spec) == {"offset_model": {"setting": "auto", "resolved": "affine"}}
    assert absorb.offset_note(spec) is None
    assert "residual_offset" not in spec_to_dict(spec)["evaluation"]   # written back as it was given: "auto"
    assert parse_spec(spec_to_dict(spec), "net.toml").offset_model == "affine"
    for stated in ("none", "affine"):
        given = parse_spec({**data, "evaluation": {**data["evaluation"], "residual_offset": stated}}, "net.toml")
        assert given.offset_model == stated and absorb.offset_resolution(given) == {}
        assert spec_to_dict(given)["evaluation"]["residual_offset"] == stated
    looped = json.loads(json.dumps(data))
    looped["agents"][0]["controller"] = statespace_controller(1)
    spec = parse_spec(looped, "net.toml")
    assert spec.offset_model == "none" and not absorb.absorbing(spec)
    why = "controllers in the loop (agents [1])"
    assert absorb.offset_resolution(spec) == {"offset_model": {"setting": "auto", "resolved": "none", "reason": why}}
    assert absorb.offset_note(spec).startswith(f"masfdi: note: net.toml: evaluation.residual_offset: 'auto' is "
                                               f"'none' here ({why}), so the thresholds cover")
    paper = default_spec()
    assert paper.offset_model == "none" and absorb.offset_resolution(paper) == {} and absorb.offset_note(paper) is None
    with pytest.raises(SpecError, match=r"^net.toml: evaluation.calibration_level: only meaningful .* 'auto' is "
                                        r"'none' here \(controllers in the loop \(agents \[1\]\)\)$"):
        parse_spec({**looped, "evaluation": {**looped["evaluation"], "calibration_level": 0.7}}, "net.toml")


def test_the_batched_engine_refuses_in_one_line(paper_design):
    from masfdi.engines.batch import unsupported
    design = with_spec(paper_design("actuator"), {"residual_offset": "affine"})
    assert "no offset model" in unsupported(design)
    assert "u_step" in unsupported(with_spec(paper_design("actuator"), u_step=(5.0, 2.0)))
    assert unsupported(paper_design("actuator")) is None


@pytest.mark.slow
def test_masfdi_run_on_perturbed_plant_fmus_reports_the_absorbing_calibration_and_isolates(plant_fmu, tmp_path,
                                                                                           paper_design):
    """Every agent's plant the Reference StateSpace with its matrices 10 % off and every operating input stepping
    to 1.5 u at 11.5 s (between two faults): the plain calibration's thresholds cover the model error and lose
    faults; with the offset model ("auto", the default) the run isolates every fault, no fault-free
    validation run (stepping too) alarms, and report.json says what was fitted."""
    from test_external_plants import short_paper, statespace_agent, write_spec
    from masfdi.jobs.workflow import run_scenario
    from masfdi.model.spec import load_spec

    (tmp_path / "plants").mkdir()
    fmu = tmp_path / "plants" / "StateSpace.fmu"
    fmu.write_bytes(plant_fmu("StateSpace").read_bytes())
    data = short_paper()
    # faults 5 s apart: thresholds near the exact model's see the tail of one fault's residual for seconds
    data["simulation"]["stop_time"] = 28.0
    for k, f in enumerate(data["faults"]):
        f["start"], f["stop"] = (float(7 * (k % 3 + 1)), float(7 * (k % 3 + 1) + 2))
    for a in data["agents"]:
        rng = np.random.default_rng([a["id"], 100])
        a.update(statespace_agent(a, "plants/StateSpace.fmu"))
        start = a["plant"]["start"]
        off = lambda M: np.array(M) * (1 + 0.1 * rng.choice([-1.0, 1.0], np.shape(M)))  # noqa: E731
        while True:
            A = off(start["A"])
            if np.linalg.eigvals(A).real.max() < 0:
                break
        start.update(A=A.tolist(), B=off(start["B"]).tolist(), C=off(start["C"]).tolist())
        a["plant"]["tolerance"] = a["plant"]["warn"] = 100.0   # the model error is the point
        a["u_step"] = {"time": 11.5, "u": [1.5 * v for v in a["u"]]}
    # native stimuli and observers beside the plant FMUs (the offset model and the step in C, the same as
    # pythonfmu's: test_pythonfmu_native_and_numpy_agree_with_offsets_slopes_and_a_step): a third of the time
    data["evaluation"]["residual_offset"] = "none"   # stated: the default "auto" is the offset model on plant FMUs
    plain = run_scenario(load_spec(write_spec(tmp_path, data, "plain.toml")), "actuator", tmp_path / "plain",
                         seeds=3, plots=False, backend="native")
    del data["evaluation"]["residual_offset"]   # "auto": the offset model, as report.json says
    r = run_scenario(load_spec(write_spec(tmp_path, data, "absorb.toml")), "actuator", tmp_path / "absorb",
                     seeds=3, plots=False, backend="native")
    assert not plain["all_isolated"] and "absorb" not in plain
    assert r["all_isolated"], r["not_isolated"]
    assert r["false_alarm_runs"] == {"1": 0, "2": 0, "3": 0, "4": 0}
    written = json.loads((tmp_path / "absorb" / "report.json").read_text())
    assert written["offset_model"] == {"setting": "auto", "resolved": "affine"} and "offset_model" not in plain
    entry = written["absorb"]
    assert entry["residual_offset"] == "affine" and entry["adaptive_threshold"] is False
    for i in ("1", "2", "3", "4"):
        m = paper_design("actuator").agent(int(i)).model
        K = np.array(entry["offset_gain"][i])
        assert K.shape == (m.nz, m.n + sum(m.input_sizes) + 1) and np.abs(K).max() > 0
        assert entry["thresholds_at_operating_input"][i] >= r["thresholds"][i]
        assert r["thresholds"][i] < plain["thresholds"][i]


def test_a_campaign_refuses_given_thresholds_with_an_absorbing_spec(tmp_path, paper_design):
    """Thresholds from elsewhere come with no offset model or slope: refused in one line before any work."""
    from masfdi.campaign.runner import run_campaign
    from masfdi.errors import CampaignError
    design = with_spec(paper_design("actuator"), {"residual_offset": "affine"})
    with pytest.raises(CampaignError) as err:
        run_campaign(design.spec, tmp_path / "c", seeds=1, engine="numpy", design=design,
                     thresholds={i: 0.05 for i in design.spec.ids}, thresholds_source="th.json")
    text = str(err.value)
    assert "\n" not in text and text.startswith("th.json: thresholds: given thresholds have no offset model")
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").iterdir())


def test_the_summary_points_to_the_offset_model_where_model_error_costs_isolation():
    from masfdi.report.summary import model_error_hint
    base = {"external_plants": {"1": {}, "2": {}}, "not_isolated": [{"agent": 1}, {"agent": 2}],
            "fault_free_J_vs_design_model": {"agents": {"1": {"ratio": 8.2}, "2": {"ratio": 1.1}}}}
    hint = model_error_hint(base)
    assert hint.startswith("model error: agent 1's fault-free J is 8.2x the design model's") and \
        "2 (agent, episode) pairs are not isolated" in hint and 'residual_offset = "affine"' in hint
    assert model_error_hint({**base, "absorb": {"residual_offset": "affine"}}) is None   # already absorbing
    assert model_error_hint({**base, "not_isolated": []}) is None                          # nothing to remedy
    assert model_error_hint({**base, "controllers": {"1": {}}}) is None                    # it refuses controllers
    two = {**base, "fault_free_J_vs_design_model": {"agents": {"1": {"ratio": 8.2}, "2": {"ratio": 2.04}}}}
    assert model_error_hint(two).startswith("model error: agents 1, 2's fault-free J is 2.0-8.2x")
    low = {**base, "fault_free_J_vs_design_model": {"agents": {"1": {"ratio": 1.9}, "2": {"ratio": None}}}}
    assert model_error_hint(low) is None   # the thresholds do not mostly cover model error: another cause
    assert model_error_hint({k: v for k, v in base.items() if k != "external_plants"}) is None


def test_thresholds_from_a_run_that_absorbed_are_refused_in_one_line(tmp_path):
    """Its J_th are of the residual with the offset model removed; a network built from them alone would lack it."""
    from masfdi.errors import ReportError
    from masfdi.jobs.workflow import thresholds_from_report
    report = {"scenario": "actuator", "thresholds": {"1": 0.02, "2": 0.02},
              "absorb": {"residual_offset": "affine", "offset_gain": {"1": [[0.1]], "2": [[0.2]]}}}
    path = tmp_path / "report.json"
    path.write_text(json.dumps([report]), encoding="utf-8")
    with pytest.raises(ReportError) as err:
        thresholds_from_report(path, "actuator", (1, 2))
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"{path}: [0].absorb: the run calibrated an offset model")
    path.write_text(json.dumps([{k: v for k, v in report.items() if k != "absorb"}]), encoding="utf-8")
    assert thresholds_from_report(path, "actuator", (1, 2)) == {1: 0.02, 2: 0.02}
