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


def alarm_fraction(runs, models: list[RelativeModel], t_skip: float) -> float:
    """Share of (run, agent) pairs of fault-free runs with any flag raised after t_skip."""
    raised = [bool(_columns(res, m.agent, "flag", m.nz)[res.time >= t_skip].max() > 0.5)
              for res in runs for m in models]
    return sum(raised) / len(raised)


@dataclass
class Episode:
    fault: Fault
    patterns: dict[int, list[list[int]]]     # agent -> blocks (neighbour order) -> 0/1 per channel
    expected: dict[int, list[list[int]]]     # the signature: what the paper reports for this fault
    decisions: dict[int, int | None]         # agent -> agent it names faulty (the decision held longest)
    detection_delay: dict[int, float | None]  # first alarm after the fault started
    isolation_delay: dict[int, float | None]  # first time the agent named the right agent
    wrong_decision_time: dict[int, float]     # seconds an agent named someone else during the episode

    def differences(self) -> list[str]:
        """Channels whose flag differs from the expected pattern, as readable lines."""
        out = []
        for i, blocks in self.patterns.items():
            for b, (got, want) in enumerate(zip(blocks, self.expected[i])):
                for k, (g, w) in enumerate(zip(got, want)):
                    if g != w:
                        out.append(f"agent {i}, block {b + 1}, channel {k + 1}: {'fired' if g else 'silent'} "
                                   f"(paper: {'fired' if w else 'silent'})")
        return out


@dataclass
class Evaluation:
    episodes: list[Episode]
    outside_alarm_time: dict[int, float] = field(default_factory=dict)     # s of any flag outside episodes
    outside_decision_time: dict[int, float] = field(default_factory=dict)  # s of naming anyone outside episodes


def evaluate(results, spec: Spec, models: list[RelativeModel]) -> Evaluation:
    """Fault patterns, decisions and delays of every fault episode of ``spec`` in one run."""
    t = results.time
    h = float(t[1] - t[0]) if len(t) > 1 else spec.simulation.step
    tail, t_skip = spec.evaluation.tail, spec.evaluation.t_skip
    in_any = np.zeros(len(t), dtype=bool)
    episodes = []
    for fault in spec.faults:
        span = (t >= fault.start) & (t < fault.stop + tail)
        in_any |= span
        patterns, expected, decisions, det, iso, wrong = {}, {}, {}, {}, {}, {}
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
        episodes.append(Episode(fault, patterns, expected, decisions, det, iso, wrong))
    outside = ~in_any & (t >= t_skip)
    alarm_time, decision_time = {}, {}
    for m in models:
        flags = _columns(results, m.agent, "flag", m.nz)[outside] > 0.5
        alarm_time[m.agent] = round(float(np.count_nonzero(flags.any(axis=1)) * h), 10)
        named = results.signals[f"{observer(m.agent)}.decision"][outside]
        decision_time[m.agent] = round(float(np.count_nonzero(named > 0) * h), 10)
    return Evaluation(episodes, alarm_time, decision_time)
