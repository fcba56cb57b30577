"""Isolation-aware gain structure, its certificate, and the certified isolation range.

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
  on the safe side; the calibrated thresholds then certify the range.

Both are linear in the gain, so they enter the H2/H- iteration of
:mod:`masfdi.design` as a sparsity pattern and as convex norm constraints.
:func:`certify_isolation` recomputes every block's transfer of the final gain
(DC and the largest over the H- band), independently of the optimiser.

:func:`isolation_range` turns a design and calibrated thresholds into the
amplitudes of a constant fault for which agent i's own pattern equals the
signature at steady state, noise-free: see its docstring for what exactly it
certifies.

:func:`choose_auto` (``design.isolation = "auto"``) picks per agent among the
structured, the dc-ratio and the L0 gain by those ranges for the listed
faults, at each candidate's predicted threshold (margin x :func:`noise_sup`, a
local simulation of the calibration): the candidate whose listed faults lie
deepest inside their ranges, counted per fault (:data:`AUTO_RULE`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are, solve_continuous_lyapunov
from scipy.optimize import minimize_scalar

from . import norms
from .relative import RelativeModel
from .runtime import zoh

ZERO_GAIN = 1e-12  # relative to the largest block gain: below it a transfer counts as zero (round-off)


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
    choice: "AutoChoice | None" = None    # design.isolation = "auto": why this gain (see choose_auto)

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
                      choice: "AutoChoice | None" = None) -> IsolationCertificate:
    dc, band = block_gains(model, L, omega_bar)
    return IsolationCertificate(mode, model.signature(), dc, band, is_structural(model, L),
                                leak_bound, noise_estimate, choice)


def _num(x):
    return float(x) if x is not None and math.isfinite(x) else None


def isolation_summary(cert: IsolationCertificate) -> dict:
    """JSON of a certificate: off-signature gains as [[block neighbour index, member index, dc, band], ...]."""
    off = [[int(b), int(j), float(cert.dc[b, j]), float(cert.band[b, j])]
           for b, j in zip(*np.nonzero(~cert.signature))]
    out = {"mode": cert.mode, "structural_zero": bool(cert.structural_zero),
           "max_off_signature_dc": cert.max_off_dc, "max_off_signature_band": cert.max_off_band,
           "off_signature": off}
    if cert.leak_bound is not None:
        lb = cert.leak_bound[~cert.signature]
        out["leak_bound_dc"] = _num(float(lb.min())) if lb.size else None
        out["noise_estimate"] = _num(cert.noise_estimate)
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


# --------------------------------------------------------------------------- isolation range

@dataclass(frozen=True)
class IsolationRange:
    """Amplitudes a of a constant fault a·v of ``fault_agent`` that agent ``agent``'s pattern isolates.

    For a in (a_detect, a_leak): at steady state and without noise, every
    on-signature block of r_agent has a channel with |r_ss| > J_th, and every
    channel of every off-signature block has |r_ss| < J_th. ``*_band``: the same
    for the peak of the steady-state response to a·v·cos(ωt), for every
    |ω| <= ω̄ at once. ``a_leak_pulse``: below it, the windowed RMS J of every
    off-signature channel stays under J_th for the whole listed pulse, its
    transient included (noise-free; inf when no pulse length was given).
    a_leak is inf where the off-signature transfer is zero, a_detect inf where
    an on-signature block does not see the fault. :attr:`in_range` needs both
    leak ends: a block lit during the transient spoils the pattern as a steady
    one does.
    """

    fault_agent: int
    agent: int
    amplitude: float      # the listed fault's amplitude (largest |entry|)
    a_detect: float
    a_leak: float
    a_detect_band: float
    a_leak_band: float
    a_leak_pulse: float = math.inf

    @property
    def upper(self) -> float:
        """The range's upper end: the smaller of the steady-state and the pulse leak limits."""
        return min(self.a_leak, self.a_leak_pulse)

    @property
    def in_range(self) -> bool:
        return self.a_detect < self.amplitude < self.upper

    @property
    def nonempty(self) -> bool:
        return self.a_detect < self.a_leak


def _range_at(G: np.ndarray, v: np.ndarray, model: RelativeModel, member: int, threshold: float
              ) -> tuple[float, float]:
    """(a_detect, a_leak) from one fault-to-residual matrix G (nz x faults of member)."""
    g = np.abs(G @ v)  # |r_c| per unit amplitude
    scale = max(float(g.max()), 1e-300)
    g = np.where(g <= ZERO_GAIN * scale, 0.0, g)
    col = model.members.index(member)
    sig = model.signature()[:, col]
    need, leak = 0.0, 0.0
    for b, nb in enumerate(model.neighbors):
        gb = float(g[model.block_slice(nb)].max())
        if sig[b]:
            need = max(need, threshold / gb if gb > 0 else math.inf)
        else:
            leak = max(leak, gb)
    return need, (threshold / leak if leak > 0 else math.inf)


