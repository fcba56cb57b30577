"""Certification of an observer gain, independent of the optimiser that produced it.

For a gain L of a :class:`~masfdi.model.relative.RelativeModel` the error dynamics (4) are

    ė = A_L e + B_dL d + B_fL f,    r = C̄ e + D̄_d d + D̄_f f,
    A_L = A - L C̄,  B_dL = B_d - L D̄_d,  B_fL = B_f - L D̄_f.

:func:`certify` returns a :class:`Certificate` with

* the spectral abscissa max Re λ(A_L) (stable iff < 0);
* the H2 norm of the *strictly proper part* of the disturbance channel,
  ||C̄ (sI - A_L)⁻¹ B_dL||_2. The full T_rd has the feedthrough D̄_d, and a
  continuous-time transfer with a feedthrough has an infinite H2 norm, so the
  number that can be certified (and that the paper's Lemma 1 minimises) is the
  strictly proper part. It comes from one Lyapunov solve,
  A_L W + W A_Lᵀ + B_dL B_dLᵀ = 0,  ||·||_2² = trace(C̄ W C̄ᵀ);
* the H- index of T_rf(s) = C̄ (sI - A_L)⁻¹ B_fL + D̄_f over the band |ω| <= ω̄,
  inf_{|ω|<=ω̄} σ_min(T_rf(jω)), twice: from a dense frequency grid refined by a
  bounded scalar minimisation around the grid minimum, and from the generalized
  KYP analysis LMI (Iwasaki & Hara 2005) solved with cvxpy + Clarabel.
  σ_min is the smallest of the min(n_z, n_f) singular values; when T_rf is wide
  (more faults than residual entries, e.g. the sensor scenario) the LMI is
  applied to the dual system (A_Lᵀ, C̄ᵀ, B_fLᵀ, D̄_fᵀ), which has the same
  singular values at every frequency;
* the signature margin (see :func:`signature_gains`): the smallest on-signature
  DC gain over the largest off-signature DC gain of the fault-to-residual-block
  transfer. ``inf`` when the structure matrix has no off-signature entry
  (an agent with a single neighbour) or when every off-signature gain is
  zero up to round-off (1e-12 of the largest gain; a structured gain);
* objective = β2 · hminus_index - β1 · h2_norm (with the grid value of the H- index).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from scipy.linalg import solve_continuous_lyapunov
from scipy.optimize import minimize_scalar

from masfdi.errors import CertificationError
from masfdi.model.relative import RelativeModel

GRID_POINTS = 201  # uniform grid on [0, ω̄]; the local refinement does the rest


@dataclass(frozen=True)
class Certificate:
    """Certified numbers of one gain; see the module docstring for the definitions.

    ``hminus_lmi`` is None when the LMI was not solved (candidates inside the
    design loop); ``signature_margin`` is ``math.inf`` when there is no
    off-signature entry; unstable gains have ``h2_norm = inf`` and
    ``hminus_index = 0``.
    """

    stable: bool
    spectral_abscissa: float
    h2_norm: float
    hminus_index: float
    hminus_lmi: float | None
    hminus_band: tuple[float, float]
    objective: float
    signature_margin: float


@dataclass(frozen=True)
class ClosedLoop:
    A: np.ndarray   # A - L C̄
    Bd: np.ndarray  # B_d - L D̄_d
    Bf: np.ndarray  # B_f - L D̄_f
    C: np.ndarray
    Dd: np.ndarray
    Df: np.ndarray


def closed_loop(model: RelativeModel, L: np.ndarray) -> ClosedLoop:
    return ClosedLoop(model.A - L @ model.C, model.Bd - L @ model.Dd, model.Bf - L @ model.Df,
                      model.C, model.Dd, model.Df)


def spectral_abscissa(model: RelativeModel, L: np.ndarray) -> float:
    """max Re λ(A - L C̄)."""
    return float(np.max(np.linalg.eigvals(model.A - L @ model.C).real))


def h2_norm(model: RelativeModel, L: np.ndarray) -> float:
    """||C̄ (sI - A_L)⁻¹ (B_d - L D̄_d)||_2 from A_L W + W A_Lᵀ + B_dL B_dLᵀ = 0 (inf if unstable).

    The feedthrough D̄_d is left out on purpose: with it the continuous-time H2
    norm is infinite for every L.
    """
    cl = closed_loop(model, L)
    if spectral_abscissa(model, L) >= 0:
        return math.inf
    W = solve_continuous_lyapunov(cl.A, -cl.Bd @ cl.Bd.T)
    return math.sqrt(max(float(np.trace(cl.C @ W @ cl.C.T)), 0.0))


def h2_gradient(model: RelativeModel, L: np.ndarray) -> tuple[float, np.ndarray]:
    """h2² and its gradient with respect to L (stable L only).

    With A_L W + W A_Lᵀ + B_dL B_dLᵀ = 0 and A_Lᵀ X + X A_L + C̄ᵀ C̄ = 0,
    d(h2²)/dL = -2 X (W C̄ᵀ + B_dL D̄_dᵀ).
    """
    cl = closed_loop(model, L)
    W = solve_continuous_lyapunov(cl.A, -cl.Bd @ cl.Bd.T)
    X = solve_continuous_lyapunov(cl.A.T, -cl.C.T @ cl.C)
    return float(np.trace(cl.C @ W @ cl.C.T)), -2.0 * X @ (W @ cl.C.T + cl.Bd @ cl.Dd.T)


def frequency_response(A, B, C, D, omegas) -> np.ndarray:
    """G(jω) = C (jωI - A)⁻¹ B + D for every ω, shape (len(omegas), p, m)."""
    omegas = np.atleast_1d(np.asarray(omegas, dtype=float))
    n = A.shape[0]
    pencil = 1j * omegas[:, None, None] * np.eye(n)[None] - A[None]
    X = np.linalg.solve(pencil, np.broadcast_to(B.astype(complex), (len(omegas),) + B.shape))
    return C[None] @ X + D[None]


def _sigma_min(cl: ClosedLoop, omegas) -> np.ndarray:
    G = frequency_response(cl.A, cl.Bf, cl.C, cl.Df, omegas)
    return np.linalg.svd(G, compute_uv=False)[:, -1]


def hminus_grid(model: RelativeModel, L: np.ndarray, omega_bar: float,
                points: int = GRID_POINTS) -> tuple[float, float]:
    """inf_{0<=ω<=ω̄} σ_min(T_rf(jω)) and the minimising ω (0 if A_L is unstable).

    σ_min on a uniform grid of ``points`` frequencies, then a bounded scalar
    minimisation (Brent) on the two grid cells around the grid minimum. The
    band is symmetric: σ(T(-jω)) = σ(T(jω)).
    """
    if spectral_abscissa(model, L) >= 0:
        return 0.0, 0.0
    cl = closed_loop(model, L)
    grid = np.linspace(0.0, omega_bar, points)
    s = _sigma_min(cl, grid)
    k = int(np.argmin(s))
    best, w_best = float(s[k]), float(grid[k])
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, points - 1)]
    res = minimize_scalar(lambda w: float(_sigma_min(cl, [w])[0]), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-10 * max(omega_bar, 1.0)})
    if res.success and res.fun < best:
        best, w_best = float(res.fun), float(res.x)
    return best, w_best


def hminus_system(cl: ClosedLoop) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of T_rf, or of its dual when T_rf is wide, so that σ_min = sqrt(λ_min(GᴴG))."""
    if cl.C.shape[0] >= cl.Bf.shape[1]:
        return cl.A, cl.Bf, cl.C, cl.Df
    return cl.A.T, cl.C.T, cl.Bf.T, cl.Df.T


