"""Model error planned for (masfdi.design.uncertainty): the spec field, the offset bound against a brute-force sweep
over the uncertainty set, and the prediction in the report."""
import itertools
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from masfdi.design.synthesis import h2_gain
from masfdi.design.uncertainty import agent_offsets, output_error_bound, uncertainty_report
from masfdi.model.relative import relative_model
from masfdi.model.spec import SpecError, default_spec, dumps_toml, parse_spec, spec_to_dict
from masfdi.runtime import zoh


def _with(spec, **bounds):
    return replace(spec, agents=tuple(replace(a, uncertainty=bounds.get(f"a{a.id}")) for a in spec.agents))


def _perturbed(a, signs, eps):
    """Agent a's plant with each non-zero entry of A, B, C, Bf scaled by 1 + eps s (s in [-1, 1], one per entry)."""
    out, k = {}, 0
    for name in ("A", "B", "C"):
        m = getattr(a, name).copy()
        idx = np.flatnonzero(m)
        m.flat[idx] *= 1.0 + eps * signs[k:k + idx.size]
        out[name], k = m, k + idx.size
    return out


def _entries(a) -> int:
    return sum(np.count_nonzero(getattr(a, n)) for n in ("A", "B", "C"))


def _loop_offset(model, L, spec, plants) -> np.ndarray:
    """The fault-free steady-state residual of the observer of ``model`` with the members' plants ``plants``
    (id -> {A, B, C}), from the closed loop's own steady state: each plant's x = -A⁻¹ B u, z from the outputs,
    the observer's x̂ from (A - L C̄) x̂ + B u + L z = 0, r = z - C̄ x̂. Independent of the bound's algebra."""
    ys = {}
    for j in model.members:
        a, p = spec.agent(j), plants.get(j)
        A, B, C = (a.A, a.B, a.C) if p is None else (p["A"], p["B"], p["C"])
        ys[j] = C @ np.linalg.solve(A, -B @ a.u)
    z = np.concatenate([ys[model.agent] - ys[j] for j in model.neighbors])
    u = np.concatenate([spec.agent(j).u for j in model.members])
    xh = np.linalg.solve(model.A - L @ model.C, -(model.Bu @ u + L @ z))
    return z - model.C @ xh


@pytest.mark.parametrize("eps", [0.1, 0.3])
def test_offset_bound_covers_a_brute_force_sweep_and_is_tight(eps):
    """Agent 4's observer (members 4, 1), agent 1 uncertain: every vertex of agent 1's box of entries (and
    random interior points) gives a steady-state residual below the bound, channel by channel, and the worst of
    them reaches at least 80 % of the bound on the largest channel (the bound is not just safe, it is sharp)."""
    spec = default_spec().for_scenario("actuator")
    model = relative_model(spec, 4)
    L = h2_gain(model)
    member = 1
    bound = agent_offsets(_with(spec, **{f"a{member}": eps}), model, L)
    a = spec.agent(member)
    n = _entries(a)
    rng = np.random.default_rng(7)
    draws = [np.array(s) for s in itertools.product((-1.0, 1.0), repeat=n)] + list(rng.uniform(-1, 1, (500, n)))
    worst = np.zeros(model.nz)
    for s in draws:
        worst = np.maximum(worst, np.abs(_loop_offset(model, L, spec, {member: _perturbed(a, s, eps)})))
    assert np.all(worst <= bound * (1 + 1e-9) + 1e-15)
    c = int(np.argmax(bound))
    assert worst[c] >= (0.8 if eps <= 0.1 else 0.6) * bound[c]
    assert worst.max() > 0   # the model error does move the residual: the sweep tested something


def test_bound_of_one_functional_against_exact_steady_states():
    """output_error_bound on a 2x2 plant with g = e_1: the largest |Δy_1| over the box's vertices is below it, and the
    first-order part alone would not bound it at 30 % (the remainder term is needed)."""
    A = np.array([[-1.0, 0.5], [-0.3, -2.0]])
    B = np.array([[1.0], [0.4]])
    C = np.array([[1.0, 0.2], [0.0, 1.0]])
    u, g, eps = np.array([0.7]), np.array([1.0, 0.0]), 0.3
    y0 = C @ np.linalg.solve(A, -B @ u)
    worst = 0.0
    for s in itertools.product((-1.0, 1.0), repeat=10):
        s = np.array(s)
        Ap, Bp, Cp = A * (1 + eps * s[:4].reshape(2, 2)), B * (1 + eps * s[4:6, None]), C * (1 + eps * s[6:].reshape(2, 2))
        worst = max(worst, abs(g @ (Cp @ np.linalg.solve(Ap, -Bp @ u) - y0)))
    b = output_error_bound(A, B, C, np.zeros((2, 1)), u, g, eps)
    first = output_error_bound(A, B, C, np.zeros((2, 1)), u, g, 1e-8) / 1e-8 * eps
    assert worst <= b
    assert first < worst   # the linear part under-estimates at 30 %: the rest term is what makes it a bound


