"""Isolation-aware design: structure and certificate (masfdi.design.structure), isolation range (masfdi.design.isolation_range),
spec fields, generator."""
from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from masfdi.design import norms
from masfdi.design.synthesis import AgentDesign, Design, design_network, design_summary, load_design, save_design
from masfdi.runtime import zoh
from masfdi.model.spec import SpecError, default_spec, parse_spec, spec_to_dict
from masfdi.design.isolation_range import isolation_range, network_ranges, range_report, range_warnings, ranges_to_json
from masfdi.design.structure import choose_start, gain_mask

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from networks import random_fault_spec, random_spec  # noqa: E402


def _independent_transfers(model, L, omegas):
    """T_rf(jω) by a direct solve per frequency (no masfdi.design.norms)."""
    A, B = model.A - L @ model.C, model.Bf - L @ model.Df
    return [model.Df + model.C @ np.linalg.solve(1j * w * np.eye(model.n) - A, B) for w in omegas]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_structured_design_has_zero_off_signature_transfers(structured_design, scenario):
    design = structured_design(scenario)
    omegas = np.linspace(0.0, design.spec.design.omega_bar, 57)
    for a in design.agents:
        m = a.model
        assert a.isolation.mode == "structured" and a.isolation.structural_zero
        assert not np.any(a.L[~gain_mask(m, own_rows=False)])  # the sparsity is exact
        assert norms.spectral_abscissa(m, a.L) < 0
        sig = m.signature()
        for T in _independent_transfers(m, a.L, omegas):
            for b, nb in enumerate(m.neighbors):
                for j, member in enumerate(m.members):
                    blk = np.abs(T[m.block_slice(nb), m.fault_slice(member)])
                    if sig[b, j]:
                        assert blk.max() > 1e-3  # on-signature blocks do see the fault
                    else:
                        assert blk.max() < 1e-9
        assert a.isolation.max_off_dc < 1e-9 and a.isolation.max_off_band < 1e-9


@pytest.mark.slow
def test_dc_ratio_design_leaks_and_the_certificate_says_so(paper_design):
    spec = paper_design("actuator").spec
    d = design_network(replace(spec, design=replace(spec.design, isolation="dc-ratio")), max_iterations=1)
    a = d.agent(1)
    assert a.isolation.mode == "dc-ratio" and not a.isolation.structural_zero
    T0 = _independent_transfers(a.model, a.L, [0.0])[0]
    m, sig = a.model, a.model.signature()
    off = max(np.linalg.norm(T0[m.block_slice(nb), m.fault_slice(mem)].real, 2)
              for b, nb in enumerate(m.neighbors) for j, mem in enumerate(m.members) if not sig[b, j])
    assert off > 1e-4
    assert a.isolation.max_off_dc == pytest.approx(off, rel=1e-9)


def test_slow_own_state_gets_a_bounded_correction():
    # Agent 7 of this network decays at 0.53 1/s < ln(100)/t_skip = 0.92 1/s: its own rows are corrected.
    spec = random_fault_spec(8, 3).for_scenario("sensor")
    from masfdi.design.synthesis import h2_gain
    from masfdi.model.relative import relative_model
    m = relative_model(spec, 7)
    w = spec.design
    start = choose_start(m, h2_gain(m), spec.faults, mode="structured", headroom=w.headroom,
                         open_loop_rate=w.open_loop_rate, noise_weight=w.noise_weight,
                         power=spec.disturbance.power, correlation_time=spec.disturbance.correlation_time)
    assert start.mode == "mixed"
    assert np.any(start.L[m.state_slice(7)])  # the own state is corrected
    assert not np.any(start.L[~start.mask])
    g = norms.signature_gains(m, start.L)
    fin = np.isfinite(start.leak_bound)
    assert fin.any() and np.all(g[fin] <= start.leak_bound[fin])
    # A fast agent of the same network runs open loop.
    fast = relative_model(spec, 1)
    s1 = choose_start(fast, h2_gain(fast), spec.faults, mode="structured", headroom=w.headroom,
                      open_loop_rate=w.open_loop_rate, noise_weight=w.noise_weight,
                      power=spec.disturbance.power, correlation_time=spec.disturbance.correlation_time)
    assert s1.mode == "structured" and not np.any(s1.L[fast.state_slice(1)])


