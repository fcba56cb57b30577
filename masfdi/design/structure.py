"""Isolation-aware gain structure, its start per agent and its certificate.

Why a structure: with a full gain every residual block corrects every state
estimate, so a fault of neighbour j moves agent i's estimate of its own state
and reaches the blocks r_ik, k != j. A DC signature ratio > 1 does not stop a
large fault from lifting those blocks over the threshold. The gain structure
(rows = states of x_Ni, columns = residual blocks) removes the path instead:

* the rows of neighbour k's state take correction from block k only;
* the rows of agent i's own state take none when A_i decays at least at
  ``design.open_loop_rate`` (mode ``structured``). Then e_i evolves on its own,
  e_k is driven by z_ik only, and a fault of j reaches r_ij alone (a fault of
  i reaches every block): every off-signature transfer is exactly zero, at
  every amplitude and frequency;
* an own state that is unstable or slower needs correction (mode ``mixed``):
  its rows are free, and the off-signature DC gains are bounded so that the
  largest amplitude of interest (``design.headroom`` x the largest listed
  amplitude of that member) leaks less than an estimate of the threshold,
  ``||T_rf(0)[b, j]||_2 a_j <= J_est``. J_est (:func:`noise_level`) is the
  stationary RMS of the noisy residual, which lies below the calibrated
  threshold (a margin times a sup of windowed RMS values), so the bound errs
  on the safe side; the calibrated thresholds then certify the range
  (:mod:`masfdi.design.isolation_range`).

Both are linear in the gain, so they enter the H2/H- iteration of
:mod:`masfdi.design.synthesis` as a sparsity pattern and as convex norm constraints
(:func:`choose_start` picks the structure and the start of one agent).
:func:`certify_isolation` recomputes every block's transfer of the final gain
(DC and the largest over the H- band), independently of the optimiser; with
``design.isolation = "auto"`` the certificate also records why its gain was
chosen (:mod:`masfdi.design.auto_choice`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are, solve_continuous_lyapunov
from scipy.optimize import minimize_scalar

from masfdi.design import norms
from masfdi.design.auto_choice import AutoChoice, choice_from_dict, choice_summary
from masfdi.files import json_number
from masfdi.model.relative import RelativeModel


# --------------------------------------------------------------------------- gain structure

def gain_mask(model: RelativeModel, own_rows: bool) -> np.ndarray:
    """Entries of L (n x nz) that may be non-zero: neighbour k's rows from block k; own rows if ``own_rows``."""
    mask = np.zeros((model.n, model.nz), dtype=bool)
    if own_rows:
        mask[model.state_slice(model.agent), :] = True
    for nb in model.neighbors:
        mask[model.state_slice(nb), model.block_slice(nb)] = True
    return mask


def own_rate(model: RelativeModel) -> float:
    """Decay rate -max Re λ(A_i) of the agent's own state (negative if unstable)."""
    s = model.state_slice(model.agent)
    return float(-np.max(np.linalg.eigvals(model.A[s, s]).real))


def pair_gain(model: RelativeModel, noise_weight: float = 1.0) -> np.ndarray:
    """Structured start: own rows zero, neighbour k's rows the Kalman gain of (A_k, z_ik) alone.

    z_ik = C_i x_i - C_k x_k + D_di d_i - D_dk d_k: for x_k the measurement is
    -C_k x_k with noise D̄_d[block k] d (correlated with B_dk d_k). R is made
    regular with ``noise_weight``·I as for L0; a tiny state weight keeps the
    Riccati solution stabilising when B_dk = 0. Raises LinAlgError/ValueError
    when (A_k, C_k) is not detectable.
    """
    L = np.zeros((model.n, model.nz))
    for nb in model.neighbors:
        s, rows = model.state_slice(nb), model.block_slice(nb)
        A, C = model.A[s, s], model.C[rows, s]
        Bd, Dd = model.Bd[s, :], model.Dd[rows, :]
        R = Dd @ Dd.T
        if np.linalg.matrix_rank(R) < R.shape[0]:
            R = R + noise_weight * np.eye(R.shape[0])
        S = Bd @ Dd.T
        Y = solve_continuous_are(A.T, C.T, Bd @ Bd.T + 1e-6 * np.eye(A.shape[0]), R, s=S)
        L[s, rows] = np.linalg.solve(R, (Y @ C.T + S).T).T
    return L


