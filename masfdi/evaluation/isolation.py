"""Thresholds, detection and isolation read off recorded co-simulation signals.

The decisions themselves are made inside the observers (each from its own and
its neighbours' flags); this module only calibrates thresholds on fault-free
runs and summarises what the observers flagged and decided in each fault
episode, against the signature the paper reports.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from masfdi.network import component_name, signal_key
from masfdi.model.relative import RelativeModel
from masfdi.runtime import decide, first_step, predicted_pattern
from masfdi.model.spec import Fault, Spec


def observer(agent: int) -> str:
    return component_name(agent, "observer")


def _columns(results, agent: int, variable: str, size: int) -> np.ndarray:
    return results.block(observer(agent), variable, size)


# ---------------------------------------------------------------------------- which rows a window holds

def output_steps(time: np.ndarray, h: float) -> np.ndarray:
    """The observer step whose J, flags and decision a record row holds: the row at t_n holds what the
    observers computed in their step at t_(n-1) (row 0, the initial outputs: step -1)."""
    return np.rint(np.asarray(time, dtype=float) / h).astype(np.int64) - 1


def output_rows(time: np.ndarray, h: float, start: float, stop: float = math.inf) -> np.ndarray:
    """Rows of a record whose observer outputs come from a step in [start, stop), by the step-grid rule
    of the FMUs and the reference (runtime.first_step): ``output_rows(t, h, t_skip)`` are exactly the
    rows in which a flag can be raised."""
    k = output_steps(time, h)
    rows = k >= first_step(start, h)
    if math.isfinite(stop):
        rows &= k < first_step(stop, h)
    return rows


def armed_maxima(results, models: list[RelativeModel], t_skip: float, h: float) -> dict[int, float]:
    """Per agent, max_m J_r_i[m] over the rows in which a flag can be raised: a flag of the run at
    threshold J_th would have fired iff J_th is below this."""
    rows = output_rows(results.time, h, t_skip)
    out = {}
    for m in models:
        J = _columns(results, m.agent, "J", m.nz)[rows]
        if not np.isfinite(J).all():
            bad = results.time[rows][~np.isfinite(J).all(axis=1)][0]
            raise ValueError(f"{observer(m.agent)}: J is not finite from t = {float(bad):.6g} s")
        out[m.agent] = float(J.max())
    return out


def run_maxima(runs, models: list[RelativeModel], t_skip: float, h: float) -> dict[int, np.ndarray]:
    """Per agent, one value per fault-free run: :func:`armed_maxima` of each run."""
    per_run = [armed_maxima(res, models, t_skip, h) for res in runs]
    return {m.agent: np.array([r[m.agent] for r in per_run]) for m in models}


# ---------------------------------------------------------------------------- one agent in one episode

ISOLATION_SHARE = Fraction(9, 10)   # exact: a verdict at exactly 90 % is not lost to rounding
ISOLATION_RULE = (f"isolated: the agent names the faulty agent in some step of the fault interval [start, stop), "
                  f"and in >= {float(ISOLATION_SHARE):.0%} of the steps from that one (the isolation delay) to stop; "
                  f"out of reach: an agent whose Algorithm 1 cannot name the faulty agent even from the exact "
                  f"signature (it reads no pattern the fault lights), counted apart")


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
    share = ISOLATION_SHARE
    return bool(share.denominator * int(np.count_nonzero(right[first[0]:])) >= share.numerator * (right.size - first[0]))


def in_reach(models: dict[int, RelativeModel], agent: int, faulty: int) -> bool:
    """Can Algorithm 1 at ``agent`` name ``faulty`` at all: does it single ``faulty`` out from the exact
    signature of the patterns it reads (its own and its neighbours')? An agent more than two hops from
    the fault reads no pattern the fault lights, and naming nobody is then the only correct answer."""
    readers = (agent, *models[agent].neighbors)
    patterns = {j: (models[j].members, predicted_pattern(models[j].members, faulty)) for j in readers}
    return decide(patterns) == faulty


VERDICTS = ("isolated", "not isolated", "out of reach")


@dataclass(frozen=True)
class AgentEpisode:
    """What one agent did during one fault episode."""

    alarm: bool                        # any flag in [start, stop + tail)
    detection_delay: float | None      # first flag in [start, stop + tail) minus start (None: none)
    named_faulty: float                # share of the steps of [start, stop) in which it named the faulty agent
    named_nobody: float                # ... named nobody
    named_other: float                 # ... named another agent
    isolation_delay: float | None      # first naming of the faulty agent in [start, stop) minus start
    share_after_isolation: float | None  # share naming the faulty agent from the isolation delay on
    most_named: int | None             # the agent it named for longest in [start, stop) (None: nobody)
    reachable: bool                    # in_reach: Algorithm 1 can name the faulty agent here
    verdict: str                       # one of VERDICTS (ISOLATION_RULE)

    @property
    def isolated(self) -> bool:
        return self.verdict == "isolated"


def agent_episode(time: np.ndarray, h: float, named: np.ndarray, alarm: np.ndarray, fault: Fault, tail: float,
                  reachable: bool = True) -> AgentEpisode:
    """One agent's metrics for one fault, from its whole-run decision ``named`` (0: nobody) and any-flag
    ``alarm``, both one value per row of ``time``; the one definition the report and the campaign use.

    Detection is read over [start, stop + tail) (a short fault may light a flag only once the window of
    the RMS has filled, after it ended); naming, the isolation delay and the verdict over [start, stop).
    Delays are from ``start`` to the time of the row that first holds the flag or naming."""
    time = np.asarray(time, dtype=float)
    named = np.asarray(named).astype(int)
    alarm = np.asarray(alarm, dtype=bool)
    if not (time.size == named.size == alarm.size):
        raise ValueError(f"time, named and alarm must be equally long, got {time.size}, {named.size}, {alarm.size}")
    span = output_rows(time, h, fault.start, fault.stop + tail)
    inside = output_rows(time, h, fault.start, fault.stop)
    if not inside.any():
        raise ValueError(f"the record has no step in the fault interval [{fault.start:g}, {fault.stop:g})")
    d, t_in = named[inside], time[inside]
    first_alarm = np.flatnonzero(alarm[span])
    first_right = np.flatnonzero(d == fault.agent)
    values, counts = np.unique(d[d > 0], return_counts=True)
    right = isolated(d, fault.agent)
    return AgentEpisode(
        alarm=bool(first_alarm.size),
        detection_delay=round(float(time[span][first_alarm[0]] - fault.start), 10) if first_alarm.size else None,
        named_faulty=float(np.count_nonzero(d == fault.agent) / d.size),
        named_nobody=float(np.count_nonzero(d == 0) / d.size),
        named_other=float(np.count_nonzero((d != 0) & (d != fault.agent)) / d.size),
        isolation_delay=round(float(t_in[first_right[0]] - fault.start), 10) if first_right.size else None,
        share_after_isolation=share_after_isolation(d, fault.agent),
        most_named=int(values[np.argmax(counts)]) if values.size else None,
        reachable=reachable,
        verdict="out of reach" if not reachable else "isolated" if right else "not isolated",
    )


@dataclass
class Episode:
    fault: Fault
    patterns: dict[int, list[list[int]]]     # agent -> blocks (neighbour order) -> 0/1 per channel
    expected: dict[int, list[list[int]]]     # the signature: what the paper reports for this fault
    agents: dict[int, AgentEpisode]          # agent -> what it named and when

    differences: list[dict] = field(default_factory=list)   # channels unlike the paper's, and why

    @property
    def all_isolated(self) -> bool:
        return all(a.isolated for a in self.agents.values() if a.reachable)


@dataclass
class Evaluation:
    episodes: list[Episode]
    false_alarm_time: dict[int, float] = field(default_factory=dict)    # s with any flag outside episodes
    wrong_naming_time: dict[int, float] = field(default_factory=dict)   # s naming anyone outside episodes

    def not_isolated(self) -> list[tuple[Episode, int]]:
        """The (episode, agent) pairs that could isolate and did not."""
        return [(ep, i) for ep in self.episodes for i, a in ep.agents.items() if a.verdict == "not isolated"]

    def out_of_reach(self) -> list[tuple[Episode, int]]:
        return [(ep, i) for ep in self.episodes for i, a in ep.agents.items() if not a.reachable]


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

    Patterns are read over [start, stop + tail); what each agent named, the delays and the verdict
    over the fault interval [start, stop). Every flag and decision is the observers' own, as
    recorded; nothing is recomputed from J. Outside every episode and its tail (after ``t_skip``),
    the time with any flag raised and the time naming anyone are counted per agent as false alarms
    and wrong naming.

    Parameters
    ----------
    results : Results
        One run, with every observer's ``J``, ``flag`` and ``decision`` recorded.
    spec : Spec
        The spec of the run, its scenario applied: its faults are the episodes.
    models : list of RelativeModel
        The agents' relative models (``[a.model for a in design.agents]``).
    gains : dict of int to ndarray
        The observer gains by agent, used to explain channels whose flag differs from the paper's
        pattern.
    thresholds : dict of int to float
        The J_th of each agent in the run, against which those explanations compare the peak of J
        and the fault's steady-state effect.

    Returns
    -------
    Evaluation
        ``episodes`` (per fault: the flag pattern and the expected signature per agent, what each
        agent named and when, its verdict, and the channels unlike the paper's with why),
        ``false_alarm_time`` and ``wrong_naming_time`` (s per agent outside the episodes);
        ``not_isolated()`` lists the (episode, agent) pairs that could isolate and did not.

    Raises
    ------
    KeyError
        ``results`` lacks an observer's ``J``, ``flag`` or ``decision`` signal.
    """
    t = results.time
    h = spec.simulation.step
    tail, t_skip = spec.evaluation.tail, spec.evaluation.t_skip
    by_agent = {m.agent: m for m in models}
    in_any = np.zeros(len(t), dtype=bool)
    episodes = []
    for fault in spec.faults:
        span = output_rows(t, h, fault.start, fault.stop + tail)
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
            named = results.signals[signal_key(observer(i), "decision")]
            agents[i] = agent_episode(t, h, named, flags.any(axis=1), fault, tail,
                                      reachable=in_reach(by_agent, i, fault.agent))
            if patterns[i] != expected[i]:
                peak = _columns(results, i, "J", m.nz)[span].max(axis=0)
                effect = steady_state_effect(m, gains[i], fault, nf)
                for c in range(m.nz):
                    b, k = divmod(c, m.ny)
                    if patterns[i][b][k] != expected[i][b][k]:
                        diffs.append(_explain(i, m.neighbors[b], k + 1, bool(patterns[i][b][k]), float(peak[c]),
                                              float(effect[c]), thresholds[i], concurrent))
        episodes.append(Episode(fault, patterns, expected, agents, diffs))
    outside = ~in_any & output_rows(t, h, t_skip)
    alarm_time, naming_time = {}, {}
    for m in models:
        flags = _columns(results, m.agent, "flag", m.nz)[outside] > 0.5
        alarm_time[m.agent] = round(float(np.count_nonzero(flags.any(axis=1)) * h), 10)
        named = results.signals[signal_key(observer(m.agent), "decision")][outside]
        naming_time[m.agent] = round(float(np.count_nonzero(named > 0) * h), 10)
    return Evaluation(episodes, alarm_time, naming_time)
