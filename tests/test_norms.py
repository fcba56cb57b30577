"""Certification numbers against independent computations."""
import math

import numpy as np
import pytest
from scipy.linalg import expm

from masfdi.design import norms
from masfdi.design.synthesis import h2_gain
from masfdi.model.relative import RelativeModel, relative_model
from masfdi.model.spec import default_spec


def _scalar_model(a=-1.0, b=1.0, c=1.0, df=0.0):
    """One agent with one neighbour reduced to a SISO channel for closed forms."""
    A = np.array([[a]])
    return RelativeModel(agent=1, members=(1, 2), A=A, Bu=np.zeros((1, 0)), Bf=np.array([[b]]),
                         Bd=np.array([[b]]), C=np.array([[c]]), Df=np.array([[df]]), Dd=np.zeros((1, 1)),
                         state_sizes=(1, 0), input_sizes=(0, 0), fault_sizes=(1, 0), ny=1)


def _models(scenario):
    spec = default_spec().for_scenario(scenario)
    return [(m, h2_gain(m, spec.design.noise_weight)) for m in (relative_model(spec, i) for i in spec.ids)]


def _h2_by_impulse(model, L, horizon=40.0, h=2e-3):
    """∫_0^T ||C̄ e^{A_L t} B_dL||_F² dt by exact stepping and Simpson's rule."""
    cl = norms.closed_loop(model, L)
    steps = int(round(horizon / h))
    steps += steps % 2
    Phi = expm(cl.A * h)
    X = cl.Bd.copy()
    vals = np.empty(steps + 1)
    for k in range(steps + 1):
        vals[k] = np.sum((cl.C @ X) ** 2)
        X = Phi @ X
    weights = np.ones(steps + 1)
    weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
    return math.sqrt(h / 3.0 * weights @ vals)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_h2_matches_impulse_response_integral(scenario):
    for m, L0 in _models(scenario):
        for L in (L0, 1.3 * L0):
            assert norms.h2_norm(m, L) == pytest.approx(_h2_by_impulse(m, L), rel=1e-6, abs=1e-9)


def test_h2_closed_form_and_unstable():
    m = _scalar_model(a=-2.0)
    # 1/(s + 2 + L): ||·||_2² = 1 / (2 (2 + L))
    assert norms.h2_norm(m, np.array([[1.0]])) == pytest.approx(math.sqrt(1 / 6))
    assert math.isinf(norms.h2_norm(m, np.array([[-3.0]])))
    assert not norms.certify(m, np.array([[-3.0]]), beta1=1, beta2=1, omega_bar=1).stable


def test_h2_gradient_matches_finite_differences():
    m, L0 = _models("sensor")[1]
    _, g = norms.h2_gradient(m, L0 + 0.1)
    E = np.zeros_like(L0)
    E[1, 2] = 1.0
    eps = 1e-6
    fd = (norms.h2_norm(m, L0 + 0.1 + eps * E) ** 2 - norms.h2_norm(m, L0 + 0.1 - eps * E) ** 2) / (2 * eps)
    assert g[1, 2] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_hminus_closed_form():
    # 1/(s + 1): σ(ω) = 1/sqrt(1 + ω²), the band minimum is at ω̄.
    m = _scalar_model()
    for wbar in (0.5, 1.0, 3.0):
        value, w = norms.hminus_grid(m, np.zeros((1, 1)), wbar)
        assert value == pytest.approx(1 / math.sqrt(1 + wbar ** 2), rel=1e-9)
        assert w == pytest.approx(wbar)
        assert norms.hminus_lmi(m, np.zeros((1, 1)), wbar) == pytest.approx(value, rel=1e-4)


@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_hminus_lmi_matches_grid(scenario):
    rng = np.random.default_rng(0)
    for m, L0 in _models(scenario):
        for L in (L0, L0 + 0.2 * rng.standard_normal(L0.shape)):
            if norms.spectral_abscissa(m, L) >= 0:
                continue
            grid, _ = norms.hminus_grid(m, L, 1.0)
            assert grid > 0
            assert norms.hminus_lmi(m, L, 1.0) == pytest.approx(grid, rel=1e-3)


def test_hminus_grid_refinement_finds_interior_minimum():
    # A lightly damped zero pair at ω = 0.6 makes the minimum interior and sharp.
    A = np.array([[0.0, 1.0], [-1.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[0.64, 0.01]])
    D = np.array([[1.0]])  # G = 1 + (0.64 + 0.01 s)/(s² + 0.5 s + 1)
    m = RelativeModel(agent=1, members=(1, 2), A=A, Bu=np.zeros((2, 0)), Bf=B, Bd=B, C=C, Df=D,
                      Dd=np.zeros((1, 1)), state_sizes=(2, 0), input_sizes=(0, 0), fault_sizes=(1, 0), ny=1)
    value, w = norms.hminus_grid(m, np.zeros((2, 1)), 2.0)
    dense = np.linspace(0, 2.0, 400001)
    brute = norms._sigma_min(norms.closed_loop(m, np.zeros((2, 1))), dense).min()
    assert value <= brute + 1e-9
    assert value == pytest.approx(brute, rel=1e-6)
    assert norms.hminus_lmi(m, np.zeros((2, 1)), 2.0) == pytest.approx(value, rel=1e-3)


def test_signature_gains_and_margin():
    for scenario in ("actuator", "sensor"):
        for m, L0 in _models(scenario):
            g = norms.signature_gains(m, L0)
            T0 = norms.dc_gain(m, L0)
            nb = m.neighbors[0]
            assert g[0, 1] == pytest.approx(np.linalg.norm(T0[m.block_slice(nb), m.fault_slice(nb)], 2))
            sig = m.signature()
            margin = norms.signature_margin(m, L0)
            if sig.all():  # one neighbour: nothing off the signature
                assert math.isinf(margin)
            else:
                assert margin == pytest.approx(g[sig].min() / g[~sig].max())
                assert margin > 1


def test_certificate_fields():
    m, L0 = _models("actuator")[0]
    c = norms.certify(m, L0, beta1=2.0, beta2=3.0, omega_bar=0.5)
    assert c.stable and c.spectral_abscissa < 0
    assert c.hminus_band == (0.0, 0.5)
    assert c.objective == pytest.approx(3.0 * c.hminus_index - 2.0 * c.h2_norm)
    assert c.hminus_lmi == pytest.approx(c.hminus_index, rel=1e-3)
    assert norms.certify(m, L0, beta1=1, beta2=1, omega_bar=1, lmi=False).hminus_lmi is None


def test_verification_of_inaccurate_multipliers():
    m, L0 = _models("actuator")[0]
    beta, (P, Q, t) = norms.hminus_lmi(m, L0, 1.0, return_multipliers=True)
    A, B, C, D = norms.hminus_system(norms.closed_loop(m, L0))
    checked = norms._verified_t(A, B, C, D, P, Q, t, 1.0)
    assert checked is not None and checked <= t and checked == pytest.approx(t, rel=1e-6)
    M = norms.gkyp_matrix(A, B, C, D, P, Q, checked, 1.0)
    assert np.linalg.eigvalsh(M).max() <= 1e-10 * np.abs(M).max()
    # Multipliers that do not certify anything are refused.
    assert norms._verified_t(A, B, C, D, P, -Q - np.eye(len(Q)), t, 1.0) is None
