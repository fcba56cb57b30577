"""Decision-level isolation range: the fault amplitudes for which one agent's decision names the faulty agent.

The certified isolation range of :mod:`masfdi.design.isolation_range` certifies a *pattern*: agent i's own residual
blocks. Algorithm 1 at agent i (:func:`masfdi.runtime.decide`) reads more than that: the patterns of i
and of every neighbour. Under the paper's exact rule one wrong block in any of them removes every
hypothesis, so the decision is certified only where all of those patterns are: the intersection of
their ranges, and only if no other single-fault hypothesis predicts the same patterns.

This module computes the decision range from the same steady-state, noise-free quantities as the
pattern range, block by block: block b of agent k's pattern fires at steady state for amplitudes
a > J_th,k / g_b, where g_b is the block's largest DC gain along the fault direction (every other
block of a pattern that does not see the fault never fires). A block that should stay quiet may also
fire during the listed pulse's transient, above J_th,k / (its windowed-RMS peak per unit amplitude).
So the patterns the decision reads are piecewise constant in a, with one breakpoint per block, and
evaluating :func:`masfdi.runtime.decide` (under the rule in use) once between each two breakpoints
gives the exact set of amplitudes for which the decision names the faulty agent. Under the exact rule
that set is one interval, the intersection of the pattern ranges; under the nearest rule
(``max_mismatched_blocks`` >= 1) it can be wider, and is in general a union of intervals.

A rule that breaks ties by the evidence (the explaining rule, :func:`masfdi.runtime.explain`) also reads
the own blocks' margins log(J/J_th), here log(a / onset) at steady state (a block lit by the transient
only: log(a / its transient onset)). Each hypothesis's evidence is then affine in log a, so two of them
can swap only where their lines cross: those crossings (and the margins' clamps) are breakpoints too, and
evaluating the rule once per piece is again exact.

*Tolerance* at the listed amplitude: how many more blocks, chosen adversarially, may flip before the
decision changes. With d_f blocks off the named hypothesis f and d_g off another one g, flipping the
blocks where the observation agrees with f but not g closes their gap by 2 per block, so the decision
survives min(budget - d_f + 1, min over g of ceil((d_g - d_f) / 2), blocks fired) - 1 flips (the last:
with every fired block turned off nobody is named): 0 under the exact rule, 1 under the nearest rule with
budget 1 at the signature if no other hypothesis is within 2 blocks and 2 or more blocks fire.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from masfdi.design import norms
from masfdi.files import json_number
from masfdi.model.decision_rules import DECISION_RULES, rule_of_budget
from masfdi.design.isolation_range import LOCAL_SECONDS, ZERO_GAIN, network_ranges, windowed_rms
from masfdi.model.relative import RelativeModel
from masfdi.runtime import MARGIN_LIMIT, mismatches, predicted_pattern, zoh


@dataclass(frozen=True)
class PatternOnsets:
    """The amplitudes at which each block of one agent's pattern fires for a fault a·v of ``fault_agent``.

    ``steady[b]``: block b fires at steady state for a > steady[b] (inf: never);
    ``transient[b]``: an off-signature block b fires during the listed pulse for
    a > transient[b] (inf: never, or no pulse given, or an on-signature block).
    ``signature``: the blocks the fault should light (:func:`masfdi.runtime.predicted_pattern`).
    """

    agent: int
    members: tuple[int, ...]
    signature: np.ndarray
    steady: np.ndarray
    transient: np.ndarray

    def __post_init__(self):
        blocks = len(self.members) - 1
        for name in ("signature", "steady", "transient"):
            if getattr(self, name).shape != (blocks,):
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected ({blocks},)")

    def fired(self, a: float, transient: bool = True) -> np.ndarray:
        """The blocks fired at amplitude ``a`` (at steady state; with ``transient``, also the quiet ones the
        pulse's transient lights)."""
        on = a > self.steady
        if transient:
            on = on | (~self.signature & (a > self.transient))
        return on

    def breakpoints(self) -> set[float]:
        return {float(x) for x in np.concatenate([self.steady, self.transient]) if math.isfinite(x)}

    def onset(self, transient: bool = True) -> np.ndarray:
        """Per block, the amplitude at which its J (noise-free: the steady-state J, or for a quiet block the
        pulse's transient peak where that is larger) reaches J_th; J/J_th = a / onset (inf: J = 0)."""
        return np.minimum(self.steady, np.where(self.signature, math.inf, self.transient)) if transient \
            else self.steady

    def margins(self, a: float, transient: bool = True) -> list[float]:
        """:func:`masfdi.runtime.block_margins` of this pattern at amplitude ``a``, noise-free."""
        ratio = [a / o if math.isfinite(o) else 0.0 for o in self.onset(transient)]
        return [math.log(min(max(q, 1.0 / MARGIN_LIMIT), MARGIN_LIMIT)) for q in ratio]


def _pulse_block_peaks(model: RelativeModel, L: np.ndarray, member: int, v: np.ndarray, *, duration: float,
                       step: float, window: float) -> np.ndarray:
    """Per block: the largest windowed RMS over the pulse of the noise-free response to a unit pulse v of
    ``member``, off-signature blocks only (0 on the signature). :func:`masfdi.design.isolation_range.pulse_leak` is the
    largest of these; the nearest rule needs them one by one."""
    col = model.members.index(member)
    cols = model.fault_slice(member)
    off = ~model.signature()[:, col]
    peaks = np.zeros(len(model.neighbors))
    if not off.any():
        return peaks
    rows = np.repeat(off, model.ny)
    cl = norms.closed_loop(model, L)
    Phi, Gam = zoh(cl.A, cl.Bf[:, cols] @ v[:, None], step)
    Cc, Dc = cl.C[rows], cl.Df[rows][:, cols] @ v
    w = max(int(round(window / step)), 1)
    steps = max(int(round(min(duration, LOCAL_SECONDS) / step)), 1)
    e = np.zeros(model.n)
    sq = np.empty((steps, int(rows.sum())))
    for k in range(steps):
        sq[k] = np.square(Cc @ e + Dc)
        e = Phi @ e + Gam[:, 0]
    channel = windowed_rms(sq, w, 0).max(axis=0)
    scale = float(np.abs(cl.C @ np.linalg.solve(-cl.A, cl.Bf[:, cols] @ v)).max()) + float(np.abs(Dc).max())
    channel = np.where(channel <= ZERO_GAIN * max(scale, 1e-300), 0.0, channel)
    peaks[off] = channel.reshape(-1, model.ny).max(axis=1)
    return peaks


def pattern_onsets(model: RelativeModel, L: np.ndarray, threshold: float, fault_agent: int,
                   direction: np.ndarray, pulse: tuple[float, float, float] | None = None) -> PatternOnsets:
    """:class:`PatternOnsets` of agent ``model.agent``'s pattern for faults a·v of ``fault_agent``.

    ``direction`` v has max |entry| = 1 (as for :func:`masfdi.design.isolation_range.isolation_range`);
    ``pulse`` = (duration, step, window) adds the transient onsets. A fault that does not enter
    z_i (``fault_agent`` not a member) never lights a block: every onset is inf.
    """
    blocks = len(model.neighbors)
    signature = predicted_pattern(model.members, fault_agent)
    steady, transient = np.full(blocks, math.inf), np.full(blocks, math.inf)
    if fault_agent in model.members:
        v = np.asarray(direction, dtype=float)
        g = np.abs(norms.dc_gain(model, L)[:, model.fault_slice(fault_agent)] @ v)
        g = np.where(g <= ZERO_GAIN * max(float(g.max()), 1e-300), 0.0, g)  # as isolation_range._range_at
        per_block = g.reshape(blocks, model.ny).max(axis=1)
        steady = np.where(per_block > 0, threshold / np.where(per_block > 0, per_block, 1.0), math.inf)
        if pulse is not None:
            duration, step, window = pulse
            peaks = _pulse_block_peaks(model, L, fault_agent, v, duration=duration, step=step, window=window)
            transient = np.where(peaks > 0, threshold / np.where(peaks > 0, peaks, 1.0), math.inf)
    return PatternOnsets(model.agent, model.members, signature, steady, transient)


@dataclass(frozen=True)
class DecisionRange:
    """Where agent ``agent``'s decision names ``fault_agent`` at steady state, noise-free, under the rule
    that allows ``budget`` mismatched blocks (0: the paper's exact rule).

    ``intervals``: open intervals of the amplitude for which it does, counting the blocks the pulse's
    transient lights as fired (the certified range, as ``in_range`` of the pattern range needs both leak
    ends); ``steady_intervals``: the same at steady state only. At the listed ``amplitude``:
    ``decision`` (0: nobody), ``wrong`` = {agent: [(block's neighbour, "missed" | "lit")]} the blocks of
    each pattern read that differ from the fault's prediction, ``tolerance`` (module docstring; None
    when the decision is not the faulty agent) and ``runner_up`` = (agent, mismatched blocks) of the
    nearest other hypothesis. ``unique``: no other hypothesis predicts the fault's patterns (else no
    amplitude is certified).
    """

    fault_agent: int
    agent: int
    amplitude: float
    budget: int
    readers: tuple[int, ...]        # the agents whose pattern the decision reads, itself first
    intervals: tuple[tuple[float, float], ...]
    steady_intervals: tuple[tuple[float, float], ...]
    decision: int
    wrong: dict
    tolerance: int | None
    runner_up: tuple[int, int] | None
    unique: bool
    rule: str = ""  # the registered rule's name ("": the budgeted rule the budget stands for)

    def __post_init__(self):
        if not self.rule:
            object.__setattr__(self, "rule", rule_of_budget(self.budget))

    @property
    def in_range(self) -> bool:
        return any(lo < self.amplitude < hi for lo, hi in self.intervals)


def _decide(rule, onsets: list[PatternOnsets], a: float, budget: int, transient: bool = True) -> int:
    """The rule's decision at amplitude ``a``, noise-free, from the patterns (and the own margins) then."""
    own = onsets[0]
    margins = {own.agent: own.margins(a, transient)} if rule.reads_margins else None
    return rule.decide({o.agent: (o.members, o.fired(a, transient)) for o in onsets}, budget, margins)


def _evidence_points(own: PatternOnsets, transient: bool) -> set[float]:
    """Where the evidence of two hypotheses can swap order (module docstring): per pair of hypotheses that
    differ on a block with a finite onset, the amplitude where their affine-in-log(a) evidences meet; and
    where a margin reaches its clamp."""
    onset = own.onset(transient)
    finite = np.isfinite(onset)
    points = {float(x) for o in onset[finite] for x in (o * MARGIN_LIMIT, o / MARGIN_LIMIT)}
    logs = np.log(onset[finite])
    signs = [np.where([k == own.members[0] or k == own.members[b + 1] for b in range(len(onset))], 1.0, -1.0)[finite]
             for k in (*own.members, None)]  # None: any agent outside the pattern (predicts none of it)
    for x in range(len(signs)):
        for y in range(x + 1, len(signs)):
            d = signs[x] - signs[y]
            if d.sum() != 0:
                points.add(float(np.exp(float(d @ logs) / float(d.sum()))))
    return {p for p in points if 0.0 < p < math.inf}


def _intervals(onsets: list[PatternOnsets], fault_agent: int, budget: int, transient: bool, rule=None
               ) -> tuple[tuple[float, float], ...]:
    """The open amplitude intervals on which the rule names ``fault_agent``: the patterns (and the evidence's
    order) are constant between two consecutive breakpoints and equal, at a breakpoint, to those just below
    it."""
    rule = rule or DECISION_RULES[rule_of_budget(budget)]
    extra = _evidence_points(onsets[0], transient) if rule.reads_margins else set()
    points = sorted({0.0, *(p for o in onsets for p in o.breakpoints()), *extra}) + [math.inf]
    out: list[list[float]] = []
    for lo, hi in zip(points[:-1], points[1:]):
        a = 2.0 * lo if math.isinf(hi) else (0.5 * hi if lo == 0.0 else math.sqrt(lo * hi))
        named = _decide(rule, onsets, a, budget, transient)
        if named != fault_agent:
            continue
        if out and out[-1][1] == lo:
            out[-1][1] = hi
        else:
            out.append([lo, hi])
    return tuple((float(lo), float(hi)) for lo, hi in out)


def _tolerance(candidates: np.ndarray, counts: np.ndarray, named: int, budget: int, fired: int) -> int:
    """Block flips the decision ``named`` survives (module docstring); ``fired``: blocks fired now (turning them
    all off leaves nothing fired, and nobody named)."""
    d_f = int(counts[candidates == named][0])
    gaps = [int(math.ceil((int(d) - d_f) / 2)) for d in counts[candidates != named]]
    return min([budget - d_f + 1, fired, *gaps]) - 1


def decision_range(onsets: list[PatternOnsets], fault_agent: int, amplitude: float, budget: int,
                   rule: str | None = None) -> DecisionRange:
    """:class:`DecisionRange` of the agent ``onsets[0].agent``, from the onsets of every pattern its decision
    reads (its own first, then its neighbours'), under the registered ``rule`` (default: the budgeted rule
    ``budget`` stands for). The tolerance is computed for the budgeted rules only (None under others)."""
    agent = onsets[0].agent
    chosen = DECISION_RULES[rule or rule_of_budget(budget)]
    patterns = {o.agent: (o.members, o.signature) for o in onsets}
    candidates, counts = mismatches(patterns)
    unique = int(np.count_nonzero(counts == 0)) == 1 and fault_agent in candidates
    at = {o.agent: (o.members, o.fired(amplitude)) for o in onsets}
    named = _decide(chosen, onsets, amplitude, budget)
    candidates, counts = mismatches(at)
    wrong = {}
    for o in onsets:
        fired = o.fired(amplitude)
        bad = [(int(o.members[b + 1]), "missed" if o.signature[b] else "lit")
               for b in np.flatnonzero(fired != o.signature)]
        if bad:
            wrong[o.agent] = bad
    runner_up = None
    others = candidates != fault_agent
    if others.any():
        k = int(np.argmin(np.where(others, counts, np.iinfo(int).max)))
        runner_up = (int(candidates[k]), int(counts[k]))
    return DecisionRange(
        fault_agent, agent, float(amplitude), int(budget), tuple(o.agent for o in onsets),
        _intervals(onsets, fault_agent, budget, True, chosen) if unique else (),
        _intervals(onsets, fault_agent, budget, False, chosen) if unique else (),
        int(named), wrong,
        _tolerance(candidates, counts, named, budget, sum(int(np.count_nonzero(f)) for _, f in at.values()))
        if named == fault_agent and chosen.function == "decide" else None,
        runner_up, bool(unique), chosen.name)


def network_onsets(design, thresholds: dict[int, float], fault) -> dict[int, PatternOnsets]:
    """Per agent of ``design``: the :class:`PatternOnsets` of its pattern for the listed ``fault``."""
    spec = design.spec
    vec = fault.vector(spec.agent(fault.agent).nf)
    amp = float(np.max(np.abs(vec)))
    pulse = (fault.stop - fault.start, spec.simulation.step, spec.evaluation.window)
    return {ad.model.agent: pattern_onsets(ad.model, ad.L, thresholds[ad.model.agent], fault.agent, vec / amp,
                                           pulse if fault.agent in ad.model.members else None)
            for ad in design.agents}


def network_decision_ranges(design, thresholds: dict[int, float], budgets: tuple[int | str, ...] | None = None
                            ) -> dict[int | str, list[DecisionRange]]:
    """Per budget of the budgeted rules (0: exact, else nearest) or name of another registered rule (default:
    the spec's rule only, keyed by its budget if it is a budgeted rule, else by its name), one
    :class:`DecisionRange` per listed fault of ``design.spec`` and agent whose decision reads a pattern
    that sees it (the faulty agent, its neighbours and theirs)."""
    spec = design.spec
    budgets = (_spec_key(spec.evaluation),) if budgets is None else budgets
    out: dict[int | str, list[DecisionRange]] = {b: [] for b in budgets}
    for f in spec.faults:
        amp = float(np.max(np.abs(f.vector(spec.agent(f.agent).nf))))
        if amp == 0.0:
            continue
        onsets = network_onsets(design, thresholds, f)
        for i in spec.ids:
            readers = (i, *spec.agent(i).neighbors)
            if any(f.agent in onsets[k].members for k in readers):
                for b in budgets:
                    rule, budget = (b, DECISION_RULES[b].budget(0)) if isinstance(b, str) else (None, b)
                    out[b].append(decision_range([onsets[k] for k in readers], f.agent, amp, budget, rule))
    return out


def _spec_key(ev):
    """The key of the spec's rule in :func:`network_decision_ranges`: its budget for the budgeted rules."""
    return ev.block_budget if DECISION_RULES[ev.decision_rule].function == "decide" else ev.decision_rule


def _fmt_intervals(intervals) -> str:
    if not intervals:
        return "empty"
    return " u ".join(f"[{lo:.3g}, {'inf' if math.isinf(hi) else f'{hi:.3g}'})" for lo, hi in intervals)


def ranges_to_json(ranges: list[DecisionRange]) -> list[dict]:
    """report.json entries (inf -> null)."""
    return [{"fault_agent": r.fault_agent, "agent": r.agent, "amplitude": r.amplitude, "rule": r.rule,
             "max_mismatched_blocks": r.budget, "readers": list(r.readers),
             "intervals": [[json_number(lo), json_number(hi)] for lo, hi in r.intervals],
             "steady_intervals": [[json_number(lo), json_number(hi)] for lo, hi in r.steady_intervals],
             "in_range": bool(r.in_range), "decision": r.decision,
             "wrong_blocks": {str(k): [[int(b), why] for b, why in v] for k, v in r.wrong.items()},
             "tolerance_blocks": r.tolerance, "runner_up": list(r.runner_up) if r.runner_up else None,
             "unique": r.unique} for r in ranges]


def _why(r: DecisionRange) -> str:
    if not r.unique:
        return (f"another single-fault hypothesis predicts the same patterns as agent {r.fault_agent}'s fault "
                f"at every amplitude")
    parts = []
    for k, blocks in r.wrong.items():
        whose = "its own pattern" if k == r.agent else f"neighbour {k}'s pattern"
        what = "; ".join(f"its block for agent {b} {'stays under' if why == 'missed' else 'exceeds'} J_th"
                         for b, why in blocks)
        parts.append(f"{whose} ({what})")
    off = sum(len(v) for v in r.wrong.values())
    named = "nobody" if r.decision == 0 else f"agent {r.decision}"
    tie = ""
    if r.runner_up and r.budget > 0 and off <= r.budget and r.runner_up[1] <= off:
        tie = f"; agent {r.runner_up[0]}'s hypothesis is as near ({r.runner_up[1]} blocks off)"
    return f"{' and '.join(parts) or 'no pattern'} is not the signature ({off} block(s) in all{tie}); it names {named}"


DECISION_STATEMENT = ("for a constant fault a·v of the listed direction v, the amplitudes for which the agent's "
                      "decision (Algorithm 1 over its own pattern and its neighbours', under the rule in use) names "
                      "the faulty agent at steady state without noise, counting a block that should stay quiet as "
                      "fired if the listed pulse's transient lifts it over J_th; under the exact rule the "
                      "intersection of the pattern ranges of the agent and the neighbours it reads")


def decision_warnings(ranges: list[DecisionRange], pattern_ranges, nearest: list[DecisionRange] | None = None
                      ) -> list[str]:
    """One line per (fault, agent) whose listed amplitude is inside the agent's own pattern range
    (``pattern_ranges``: :class:`masfdi.design.isolation_range.IsolationRange` list) but outside its decision range,
    naming the patterns that break it. ``nearest``: the same ranges under the nearest rule, to say whether
    it would name the fault (given when the exact rule is in use; the nearest names every fault the exact
    names)."""
    own = {(p.fault_agent, p.agent): p for p in pattern_ranges}
    other = {(r.fault_agent, r.agent): r for r in nearest or ()}
    lines = []
    for r in ranges:
        p = own.get((r.fault_agent, r.agent))
        if p is None or not p.in_range or r.in_range:
            continue
        line = (f"fault of agent {r.fault_agent} (amplitude {r.amplitude:g}): agent {r.agent}'s own pattern is "
                f"certified, but its decision ({r.rule} rule) names agent {r.fault_agent} only for amplitudes in "
                f"{_fmt_intervals(r.intervals)}: {_why(r)}")
        alt = other.get((r.fault_agent, r.agent))
        if alt is not None and alt.in_range:
            line += f" (the nearest rule with max_mismatched_blocks = {alt.budget} names agent {r.fault_agent} here)"
        lines.append(line)
    return lines


def decision_report(design, thresholds: dict[int, float], pattern_ranges=None) -> dict:
    """The ``decision_ranges`` object for report.json: the rule, what is certified, the ranges, the warnings.
    ``pattern_ranges``: :func:`masfdi.design.isolation_range.network_ranges` of the same thresholds, if at hand."""
    ev = design.spec.evaluation
    if pattern_ranges is None:
        pattern_ranges = network_ranges(design, thresholds)
    budget, key = ev.block_budget, _spec_key(ev)
    budgets = (0, 1) if key == 0 else (key,)  # under the exact rule the warnings say what the nearest would do
    ranges = network_decision_ranges(design, thresholds, budgets)
    return {"rule": ev.decision_rule, "max_mismatched_blocks": budget, "certifies": DECISION_STATEMENT,
            "ranges": ranges_to_json(ranges[key]),
            "warnings": decision_warnings(ranges[key], pattern_ranges, ranges.get(1) if key == 0 else None)}


__all__ = ["PatternOnsets", "DecisionRange", "pattern_onsets", "decision_range", "network_onsets",
           "network_decision_ranges", "decision_report", "decision_warnings", "ranges_to_json"]