def isolation_range(model: RelativeModel, L: np.ndarray, threshold: float, fault_agent: int,
                    direction: np.ndarray, omega_bar: float, amplitude: float = math.nan,
                    points: int = norms.GRID_POINTS, pulse: tuple[float, float, float] | None = None
                    ) -> IsolationRange:
    """Certified isolation range of agent ``model.agent`` for faults ``a·v`` of ``fault_agent``.

    ``direction`` v is the fault vector (one entry per fault channel of that
    member) scaled so that its largest |entry| is 1; ``amplitude`` is the listed
    amplitude (for :attr:`IsolationRange.in_range`). What it certifies, given
    J_r = windowed RMS of r: at steady state a constant fault adds r_ss = a T_rf(0) v
    to every window, so J_c ≈ |r_ss,c| on top of the noise. The range compares
    |r_ss,c| with J_th noise-free; with noise an off-signature channel close
    to a_leak can still cross J_th, and an on-signature one just above a_detect
    fires only once the window has filled. The band values use the grid of
    ``points`` frequencies on [0, ω̄] (no refinement: they are reported, the
    DC values decide). ``pulse`` = (duration, step, window) of the listed
    pulse and the evaluation adds a_leak_pulse (:func:`pulse_leak`).
    """
    if fault_agent not in model.members:
        raise ValueError(f"agent {fault_agent} is not agent {model.agent} or one of its neighbours")
    v = np.asarray(direction, dtype=float)
    cols = model.fault_slice(fault_agent)
    if v.shape != (cols.stop - cols.start,):
        raise ValueError(f"direction has shape {v.shape}, expected ({cols.stop - cols.start},)")
    cl = norms.closed_loop(model, L)
    T = norms.frequency_response(cl.A, cl.Bf, cl.C, cl.Df, np.linspace(0.0, omega_bar, points))[:, :, cols]
    per = [_range_at(G, v, model, fault_agent, threshold) for G in T]
    T0 = norms.dc_gain(model, L)[:, cols]
    a_det, a_leak = _range_at(T0, v, model, fault_agent, threshold)
    a_pulse = math.inf
    if pulse is not None:
        duration, step, window = pulse
        peak = pulse_leak(model, L, fault_agent, v, duration=duration, step=step, window=window)
        a_pulse = threshold / peak if peak > 0 else math.inf
    return IsolationRange(fault_agent, model.agent, float(amplitude), a_det, a_leak,
                          max(max(p[0] for p in per), a_det), min(min(p[1] for p in per), a_leak), a_pulse)


def network_ranges(design, thresholds: dict[int, float]) -> list[IsolationRange]:
    """One :class:`IsolationRange` per listed fault of ``design.spec`` and agent that sees it in z_i."""
    spec, w = design.spec, design.spec.design
    out = []
    for f in spec.faults:
        vec = f.vector(spec.agent(f.agent).nf)
        amp = float(np.max(np.abs(vec)))
        if amp == 0.0:
            continue
        for ad in design.agents:
            if f.agent in ad.model.members:
                out.append(isolation_range(ad.model, ad.L, thresholds[ad.model.agent], f.agent, vec / amp,
                                           w.omega_bar, amp, pulse=(f.stop - f.start, spec.simulation.step,
                                                                    spec.evaluation.window)))
    return out


def ranges_to_json(ranges: list[IsolationRange]) -> list[dict]:
    """report.json entries (inf -> null)."""
    return [{"fault_agent": r.fault_agent, "agent": r.agent, "amplitude": r.amplitude,
             "a_detect": _num(r.a_detect), "a_leak": _num(r.a_leak),
             "a_detect_band": _num(r.a_detect_band), "a_leak_band": _num(r.a_leak_band),
             "a_leak_pulse": _num(r.a_leak_pulse), "in_range": bool(r.in_range)} for r in ranges]


RANGE_STATEMENT = ("for a constant fault a·v of the listed direction v, a in (a_detect, min(a_leak, a_leak_pulse)): "
                   "at steady state and without noise, every residual block that should fire has a channel with "
                   "|r_ss| > J_th and every other block of the agent stays below J_th, at steady state (a_leak) "
                   "and through the whole listed pulse, transient included (a_leak_pulse); J adds the noise on top")