def noise_level(model: RelativeModel, L: np.ndarray, power: float, correlation_time: float) -> float:
    """Estimate of the threshold: the largest stationary RMS of a residual component under the noise.

    The band-limited noise is taken as white with intensity ``power`` for the
    states (A_L W + W A_Lᵀ + power B_dL B_dLᵀ = 0) plus its held sample
    (variance power / t_c) through the feedthrough D̄_d. The calibrated
    threshold is a margin times the sup of windowed RMS values of the same
    residual, so it lies above this level.
    """
    cl = norms.closed_loop(model, L)
    W = solve_continuous_lyapunov(cl.A, -power * cl.Bd @ cl.Bd.T)
    var = np.diag(cl.C @ W @ cl.C.T) + (power / correlation_time) * np.diag(cl.Dd @ cl.Dd.T)
    return float(np.sqrt(np.max(np.maximum(var, 0.0))))


def amplitudes_of_interest(model: RelativeModel, faults, headroom: float) -> np.ndarray:
    """Per member of (i, N_i): headroom x the largest listed amplitude of that member's faults.

    A member without a listed fault gets the largest listed amplitude of any
    agent; without any listed fault every entry is NaN (nothing to protect).
    The amplitude of a fault is its largest entry in absolute value.
    """
    amp = {}
    for f in faults:
        a = max(abs(x) for x in f.amplitude)
        amp[f.agent] = max(amp.get(f.agent, 0.0), a)
    fallback = max(amp.values()) if amp else math.nan
    return np.array([headroom * amp.get(m, fallback) for m in model.members])


def leak_bounds(model: RelativeModel, noise: float, amplitudes: np.ndarray) -> np.ndarray:
    """Bound on the DC gain of each off-signature entry (b, j): J_est / a_j; inf on the signature."""
    sig = model.signature()
    bound = np.full(sig.shape, math.inf)
    for j, a in enumerate(amplitudes):
        if math.isfinite(a) and a > 0:
            bound[~sig[:, j], j] = noise / a
    return bound


# --------------------------------------------------------------------------- certificate

