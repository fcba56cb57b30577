"""design.isolation = "auto": the per-agent choice among the structured, dc-ratio and L0 gains."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import solve_continuous_lyapunov

from masfdi.design import design_network, design_summary, load_design, save_design
from masfdi.spec import default_spec
from masfdi.structure import CandidateScore, choose_auto


def _independent_ratios(model, L, faults, headroom, power, tc):
    """(max a_detect/a, min a_leak/(headroom a)) from a direct Lyapunov solve and DC gain (no masfdi.norms)."""
    A, Bd = model.A - L @ model.C, model.Bd - L @ model.Dd
    W = solve_continuous_lyapunov(A, -power * Bd @ Bd.T)
    J = math.sqrt(max(np.max(np.diag(model.C @ W @ model.C.T) + power / tc * np.diag(model.Dd @ model.Dd.T)), 0.0))
    T0 = model.Df - model.C @ np.linalg.solve(A, model.Bf - L @ model.Df)
    sig = model.signature()
    det, leak = 0.0, math.inf
    for f in faults:
        if f.agent not in model.members:
            continue
        cols = model.fault_slice(f.agent)
        v = f.vector(cols.stop - cols.start)
        a = float(np.max(np.abs(v)))
        g = np.abs(T0[:, cols] @ (v / a))
        g[g < 1e-12 * g.max()] = 0.0
        j = model.members.index(f.agent)
        for b, nb in enumerate(model.neighbors):
            gb = float(g[model.block_slice(nb)].max())
            if sig[b, j]:
                det = max(det, (J / gb if gb > 0 else math.inf) / a)
            elif gb > 0:
                leak = min(leak, J / gb / (headroom * a))
    return det, leak


def _auto(spec, scale=1.0):
    spec = replace(spec, design=replace(spec.design, isolation="auto"),
                   faults=tuple(replace(f, amplitude=tuple(scale * x for x in f.amplitude)) for f in spec.faults))
    return design_network(spec, max_iterations=2)


def _score(mode, det, leak):
    return CandidateScore(mode, mode, 0.01, det, leak)


def test_choose_auto_rule_on_scores():
    # All leak-safe: the most sensitive wins, a later one only if it cuts a_detect/a below 0.9x.
    c = choose_auto([_score("structured", 0.2, math.inf), _score("dc-ratio", 0.15, 3.0), _score("L0", 0.1, 1.5)])
    assert c.chosen == "L0" and c.reason.startswith("L0: leak-safe") and "max a_detect/a = 0.1," in c.reason
    c = choose_auto([_score("structured", 0.2, math.inf), _score("dc-ratio", 0.19, 3.0), _score("L0", 0.185, 1.5)])
    assert c.chosen == "structured"
    # L0 leaks above a_leak/headroom: not a candidate however sensitive.
    c = choose_auto([_score("structured", 0.2, math.inf), _score("dc-ratio", 0.17, 0.8), _score("L0", 0.05, 0.6)])
    assert c.chosen == "structured" and "min a_leak/(headroom a) = 0.6" in c.reason
    # Nobody leak-safe: the least leaking.
    c = choose_auto([_score("structured", 0.2, 0.7), _score("dc-ratio", 0.1, 0.9), _score("L0", 0.05, 0.6)])
    assert c.chosen == "dc-ratio" and c.reason.startswith("dc-ratio: no candidate is leak-safe")


def test_auto_picks_l0_where_its_leak_is_harmless_and_not_where_it_is_not():
    spec = default_spec().for_scenario("actuator")
    w, dist = spec.design, spec.disturbance
    listed = _auto(spec)
    large = _auto(spec, scale=3.0)  # L0's leak of a neighbour's fault now exceeds J_est / (headroom a) for some agents
    picked_l0, switched = [], []
    for d, sp in ((listed, spec), (large, None)):
        faults = d.spec.faults
        for a in d.agents:
            choice = a.isolation.choice
            assert [s.mode for s in choice.candidates] == ["structured", "dc-ratio", "L0"]
            l0 = next(s for s in choice.candidates if s.mode == "L0")
            det, leak = _independent_ratios(a.model, a.L0, faults, w.headroom, dist.power, dist.correlation_time)
            assert l0.detect_ratio == pytest.approx(det, rel=1e-6)
            assert l0.leak_ratio == pytest.approx(leak, rel=1e-6) or (math.isinf(leak) and math.isinf(l0.leak_ratio))
            chosen = next(s for s in choice.candidates if s.mode == choice.chosen)
            assert chosen.leak_safe and choice.reason.startswith(f"{choice.chosen}: leak-safe")
            if choice.chosen == "L0":
                np.testing.assert_array_equal(a.L, a.L0)
                assert leak > 1.0 and a.isolation.mode == "L0"
                if sp is not None:
                    picked_l0.append(a.model.agent)
            if sp is None and leak <= 1.0:
                assert choice.chosen != "L0"
                switched.append(a.model.agent)
                if choice.chosen == "structured":
                    assert a.isolation.structural_zero and a.isolation.max_off_dc < 1e-9
            # The chosen gain's certificate is recomputed as for any mode.
            if choice.chosen == "dc-ratio" or choice.chosen == "L0":
                assert not a.isolation.structural_zero
    assert picked_l0 and set(switched) & set(picked_l0)  # the case exercises both branches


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