def range_report(design, thresholds: dict[int, float]) -> dict:
    """The ``isolation_ranges`` object for report.json: what is certified, the ranges, the warnings."""
    ranges = network_ranges(design, thresholds)
    return {"certifies": RANGE_STATEMENT, "ranges": ranges_to_json(ranges), "warnings": range_warnings(ranges)}


def range_warnings(ranges: list[IsolationRange]) -> list[str]:
    """One line per (fault, agent) whose listed amplitude is outside the certified range."""
    lines = []
    for r in ranges:
        if r.in_range:
            continue
        where = f"[{r.a_detect:.3g}, {'inf' if math.isinf(r.upper) else f'{r.upper:.3g}'})"
        if r.amplitude <= r.a_detect:
            why = ("below a_detect: some block that should fire stays under J_th at steady state"
                   if math.isfinite(r.a_detect) else "an on-signature block does not see this fault at all")
        elif r.amplitude >= r.a_leak:
            why = "above a_leak: a block that should stay quiet exceeds J_th at steady state"
        else:
            why = ("above a_leak_pulse: a block that should stay quiet exceeds J_th during the pulse's transient "
                   "(below it at steady state)")
        lines.append(f"fault of agent {r.fault_agent} (amplitude {r.amplitude:g}): agent {r.agent} "
                     f"certifies isolation for amplitudes in {where} only; {why}")
    return lines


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


# --------------------------------------------------------------------------- auto: the best of the candidates

AUTO_ORDER = ("structured", "dc-ratio", "L0")  # candidates of design.isolation = "auto", safest first
LOCAL_RUNS = 4  # fault-free runs of the neighbourhood behind one threshold prediction (calibration uses 3-10)
LOCAL_SECONDS = 600.0  # at most this much of each run is simulated: the sup grows only slowly beyond it


def _windowed_rms(sq: np.ndarray, w: int, first: int) -> np.ndarray:
    """J after each sample k >= ``first`` of squared residuals ``sq`` (time on axis 0): the RMS of the
    last ``w`` samples, missing ones counting as zero, as :class:`masfdi.runtime.WindowedRMS` keeps it."""
    csum = np.concatenate([np.zeros((1,) + sq.shape[1:]), np.cumsum(sq, axis=0)])
    k = np.arange(first, sq.shape[0]) + 1
    return np.sqrt(np.maximum(csum[k] - csum[np.maximum(k - w, 0)], 0.0) / w)


