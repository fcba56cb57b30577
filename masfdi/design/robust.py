"""``design.isolation = "robust"``: the gain designed for the worst case over a set of plant models.

The multiple-model idea of Varga's syntheses (FaultDetectionTools.jl ``amdsyn``/``emdsyn``): instead of one
design model, a set of models the plant may be, and the filter judged by its worst member. Here the set is
drawn from the agents' ``[agents.uncertainty] relative`` bounds: :data:`SAMPLES` vertices of each agent's box
of entries (every non-zero entry of A, B, C, B_f scaled by 1 ± ε, the signs drawn per agent and model from a
fixed seed, a draw with an unstable A drawn again), the same models of an agent in every neighbourhood.

Per agent, the gain starts from the ``auto`` design and is moved to maximise the worst case over the models of
the listed faults' margins at steady state (:func:`worst_margins`): for model k the fault-free offset
r_k = T_rz(0) Δz_k sets the threshold the calibration would reach on that plant, J_k = margin x
sqrt(max |r_k|² + noise²) (the noise: the design model's stationary RMS scaled to its calibrated sup at the
start gain), and each listed fault's margin is min(on-signature blocks' largest |r_k + r_f,k| / J_k,
J_k / off-signature blocks' largest |r_k + r_f,k|), r_f,k the fault's residual through model k's plant.
The objective is the ``auto`` rule's score of the per-fault worst margins (mean of tanh(log q / log headroom));
Powell's method over the start gain's non-zero entries (a structured gain keeps its zeros, so its zero leak),
kept only if its slowest pole keeps half the start's decay rate, it scores higher and its H2/H- certificate holds (else the start is delivered).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from masfdi.design.auto_choice import listed_faults, margin_utility, noise_sup
from masfdi.design.structure import noise_level
from masfdi.design.uncertainty import residual_map, steady_output

SAMPLES = 16          # plant models per agent (vertices of its box of entries)
EVALUATIONS = 3000    # objective evaluations of Powell's method per agent
MAX_REDRAWS = 100     # draws with an unstable A before the agent is refused
ABSCISSA_KEEP = 0.5   # the robust gain's slowest closed-loop pole stays at least half as fast as the start's


def sample_plants(agent, count: int = SAMPLES) -> list[tuple[np.ndarray, ...]]:
    """``count`` vertex models (A, B, C, Bf) of ``agent``'s uncertainty set, seeded by its id (the same in every
    neighbourhood); the nominal matrices for an agent without an uncertainty."""
    eps = agent.uncertainty or 0.0
    out = []
    for k in range(count):
        rng = np.random.default_rng([agent.id, k, 0x726f62])
        for _ in range(MAX_REDRAWS):
            A = agent.A * (1.0 + eps * rng.choice([-1.0, 1.0], size=agent.A.shape))
            if np.linalg.eigvals(A).real.max() < 0:
                break
        else:
            raise ValueError(f"agent {agent.id}: no stable vertex of the uncertainty set in {MAX_REDRAWS} draws")
        B, C, Bf = (m * (1.0 + eps * rng.choice([-1.0, 1.0], size=m.shape)) for m in (agent.B, agent.C, agent.Bf))
        out.append((A, B, C, Bf))
    return out


@dataclass(frozen=True)
class ModelSet:
    """Agent i's neighbourhood over the sampled models: ``dz`` (nz x K) the fault-free steady-state error of z
    per model, ``fz`` (faults x nz x K) each listed fault's steady-state z at its listed amplitude per model,
    ``members``/``signature`` columns of the listed faults."""

    dz: np.ndarray
    fz: np.ndarray
    columns: tuple[int, ...]     # per listed fault: its member's column of the structure matrix


def model_set(spec, model, count: int = SAMPLES) -> ModelSet:
    samples = {j: sample_plants(spec.agent(j), count) for j in model.members}
    M = residual_map(model, np.zeros((model.n, model.nz)))   # L = 0: T_rz(0) = I, the plain S_j maps
    dz = np.zeros((model.nz, count))
    for j in model.members:
        a = spec.agent(j)
        D = np.zeros((a.ny, a.nu))
        y0 = steady_output(a.A, a.B, a.C, D, a.u)
        for k, (A, B, C, _) in enumerate(samples[j]):
            dz[:, k] += M[j] @ (steady_output(A, B, C, D, a.u) - y0)
    listed = listed_faults(model, spec.faults)
    fz = np.zeros((len(listed), model.nz, count))
    for n, (member, v, amp, _) in enumerate(listed):
        a = spec.agent(member)
        for k, (A, _, C, Bf) in enumerate(samples[member]):
            fz[n, :, k] = M[member] @ steady_output(A, Bf, C, a.Df, amp * v)
    return ModelSet(dz, fz, tuple(model.members.index(f[0]) for f in listed))


def worst_margins(model, L: np.ndarray, models: ModelSet, noise: float, margin: float,
                  abscissa: float = 0.0) -> np.ndarray | None:
    """Per listed fault, the smallest over the models of its steady-state margin (module docstring); None if
    the spectral abscissa of A - L C̄ is not below ``abscissa``."""
    AL = model.A - L @ model.C
    if np.linalg.eigvals(AL).real.max() >= abscissa:
        return None
    T = np.eye(model.nz) + model.C @ np.linalg.solve(AL, L)
    off = T @ models.dz                                   # nz x K
    J = margin * np.sqrt(np.abs(off).max(axis=0) ** 2 + noise ** 2)
    sig = model.signature()
    out = np.empty(len(models.columns))
    for n, col in enumerate(models.columns):
        r = np.abs(off + T @ models.fz[n]).reshape(len(model.neighbors), model.ny, -1).max(axis=1)   # blocks x K
        on = r[sig[:, col]].min(axis=0) / J
        quiet = sig[:, col].all()
        leak = np.full_like(J, np.inf) if quiet else J / np.maximum(r[~sig[:, col]].max(axis=0), 1e-300)
        out[n] = float(np.minimum(on, leak).min())
    return out


@dataclass(frozen=True)
class RobustResult:
    L: np.ndarray
    start_margins: tuple[float, ...]
    margins: tuple[float, ...]
    start_score: float
    score: float


def _score(q, headroom: float) -> float:
    return float(np.mean([margin_utility(x, headroom) for x in q])) if len(q) else 0.0


def robust_gain(spec, model, L_start: np.ndarray) -> RobustResult:
    """The gain of the module docstring from ``L_start`` (same sparsity), before its certificate."""
    ev, sim, dist, w = spec.evaluation, spec.simulation, spec.disturbance, spec.design
    margin = ev.threshold_margin if ev.threshold_rule == "margin" else 1.0
    models = model_set(spec, model)
    sup = noise_sup(model, L_start, step=sim.step, window=ev.window, t_skip=ev.t_skip,
                    run_length=sim.stop_time - ev.t_skip, power=dist.power, correlation_time=dist.correlation_time)
    scale = sup / max(noise_level(model, L_start, dist.power, dist.correlation_time), 1e-300)

    def noise(L):
        return scale * noise_level(model, L, dist.power, dist.correlation_time)

    start = worst_margins(model, L_start, models, sup, margin)
    if start is None or not len(start):
        q = () if start is None else tuple(start)
        return RobustResult(L_start, q, q, _score(q, w.headroom), _score(q, w.headroom))
    free = np.flatnonzero(L_start)

    def gain(x):
        L = np.zeros_like(L_start)
        L.flat[free] = x
        return L

    # Why a bound on the decay rate: near a pole at 0 the DC map T_rz(0) grows without limit, fault and offset
    # alike, and the ratios the objective sees can look good on a gain that rings for minutes.
    slowest = ABSCISSA_KEEP * float(np.linalg.eigvals(model.A - L_start @ model.C).real.max())

    def loss(x):
        L = gain(x)
        if np.linalg.eigvals(model.A - L @ model.C).real.max() >= slowest:
            return 10.0
        return -_score(worst_margins(model, L, models, noise(L), margin), w.headroom)

    res = minimize(loss, L_start.flat[free], method="Powell", options={"maxfev": EVALUATIONS, "xtol": 1e-4})
    L = gain(res.x)
    q = worst_margins(model, L, models, noise(L), margin, slowest) if res.fun < 10.0 else None
    s0 = _score(start, w.headroom)
    if q is None or _score(q, w.headroom) <= s0:
        return RobustResult(L_start, tuple(start), tuple(start), s0, s0)
    return RobustResult(L, tuple(start), tuple(q), s0, _score(q, w.headroom))


def robust_report(design) -> dict:
    """Per agent of a design: the worst case over the sampled models of each listed fault's steady-state margin,
    and the largest fault-free offset per model, recomputed from the delivered gain (for report.json and the
    benchmark); the same for the design model alone (the nominal row)."""
    spec = design.spec
    ev = spec.evaluation
    margin = ev.threshold_margin if ev.threshold_rule == "margin" else 1.0
    out = {}
    for ad in design.agents:
        m = ad.model
        models = model_set(spec, m)
        AL = m.A - ad.L @ m.C
        T = np.eye(m.nz) + m.C @ np.linalg.solve(AL, ad.L)
        sup = noise_sup(m, ad.L, step=spec.simulation.step, window=ev.window, t_skip=ev.t_skip,
                        run_length=spec.simulation.stop_time - ev.t_skip, power=spec.disturbance.power,
                        correlation_time=spec.disturbance.correlation_time)
        q = worst_margins(m, ad.L, models, sup, margin)
        out[str(m.agent)] = {"models": models.dz.shape[1], "mode": ad.isolation.mode if ad.isolation else None,
                             "offset_per_model": [float(x) for x in np.abs(T @ models.dz).max(axis=0)],
                             "worst_margins": [float(x) if math.isfinite(x) else None for x in q]}
    return out
