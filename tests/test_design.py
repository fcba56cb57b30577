"""Relative model, L0, the certified H2/H- design, literal Theorem 1, save/load, bad input."""
import json
import math
from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest
from scipy.linalg import block_diag

from masfdi.design import synthesis as D
from masfdi.design import norms
from masfdi.model.relative import relative_model
from masfdi.model.spec import SpecError, default_spec

pytestmark = pytest.mark.usefixtures("no_design_cache")


@pytest.fixture(scope="module")
def designs(structured_design):
    return {sc: structured_design(sc) for sc in ("actuator", "sensor")}


@pytest.fixture(scope="module")
def dc_ratio_designs():
    """Today's unstructured ΔL (isolation = "dc-ratio")."""
    out = {}
    for sc in ("actuator", "sensor"):
        spec = default_spec().for_scenario(sc)
        out[sc] = D.design_network(replace(spec, design=replace(spec.design, isolation="dc-ratio")))
    return out


# --------------------------------------------------------------------------- relative model

@pytest.mark.parametrize("scenario", ["as-given", "actuator", "sensor"])
def test_relative_model_of_agent4_by_hand(scenario):
    spec = default_spec().for_scenario(scenario)
    a4, a1 = spec.agent(4), spec.agent(1)
    m = relative_model(spec, 4)
    assert m.members == (4, 1) and m.neighbors == (1,)
    np.testing.assert_array_equal(m.A, block_diag(a4.A, a1.A))
    np.testing.assert_array_equal(m.Bu, block_diag(a4.B, a1.B))
    np.testing.assert_array_equal(m.Bf, block_diag(a4.Bf, a1.Bf))
    np.testing.assert_array_equal(m.Bd, block_diag(a4.Bd, a1.Bd))
    np.testing.assert_array_equal(m.C, np.hstack([a4.C, -a1.C]))
    np.testing.assert_array_equal(m.Df, np.hstack([a4.Df, -a1.Df]))
    np.testing.assert_array_equal(m.Dd, np.hstack([a4.Dd, -a1.Dd]))
    assert m.A.shape == (5, 5) and m.C.shape == (2, 5)
    # The paper's numbers, written out: C̄4 = [C4, -C1].
    if scenario == "as-given":
        np.testing.assert_array_equal(m.C, [[0.7, 0.5, 0.1, -3.0, 0.0], [0.5, 0.1, 0.1, -0.01, -0.1]])
        np.testing.assert_array_equal(m.A[3:, 3:], [[-5.0, 0.05], [0.0, -13.0]])
        np.testing.assert_array_equal(m.A[:3, 3:], np.zeros((3, 2)))


def test_relative_model_of_agent1_blocks():
    spec = default_spec().for_scenario("sensor")
    m = relative_model(spec, 1)
    a = {i: spec.agent(i) for i in (1, 2, 3, 4)}
    assert m.members == (1, 2, 3, 4)
    rows = m.block_slice(3)
    np.testing.assert_array_equal(m.C[rows, m.state_slice(1)], a[1].C)
    np.testing.assert_array_equal(m.C[rows, m.state_slice(3)], -a[3].C)
    np.testing.assert_array_equal(m.C[rows, m.state_slice(2)], np.zeros((2, 2)))
    np.testing.assert_array_equal(m.Df[rows, m.fault_slice(1)], np.eye(2))
    np.testing.assert_array_equal(m.Df[rows, m.fault_slice(3)], -np.eye(2))


# --------------------------------------------------------------------------- L0

@pytest.mark.parametrize("scenario", ["actuator", "sensor", "as-given"])
def test_riccati_residual(scenario):
    spec = default_spec().for_scenario(scenario)
    for i in spec.ids:
        m = relative_model(spec, i)
        Y, L0 = D.filter_riccati(m, spec.design.noise_weight)
        R = D.noise_covariance(m, spec.design.noise_weight)
        S = m.Bd @ m.Dd.T
        res = m.A @ Y + Y @ m.A.T - (Y @ m.C.T + S) @ np.linalg.solve(R, m.C @ Y + S.T) + m.Bd @ m.Bd.T
        assert np.abs(res).max() < 1e-10 * max(1.0, np.abs(Y).max())
        np.testing.assert_allclose(Y, Y.T, atol=1e-12)
        assert np.linalg.eigvalsh(0.5 * (Y + Y.T)).min() > -1e-10
        np.testing.assert_allclose(L0, (Y @ m.C.T + S) @ np.linalg.inv(R), rtol=1e-10, atol=1e-12)
        assert norms.spectral_abscissa(m, L0) < 0
        np.testing.assert_array_equal(L0, D.h2_gain(m, spec.design.noise_weight))