def noise_sup(model: RelativeModel, L: np.ndarray, *, step: float, window: float, t_skip: float,
              run_length: float, power: float, correlation_time: float, runs: int = LOCAL_RUNS) -> float:
    """Prediction of the sup that agent i's threshold calibration takes (the threshold is a margin times
    it): the sup, over ``runs`` fault-free runs of ``run_length`` seconds after t_skip, of the largest
    windowed RMS of any residual component, as ``masfdi.isolation.calibrate`` takes it from the
    co-simulations.

    Why simulate instead of a formula: the calibrated threshold is a sup of windowed RMS values,
    whose excursion above the stationary RMS depends on how slowly the residual varies against the
    window, so it differs between gains by more than the candidates' sensitivities do (the
    stationary RMS J_est of :func:`noise_level` lay 1.6-2.5x below the calibrated thresholds of
    generated networks). The neighbourhood (i, N_i) alone determines r_i: its plants and agent i's
    observer are simulated exactly as the network's reference does (zero-order hold at ``step``,
    band-limited noise held for ``correlation_time``), vectorised over the runs, with seeds from
    the agent id, so the prediction is deterministic. Runs longer than :data:`LOCAL_SECONDS` after
    t_skip are simulated for that long only (the sup over a longer run is then slightly underestimated;
    it bounds the design's time and memory).
    """
    h = step
    per = max(int(round(correlation_time / h)), 1)
    w = max(int(round(window / h)), 1)
    skip = int(round(t_skip / h))
    steps = skip + max(int(round(min(run_length, LOCAL_SECONDS) / h)), 1)
    Phi, Gam = zoh(model.A, model.Bd, h)
    PhiL, GamL = zoh(model.A - L @ model.C, L, h)
    nd = model.Bd.shape[1]
    rng = np.random.default_rng([model.agent, 0x6d617366])
    noise = math.sqrt(power / correlation_time) * rng.standard_normal((steps // per + 1, nd, runs))
    x = np.zeros((model.n, runs))
    xh = np.zeros((model.n, runs))
    sq = np.empty((steps, model.nz, runs))
    C, Dd = model.C, model.Dd
    for k in range(steps):
        d = noise[k // per]
        z = C @ x + Dd @ d
        sq[k] = np.square(z - C @ xh)
        x = Phi @ x + Gam @ d
        xh = PhiL @ xh + GamL @ z
    J = _windowed_rms(sq, w, skip)
    return float(J.max())


def pulse_leak(model: RelativeModel, L: np.ndarray, member: int, direction: np.ndarray, *, duration: float,
               step: float, window: float) -> float:
    """Largest windowed RMS, over the pulse [0, duration) and every off-signature channel of agent i, of the
    noise-free residual of a unit fault pulse ``direction`` of ``member`` (per unit amplitude).

    Why not the DC gain alone: a fault of a slow agent, or one that agent i's own-state correction
    spreads, can lift an off-signature block far above its steady-state value for seconds while the
    observer settles; J_r sees that transient. Sampled as the reference simulation samples it (zero-order
    hold at ``step``, window of ``window`` seconds); 0 where the structure makes the transfer zero.
    A pulse longer than :data:`LOCAL_SECONDS` is followed for that long (the steady state beyond it is
    a_leak's, at DC).
    """
    cols = model.fault_slice(member)
    col = model.members.index(member)
    off = np.repeat(~model.signature()[:, col], model.ny)
    if not off.any():
        return 0.0
    cl = norms.closed_loop(model, L)
    Phi, Gam = zoh(cl.A, cl.Bf[:, cols] @ direction[:, None], step)
    Cc, Dc = cl.C[off], cl.Df[off][:, cols] @ direction
    w = max(int(round(window / step)), 1)
    steps = max(int(round(min(duration, LOCAL_SECONDS) / step)), 1)
    e = np.zeros(model.n)
    sq = np.empty((steps, int(off.sum())))
    for k in range(steps):
        sq[k] = np.square(Cc @ e + Dc)
        e = Phi @ e + Gam[:, 0]
    J = _windowed_rms(sq, w, 0)
    peak = float(J.max())
    scale = float(np.abs(cl.C @ np.linalg.solve(-cl.A, cl.Bf[:, cols] @ direction)).max()) + abs(Dc).max()
    return 0.0 if peak <= ZERO_GAIN * max(scale, 1e-300) else peak


def fault_margins(model: RelativeModel, L: np.ndarray, noise_sup: float, margin: float, listed,
                  omega_bar: float, *, step: float, window: float) -> tuple[float, ...]:
    """Per listed fault (member j, direction v, amplitude a, duration): how far inside its range agent i
    keeps the fault, as a factor (> 1: inside), at the threshold J_th = margin x noise_sup.

    min(a / a_detect, ℓ_free / (a · pulse leak)): a_detect of the DC range at J_th; on the leak side
    the windowed-RMS peak of the pulse response (:func:`pulse_leak`) against the part of J_th the noise
    leaves free, ℓ_free = sqrt(J_th² − noise_sup²) (a leak ℓ and the noise add in J as sqrt(ℓ² + n²)
    for uncorrelated signals, and the noise reaches noise_sup).
    """
    threshold = margin * noise_sup
    free = math.sqrt(max(threshold ** 2 - noise_sup ** 2, 0.0))
    out = []
    for member, v, amp, duration in listed:
        r = isolation_range(model, L, threshold, member, v, omega_bar, amp, points=2)
        leak = pulse_leak(model, L, member, v, duration=duration, step=step, window=window)
        q_leak = math.inf if leak == 0.0 else free / (leak * amp)
        out.append(min(amp / r.a_detect if r.a_detect > 0 else math.inf, q_leak))
    return tuple(float(q) for q in out)


def margin_utility(q: float, headroom: float) -> float:
    """tanh(log(q) / log(headroom)): 0 at the range's edge, 0.76 a headroom inside, -0.76 a headroom
    outside, saturating both ways (a fault far outside is lost by a little or by much alike; far
    inside, more margin still buys robustness against the threshold and the noise, but less and less)."""
    if q <= 0.0:
        return -1.0
    if math.isinf(q):
        return 1.0
    return math.tanh(math.log(q) / math.log(headroom))


@dataclass(frozen=True)
class CandidateScore:
    """One candidate gain of an agent, judged by its isolation ranges at its own predicted threshold.

    ``margins`` has one entry per listed fault of (i, N_i) (:func:`fault_margins`);
    ``score`` is the mean of their :func:`margin_utility`. ``mode`` is the
    candidate's family (structured, dc-ratio, L0); ``gain_mode`` what the family's
    design produced (``mixed`` for a structured agent whose own state needs
    correction); ``threshold_estimate`` the predicted threshold, margin x :func:`noise_sup`.
    """

    mode: str
    gain_mode: str
    threshold_estimate: float
    margins: tuple[float, ...]
    score: float

    @property
    def in_range(self) -> int:
        """Listed faults inside the candidate's range."""
        return sum(q > 1.0 for q in self.margins)


@dataclass(frozen=True)
class AutoChoice:
    chosen: str                               # a mode of AUTO_ORDER
    reason: str
    candidates: tuple[CandidateScore, ...]


SCORE_TIE = 1e-9  # scores closer than this are equal: the earlier candidate of AUTO_ORDER wins
AUTO_RULE = ("per listed fault of the agent and its neighbours, q = min(a / a_detect at DC, free part of the "
             "threshold / (a x windowed-RMS peak of the pulse's off-signature response)) at the candidate's "
             "predicted threshold; score = mean of tanh(log q / log headroom); the highest score wins, "
             "ties going to the earlier of structured, dc-ratio, L0")


def listed_faults(model: RelativeModel, faults) -> list[tuple[int, np.ndarray, float, float]]:
    """(member, direction v with max |v| = 1, amplitude a, duration) of every listed fault of (i, N_i)
    with a > 0."""
    out = []
    for f in faults:
        if f.agent not in model.members:
            continue
        cols = model.fault_slice(f.agent)
        vec = f.vector(cols.stop - cols.start)
        amp = float(np.max(np.abs(vec))) if vec.size else 0.0
        if amp > 0.0:
            out.append((f.agent, vec / amp, amp, f.stop - f.start))
    return out


def score_candidate(model: RelativeModel, L: np.ndarray, mode: str, gain_mode: str, listed, *, headroom: float,
                    omega_bar: float, margin: float, **estimate) -> CandidateScore:
    """:class:`CandidateScore` of gain L; ``estimate`` are the keyword arguments of :func:`noise_sup`."""
    sup = noise_sup(model, L, **estimate)
    margins = fault_margins(model, L, sup, margin, listed, omega_bar, step=estimate["step"],
                            window=estimate["window"])
    score = float(np.mean([margin_utility(q, headroom) for q in margins]))
    return CandidateScore(mode, gain_mode, margin * sup, margins, score)


def choose_auto(scores: list[CandidateScore]) -> AutoChoice:
    """The rule of :data:`AUTO_RULE`; ``scores`` in the order of :data:`AUTO_ORDER`.

    Why one score over all listed faults and not the worst one: a fault that no
    candidate can isolate (too small for every threshold) would decide the
    choice alone and hide the differences on every other fault. Why a saturating
    logarithm: a fault far outside is lost by a little or by much alike, and far
    inside more margin buys less and less. A leak and a missed detection cost
    the same: either way the pattern is wrong.
    Ties go to the structured gain, whose zero leak also covers amplitudes
    nobody listed.
    """
    best = scores[0]
    for s in scores[1:]:
        if s.score > best.score + SCORE_TIE:
            best = s
    others = "; ".join(f"{s.mode} {_describe(s)}" for s in scores if s is not best)
    reason = f"{best.mode}: the highest score ({_describe(best)}); {others}"
    return AutoChoice(best.mode, reason, tuple(scores))


def _describe(s: CandidateScore) -> str:
    qs = ", ".join("inf" if math.isinf(q) else f"{q:.3g}" for q in s.margins)
    return f"score {s.score:.3g}, {s.in_range} of {len(s.margins)} listed faults in range, q = [{qs}]"


def choice_summary(c: AutoChoice) -> dict:
    return {"chosen": c.chosen, "reason": c.reason, "rule": AUTO_RULE,
            "candidates": [{"mode": s.mode, "gain_mode": s.gain_mode,
                            "threshold_estimate": float(s.threshold_estimate),
                            "margins": [_num(q) for q in s.margins], "score": float(s.score),
                            "listed_in_range": s.in_range} for s in c.candidates]}


def choice_from_dict(d: dict) -> AutoChoice:
    """Inverse of :func:`choice_summary`. A record of the earlier rule (candidates judged by
    max_detect_ratio/min_leak_ratio at J_est) keeps its choice and reason; its numbers are not comparable
    with today's scores and are dropped."""
    if any("score" not in c for c in d["candidates"]):
        return AutoChoice(str(d["chosen"]), str(d["reason"]), ())
    return AutoChoice(str(d["chosen"]), str(d["reason"]), tuple(
        CandidateScore(str(c["mode"]), str(c["gain_mode"]), float(c["threshold_estimate"]),
                       tuple(math.inf if q is None else float(q) for q in c["margins"]), float(c["score"]))
        for c in d["candidates"]))
