"""design.isolation = "auto": the per-agent choice among the structured, dc-ratio and L0 gains."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from masfdi.design import norms
from masfdi.design.synthesis import design_network, design_summary, load_design, save_design
from masfdi.model.spec import default_spec
from scipy.signal import cont2discrete, dlsim

from masfdi.evaluation.calibration import calibrate
from masfdi.design.auto_choice import CandidateScore, choose_auto, margin_utility, noise_sup
from masfdi.design.isolation_range import pulse_leak
from masfdi.design.structure import noise_level


def _independent_margins(model, L, faults, threshold, margin, step, window):
    """q per listed fault of (i, N_i): the DC detection side from a direct DC gain (no masfdi.design.norms), the
    leak side from a pulse response simulated with scipy.signal (no masfdi.runtime)."""
    A = model.A - L @ model.C
    Bf = model.Bf - L @ model.Df
    T0 = model.Df - model.C @ np.linalg.solve(A, Bf)
    sig = model.signature()
    free = threshold * math.sqrt(1.0 - 1.0 / margin ** 2)
    out = []
    for f in faults:
        if f.agent not in model.members:
            continue
        cols = model.fault_slice(f.agent)
        v = f.vector(cols.stop - cols.start)
        a = float(np.max(np.abs(v)))
        g = np.abs(T0[:, cols] @ (v / a))
        j = model.members.index(f.agent)
        det = 0.0
        for b, nb in enumerate(model.neighbors):
            gb = float(g[model.block_slice(nb)].max())
            if sig[b, j]:
                det = max(det, threshold / gb if gb > 0 else math.inf)
        off = np.repeat(~sig[:, j], model.ny)
        leak = 0.0
        if off.any():
            sysd = cont2discrete((A, (Bf[:, cols] @ (v / a))[:, None], model.C[off],
                                  (model.Df[off][:, cols] @ (v / a))[:, None]), step, method="zoh")
            steps = int(round((f.stop - f.start) / step))
            _, y, _ = dlsim(sysd[:4] + (step,), np.ones((steps, 1)))
            w = int(round(window / step))
            sq = np.vstack([np.zeros((w, y.shape[1])), np.square(y)])
            J = np.sqrt(np.array([sq[k + 1:k + w + 1].sum(axis=0) for k in range(steps)]) / w)
            leak = float(J.max()) if J.max() > 1e-9 * max(float(np.abs(y).max()), 1e-300) else 0.0
        out.append(min(a / det, math.inf if leak == 0.0 else free / (leak * a)))
    return out


def _auto(spec, scale=1.0):
    spec = replace(spec, design=replace(spec.design, isolation="auto"),
                   faults=tuple(replace(f, amplitude=tuple(scale * x for x in f.amplitude)) for f in spec.faults))
    return design_network(spec, max_iterations=2)


def _score(mode, score, margins=(2.0,)):
    return CandidateScore(mode, mode, 0.01, tuple(margins), score)


def test_margin_utility_saturates_in_headroom_units():
    assert margin_utility(1.0, 2.0) == 0.0
    assert margin_utility(2.0, 2.0) == pytest.approx(math.tanh(1.0))
    assert margin_utility(0.5, 2.0) == pytest.approx(-math.tanh(1.0))
    assert margin_utility(4.0, 2.0) == pytest.approx(math.tanh(2.0)) and margin_utility(4.0, 4.0) == pytest.approx(
        math.tanh(1.0))
    qs = [0.0, 1e-6, 0.3, 0.9, 1.1, 3.0, 50.0, math.inf]
    us = [margin_utility(q, 2.0) for q in qs]
    assert us == sorted(us) and us[0] == -1.0 and us[-1] == 1.0 and all(-1 <= u <= 1 for u in us)


def test_choose_auto_rule_on_scores():
    c = choose_auto([_score("structured", 0.4), _score("dc-ratio", 0.5), _score("L0", 0.7)])
    assert c.chosen == "L0" and c.reason.startswith("L0: the highest score (score 0.7,")
    c = choose_auto([_score("structured", 0.4), _score("dc-ratio", 0.9), _score("L0", 0.7)])
    assert c.chosen == "dc-ratio"
    # Equal scores: the earlier candidate (the structured gain first).
    c = choose_auto([_score("structured", 1.0), _score("dc-ratio", 1.0), _score("L0", 1.0)])
    assert c.chosen == "structured"
    c = choose_auto([_score("structured", 0.2), _score("dc-ratio", 0.6), _score("L0", 0.6)])
    assert c.chosen == "dc-ratio"
    assert "1 of 1 listed faults in range, q = [2]" in c.reason


@pytest.mark.slow
def test_noise_sup_predicts_the_calibration():
    """The local simulation of one neighbourhood against the calibration of the whole network."""
    d = design_network(default_spec().for_scenario("actuator"), max_iterations=0)
    spec = d.spec
    ev, sim, dist = spec.evaluation, spec.simulation, spec.disturbance
    cal = calibrate(d, 4, engine="batch", workers=1)   # the batched engine: the reference's maxima, at once
    calibrated = {i: v.max() for i, v in cal.maxima.items()}
    for a in d.agents:
        kw = dict(step=sim.step, window=ev.window, t_skip=ev.t_skip, run_length=sim.stop_time - ev.t_skip,
                  power=dist.power, correlation_time=dist.correlation_time)
        est = noise_sup(a.model, a.L, **kw)
        assert est == noise_sup(a.model, a.L, **kw)  # deterministic
        assert 0.8 < est / calibrated[a.model.agent] < 1.25, (a.model.agent, est, calibrated[a.model.agent])
        assert est > noise_level(a.model, a.L, dist.power, dist.correlation_time)  # a sup, not an RMS


def test_pulse_leak_is_zero_by_structure_and_at_least_the_dc_leak():
    spec = replace(default_spec().for_scenario("sensor"), design=replace(default_spec().design, isolation="structured"))
    d = design_network(spec, max_iterations=0)
    ev, sim = spec.evaluation, spec.simulation
    for a in d.agents:
        m = a.model
        for member in m.members:
            cols = m.fault_slice(member)
            v = np.ones(cols.stop - cols.start)
            kw = dict(duration=6.0, step=sim.step, window=ev.window)
            if a.isolation.structural_zero:
                assert pulse_leak(m, a.L, member, v, **kw) == 0.0
            # L0 leaks; a long pulse's windowed RMS settles at the DC leak, so its peak is at least that.
            sig = m.signature()[:, m.members.index(member)]
            dc = np.abs(norms.dc_gain(m, a.L0)[:, cols] @ v)
            off_dc = max((float(dc[m.block_slice(nb)].max()) for b, nb in enumerate(m.neighbors) if not sig[b]),
                         default=0.0)
            assert pulse_leak(m, a.L0, member, v, **{**kw, "duration": 60.0}) >= 0.999 * off_dc


@pytest.mark.slow
def test_auto_picks_l0_for_small_faults_and_the_structured_gain_for_large_ones():
    spec = default_spec().for_scenario("actuator")
    chosen = {}
    for scale in (0.25, 10.0):
        d = _auto(spec, scale)
        chosen[scale] = []
        for a in d.agents:
            choice = a.isolation.choice
            assert [s.mode for s in choice.candidates] == ["structured", "dc-ratio", "L0"]
            gains = {"L0": a.L0, a.isolation.choice.chosen: a.L}
            for s in choice.candidates:
                if s.mode in gains:  # the margins of the delivered gains, recomputed independently
                    q = _independent_margins(a.model, gains[s.mode], d.spec.faults, s.threshold_estimate,
                                             spec.evaluation.threshold_margin, spec.simulation.step,
                                             spec.evaluation.window)
                    np.testing.assert_allclose(s.margins, q, rtol=1e-6)
                    assert s.score == pytest.approx(np.mean([margin_utility(x, spec.design.headroom) for x in q]))
            best = max(s.score for s in choice.candidates)
            winner = next(s for s in choice.candidates if s.score >= best - 1e-9)
            assert choice.chosen == winner.mode
            if choice.chosen == "L0":
                np.testing.assert_array_equal(a.L, a.L0)
                assert a.isolation.mode == "L0" and not a.isolation.structural_zero
            if choice.chosen == "structured":
                assert a.isolation.structural_zero and a.isolation.max_off_dc < 1e-9
            chosen[scale].append(choice.chosen)
    # Small faults: L0 is the most sensitive for most agents; ten times larger ones leak through L0's full gain.
    assert chosen[0.25].count("L0") >= 2
    assert "L0" not in chosen[10.0] and chosen[10.0].count("structured") >= 3


@pytest.mark.slow
def test_auto_choice_is_in_json_and_design_file(tmp_path):
    d = _auto(default_spec().for_scenario("actuator"))
    js = design_summary(d)["agents"][0]["isolation"]
    assert {"mode", "structural_zero", "max_off_signature_dc", "off_signature"} <= set(js)
    assert js["auto"]["chosen"] == d.agents[0].isolation.choice.chosen
    assert js["auto"]["reason"] == d.agents[0].isolation.choice.reason
    assert [c["mode"] for c in js["auto"]["candidates"]] == ["structured", "dc-ratio", "L0"]
    back = load_design(save_design(d, tmp_path / "d.json"))
    assert design_summary(back)["agents"][0]["isolation"] == js


def test_auto_without_listed_faults_keeps_the_structured_gain():
    spec = default_spec().for_scenario("sensor")
    d = design_network(replace(spec, faults=(), design=replace(spec.design, isolation="auto")), max_iterations=1)
    s = design_network(replace(spec, faults=(), design=replace(spec.design, isolation="structured")),
                       max_iterations=1)
    for a, b in zip(d.agents, s.agents):
        np.testing.assert_array_equal(a.L, b.L)
        assert a.isolation.choice.chosen == "structured" and "no listed fault" in a.isolation.choice.reason


def test_design_file_with_an_auto_record_of_the_earlier_rule_still_loads(tmp_path):
    d = _auto(default_spec().for_scenario("actuator"))
    path = save_design(d, tmp_path / "d.json")
    data = json.loads(path.read_text())
    for entry in data["agents"]:
        entry["isolation"]["auto"]["candidates"] = [
            {"mode": "structured", "gain_mode": "structured", "noise_estimate": 0.01, "max_detect_ratio": 0.2,
             "min_leak_ratio": None, "leak_safe": True}]
    path.write_text(json.dumps(data))
    back = load_design(path)
    for a, b in zip(d.agents, back.agents):
        assert b.isolation.choice.chosen == a.isolation.choice.chosen and b.isolation.choice.candidates == ()
        np.testing.assert_array_equal(a.L, b.L)
