"""Thresholds, detection and isolation read off recorded co-simulation signals.

The decisions themselves are made inside the observers (each from its own and
its neighbours' flags); this module only calibrates thresholds on fault-free
runs and summarises what the observers flagged and decided in each fault
episode, against the signature the paper reports.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .relative import RelativeModel
from .runtime import predicted_pattern
from .spec import Fault, Spec


def observer(agent: int) -> str:
    return f"agent{agent}_observer"


def _columns(results, agent: int, variable: str, size: int) -> np.ndarray:
    return np.column_stack([results.signals[f"{observer(agent)}.{variable}[{m + 1}]"] for m in range(size)])


def calibrate(runs, models: list[RelativeModel], t_skip: float) -> dict[int, float]:
    """J_th,i = sup over fault-free runs and t >= t_skip of max_m J_r_i[m](t) (eq. 17)."""
    thresholds = {}
    for m in models:
        sup = 0.0
        for res in runs:
            keep = res.time >= t_skip
            sup = max(sup, float(_columns(res, m.agent, "J", m.nz)[keep].max()))
        thresholds[m.agent] = sup
    return thresholds


@dataclass
class Episode:
    fault: Fault
    patterns: dict[int, list[list[int]]]     # agent -> blocks (neighbour order) -> 0/1 per channel
    expected: dict[int, list[list[int]]]     # the signature: what the paper reports for this fault
    decisions: dict[int, int | None]         # agent -> agent it names faulty (the decision held longest)
    detection_delay: dict[int, float | None]  # first alarm after the fault started
    isolation_delay: dict[int, float | None]  # first time the agent named the right agent
    wrong_decision_time: dict[int, float]     # seconds an agent named someone else during the episode

    differences: list[dict] = field(default_factory=list)   # channels unlike the paper's, and why


@dataclass
class Evaluation:
    episodes: list[Episode]
    outside_alarm_time: dict[int, float] = field(default_factory=dict)     # s of any flag outside episodes
    outside_decision_time: dict[int, float] = field(default_factory=dict)  # s of naming anyone outside episodes


def steady_state_effect(model: RelativeModel, L: np.ndarray, fault: Fault, nf: int) -> np.ndarray:
    """|r_ss| per residual component for a constant fault: r_ss = T_rf(0) f, with
    T_rf(0) = D̄_f - C̄ (A - L C̄)⁻¹ (B̄_f - L D̄_f). Zero if the faulty agent is not in the model."""
    if fault.agent not in model.members:
        return np.zeros(model.nz)
    f = np.zeros(sum(model.fault_sizes))
    f[model.fault_slice(fault.agent)] = fault.vector(nf)
    A_L = model.A - L @ model.C
    G0 = model.Df - model.C @ np.linalg.solve(A_L, model.Bf - L @ model.Df)
    return np.abs(G0 @ f)


def _explain(i: int, neighbor: int, channel: int, fired: bool, peak: float, effect: float, threshold: float) -> dict:
    if fired:
        why = (f"J peaked at {peak:.3g} > J_th = {threshold:.3g} although the fault's steady-state effect on "
               f"this residual is {effect:.2g}: a noise peak during the episode, or the fault's transient "
               f"spread through the observer")
    elif effect < threshold:
        why = (f"the fault's steady-state effect on this residual, |T_rf(0) f| = {effect:.2g}, is below "
               f"J_th = {threshold:.3g} (J peaked at {peak:.3g})")
    else:
        why = f"J peaked at {peak:.3g}, just below J_th = {threshold:.3g} (steady-state effect {effect:.2g})"
    return {"agent": i, "neighbor": neighbor, "channel": channel, "observed": int(fired), "paper": int(not fired),
            "reason": why}


def evaluate(results, spec: Spec, models: list[RelativeModel], gains: dict[int, np.ndarray],
             thresholds: dict[int, float]) -> Evaluation:
    """Fault patterns, decisions and delays of every fault episode of ``spec`` in one run.

    ``gains`` are the observer gains by agent, used to explain channels whose
    flag differs from the paper's pattern.
    """
    t = results.time
    h = float(t[1] - t[0]) if len(t) > 1 else spec.simulation.step
    tail, t_skip = spec.evaluation.tail, spec.evaluation.t_skip
    in_any = np.zeros(len(t), dtype=bool)
    episodes = []
    for fault in spec.faults:
        span = (t >= fault.start) & (t < fault.stop + tail)
        in_any |= span
        patterns, expected, decisions, det, iso, wrong, diffs = {}, {}, {}, {}, {}, {}, []
        nf = spec.agent(fault.agent).nf
        for m in models:
            i = m.agent
            flags = _columns(results, i, "flag", m.nz)[span] > 0.5
            fired = flags.any(axis=0).reshape(-1, m.ny)
            patterns[i] = fired.astype(int).tolist()
            signature = predicted_pattern(m.members, fault.agent)
            expected[i] = [[int(s)] * m.ny for s in signature]
            first = np.flatnonzero(flags.any(axis=1))
            det[i] = round(float(t[span][first[0]] - fault.start), 10) if first.size else None
            named = results.signals[f"{observer(i)}.decision"][span].astype(int)
            values, counts = np.unique(named[named > 0], return_counts=True)
            decisions[i] = int(values[np.argmax(counts)]) if values.size else None
            right = np.flatnonzero(named == fault.agent)
            iso[i] = round(float(t[span][right[0]] - fault.start), 10) if right.size else None
            wrong[i] = round(float(np.count_nonzero((named > 0) & (named != fault.agent)) * h), 10)
            if patterns[i] != expected[i]:
                peak = _columns(results, i, "J", m.nz)[span].max(axis=0)
                effect = steady_state_effect(m, gains[i], fault, nf)
                for c in range(m.nz):
                    b, k = divmod(c, m.ny)
                    if patterns[i][b][k] != expected[i][b][k]:
                        diffs.append(_explain(i, m.neighbors[b], k + 1, bool(patterns[i][b][k]), float(peak[c]),
                                              float(effect[c]), thresholds[i]))
        episodes.append(Episode(fault, patterns, expected, decisions, det, iso, wrong, diffs))
    outside = ~in_any & (t >= t_skip)
    alarm_time, decision_time = {}, {}
    for m in models:
        flags = _columns(results, m.agent, "flag", m.nz)[outside] > 0.5
        alarm_time[m.agent] = round(float(np.count_nonzero(flags.any(axis=1)) * h), 10)
        named = results.signals[f"{observer(m.agent)}.decision"][outside]
        decision_time[m.agent] = round(float(np.count_nonzero(named > 0) * h), 10)
    return Evaluation(episodes, alarm_time, decision_time)
