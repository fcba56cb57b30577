"""``design.isolation = "auto"``: the choice of one agent's gain among the structured, dc-ratio and L0 candidates.

:func:`choose_auto` picks per agent among the structured, the dc-ratio and the
L0 gain by their certified isolation ranges (:mod:`masfdi.design.isolation_range`)
for the listed faults, at each candidate's predicted threshold (margin x
:func:`noise_sup`, a local simulation of the calibration): the candidate whose
listed faults lie deepest inside their ranges, counted per fault
(:data:`AUTO_RULE`). The choice and its reason go into the agent's isolation
certificate (:class:`masfdi.design.structure.IsolationCertificate`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from masfdi.files import json_number
from masfdi.design.isolation_range import LOCAL_SECONDS, isolation_range, pulse_leak, windowed_rms
from masfdi.model.relative import RelativeModel
from masfdi.runtime import zoh

AUTO_ORDER = ("structured", "dc-ratio", "L0")  # candidates of design.isolation = "auto", safest first
LOCAL_RUNS = 4  # fault-free runs of the neighbourhood behind one threshold prediction (calibration uses 3-10)


def noise_sup(model: RelativeModel, L: np.ndarray, *, step: float, window: float, t_skip: float,
              run_length: float, power: float, correlation_time: float, runs: int = LOCAL_RUNS,
              offset: np.ndarray | None = None) -> float:
    """Prediction of the sup that agent i's threshold calibration takes (the threshold is a margin times
    it): the sup, over ``runs`` fault-free runs of ``run_length`` seconds after t_skip, of the largest
    windowed RMS of any residual component, as ``masfdi.evaluation.isolation.calibrate`` takes it from the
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

    ``offset`` (nz): a constant added to every residual channel, the steady-state fault-free offset of a plant
    off its design model: the windowed RMS of offset plus noise is not sqrt(offset² + noise sup²), since the
    window's mean of a slow noise adds to the offset linearly.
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
        sq[k] = np.square(z - C @ xh if offset is None else z - C @ xh + offset[:, None])
        x = Phi @ x + Gam @ d
        xh = PhiL @ xh + GamL @ z
    J = windowed_rms(sq, w, skip)
    return float(J.max())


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
                            "margins": [json_number(q) for q in s.margins], "score": float(s.score),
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