def block_gains(model: RelativeModel, L: np.ndarray, omega_bar: float,
                points: int = norms.GRID_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(DC, band) gains ||T_rf(jω)[block b, faults of member j]||_2 of every (b, j).

    DC from T_rf(0) = D̄_f - C̄ A_L⁻¹ B_fL; band = the largest over |ω| <= ω̄ from
    a uniform grid of ``points`` frequencies refined by a bounded Brent search
    around each entry's grid maximum. Computed from the closed loop directly,
    not from any quantity of the synthesis.
    """
    cl = norms.closed_loop(model, L)
    sig = model.signature()
    blocks = [(b, j, model.block_slice(nb), model.fault_slice(m))
              for b, nb in enumerate(model.neighbors) for j, m in enumerate(model.members)]

    def gains_at(omegas):
        G = norms.frequency_response(cl.A, cl.Bf, cl.C, cl.Df, omegas)
        out = np.zeros((len(np.atleast_1d(omegas)),) + sig.shape)
        for b, j, rows, cols in blocks:
            blk = G[:, rows, cols]
            if blk.size:
                out[:, b, j] = np.linalg.svd(blk, compute_uv=False)[:, 0]
        return out

    dc = np.abs(gains_at([0.0])[0])
    grid = np.linspace(0.0, omega_bar, points)
    g = gains_at(grid)
    band = g.max(axis=0)
    for b, j, _, _ in blocks:
        k = int(np.argmax(g[:, b, j]))
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, points - 1)]
        if hi > lo and band[b, j] > 0:
            res = minimize_scalar(lambda w: -float(gains_at([w])[0, b, j]), bounds=(lo, hi), method="bounded",
                                  options={"xatol": 1e-10 * max(omega_bar, 1.0)})
            if res.success:
                band[b, j] = max(band[b, j], -float(res.fun))
    return dc, np.maximum(band, dc)


@dataclass(frozen=True)
class IsolationCertificate:
    """Off-signature transfers of one gain, recomputed from the closed loop.

    ``mode``: ``structured`` (own state open loop: off-signature transfers zero
    by structure), ``mixed`` (own rows corrected, off-signature DC gains bounded
    by ``leak_bound``), ``threshold`` (full gain with those bounds) or
    ``dc-ratio`` (full gain, DC signature ratio kept) or ``L0`` (the Riccati
    gain, chosen by ``auto``). ``dc`` and ``band`` are the block gains of
    :func:`block_gains` for every (block, member); ``choice`` the candidates
    and the rule's reason when the spec asked for ``auto``.
    """

    mode: str
    signature: np.ndarray       # (blocks, members) bool
    dc: np.ndarray              # (blocks, members)
    band: np.ndarray            # (blocks, members)
    structural_zero: bool       # the gain's sparsity makes every off-signature transfer zero
    leak_bound: np.ndarray | None = None  # design-time bound on the off-signature DC gains
    noise_estimate: float | None = None   # J_est used for leak_bound
    choice: AutoChoice | None = None    # design.isolation = "auto": why this gain (see choose_auto)

    def __post_init__(self):
        for name in ("dc", "band"):
            if getattr(self, name).shape != self.signature.shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, "
                                 f"expected {self.signature.shape}")

    @property
    def max_off_dc(self) -> float:
        off = self.dc[~self.signature]
        return float(off.max()) if off.size else 0.0

    @property
    def max_off_band(self) -> float:
        off = self.band[~self.signature]
        return float(off.max()) if off.size else 0.0


def is_structural(model: RelativeModel, L: np.ndarray) -> bool:
    """Own rows zero and neighbour k's rows zero outside block k (exactly)."""
    return not np.any(L[~gain_mask(model, own_rows=False)])


def certify_isolation(model: RelativeModel, L: np.ndarray, omega_bar: float, mode: str,
                      leak_bound: np.ndarray | None = None, noise_estimate: float | None = None,
                      choice: AutoChoice | None = None) -> IsolationCertificate:
    dc, band = block_gains(model, L, omega_bar)
    return IsolationCertificate(mode, model.signature(), dc, band, is_structural(model, L),
                                leak_bound, noise_estimate, choice)


def isolation_summary(cert: IsolationCertificate) -> dict:
    """JSON of a certificate: off-signature gains as [[block neighbour index, member index, dc, band], ...]."""
    off = [[int(b), int(j), float(cert.dc[b, j]), float(cert.band[b, j])]
           for b, j in zip(*np.nonzero(~cert.signature))]
    out = {"mode": cert.mode, "structural_zero": bool(cert.structural_zero),
           "max_off_signature_dc": cert.max_off_dc, "max_off_signature_band": cert.max_off_band,
           "off_signature": off}
    if cert.leak_bound is not None:
        lb = cert.leak_bound[~cert.signature]
        out["leak_bound_dc"] = json_number(float(lb.min())) if lb.size else None
        out["noise_estimate"] = json_number(cert.noise_estimate)
    if cert.choice is not None:
        out["auto"] = choice_summary(cert.choice)
    return out


def isolation_from_dict(d: dict, model: RelativeModel) -> IsolationCertificate:
    """Inverse of :func:`isolation_summary` (the bound is restored as its smallest value)."""
    sig = model.signature()
    dc, band = np.zeros(sig.shape), np.zeros(sig.shape)
    for b, j, g0, gb in d["off_signature"]:
        dc[b, j], band[b, j] = g0, gb
    bound = None
    if "leak_bound_dc" in d:
        bound = np.full(sig.shape, math.inf)
        bound[~sig] = math.inf if d["leak_bound_dc"] is None else float(d["leak_bound_dc"])
    return IsolationCertificate(str(d["mode"]), sig, dc, band, bool(d["structural_zero"]), bound,
                                None if d.get("noise_estimate") is None else float(d["noise_estimate"]),
                                choice_from_dict(d["auto"]) if "auto" in d else None)


# --------------------------------------------------------------------------- choice per agent

@dataclass(frozen=True)
class StructuredStart:
    """Where the H2/H- iteration of one agent starts and what it must keep."""

    mode: str                      # structured | mixed | threshold
    L: np.ndarray                  # stable start gain
    mask: np.ndarray | None        # sparsity kept by every step (None: full gain)
    leak_bound: np.ndarray | None  # off-signature DC gain bounds (None: zero by structure)
    noise_estimate: float | None


OWN_SCALES = (0.0,) + tuple(2.0 ** -k for k in range(8, -1, -1))  # 0, 1/256, ..., 1: own rows = s x L0's
PAIR_SCALES = (1.0, 0.5, 0.25, 0.1, 0.0)  # neighbour rows = s x the pair Kalman gains


def _scaled_pair(model: RelativeModel, Lp: np.ndarray, open_loop_rate: float, objective) -> np.ndarray:
    """s·Lp with the best certified objective among :data:`PAIR_SCALES` whose decay rate is at least
    min(open_loop_rate, Lp's): the Kalman gains of the pairs minimise the estimation error, not the
    H2/H- objective, and with the structure a smaller correction of a neighbour's state absorbs less
    of a fault."""
    need = max(-open_loop_rate, norms.spectral_abscissa(model, Lp))
    best, best_obj = Lp, -math.inf
    for scale in PAIR_SCALES:
        L = scale * Lp
        if norms.spectral_abscissa(model, L) > need + 1e-12:
            continue
        obj = objective(L)
        if obj > best_obj:
            best, best_obj = L, obj
    return best


def choose_start(model: RelativeModel, L0: np.ndarray, faults, *, mode: str, headroom: float,
                 open_loop_rate: float, noise_weight: float, power: float, correlation_time: float,
                 beta1: float = 1.0, beta2: float = 1.0, omega_bar: float = 1.0) -> StructuredStart:
    """Pick the structure of one agent (``mode`` = the spec's ``design.isolation``, not dc-ratio).

    ``structured``: own state open loop if it decays at >= ``open_loop_rate``;
    else (or if a neighbour's pair (A_k, C_k) is not detectable, or the start
    is unstable) the mixed structure. Neighbour rows: :func:`pair_gain` scaled
    by :func:`_scaled_pair` (β1, β2, ω̄ are the objective's).
    own rows s·L0's own rows with the smallest s in :data:`OWN_SCALES` whose
    start meets the leak bounds and decays at >= ``open_loop_rate`` (else the
    fastest that meets them, else the stable one with the smallest leak
    ratio). ``threshold``: the full gain from L0 with leak bounds.
    """
    amps = amplitudes_of_interest(model, faults, headroom)

    def bounded(L, m, mask):
        noise = noise_level(model, L, power, correlation_time)
        return StructuredStart(m, L, mask, leak_bounds(model, noise, amps), noise)

    if mode == "threshold":
        return bounded(L0, "threshold", None)
    try:
        Lp = pair_gain(model, noise_weight)
    except (np.linalg.LinAlgError, ValueError):
        return bounded(L0, "threshold", None)
    if own_rate(model) >= open_loop_rate and norms.spectral_abscissa(model, Lp) < 0:
        def objective(L):
            return norms.certify(model, L, beta1=beta1, beta2=beta2, omega_bar=omega_bar, lmi=False).objective
        Lp = _scaled_pair(model, Lp, open_loop_rate, objective)
        return StructuredStart("structured", Lp, gain_mask(model, own_rows=False), None, None)
    own = model.state_slice(model.agent)
    best, best_key = None, None
    for scale in OWN_SCALES[1:]:
        L = Lp.copy()
        L[own, :] = scale * L0[own, :]
        alpha = norms.spectral_abscissa(model, L)
        if alpha >= 0:
            continue
        cand = bounded(L, "mixed", gain_mask(model, own_rows=True))
        g = norms.signature_gains(model, L)
        fin = np.isfinite(cand.leak_bound)
        ratio = float(np.max(g[fin] / cand.leak_bound[fin])) if fin.any() else 0.0
        meets = ratio <= 1.0
        if meets and -alpha >= open_loop_rate:
            return cand
        key = (meets, -alpha if meets else -ratio)
        if best_key is None or key > best_key:
            best, best_key = cand, key
    return best if best is not None else bounded(L0, "threshold", None)