def test_noise_weight_only_where_singular():
    spec = default_spec()
    m = relative_model(spec.for_scenario("actuator"), 1)
    np.testing.assert_array_equal(D.noise_covariance(m, 0.3), 0.3 * np.eye(m.nz))
    m = relative_model(spec.for_scenario("sensor"), 4)
    np.testing.assert_array_equal(D.noise_covariance(m, 0.3), m.Dd @ m.Dd.T)


# --------------------------------------------------------------------------- design

@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_dc_ratio_design_never_worse_than_baseline(dc_ratio_designs, scenario):
    d = dc_ratio_designs[scenario]
    assert [a.model.agent for a in d.agents] == [1, 2, 3, 4]
    for a in d.agents:
        c, b = a.certificate, a.baseline
        assert c.stable and b.stable and c.spectral_abscissa < 0
        assert c.objective >= b.objective
        assert c.objective > b.objective  # the paper's network leaves room in every agent
        # Certified independently of the design loop: recompute from the gain.
        again = norms.certify(a.model, a.L, beta1=1.0, beta2=1.0, omega_bar=1.0)
        assert again == c
        assert c.hminus_lmi == pytest.approx(c.hminus_index, rel=1e-3)
        assert b.hminus_lmi == pytest.approx(b.hminus_index, rel=1e-3)
        np.testing.assert_array_equal(a.L0, D.h2_gain(a.model, 1.0))


@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_structured_design_never_worse_than_its_start(designs, scenario):
    # The structure costs objective against the unstructured L0 (sensor scenario); the
    # iteration never loses against the structured gain it starts from.
    from masfdi.design.structure import choose_start
    d = designs[scenario]
    w, dist = d.spec.design, d.spec.disturbance
    for a in d.agents:
        start = choose_start(a.model, a.L0, d.spec.faults, mode=w.isolation, headroom=w.headroom,
                             open_loop_rate=w.open_loop_rate, noise_weight=w.noise_weight, power=dist.power,
                             correlation_time=dist.correlation_time, beta1=w.beta1, beta2=w.beta2,
                             omega_bar=w.omega_bar)
        c0 = norms.certify(a.model, start.L, beta1=w.beta1, beta2=w.beta2, omega_bar=w.omega_bar)
        c = a.certificate
        assert c.stable and c.objective >= c0.objective
        assert norms.certify(a.model, a.L, beta1=1.0, beta2=1.0, omega_bar=1.0) == c
        assert c.hminus_lmi == pytest.approx(c.hminus_index, rel=1e-3)
    if scenario == "actuator":  # here the structured gain beats L0 in every agent
        assert all(a.certificate.objective > a.baseline.objective for a in d.agents)


@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_signature_kept(dc_ratio_designs, scenario):
    for a in dc_ratio_designs[scenario].agents:
        c, b = a.certificate, a.baseline
        if b.signature_margin > 1:
            assert c.signature_margin > 1
        if math.isinf(b.signature_margin):
            assert math.isinf(c.signature_margin)
        else:
            assert c.signature_margin >= D.SIGNATURE_KEEP * b.signature_margin * (1 - 1e-12)


@pytest.mark.slow
def test_design_is_deterministic(paper_design):
    again = D.design_network(default_spec().for_scenario("sensor"))   # the default (auto) design, twice
    for a, b in zip(paper_design("sensor").agents, again.agents):
        assert a.L.tobytes() == b.L.tobytes()
        assert a.certificate == b.certificate


@pytest.mark.slow
def test_objective_weights_move_the_design():
    spec = default_spec().for_scenario("actuator")
    spec = replace(spec, design=replace(spec.design, beta1=1.0, beta2=0.0))
    d = D.design_network(spec, max_iterations=3)
    for a in d.agents:
        assert a.certificate.h2_norm <= a.baseline.h2_norm
        assert a.certificate.objective == pytest.approx(-a.certificate.h2_norm)


