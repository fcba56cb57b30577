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


def run_maxima(runs, models: list[RelativeModel], t_skip: float) -> dict[int, np.ndarray]:
    """Per agent, one value per fault-free run: the sup over t >= t_skip of max_m J_r_i[m](t)."""
    return {m.agent: np.array([float(_columns(res, m.agent, "J", m.nz)[res.time >= t_skip].max()) for res in runs])
            for m in models}


def calibrate(runs, models: list[RelativeModel], t_skip: float) -> dict[int, float]:
    """J_th,i = sup over fault-free runs and t >= t_skip of max_m J_r_i[m](t) (eq. 17)."""
    return {i: float(v.max()) for i, v in run_maxima(runs, models, t_skip).items()}


ISOLATION_SHARE = 0.9
ISOLATION_RULE = ("isolated: the agent names the faulty agent at some time in the fault interval [start, stop), "
                  "and for >= 90 % of the interval from that time (the isolation delay) to stop")


def share_after_isolation(named: np.ndarray, faulty: int) -> float | None:
    """Share of the samples from the first naming of ``faulty`` to the end in which ``faulty`` is named.

    ``named`` is one agent's decision over a fault interval, one sample per step
    (0: nobody). None if the faulty agent is never named.
    """
    right = np.asarray(named) == faulty
    first = np.flatnonzero(right)
    if not first.size:
        return None
    return float(np.count_nonzero(right[first[0]:]) / (right.size - first[0]))


def isolated(named: np.ndarray, faulty: int) -> bool:
    """The isolation verdict (ISOLATION_RULE) on one agent's decisions over a fault interval [start, stop)."""
    right = np.asarray(named) == faulty
    first = np.flatnonzero(right)
    if not first.size:
        return False
    # Counted in whole samples so that exactly 90 % is not lost to rounding.
    return bool(10 * int(np.count_nonzero(right[first[0]:])) >= 9 * (right.size - first[0]))


@dataclass(frozen=True)
class AgentEpisode:
    """What one agent did during one fault interval [start, stop)."""

    named_faulty: float                # share of the interval in which it named the faulty agent
    named_nobody: float                # ... named nobody
    named_other: float                 # ... named another agent
    detection_delay: float | None      # first flag minus start (None: no flag in the interval)
    isolation_delay: float | None      # first naming of the faulty agent minus start (None: never)
    share_after_isolation: float | None  # share naming the faulty agent from the isolation delay on
    isolated: bool                     # ISOLATION_RULE
    most_named: int | None             # the agent it named for longest (None: nobody); not a verdict


def agent_episode(time: np.ndarray, named: np.ndarray, alarm: np.ndarray, faulty: int,
                  start: float) -> AgentEpisode:
    """Metrics of one agent over one fault interval, from its decision ``named`` (0: nobody) and its
    any-flag ``alarm``, both sampled at ``time`` (the steps with start <= t < stop), delays from ``start``."""
    time = np.asarray(time, dtype=float)
    named = np.asarray(named).astype(int)
    alarm = np.asarray(alarm, dtype=bool)
    if not (time.size == named.size == alarm.size) or named.size == 0:
        raise ValueError(f"time, named and alarm must be equally long and not empty, got "
                         f"{time.size}, {named.size}, {alarm.size}")
    first_alarm = np.flatnonzero(alarm)
    first_right = np.flatnonzero(named == faulty)
    values, counts = np.unique(named[named > 0], return_counts=True)
    return AgentEpisode(
        named_faulty=float(np.count_nonzero(named == faulty) / named.size),
        named_nobody=float(np.count_nonzero(named == 0) / named.size),
        named_other=float(np.count_nonzero((named != 0) & (named != faulty)) / named.size),
        detection_delay=round(float(time[first_alarm[0]] - start), 10) if first_alarm.size else None,
        isolation_delay=round(float(time[first_right[0]] - start), 10) if first_right.size else None,
        share_after_isolation=share_after_isolation(named, faulty),
        isolated=isolated(named, faulty),
        most_named=int(values[np.argmax(counts)]) if values.size else None,
    )


@dataclass
class Episode:
    fault: Fault
    patterns: dict[int, list[list[int]]]     # agent -> blocks (neighbour order) -> 0/1 per channel
    expected: dict[int, list[list[int]]]     # the signature: what the paper reports for this fault
    agents: dict[int, AgentEpisode]          # agent -> what it named and when, over [start, stop)

    differences: list[dict] = field(default_factory=list)   # channels unlike the paper's, and why

    @property
    def all_isolated(self) -> bool:
        return all(a.isolated for a in self.agents.values())


@dataclass
class Evaluation:
    episodes: list[Episode]
    false_alarm_time: dict[int, float] = field(default_factory=dict)    # s with any flag outside episodes
    wrong_naming_time: dict[int, float] = field(default_factory=dict)   # s naming anyone outside episodes

    def not_isolated(self) -> list[tuple[Episode, int]]:
        return [(ep, i) for ep in self.episodes for i, a in ep.agents.items() if not a.isolated]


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


