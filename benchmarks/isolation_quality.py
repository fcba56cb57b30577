"""Isolation quality of L0, ΔL (dc-ratio), the structured and the auto design on generated networks.

    python benchmarks/isolation_quality.py [--networks 10] [--designs L0,dL,auto] [--quick] [--workers 2]
                                           [--json cases.json]

Networks from benchmarks/networks.py (N = 6..12 agents, seeds 0..networks-1,
3 faults on distinct agents, amplitudes log-uniform in [0.02, 1]), each in the
actuator and the sensor scenario, co-simulated with the numpy reference
(masfdi.engines.reference; the FMU path is proven equal to it). Per design the same
rule sets the thresholds: J_th,i = threshold_margin (1.2) x sup of J_i over
``--cal-seeds`` fault-free runs after t_skip; the false-alarm rate is measured
on as many other fault-free seeds (share of (run, agent) pairs with any
J > J_th after t_skip, with its 90 % Clopper-Pearson interval): the same rule
gives every design the same false-alarm rate up to that interval.

A case is (network, fault, agent within two hops of the faulty agent).
*Isolated*: the agent names the faulty agent at some time in the fault
interval (isolation delay finite) and for >= 90 % of the rest of the interval.
*In range*: the fault's amplitude lies inside the certified isolation range
(masfdi.design.isolation_range.isolation_range, with that design's calibrated thresholds:
above a_detect, below a_leak and below a_leak_pulse, the pulse transient's
leak limit) of every agent whose pattern the case's agent reads (itself and its
neighbours) and that sees the fault in its residual; a row also counts the
cases in range by the steady-state ends alone (a_leak, not a_leak_pulse); the table also counts the
cases at least 1.5x inside (amplitude >= 1.5 a_detect and <= a_leak / 1.5),
since J adds the noise to the steady-state effect that the range compares.
Prints a markdown table (rows = metrics, columns = designs).

``--rules`` compares the decision rules (exact and nearest: masfdi.runtime.decide, ``--budget`` blocks for
the nearest rule; explain: masfdi.runtime.explain) on the same runs: flags do not depend on the rule, so
each rule's decisions are replayed from the recorded flags, as the observers make them (checked against the
recorded decisions of the spec's exact rule). Paired per case: isolated share, named-another-agent share (of the fault interval,
mean over the cases), delays; false-alarm naming outside the faults (fault run after t_skip outside every
[start, stop + tail), and the fault-free validation runs). The target cases: the agents whose readers
include exactly one agent outside its pattern range, other than themselves (a weak neighbour), and at
least one inside; a line lists each such case the nearest or the explaining rule leaves unisolated, with what
the nearest rule's decision range says, and, where a rule's named-another-agent share rises by more than the
target, the cases that make up the rise, largest first.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from masfdi.evaluation.calibration import choose_thresholds, fault_free_maxima  # noqa: E402
from masfdi.design.decision_range import network_decision_ranges  # noqa: E402
from masfdi.design.synthesis import AgentDesign, Design, design_network  # noqa: E402
from masfdi.runtime import Confirmation, block_margins, decide, explain, predicted_pattern, steps_per  # noqa: E402
from masfdi.engines.reference import simulate  # noqa: E402
from masfdi.model.spec import SpecError  # noqa: E402
from masfdi.design.isolation_range import network_ranges  # noqa: E402
from masfdi.evaluation.thresholds import clopper_pearson  # noqa: E402

from networks import random_fault_spec  # noqa: E402

DESIGNS = ("L0", "dL", "structured", "auto")
LABELS = {"L0": "L0", "dL": "ΔL (dc-ratio)", "structured": "structured", "auto": "auto"}
ISOLATED_SHARE = 0.9
DEEP = 1.5  # J adds noise to |r_ss|: a case this far inside the noise-free range has room for it


def isolation_verdict(named: np.ndarray, faulty: int, h: float) -> tuple[float | None, float, bool]:
    """(isolation delay, share of the interval naming ``faulty``, isolated) of one decision trace.

    ``named`` is the agent's decision over the fault interval. Isolated: the
    delay is finite and ``faulty`` is named for >= 90 % of the interval after it.
    """
    right = named == faulty
    share = float(right.mean()) if named.size else 0.0
    first = np.flatnonzero(right)
    if not first.size:
        return None, share, False
    return float(first[0] * h), share, bool(right[first[0]:].mean() >= ISOLATED_SHARE)


def two_hop(spec, j: int) -> list[int]:
    near = {j} | set(spec.agent(j).neighbors)
    for k in list(near):
        near |= set(spec.agent(k).neighbors)
    return sorted(near)


RULES = ("exact", "nearest", "explain")


def decide_by_pattern(patterns, budget: int, margins=None) -> int:
    """An experiment, not a masfdi rule: the nearest hypothesis counted in whole patterns (an agent whose
    pattern differs from the prediction in any number of blocks costs 1), if unique and <= ``budget``."""
    if not any(np.any(f) for _, f in patterns.values()):
        return 0
    hyps = sorted({k for m, _ in patterns.values() for k in m})
    off = [sum(not np.array_equal(predicted_pattern(m, k), np.asarray(f, bool)) for m, f in patterns.values())
           for k in hyps]
    best = min(off)
    return hyps[off.index(best)] if off.count(best) == 1 and best <= budget else 0


def capped_explain(patterns, margins, cap: int) -> int:
    """An experiment, not a masfdi rule: the explaining rule's choice, kept only if it costs at most ``cap``
    (2 per lit block, 1 per silent one)."""
    named = explain(patterns, 0, margins)
    if not named:
        return 0
    cost = 0
    for m, f in patterns.values():
        p, f = predicted_pattern(m, named), np.asarray(f, bool)
        cost += 2 * int(np.sum(f & ~p)) + int(np.sum(p & ~f))
    return named if cost <= cap else 0


def rule_functions(budget: int, extra: tuple[int, ...]) -> dict:
    """name -> (decide(patterns, margins), its key in network_decision_ranges (a block budget, a registered
    rule's name) or None where the benchmark computes no decision range): the exact, the nearest and the
    explaining rule, the nearest with the ``extra`` budgets (sensitivity), and the whole-pattern experiment."""
    rules = {"exact": (lambda p, m: decide(p, 0), 0), "nearest": (lambda p, m: decide(p, budget), budget),
             "explain": (lambda p, m: explain(p, 0, m), "explain")}
    for b in extra:
        rules[f"nearest, {b} blocks"] = (lambda p, m, b=b: decide(p, b), b)
    rules["nearest, 1 pattern (experiment)"] = (lambda p, m: decide_by_pattern(p, 1), None)
    for cost in (3, 100):  # how dear a lit block should be (100: explain every fired block unless none can)
        rules[f"explain, lit block costs {cost} (experiment)"] = (lambda p, m, c=cost: explain(p, 0, m, c), None)
    for cap in (3, 4):  # the explaining rule naming only a hypothesis that costs at most this much
        rules[f"explain, cost <= {cap} (experiment)"] = (lambda p, m, c=cap: capped_explain(p, m, c), None)
    return rules


def replay_decisions(d: Design, res, rule, thresholds) -> dict[int, np.ndarray]:
    """Every agent's decision over the run ``res`` under ``rule`` ((patterns, margins) -> agent), from the
    recorded flags and J. As in masfdi.engines.reference, the decision recorded at row n is made from the
    agent's own flags and J recorded at row n and its neighbours' flags recorded at row n - 1, then confirmed.
    The margins are read only where the rule without them names nobody (they only break its ties)."""
    spec = d.spec
    confirm = steps_per(spec.evaluation.confirm_time, spec.simulation.step, "confirm_time")
    rows = res.time.size
    blocks = {}
    for a in d.agents:
        m = a.model
        flags = np.column_stack([res.signals[f"agent{m.agent}_observer.flag[{c + 1}]"] for c in range(m.nz)])
        blocks[m.agent] = flags.reshape(rows, -1, m.ny).max(axis=2) > 0.5
    out = {}
    for a in d.agents:
        m = a.model
        readers = [(j, d.agent(j).model.members) for j in m.neighbors]
        lit = blocks[m.agent].any(axis=1)
        for j, _ in readers:
            lit[1:] |= blocks[j][:-1].any(axis=1)
        J = np.column_stack([res.signals[f"agent{m.agent}_observer.J[{c + 1}]"] for c in range(m.nz)])
        J_th = thresholds.get(m.agent, np.inf)
        conf, named = Confirmation(confirm), np.zeros(rows, dtype=int)
        seen: dict[bytes, int] = {}  # a rule is a function of the patterns: each distinct set decided once
        for n in range(1, rows):
            cand = 0
            if lit[n]:
                key = blocks[m.agent][n].tobytes() + b"".join(blocks[j][n - 1].tobytes() for j, _ in readers)
                if key not in seen:
                    pats = {m.agent: (m.members, blocks[m.agent][n])}
                    pats.update({j: (ms, blocks[j][n - 1]) for j, ms in readers})
                    seen[key] = (rule(pats, None), pats)
                cand, pats = seen[key]
                if not cand:
                    cand = rule(pats, {m.agent: block_margins(J[n], J_th, m.ny)})
            named[n] = conf.update(cand)
        out[m.agent] = named
    return out


def outside_faults(spec, t: np.ndarray) -> np.ndarray:
    """After t_skip and outside every [start, stop + tail): where any naming is a false-alarm naming."""
    keep = t >= spec.evaluation.t_skip
    for f in spec.faults:
        keep &= ~((t >= f.start) & (t < f.stop + spec.evaluation.tail))
    return keep


def l0_design(d: Design) -> Design:
    return Design(d.spec, tuple(AgentDesign(a.model, a.L0, a.L0) for a in d.agents))


def evaluate_design(d: Design, cal_seeds, val_seeds, cal_stop: float, budget: int = 1,
                    extra: tuple[int, ...] = ()) -> dict:
    spec = d.spec
    ev = spec.evaluation
    models = [a.model for a in d.agents]
    rules = rule_functions(budget, extra)
    short = replace(d, spec=replace(spec, simulation=replace(spec.simulation, stop_time=cal_stop)))
    maxima = fault_free_maxima(short, list(cal_seeds) + list(val_seeds), engine="numpy", workers=1)
    k = len(cal_seeds)
    thresholds = {i: c.threshold for i, c in choose_thresholds(spec, {i: m[:k] for i, m in maxima.items()}).items()}
    alarms = sum(int(np.count_nonzero(maxima[m.agent][k:] > thresholds[m.agent])) for m in models)
    # The validation runs again, with the thresholds set, for what each rule names on them (flags, hence
    # every rule's decisions, need the thresholds).
    val_named = {rule: 0 for rule in rules}
    for s in val_seeds:
        r = simulate(d, seed=s, stop_time=cal_stop, faults=False, thresholds=thresholds)
        keep = r.time >= ev.t_skip
        for rule, (fn, _) in rules.items():
            named = replay_decisions(d, r, fn, thresholds)
            val_named[rule] += sum(bool((v[keep] != 0).any()) for v in named.values())
    fa = alarms / (len(val_seeds) * len(models))
    res = simulate(d, thresholds=thresholds)
    t, h = res.time, spec.simulation.step
    replayed = {rule: replay_decisions(d, res, fn, thresholds) for rule, (fn, _) in rules.items()}
    for i, v in replayed["exact"].items():  # the replay decides as the observers do
        if not np.array_equal(v, res.signals[f"agent{i}_observer.decision"].astype(int)):
            raise AssertionError(f"replayed decisions of agent {i} differ from the simulated ones")
    quiet = outside_faults(spec, t)
    naming = {rule: {i: float(np.count_nonzero(v[quiet] != 0) * h) for i, v in named.items()}
              for rule, named in replayed.items()}
    ranges = {(r.fault_agent, r.agent): r for r in network_ranges(d, thresholds)}
    budgets = tuple(sorted({b for _, b in rules.values() if b is not None}, key=str))
    dranges = network_decision_ranges(d, thresholds, budgets)
    drange = {rule: {(r.fault_agent, r.agent): r for r in dranges[b]} if b is not None else {}
              for rule, (_, b) in rules.items()}
    cases, detected_amps = [], []
    for f in spec.faults:
        j, amp = f.agent, abs(f.amplitude[0])
        span = (t >= f.start) & (t < f.stop)
        any_flag = False
        for i in two_hop(spec, j):
            m = d.agent(i).model
            named = res.signals[f"agent{i}_observer.decision"][span].astype(int)
            delay, share, isolated = isolation_verdict(named, j, h)
            flags = np.column_stack([res.signals[f"agent{i}_observer.flag[{c + 1}]"] for c in range(m.nz)])[span]
            fired = np.flatnonzero(flags.any(axis=1))
            det = float(fired[0] * h) if fired.size and j in m.members else None
            any_flag |= bool(fired.size)
            readers = [k for k in (i, *m.neighbors) if (j, k) in ranges]
            # How far inside the range: min over the readers of amp/a_detect and a_leak/amp (> 1: in range).
            depth = min((min(amp / ranges[(j, k)].a_detect, ranges[(j, k)].upper / amp) for k in readers),
                        default=0.0)
            depth_dc = min((min(amp / ranges[(j, k)].a_detect, ranges[(j, k)].a_leak / amp) for k in readers),
                           default=0.0)
            per_rule = {}
            for rule in rules:
                v = replayed[rule][i][span]
                r_delay, r_share, r_isolated = isolation_verdict(v, j, h)
                dr = drange[rule].get((j, i))
                wrong_named = v[(v != 0) & (v != j)]
                per_rule[rule] = dict(isolated=r_isolated, share=r_share, delay=r_delay,
                                   other=float(np.mean((v != 0) & (v != j))), certified=bool(dr and dr.in_range),
                                   other_agent=int(np.bincount(wrong_named).argmax()) if wrong_named.size else None,
                                   wrong=sum(len(w) for w in dr.wrong.values()) if dr else None,
                                   steady=dr.decision if dr else None,
                                   runner_up=list(dr.runner_up) if dr and dr.runner_up else None)
            cases.append(dict(fault=j, agent=i, amplitude=amp, isolated=isolated, share=share, delay=delay,
                              detect=det, in_range=depth > 1, depth=depth, in_range_dc=depth_dc > 1,
                              readers=readers, outside=[k for k in readers if not ranges[(j, k)].in_range],
                              rules=per_rule))
        if any_flag:
            detected_amps.append(amp)
    return dict(cases=cases, fa=fa, alarms=alarms, pairs=len(val_seeds) * len(models), detected=detected_amps,
                thresholds=thresholds, naming=naming, quiet_seconds=float(np.count_nonzero(quiet) * h),
                val_named=val_named)


MODES = {"dL": "dc-ratio", "structured": "structured", "auto": "auto"}


def run_network(job) -> dict:
    seed, scenario, n_cal, cal_stop, names, budget, extra = job
    n = 6 + seed % 7
    spec = random_fault_spec(n, seed).for_scenario(scenario)
    t0 = time.perf_counter()
    try:
        designs = {name: design_network(replace(spec, design=replace(spec.design, isolation=MODES[name])))
                   for name in names if name != "L0"}
    except SpecError as exc:  # a design that cannot be certified: reported, not counted
        return dict(seed=seed, n=n, scenario=scenario, error=str(exc), seconds=time.perf_counter() - t0)
    if "L0" in names:
        # L0 needs only the relative models: those of any design, or of one without the ΔL iterations
        base = next(iter(designs.values())) if designs else design_network(spec, max_iterations=0)
        designs = {"L0": l0_design(base), **designs}
    cal_seeds = [1000 + k for k in range(n_cal)]
    val_seeds = [2000 + k for k in range(n_cal)]
    out = {}
    for name, d in designs.items():
        # Equal gains give equal runs (the simulation is deterministic per seed): reuse them.
        same = next((o for o in out if all(np.array_equal(a.L, b.L) for a, b in zip(d.agents, designs[o].agents))),
                    None)
        out[name] = out[same] if same else evaluate_design(d, cal_seeds, val_seeds, cal_stop, budget, extra)
    modes = {name: [a.isolation.mode for a in designs[name].agents] for name in ("structured", "auto")
             if name in designs}
    return dict(seed=seed, n=n, scenario=scenario, results=out, modes=modes, seconds=time.perf_counter() - t0)


def _median(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def table(rows: list[dict], names) -> str:
    def fmt(x, pct=False, unit=""):
        if x is None:
            return "–"
        return f"{100 * x:.1f} %" if pct else f"{x:.3g}{unit}"

    def count(xs):
        xs = list(xs)
        return f"{fmt(np.mean(xs), pct=True)} ({sum(xs)} of {len(xs)})" if xs else "–"

    base = [c for r in rows for c in r["results"]["L0"]["cases"]] if "L0" in names else None
    stats = {}
    for name in names:
        cases = [c for r in rows for c in r["results"][name]["cases"]]
        inr = [c for c in cases if c["in_range"]]
        deep = [c for c in cases if c["depth"] >= DEEP]
        dets = [a for r in rows for a in r["results"][name]["detected"]]
        alarms = sum(r["results"][name]["alarms"] for r in rows)
        pairs = sum(r["results"][name]["pairs"] for r in rows)
        lo, hi = clopper_pearson(alarms, pairs, 0.9)
        stats[name] = {
            "cases isolated": count(c["isolated"] for c in cases),
            "in-range cases (own certified range)": f"{len(inr)} of {len(cases)}",
            "in-range cases isolated": count(c["isolated"] for c in inr),
            "in the steady-state range only: cases isolated": count(c["isolated"] for c in cases if c["in_range_dc"]),
            f"cases >= {DEEP:g}x inside the range isolated": count(c["isolated"] for c in deep),
            "median isolation-time share": fmt(_median([c["share"] for c in cases]), pct=True),
            "cases detected": str(sum(c["detect"] is not None for c in cases)),
            "median detection delay (of the cases this design detects)": fmt(_median([c["detect"] for c in cases]),
                                                                            unit=" s"),
            "false-alarm rate [90 % interval]": f"{fmt(alarms / pairs, pct=True)} [{100 * lo:.1f}, {100 * hi:.1f}]",
            "smallest detected amplitude": fmt(min(dets) if dets else None),
        }
        if base is not None:  # the same cases in the same order: paired against L0
            both = [c["detect"] - b["detect"] for b, c in zip(base, cases)
                    if b["detect"] is not None and c["detect"] is not None]
            stats[name]["detection delay minus L0's, cases both detect: median / mean"] = (
                f"{fmt(_median(both), unit=' s')} / {fmt(float(np.mean(both)) if both else None, unit=' s')}"
                f" ({len(both)} cases)")
            stats[name]["isolated by L0, not by this design"] = str(sum(b["isolated"] and not c["isolated"]
                                                                         for b, c in zip(base, cases)))
            stats[name]["isolated by this design, not by L0"] = str(sum(c["isolated"] and not b["isolated"]
                                                                         for b, c in zip(base, cases)))
    lines = ["| metric | " + " | ".join(LABELS[n] for n in names) + " |", "|---|" + "---|" * len(names)]
    for key in stats[names[0]]:
        lines.append(f"| {key} | " + " | ".join(stats[n][key] for n in names) + " |")
    return "\n".join(lines)


TARGET_ISOLATED = 0.9     # of the weak-neighbour cases, with the nearest rule
TARGET_OTHER_RISE = 0.005  # the named-another-agent share may rise by at most 0.5 percentage points


def weak_neighbour(c: dict) -> bool:
    """Of the agents whose pattern the case's agent reads and that see the fault, exactly one is outside its
    pattern range, it is not the case's agent itself, and at least one other is inside (an agent whose only
    view of the fault is the weak pattern has nothing else to isolate it by)."""
    return len(c["outside"]) == 1 and c["outside"][0] != c["agent"] and len(c["readers"]) > 1


def rule_stats(rows: list[dict], name: str) -> dict[str, dict[str, str]]:
    """Per rule, the paired comparison's rows over the cases of design ``name`` in ``rows``."""
    def fmt(x, pct=False, unit=""):
        if x is None:
            return "–"
        return f"{100 * x:.1f} %" if pct else f"{x:.3g}{unit}"

    def count(xs):
        xs = list(xs)
        return f"{fmt(np.mean(xs), pct=True)} ({sum(xs)} of {len(xs)})" if xs else "–"

    res = [r["results"][name] for r in rows]
    cases = [c for r in res for c in r["cases"]]
    out = {}
    for rule in RULES:
        rc = [c["rules"][rule] for c in cases]
        named_s = sum(v for r in res for v in r["naming"][rule].values())
        agents_quiet = sum(r["quiet_seconds"] * len(r["naming"][rule]) for r in res)
        val_named, pairs = sum(r["val_named"][rule] for r in res), sum(r["pairs"] for r in res)
        both = [(c["rules"]["exact"]["delay"], c["rules"][rule]["delay"]) for c in cases
                if c["rules"]["exact"]["isolated"] and c["rules"][rule]["isolated"]]
        out[rule] = {
            "cases isolated": count(x["isolated"] for x in rc),
            "weak-neighbour cases isolated (one reader outside its pattern range, not the agent, others inside)":
                count(c["rules"][rule]["isolated"] for c in cases if weak_neighbour(c)),
            "the weak agent's own cases isolated (it alone is outside)":
                count(c["rules"][rule]["isolated"] for c in cases if c["outside"] == [c["agent"]]),
            "cases with every reader in its pattern range isolated":
                count(c["rules"][rule]["isolated"] for c in cases if not c["outside"]),
            "cases in this rule's decision range": f"{sum(x['certified'] for x in rc)} of {len(rc)}",
            "cases in this rule's decision range isolated": count(x["isolated"] for x in rc if x["certified"]),
            "named another agent: mean share of the fault interval": fmt(float(np.mean([x["other"] for x in rc]))
                                                                         if rc else None, pct=True),
            "cases naming another agent at some time": str(sum(x["other"] > 0 for x in rc)),
            "false-alarm naming in the fault run (agent time outside faults)":
                f"{fmt(named_s / agents_quiet if agents_quiet else None, pct=True)} ({named_s:.1f} s)",
            "validation runs: (run, agent) pairs naming anyone": f"{val_named} of {pairs}",
            "median isolation delay, cases this rule and exact isolate": fmt(_median([d[1] for d in both]),
                                                                            unit=" s") + f" ({len(both)} cases)",
        }
    ex = [c["rules"]["exact"] for c in cases]
    for rule in RULES[1:]:
        ne = [c["rules"][rule] for c in cases]
        rise = float(np.mean([b["other"] - a["other"] for a, b in zip(ex, ne)])) if cases else 0.0
        out[rule]["paired: isolated by exact, not by this rule"] = str(sum(a["isolated"] and not b["isolated"]
                                                                         for a, b in zip(ex, ne)))
        out[rule]["paired: isolated by this rule, not by exact"] = str(sum(b["isolated"] and not a["isolated"]
                                                                         for a, b in zip(ex, ne)))
        out[rule]["paired: named-another-agent share minus exact's"] = f"{100 * rise:+.2f} pp"
    return out


def rule_table(rows: list[dict], name: str) -> str:
    """Columns: each rule per scenario and over both (rows = metrics)."""
    groups = [(sc, [r for r in rows if r["scenario"] == sc]) for sc in ("actuator", "sensor")] + [("both", rows)]
    stats = [(sc, rule_stats(rs, name)) for sc, rs in groups if rs]
    head = [f"{sc} {rule}" for sc, _ in stats for rule in RULES]
    lines = ["| metric | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for key in stats[0][1]["nearest"]:
        lines.append(f"| {key} | " + " | ".join(st[rule].get(key, "") for _, st in stats for rule in RULES) + " |")
    return "\n".join(lines)


def rule_verdict(rows: list[dict], name: str, budget: int, rule: str = "nearest") -> str:
    """The issue's targets on ``rule`` (the nearest or the explaining one), and every weak-neighbour case it
    leaves unisolated, with the reason the decision range gives (the nearest rule's, for the explaining rule
    the patterns' blocks off the signature and their margins)."""
    lines = []
    weak, rise = [], []
    for r in rows:
        for c in r["results"][name]["cases"]:
            rise.append(c["rules"][rule]["other"] - c["rules"]["exact"]["other"])
            if weak_neighbour(c):
                weak.append((r, c))
    got = [c["rules"][rule]["isolated"] for _, c in weak]
    share = float(np.mean(got)) if got else None
    up = float(np.mean(rise)) if rise else 0.0
    label = f"the nearest rule (max_mismatched_blocks = {budget})" if rule == "nearest" else f"the {rule} rule"
    lines.append(f"target: >= {100 * TARGET_ISOLATED:.0f} % of the weak-neighbour cases isolated with {label}: "
                 + (f"{100 * share:.1f} % ({sum(got)} of {len(got)}): {'met' if share >= TARGET_ISOLATED else 'NOT met'}"
                    if got else "no such case"))
    lines.append(f"target: named-another-agent share rises by <= {100 * TARGET_OTHER_RISE:.1f} pp over all cases "
                 f"({label}): "
                 f"{100 * up:+.2f} pp ({len(rise)} cases): {'met' if up <= TARGET_OTHER_RISE else 'NOT met'}")
    if up > TARGET_OTHER_RISE:  # the cases that make up the rise, largest first, until the rest is within target
        rises = sorted(((c["rules"][rule]["other"] - c["rules"]["exact"]["other"], r, c) for r in rows
                        for c in r["results"][name]["cases"]), key=lambda x: -x[0])
        left = sum(x[0] for x in rises)
        for d, r, c in rises:
            if left / len(rises) <= TARGET_OTHER_RISE or d <= 0:
                break
            left -= d
            x, who = c["rules"][rule], c["rules"][rule].get("other_agent")
            lines.append(f"  names another agent: seed {r['seed']} N={r['n']} {r['scenario']}, fault of agent "
                         f"{c['fault']} (amplitude {c['amplitude']:.3g}) at agent {c['agent']}: "
                         f"{100 * x['other']:.0f} % of the interval (exact rule "
                         f"{100 * c['rules']['exact']['other']:.0f} %)" + (f", mostly agent {who}" if who else "")
                         + f", readers outside their pattern range {c['outside'] or 'none'}; without it and the "
                         f"cases above: {100 * left / len(rises):+.2f} pp")
    for r, c in weak:
        x = c["rules"][rule]
        if x["isolated"]:
            continue
        if rule != "nearest":
            own = x.get("steady")
            x = {**c["rules"]["nearest"], **{k: x[k] for k in ("share", "other")}}
            why = (f"named faulty {100 * x['share']:.0f} %, another agent {100 * x['other']:.0f} %; the patterns "
                   f"it reads are {x['wrong']} blocks off the signature at steady state (steady-state decision "
                   f"of the nearest rule {x['steady']}, runner-up {x['runner_up']}"
                   + (f"; of the {rule} rule {own})" if own is not None else ")"))
        elif x["certified"]:
            why = (f"inside its nearest-rule decision range (noise-free steady state) yet not isolated: "
                   f"depth {c['depth']:.2g}, named faulty {100 * x['share']:.0f} %, another agent {100 * x['other']:.0f} %")
        elif x["wrong"] is not None and x["wrong"] > budget:
            why = f"the patterns it reads are {x['wrong']} blocks off the signature (> {budget})"
        elif x["runner_up"] and x["runner_up"][1] <= (x["wrong"] or 0):
            why = (f"agent {x['runner_up'][0]}'s hypothesis is as near ({x['runner_up'][1]} blocks) as the fault's "
                   f"({x['wrong']})")
        else:
            why = f"outside its decision range (steady-state decision {x['steady']})"
        lines.append(f"  not isolated: seed {r['seed']} N={r['n']} {r['scenario']}, fault of agent {c['fault']} "
                     f"(amplitude {c['amplitude']:.3g}) at agent {c['agent']}, weak reader {c['outside'][0]}: {why}")
    return "\n".join(lines)


def sensitivity_table(rows: list[dict], name: str) -> str:
    """One row per rule replayed: the weak-neighbour cases, the cases, wrong naming and false-alarm naming."""
    cases = [c for r in rows for c in r["results"][name]["cases"]]
    res = [r["results"][name] for r in rows]
    lines = ["| rule | weak-neighbour cases isolated | cases isolated | named another agent, minus exact's | "
             "cases naming another agent | false-alarm naming, fault run | validation pairs naming anyone |",
             "|---|---|---|---|---|---|---|"]
    weak = [c for c in cases if weak_neighbour(c)]
    for rule in cases[0]["rules"] if cases else ():
        iso = [c["rules"][rule]["isolated"] for c in weak]
        named_s = sum(v for r in res for v in r["naming"][rule].values())
        agents_quiet = sum(r["quiet_seconds"] * len(r["naming"][rule]) for r in res)
        rise = float(np.mean([c["rules"][rule]["other"] - c["rules"]["exact"]["other"] for c in cases]))
        share = f"{100 * np.mean(iso):.1f} %" if iso else "–"
        lines.append(f"| {rule} | {share} ({sum(iso)} of {len(iso)}) | "
                     f"{100 * np.mean([c['rules'][rule]['isolated'] for c in cases]):.1f} % | {100 * rise:+.2f} pp | "
                     f"{sum(c['rules'][rule]['other'] > 0 for c in cases)} | "
                     f"{100 * named_s / agents_quiet:.2f} % ({named_s:.1f} s) | "
                     f"{sum(r['val_named'][rule] for r in res)} of {sum(r['pairs'] for r in res)} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--networks", type=int, default=10)
    p.add_argument("--designs", default="L0,dL,auto",
                   help=f"comma-separated, of {', '.join(DESIGNS)} (default L0,dL,auto)")
    p.add_argument("--cal-seeds", type=int, default=3)
    p.add_argument("--cal-stop", type=float, default=20.0, help="length of a fault-free run (s)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="4 networks, 2 calibration seeds")
    p.add_argument("--budget", type=int, default=1, help="max_mismatched_blocks of the nearest rule (default 1)")
    p.add_argument("--also-budgets", default="2,3",
                   help="further budgets of the nearest rule, for the sensitivity table (default 2,3)")
    p.add_argument("--rules", action="store_true",
                   help="also compare the exact, the nearest and the explaining decision rule on every design (paired)")
    p.add_argument("--json", type=Path, help="write every case of every design to this file")
    p.add_argument("--from-json", type=Path, help="tabulate a --json file of an earlier run (no simulation)")
    args = p.parse_args(argv)
    names = tuple(args.designs.split(","))
    if not names or any(n not in DESIGNS for n in names):
        p.error(f"--designs: expected names of {', '.join(DESIGNS)}, got {args.designs!r}")
    if args.quick:
        args.networks, args.cal_seeds = 4, 2
    extra = tuple(int(b) for b in args.also_budgets.split(",") if b) if args.also_budgets else ()
    jobs = [(seed, sc, args.cal_seeds, args.cal_stop, names, args.budget, extra) for seed in range(args.networks)
            for sc in ("actuator", "sensor")]
    t0 = time.perf_counter()
    if args.from_json:
        rows = json.loads(args.from_json.read_text())
    elif args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            rows = list(pool.map(run_network, jobs))
    else:
        rows = [run_network(j) for j in jobs]
    for r in [r for r in rows if "error" in r]:
        print(f"seed {r['seed']} N={r['n']} {r['scenario']}: not counted: {r['error']}", file=sys.stderr)
    rows = [r for r in rows if "error" not in r]
    for r in rows:
        modes = {name: {m: ms.count(m) for m in sorted(set(ms))} for name, ms in r["modes"].items()}
        print(f"seed {r['seed']} N={r['n']} {r['scenario']}: modes {modes}, {r['seconds']:.1f} s", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float))
    for sc in ("actuator", "sensor"):
        print(f"\n{sc} scenario ({sum(r['scenario'] == sc for r in rows)} networks)\n")
        print(table([r for r in rows if r["scenario"] == sc], names))
    print(f"\nboth scenarios\n\n{table(rows, names)}")
    if args.rules:
        for name in names:
            print(f"\ndecision rules on the {LABELS[name]} design (paired, the same runs)\n")
            print(rule_table(rows, name))
            for rule in RULES[1:]:
                print(f"\n{rule_verdict(rows, name, args.budget, rule)}")
            print(f"\nsensitivity (both scenarios, paired against the exact rule)\n\n{sensitivity_table(rows, name)}")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