def sym_basis(n: int) -> np.ndarray:
    """Basis of the symmetric n×n matrices, shape (n(n+1)/2, n, n)."""
    rows, cols = np.triu_indices(n)
    S = np.zeros((len(rows), n, n))
    S[np.arange(len(rows)), rows, cols] = 1.0
    S[np.arange(len(rows)), cols, rows] = 1.0
    return S


def gkyp_matrix(A, B, C, D, P, Q, t, omega_bar: float) -> np.ndarray:
    """The GKYP matrix of the low-frequency H- condition (numpy; P, Q may be stacks (K, n, n)).

        [ -AᵀQA + AᵀP + PA + ω̄²Q - CᵀC    PB - AᵀQB - CᵀD    ]
        [ BᵀP - BᵀQA - DᵀC              -BᵀQB - DᵀD + t I   ]

    M < 0 with Q >= 0 certifies σ_min(G(jω))² > t on |ω| <= ω̄ (Iwasaki & Hara 2005).
    """
    m = B.shape[1]
    M11 = -A.T @ Q @ A + A.T @ P + P @ A + omega_bar ** 2 * Q - C.T @ C
    M12 = P @ B - A.T @ Q @ B - C.T @ D
    M22 = -B.T @ Q @ B - D.T @ D + t * np.eye(m)
    batch = np.broadcast_shapes(np.shape(P)[:-2], np.shape(Q)[:-2])
    M11, M12, M22 = (np.broadcast_to(X, batch + X.shape[-2:]) for X in (M11, M12, M22))
    return np.concatenate([np.concatenate([M11, M12], axis=-1),
                           np.concatenate([np.swapaxes(M12, -1, -2), M22], axis=-1)], axis=-2)