def test_summary_json(designs):
    s = D.design_summary(designs["actuator"])
    text = json.dumps(s, allow_nan=False)
    back = json.loads(text)
    assert back["scenario"] == "actuator"
    keys = {"agent", "neighbors", "stable", "spectral_abscissa", "h2_norm", "hminus_index", "hminus_band",
            "objective", "signature_margin"}
    for entry, a in zip(back["agents"], designs["actuator"].agents):
        assert set(entry) == keys | {"gain", "baseline", "isolation"}
        assert entry["isolation"]["mode"] == "structured" and entry["isolation"]["structural_zero"] is True
        assert set(entry["baseline"]) == keys | {"isolation"}
        if a.model.agent != 4:  # L0 leaks off the signature; the structured gain does not
            assert entry["baseline"]["isolation"]["max_off_signature_dc"] > 1e-6
        assert entry["agent"] == a.model.agent and entry["neighbors"] == list(a.model.neighbors)
        assert np.array(entry["gain"]).shape == (a.model.n, a.model.nz)
        assert entry["hminus_band"] == [0.0, 1.0]
        assert entry["stable"] is True
    # Agent 4 has a single neighbour: nothing off the signature, the margin is infinite -> null.
    assert back["agents"][3]["signature_margin"] is None
    # Structured gains: the off-signature gains are zero up to round-off, so the margin is infinite too.
    assert all(e["signature_margin"] is None for e in back["agents"])


def test_save_load_roundtrip(designs, tmp_path):
    d = designs["sensor"]
    path = D.save_design(d, tmp_path / "design.json")
    back = D.load_design(path)
    assert back.spec.scenario == "sensor"
    for a, b in zip(d.agents, back.agents):
        assert a.L.tobytes() == b.L.tobytes() and a.L0.tobytes() == b.L0.tobytes()
        assert b.certificate == a.certificate and b.baseline == a.baseline
    assert D.design_summary(back) == D.design_summary(d)
    assert list(tmp_path.iterdir()) == [path]


# --------------------------------------------------------------------------- bad input

def _undetectable_spec():
    spec = default_spec()
    a4 = spec.agent(4)
    # An unstable mode (eigenvalue 0.5) that no output sees.
    bad = replace(a4, A=np.diag([-1.0, -2.0, 0.5]), C=np.array([[1.0, 0.2, 0.0], [0.3, 1.0, 0.0]]))
    return replace(spec, agents=tuple(bad if a.id == 4 else a for a in spec.agents))


def test_undetectable_model_is_a_spec_error():
    spec = _undetectable_spec().for_scenario("sensor")
    with pytest.raises(SpecError) as exc:
        D.design_network(spec)
    assert exc.value.field == "agents[3].A"  # agent 4's own mode, though agent 1's observer reads it first
    assert exc.value.problem.startswith("agent 4 has an unstable mode its outputs C do not see (0.5+0j), so the "
                                        "relative model of agent 1 is not detectable")
    assert "\n" not in str(exc.value)


def test_solver_failure_is_a_spec_error(monkeypatch):
    def failing(*args, **kwargs):
        raise norms.CertificationError("Clarabel reports 'optimal_inaccurate' on the GKYP analysis LMI")
    monkeypatch.setattr(norms, "hminus_lmi", failing)
    with pytest.raises(SpecError) as exc:
        D.design_network(default_spec().for_scenario("actuator"))
    assert exc.value.field == "agents[0]"
    assert "optimal_inaccurate" in exc.value.problem and "\n" not in str(exc.value)


def test_scenario_required():
    with pytest.raises(SpecError, match=r"scenario: no scenario applied"):
        D.design_network(default_spec())


# --------------------------------------------------------------------------- printed Theorem 1

@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_literal_theorem1_reports_infeasible(scenario):
    spec = default_spec().for_scenario(scenario)
    for i in (1, 4):
        result = D.theorem1_literal(relative_model(spec, i))
        assert not result.feasible
        assert result.status != "optimal"
        assert result.status not in cp.settings.SOLUTION_PRESENT and result.detail