def _explain(i: int, neighbor: int, channel: int, fired: bool, peak: float, effect: float, threshold: float,
             concurrent: tuple[int, ...] = ()) -> dict:
    """Why channel ``channel`` of r_{i,neighbor} differs from the signature; ``concurrent``: the agents
    whose listed faults act in the same episode (then neither this fault's effect nor noise is the story)."""
    # The steady-state effect decides which story is true: a constant fault that moves the residual
    # above J_th at steady state is a leak, not noise; below J_th, a flag came from noise or a transient.
    if fired and effect > threshold:
        why = (f"the fault's steady-state effect on this residual, |T_rf(0) f| = {effect:.2g}, is above "
               f"J_th = {threshold:.3g} (J peaked at {peak:.3g}): the fault leaks into a residual the "
               f"signature keeps quiet")
    elif fired and concurrent:
        why = (f"J peaked at {peak:.3g} > J_th = {threshold:.3g} although this fault's steady-state effect on this "
               f"residual, {effect:.2g}, is below J_th: the fault of agent "
               f"{', '.join(map(str, concurrent))} acts in the same interval (Algorithm 1 isolates one fault at a time)")
    elif fired:
        why = (f"J peaked at {peak:.3g} > J_th = {threshold:.3g} although the fault's steady-state effect on "
               f"this residual, {effect:.2g}, is below J_th: a noise peak during the episode, or the fault's "
               f"transient spread through the observer")
    elif effect < threshold:
        why = (f"the fault's steady-state effect on this residual, |T_rf(0) f| = {effect:.2g}, is below "
               f"J_th = {threshold:.3g} (J peaked at {peak:.3g})")
    else:
        why = (f"J peaked at {peak:.3g}, below J_th = {threshold:.3g}, although the steady-state effect "
               f"{effect:.2g} is above it: the episode is too short for the windowed J to reach steady state")
    return {"agent": i, "neighbor": neighbor, "channel": channel, "observed": int(fired), "paper": int(not fired),
            "reason": why}


def evaluate(results, spec: Spec, models: list[RelativeModel], gains: dict[int, np.ndarray],
             thresholds: dict[int, float]) -> Evaluation:
    """Fault patterns, per-agent isolation metrics and delays of every fault episode of ``spec`` in one run.

    Patterns are read over [start, stop + tail); what each agent named, the
    delays and the verdict over the fault interval [start, stop). ``gains`` are
    the observer gains by agent, used to explain channels whose flag differs
    from the paper's pattern.
    """
    t = results.time
    h = float(t[1] - t[0]) if len(t) > 1 else spec.simulation.step
    tail, t_skip = spec.evaluation.tail, spec.evaluation.t_skip
    in_any = np.zeros(len(t), dtype=bool)
    episodes = []
    for fault in spec.faults:
        span = (t >= fault.start) & (t < fault.stop + tail)
        inside = (t >= fault.start) & (t < fault.stop)
        in_any |= span
        patterns, expected, agents, diffs = {}, {}, {}, []
        nf = spec.agent(fault.agent).nf
        concurrent = tuple(g.agent for g in spec.faults
                           if g is not fault and g.start < fault.stop + tail and fault.start < g.stop + tail)
        for m in models:
            i = m.agent
            flags = _columns(results, i, "flag", m.nz) > 0.5
            fired = flags[span].any(axis=0).reshape(-1, m.ny)
            patterns[i] = fired.astype(int).tolist()
            signature = predicted_pattern(m.members, fault.agent)
            expected[i] = [[int(s)] * m.ny for s in signature]
            named = results.signals[f"{observer(i)}.decision"]
            agents[i] = agent_episode(t[inside], named[inside], flags[inside].any(axis=1), fault.agent, fault.start)
            if patterns[i] != expected[i]:
                peak = _columns(results, i, "J", m.nz)[span].max(axis=0)
                effect = steady_state_effect(m, gains[i], fault, nf)
                for c in range(m.nz):
                    b, k = divmod(c, m.ny)
                    if patterns[i][b][k] != expected[i][b][k]:
                        diffs.append(_explain(i, m.neighbors[b], k + 1, bool(patterns[i][b][k]), float(peak[c]),
                                              float(effect[c]), thresholds[i], concurrent))
        episodes.append(Episode(fault, patterns, expected, agents, diffs))
    outside = ~in_any & (t >= t_skip)
    alarm_time, naming_time = {}, {}
    for m in models:
        flags = _columns(results, m.agent, "flag", m.nz)[outside] > 0.5
        alarm_time[m.agent] = round(float(np.count_nonzero(flags.any(axis=1)) * h), 10)
        named = results.signals[f"{observer(m.agent)}.decision"][outside]
        naming_time[m.agent] = round(float(np.count_nonzero(named > 0) * h), 10)
    return Evaluation(episodes, alarm_time, naming_time)