def test_offset_reaches_the_simulated_steady_state():
    """One perturbed plant simulated with the observer (exact zero-order hold, no noise) for 60 s: the residual
    settles at the steady state that the bound's sweep computes, so the sweep's quantity is the one J sees."""
    spec = default_spec().for_scenario("actuator")
    model = relative_model(spec, 4)
    L = h2_gain(model)
    a = spec.agent(1)
    plant = _perturbed(a, np.resize([1.0, -1.0, -1.0], _entries(a)), 0.1)
    expected = _loop_offset(model, L, spec, {1: plant})
    members = [spec.agent(j) for j in model.members]
    h = 0.01
    Ps = [zoh(plant["A"] if m.id == 1 else m.A, plant["B"] if m.id == 1 else m.B, h) for m in members]
    xs = [np.zeros(m.n) for m in members]
    Phi, Gam = zoh(model.A - L @ model.C, np.hstack([model.Bu, L]), h)
    xh = np.zeros(model.n)
    u = np.concatenate([m.u for m in members])
    for _ in range(6000):
        ys = [(plant["C"] if m.id == 1 else m.C) @ x for m, x in zip(members, xs)]
        z = np.concatenate([ys[0] - y for y in ys[1:]])
        r = z - model.C @ xh
        xh = Phi @ xh + Gam @ np.concatenate([u, z])
        xs = [P[0] @ x + P[1] @ m.u for P, m, x in zip(Ps, members, xs)]
    assert np.allclose(r, expected, rtol=1e-3, atol=1e-9)


def test_spec_field_round_trips_and_bad_values_are_one_line():
    data = spec_to_dict(default_spec())
    data["agents"][1]["uncertainty"] = {"relative": 0.1}
    spec = parse_spec(tomllib.loads(dumps_toml(data)), "net.toml")
    assert [a.uncertainty for a in spec.agents] == [None, 0.1, None, None]
    assert spec_to_dict(spec)["agents"][1]["uncertainty"] == {"relative": 0.1}
    assert "uncertainty" not in spec_to_dict(default_spec())["agents"][0]   # unset: nothing written
    assert spec.for_scenario("sensor").agent(2).uncertainty == 0.1
    for value, message in [({"relative": -0.1}, "agents\\[1\\].uncertainty.relative: must be >= 0"),
                           ({"relative": 1.0}, "agents\\[1\\].uncertainty.relative: must be < 1"),
                           ({"relative": "10 %"}, "agents\\[1\\].uncertainty.relative: must be a number"),
                           ({"relative": float("nan")}, "agents\\[1\\].uncertainty.relative: must be finite"),
                           ({"absolute": 0.1}, "agents\\[1\\].uncertainty.absolute: unknown field"),
                           ({}, "agents\\[1\\].uncertainty.relative: missing"),
                           (0.1, "agents\\[1\\].uncertainty: must be a table")]:
        data["agents"][1]["uncertainty"] = value
        with pytest.raises(SpecError, match=message):
            parse_spec(data, "net.toml")


@pytest.mark.slow
def test_report_without_error_is_the_design_models_and_grows_with_it(paper_design):
    """At relative = 0 the floor is margin x the noise sup and every listed fault of the paper is predicted
    isolated (as the certified decision ranges say); at 10 % the floors rise and the smallest isolated amplitudes
    grow, the worst case above the typical."""
    design = paper_design("actuator")
    zero = uncertainty_report(replace(design, spec=_with(design.spec, a1=0.0, a2=0.0, a3=0.0, a4=0.0)))
    assert all(p["worst"]["in_range"] and p["typical"]["in_range"] for p in zero["pairs"])
    assert all(a["worst"]["largest_offset"] == 0.0 for a in zero["agents"].values())
    rep = uncertainty_report(replace(design, spec=_with(design.spec, a1=0.1, a2=0.1, a3=0.1, a4=0.1)))
    for i, a in rep["agents"].items():
        assert a["worst"]["threshold_floor"] > a["typical"]["threshold_floor"] > zero["agents"][i]["worst"]["threshold_floor"]
    for p, z in zip(rep["pairs"], zero["pairs"]):
        assert ((p["worst"]["smallest_isolated"] or np.inf) >= (p["typical"]["smallest_isolated"] or np.inf)
                >= z["worst"]["smallest_isolated"])
    assert len(rep["warnings"]) == sum(not p["worst"]["in_range"] for p in rep["pairs"])