def _steady_residual_sweep(model, L, member, v, amplitudes, h=0.01, steps=4000):
    """Brute force: step the noise-free error dynamics with a constant fault and read r at the end."""
    f = np.zeros(model.Bf.shape[1])
    f[model.fault_slice(member)] = v
    Phi, Gam = zoh(model.A - L @ model.C, (model.Bf - L @ model.Df) @ f[:, None], h)
    e = np.zeros((model.n, len(amplitudes)))
    a = np.asarray(amplitudes)[None, :]
    for _ in range(steps):
        e = Phi @ e + Gam @ a
    return model.C @ e + (model.Df @ f)[:, None] * a  # (nz, amplitudes)


def test_isolation_range_matches_a_brute_force_amplitude_sweep(paper_design):
    # L0 of agent 1 (actuator) leaks a fault of neighbour 4 into blocks 2 and 3: a finite a_leak.
    a = paper_design("actuator").agent(1)
    m, L = a.model, a.L0
    threshold = 0.01
    r = isolation_range(m, L, threshold, 4, np.array([1.0]), omega_bar=1.0, amplitude=0.5)
    assert 0 < r.a_detect < r.a_leak < math.inf
    amps = np.geomspace(r.a_detect / 20, r.a_leak * 20, 400)
    rss = np.abs(_steady_residual_sweep(m, L, 4, np.array([1.0]), amps))
    sig = m.signature()[:, m.members.index(4)]
    fired = np.array([[rss[m.block_slice(nb), k].max() > threshold for nb in m.neighbors]
                      for k in range(len(amps))])
    isolates = (fired == sig[None, :]).all(axis=1)
    clear = (np.abs(amps / r.a_detect - 1) > 1e-3) & (np.abs(amps / r.a_leak - 1) > 1e-3)
    inside = (amps > r.a_detect) & (amps < r.a_leak)
    assert np.array_equal(isolates[clear], inside[clear])
    assert isolates.any() and not isolates.all()
    # The band range is at most as wide as the DC range.
    assert r.a_detect_band >= r.a_detect and r.a_leak_band <= r.a_leak


def test_network_ranges_json_and_warnings(structured_design):
    d = structured_design("actuator")
    th = {i: 0.01 for i in d.spec.ids}
    ranges = network_ranges(d, th)
    assert {(r.fault_agent, r.agent) for r in ranges} == {(1, 1), (1, 2), (1, 3), (1, 4), (4, 1), (4, 4),
                                                          (3, 1), (3, 2), (3, 3)}
    js = ranges_to_json(ranges)
    json.dumps(js, allow_nan=False)
    assert all(e["a_leak"] is None for e in js)  # structured: nothing leaks at any amplitude
    assert range_warnings(ranges) == []
    rep = range_report(d, th)
    assert rep["ranges"] == js and rep["warnings"] == [] and "steady state" in rep["certifies"]
    # A threshold far above the fault's effect: the listed amplitude is below a_detect.
    low = network_ranges(d, {i: 10.0 for i in d.spec.ids})
    warn = range_warnings(low)
    assert len(warn) == len(low) and all("below a_detect" in w for w in warn)
    # L0 with a tiny threshold: the fault of agent 4 leaks into agent 1's other blocks.
    l0 = Design(d.spec, tuple(AgentDesign(a.model, a.L0, a.L0) for a in d.agents))
    leaky = [w for w in range_warnings(network_ranges(l0, {i: 1e-4 for i in d.spec.ids})) if "above a_leak" in w]
    assert any(w.startswith("fault of agent 4 (amplitude 0.5): agent 1 ") for w in leaky)