def affine_lmi(values: np.ndarray, at_zero: np.ndarray, x: cp.Expression) -> cp.Expression:
    """cvxpy expression of the affine matrix map x ↦ M(0) + Σ_k x_k (M(e_k) - M(0)).

    ``values`` stacks M(e_k) for the basis vectors e_k. One sparse-free matrix
    product compiles an order of magnitude faster than the same map written
    with cvxpy matrix atoms, which is what keeps the design of large networks
    tractable. The map is symmetrised, as the LMIs are.
    """
    k = at_zero.shape[0]
    F = values - at_zero[None]
    F = 0.5 * (F + np.swapaxes(F, -1, -2))
    F0 = 0.5 * (at_zero + at_zero.T)
    # Column-major flattening matches cp.reshape(order="F").
    Fmat = F.transpose(0, 2, 1).reshape(F.shape[0], k * k).T
    return cp.reshape(F0.T.reshape(-1) + Fmat @ x, (k, k), order="F")


# One thread: faer's parallel factorisation is not guaranteed to be bit-reproducible.
SOLVER_SETTINGS = ({"max_threads": 1}, {"max_threads": 1, "direct_solve_method": "qdldl"})


def solve(problem: cp.Problem, accept_inaccurate: bool = False) -> str:
    """Solve with Clarabel, retrying with the QDLDL factorisation unless the status is optimal."""
    status = "solver_error"
    for settings in SOLVER_SETTINGS:
        try:
            with warnings.catch_warnings():
                # The status carries the same information; callers decide what to do with it.
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=cp.CLARABEL, **settings)
            status = problem.status
        except cp.error.SolverError:
            status = "solver_error"
        if status == cp.OPTIMAL or (accept_inaccurate and status == cp.OPTIMAL_INACCURATE):
            break
    return status


def _verified_t(A, B, C, D, P, Q, t, omega_bar: float) -> float | None:
    """Largest t' <= t with M(P, Q⁺, t') <= 0 (Q⁺ = Q projected on the PSD cone), or None.

    Turns an inaccurate solver answer into a checked certificate: (P, Q⁺, t')
    satisfy the GKYP inequality up to round-off (1e-11 relative), so √t' is a valid lower
    bound of the H- index whatever the solver's status said.
    """
    lam, V = np.linalg.eigh(0.5 * (Q + Q.T))
    Qp = (V * np.maximum(lam, 0.0)) @ V.T
    P = 0.5 * (P + P.T)

    # Exact null directions of M (e.g. states no fault reaches) sit at ±1e-16: allow round-off.
    tol = 1e-11 * max(1.0, np.abs(gkyp_matrix(A, B, C, D, P, Qp, t, omega_bar)).max())

    def lam_max(s):
        return np.linalg.eigvalsh(gkyp_matrix(A, B, C, D, P, Qp, s, omega_bar)).max() - tol

    if lam_max(0.0) > 0:
        return None
    if lam_max(t) <= 0:
        return t
    lo, hi = 0.0, t
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if lam_max(mid) <= 0 else (lo, mid)
    return lo