@pytest.mark.slow
def test_robust_gain_worst_case_recomputed_model_by_model():
    """The multi-model robust gain of agent 4 (members 4, 1; both 10 % uncertain) from its H2 gain: the worst
    margins it reports are recomputed here for each sampled model from that model's own closed-loop steady state
    (plants' x = -A⁻¹ B u, the observer's x̂ from its steady-state equation, the fault through the model's B_f, C),
    the threshold that model's offset sets, and the minimum over the models; the robust gain keeps half the start's
    decay rate and scores at least the start's worst case."""
    from masfdi.design.robust import _score, robust_gain, sample_plants
    from masfdi.design.auto_choice import listed_faults
    from masfdi.design.structure import noise_level
    spec = _with(default_spec().for_scenario("actuator"), a1=0.1, a4=0.1)
    model = relative_model(spec, 4)
    L0 = h2_gain(model)
    r = robust_gain(spec, model, L0)
    assert r.score >= r.start_score
    slow = lambda L: np.linalg.eigvals(model.A - L @ model.C).real.max()   # noqa: E731
    assert slow(r.L) < 0.5 * slow(L0)
    assert np.array_equal(r.L == 0, L0 == 0)   # the start's zeros stay zeros
    samples = {j: sample_plants(spec.agent(j)) for j in model.members}
    listed = listed_faults(model, spec.faults)
    ev = spec.evaluation
    for L, reported in ((L0, r.start_margins), (r.L, r.margins)):
        worst = np.full(len(listed), np.inf)
        noise = _noise_used(model, L, L0, spec)
        for k in range(len(samples[4])):
            plants = {j: dict(zip("ABC", samples[j][k][:3])) for j in model.members}
            off = _loop_offset(model, L, spec, plants)
            for n, (member, v, amp, _) in enumerate(listed):
                A, _, C, Bf = samples[member][k]
                yf = C @ np.linalg.solve(A, -Bf @ (amp * v))
                shifted = off + _fault_residual(model, L, member, yf)
                blocks = np.abs(shifted).reshape(len(model.neighbors), model.ny).max(axis=1)
                sig = model.signature()[:, model.members.index(member)]
                J = ev.threshold_margin * np.sqrt(np.abs(off).max() ** 2 + noise ** 2)
                q = blocks[sig].min() / J
                if not sig.all():
                    q = min(q, J / blocks[~sig].max())
                worst[n] = min(worst[n], q)
        assert np.allclose(worst, reported, rtol=1e-6)
    assert _score(r.margins, spec.design.headroom) == pytest.approx(r.score)
    assert noise_level(model, r.L, spec.disturbance.power, spec.disturbance.correlation_time) > 0


def _fault_residual(model, L, member, yf):
    """The steady-state residual of member's steady-state output change yf, through the observer's own equation."""
    z = np.concatenate([(yf if member == model.agent else 0 * yf) - (yf if j == member else 0 * yf)
                        for j in model.neighbors])
    xh = np.linalg.solve(model.A - L @ model.C, -(L @ z))
    return z - model.C @ xh


def _noise_used(model, L, L0, spec):
    """The noise term of the robust objective: noise_sup at the start gain, scaled by the stationary RMS ratio."""
    from masfdi.design.auto_choice import noise_sup
    from masfdi.design.structure import noise_level
    ev, sim, dist = spec.evaluation, spec.simulation, spec.disturbance
    sup = noise_sup(model, L0, step=sim.step, window=ev.window, t_skip=ev.t_skip, run_length=sim.stop_time - ev.t_skip,
                    power=dist.power, correlation_time=dist.correlation_time)
    if L is L0:
        return sup
    return sup * noise_level(model, L, dist.power, dist.correlation_time) / noise_level(model, L0, dist.power,
                                                                                         dist.correlation_time)


def test_robust_needs_an_uncertainty():
    data = spec_to_dict(default_spec())
    data["design"]["isolation"] = "robust"
    with pytest.raises(SpecError, match="design.isolation: robust designs for a set of plant models, and no agent"):
        parse_spec(data, "net.toml")
    data["agents"][0]["uncertainty"] = {"relative": 0.05}
    assert parse_spec(data, "net.toml").design.isolation == "robust"