def test_design_file_keeps_the_isolation_certificate(paper_design, tmp_path):
    d = paper_design("sensor")
    path = save_design(d, tmp_path / "d.json")
    back = load_design(path)
    for a, b in zip(d.agents, back.agents):
        assert b.isolation.mode == a.isolation.mode
        assert b.isolation.structural_zero == a.isolation.structural_zero
        np.testing.assert_array_equal(b.isolation.dc[~a.isolation.signature], a.isolation.dc[~a.isolation.signature])
    assert design_summary(back)["agents"][0]["isolation"] == design_summary(d)["agents"][0]["isolation"]
    # A file of the earlier version (no isolation record) still loads; the transfers are recomputed.
    data = json.loads(path.read_text())
    for entry in data["agents"]:
        del entry["isolation"]
        data["spec"]["design"] = {k: v for k, v in data["spec"]["design"].items()
                                  if k in ("beta1", "beta2", "omega_bar", "noise_weight")}
    old = tmp_path / "old.json"
    old.write_text(json.dumps(data))
    summary = design_summary(load_design(old))
    assert summary["agents"][0]["isolation"]["mode"] == "unknown"
    assert summary["agents"][0]["isolation"]["max_off_signature_dc"] < 1e-9


def test_spec_isolation_fields_are_validated():
    base = spec_to_dict(default_spec())
    assert default_spec().design.isolation == "auto"
    assert default_spec().design.open_loop_rate == pytest.approx(math.log(100) / 5.0)

    def parse(**design):
        return parse_spec({**base, "design": {**base["design"], **design}}, "net.toml")

    assert parse(isolation="threshold", headroom=3.0).design.headroom == 3.0
    assert parse(isolation="auto").design.isolation == "auto"
    with pytest.raises(SpecError, match=r"^net\.toml: design\.isolation: must be one of structured, threshold, "
                                         r"dc-ratio, auto, robust, got 'exact'$"):
        parse(isolation="exact")
    with pytest.raises(SpecError, match=r"^net\.toml: design\.headroom: must be >= 1 .*got 0\.5$"):
        parse(headroom=0.5)
    with pytest.raises(SpecError, match=r"^net\.toml: design\.headroom: must be a number"):
        parse(headroom="2")
    with pytest.raises(SpecError, match=r"^net\.toml: design\.open_loop_rate: must be >= 0, got -1$"):
        parse(open_loop_rate=-1.0)
    with pytest.raises(SpecError, match=r"^net\.toml: design\.isolaton: unknown field"):
        parse(isolaton="structured")


def test_benchmark_generator_is_deterministic_per_seed():
    a, b, c = random_fault_spec(9, 4), random_fault_spec(9, 4), random_fault_spec(9, 5)
    assert spec_to_dict(a) == spec_to_dict(b)
    assert spec_to_dict(a) != spec_to_dict(c)
    # The fault-free network equals design_scaling's generator for the same seed.
    assert spec_to_dict(a)["agents"] == spec_to_dict(random_spec(9, 4))["agents"]
    agents = {f.agent for f in a.faults}
    assert len(agents) == 3 and len(a.faults) == 6  # 3 agents, listed for both kinds


def test_isolation_verdict_needs_most_of_the_interval():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from isolation_quality import isolation_verdict
    trace = np.zeros(1000, dtype=int)
    trace[100:180] = 3  # named the faulty agent for 8 % of the interval, nobody otherwise
    delay, share, ok = isolation_verdict(trace, 3, 0.01)
    assert delay == pytest.approx(1.0) and share == pytest.approx(0.08) and not ok
    trace[180:] = 3
    assert isolation_verdict(trace, 3, 0.01)[2]
    assert isolation_verdict(np.zeros(10, dtype=int), 3, 0.01) == (None, 0.0, False)