def hminus_lmi(model: RelativeModel, L: np.ndarray, omega_bar: float,
               return_multipliers: bool = False):
    """H- index over |ω| <= ω̄ from the GKYP analysis LMI: max β² s.t. M(P, Q, β²) <= 0, Q >= 0.

    P is symmetric and sign-indefinite, Q >= 0. An ``optimal_inaccurate`` answer
    of Clarabel (after a retry with another factorisation) is accepted only if
    its multipliers pass the check of :func:`_verified_t` and lose less than
    0.1 % of β²; otherwise :class:`CertificationError`. With
    ``return_multipliers`` also returns (P, Q, β²) for the synthesis step.
    """
    A, B, C, D = hminus_system(closed_loop(model, L))
    n = A.shape[0]
    if not B.any() or not C.any():
        # No fault reaches the output through the states (e.g. a structured gain that leaves every
        # state open loop in the sensor scenario): G = D at every frequency, and P = Q = 0 with
        # t = λ_min(DᵀD) satisfy M <= 0 exactly. The LMI solver struggles with this degenerate case.
        t = max(float(np.linalg.eigvalsh(D.T @ D).min()), 0.0)
        if return_multipliers:
            return math.sqrt(t), (np.zeros((n, n)), np.zeros((n, n)), t)
        return math.sqrt(t)
    S = sym_basis(n)
    ns = S.shape[0]
    Z = np.zeros((1, n, n))
    # Variables x = (p, q, t): P = Σ p_k S_k, Q = Σ q_k S_k.
    basis = np.concatenate([gkyp_matrix(A, B, C, D, S, Z, 0.0, omega_bar),
                            gkyp_matrix(A, B, C, D, Z, S, 0.0, omega_bar),
                            gkyp_matrix(A, B, C, D, Z, Z, 1.0, omega_bar)])
    at_zero = gkyp_matrix(A, B, C, D, Z, Z, 0.0, omega_bar)[0]
    x = cp.Variable(2 * ns + 1)
    M = affine_lmi(basis, at_zero, x)
    Qexpr = affine_lmi(S, np.zeros((n, n)), x[ns:2 * ns])
    problem = cp.Problem(cp.Maximize(x[-1]), [M << 0, Qexpr >> 0])
    status = solve(problem, accept_inaccurate=True)
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or x.value is None:
        raise CertificationError(f"Clarabel reports {status!r} on the GKYP analysis LMI")
    t = max(float(x.value[-1]), 0.0)
    P = np.tensordot(x.value[:ns], S, axes=1)
    Q = np.tensordot(x.value[ns:2 * ns], S, axes=1)
    if status != cp.OPTIMAL:
        checked = _verified_t(A, B, C, D, P, Q, t, omega_bar)
        if checked is None or checked < (1 - 1e-3) * t:
            raise CertificationError(f"Clarabel reports {status!r} on the GKYP analysis LMI "
                                     "and its multipliers do not verify")
        t = checked
    if return_multipliers:
        return math.sqrt(t), (P, Q, t)
    return math.sqrt(t)


def dc_gain(model: RelativeModel, L: np.ndarray) -> np.ndarray:
    """T_rf(0) = D̄_f - C̄ A_L⁻¹ B_fL (A_L stable)."""
    cl = closed_loop(model, L)
    return cl.Df - cl.C @ np.linalg.solve(cl.A, cl.Bf)


def signature_gains(model: RelativeModel, L: np.ndarray) -> np.ndarray:
    """Gains of the structure matrix: entry (b, j) = ||T_rf(0)[block b, faults of member j]||_2.

    Rows are the residual blocks (neighbour order), columns the members (i, N_i).
    The DC gain is used because the faults are steps and pulses and the
    residual is evaluated as an RMS over a window much longer than the
    observer's time constants, so the steady-state response decides which
    blocks fire. ||·||_2 is the largest singular value of the block.
    """
    T0 = dc_gain(model, L)
    g = np.zeros(model.signature().shape)
    for b, nb in enumerate(model.neighbors):
        for j, member in enumerate(model.members):
            block = T0[model.block_slice(nb), model.fault_slice(member)]
            g[b, j] = np.linalg.norm(block, 2) if block.size else 0.0
    return g


def signature_margin(model: RelativeModel, L: np.ndarray) -> float:
    """min on-signature gain / max off-signature gain (DC); inf without off-signature entries."""
    if spectral_abscissa(model, L) >= 0:
        return 0.0
    sig = model.signature()
    g = signature_gains(model, L)
    if sig.all():
        return math.inf
    off = float(g[~sig].max())
    on = float(g[sig].min())
    # A structured gain makes the off-signature gains zero up to round-off (~1e-17): that is inf, not 1e15.
    return math.inf if off <= 1e-12 * max(float(g.max()), 1e-300) else on / off


def certify(model: RelativeModel, L: np.ndarray, *, beta1: float, beta2: float, omega_bar: float,
            lmi: bool = True) -> Certificate:
    """All certified numbers of gain ``L`` (the LMI only when ``lmi``)."""
    L = np.asarray(L, dtype=float)
    alpha = spectral_abscissa(model, L)
    stable = alpha < 0
    if not stable:
        return Certificate(False, alpha, math.inf, 0.0, None, (0.0, float(omega_bar)), -math.inf, 0.0)
    h2 = h2_norm(model, L)
    hm, _ = hminus_grid(model, L, omega_bar)
    hm_lmi = hminus_lmi(model, L, omega_bar) if lmi else None
    return Certificate(True, alpha, h2, hm, hm_lmi, (0.0, float(omega_bar)),
                       beta2 * hm - beta1 * h2, signature_margin(model, L))
