"""Do the thresholds keep the false-alarm rate they promise? Predicted against measured, per agent.

    python benchmarks/false_alarm_calibration.py [--calibration 50] [--validation 200] [--stop-time 25]
        [--rate 0.05] [--period 20] [--confidence 0.9] [--workers 2]

For each paper scenario: K fault-free calibration runs and N held-out
fault-free validation runs (other noise seeds) of the numpy reference
``masfdi.simulate.simulate`` (equal to the FMU co-simulation, tested), each
``--stop-time`` seconds long, so ``stop-time - t_skip`` seconds count. The
thresholds come from ``masfdi.calibration.choose_thresholds`` for the target
(``--rate`` false alarms per agent per ``--period`` seconds, at
``--confidence``) by the GEV, Gumbel and order-statistic rules on the K runs,
and by the margin rule (1.2 on the first 5 runs, `masfdi run`'s default
without a target). A validation run has a false alarm of agent i when its J
exceeds J_th,i after t_skip.

Prints a markdown table per agent: the predicted per-run rate with its
(1 - c, c) interval, the measured k of N with its Clopper-Pearson interval (at
the same confidence), and four checks: k/N inside the predicted interval of p
(which leaves out the binomial noise of N runs), the Clopper-Pearson interval
meeting it, k inside the predicted count interval (Binomial(N, p) mixed over
the prediction's distribution of p, same level 2c - 1), and k inside the
count interval at level 1 - (2 - 2c)/m, m the number of agents a rule is
checked on (Bonferroni: then all m are inside together with probability >=
2c - 1 if the predictions are right), and k/N <= target. Then one line per
rule with the counts.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from masfdi import thresholds as th  # noqa: E402
from masfdi.design import design_network  # noqa: E402
from masfdi.calibration import choose_thresholds, fault_free_maxima, per_run_target  # noqa: E402
from masfdi.spec import default_spec  # noqa: E402

def maxima_over(design, seeds, stop_time, workers) -> dict[int, np.ndarray]:
    """masfdi.calibration's own fault-free maxima (numpy reference) of runs of ``stop_time`` seconds."""
    spec = design.spec
    short = replace(design, spec=replace(spec, simulation=replace(spec.simulation, stop_time=stop_time)))
    return fault_free_maxima(short, seeds, engine="numpy", workers=workers)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calibration", type=int, default=50, help="calibration runs K (default 50)")
    p.add_argument("--validation", type=int, default=200, help="held-out validation runs N (default 200)")
    p.add_argument("--stop-time", type=float, default=25.0, help="length of every run in s (default 25)")
    p.add_argument("--rate", type=float, default=0.05, help="target false alarms per agent per period")
    p.add_argument("--period", type=float, default=None, help="the target's period in s (default: one run)")
    p.add_argument("--confidence", type=float, default=0.9)
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--scenarios", nargs="+", default=["actuator", "sensor"])
    p.add_argument("--rules", nargs="+", default=["gev", "gumbel", "order-statistic", "margin"])
    p.add_argument("--cache", type=Path, default=None,
                   help="an .npz of the runs' maxima: read if it exists (same arguments), else written")
    args = p.parse_args(argv)
    cache = dict(np.load(args.cache)) if args.cache and args.cache.exists() else {}

    rows = []
    started = time.monotonic()
    for scenario in args.scenarios:
        design = design_network(default_spec().for_scenario(scenario))
        spec = design.spec
        spec = replace(spec, simulation=replace(spec.simulation, stop_time=args.stop_time))
        cal = [50_000 + k for k in range(1, args.calibration + 1)]
        val = [60_000 + k for k in range(1, args.validation + 1)]
        t0 = time.monotonic()
        key = f"{scenario}_{args.stop_time:g}_{args.calibration}_{args.validation}"
        if f"{key}_cal" in cache:
            m_cal = {i + 1: row for i, row in enumerate(cache[f"{key}_cal"])}
            m_val = {i + 1: row for i, row in enumerate(cache[f"{key}_val"])}
        else:
            m_cal = maxima_over(design, cal, args.stop_time, args.workers)
            m_val = maxima_over(design, val, args.stop_time, args.workers)
            cache[f"{key}_cal"] = np.array([m_cal[i] for i in sorted(m_cal)])
            cache[f"{key}_val"] = np.array([m_val[i] for i in sorted(m_val)])
            if args.cache:
                np.savez(args.cache, **cache)
        sim_time = time.monotonic() - t0
        for rule in args.rules:
            ev = replace(spec.evaluation, threshold_rule=rule,
                         false_alarm_rate=None if rule == "margin" else args.rate,
                         false_alarm_period=None if rule == "margin" else args.period,
                         false_alarm_confidence=args.confidence)
            s = replace(spec, evaluation=ev)
            # Today's default: margin 1.2 on 5 calibration runs.
            used = {i: (m[:5] if rule == "margin" else m) for i, m in m_cal.items()}
            if rule == "order-statistic" and args.calibration < th.runs_needed(per_run_target(s), args.confidence):
                continue
            choices = choose_thresholds(s, used)
            target = per_run_target(s)
            for i, c in choices.items():
                k = int(np.count_nonzero(m_val[i] > c.threshold))
                rows.append((scenario, rule, len(next(iter(used.values()))), i, c, k, m_val[i].size, target))
        print(f"[{scenario}] {args.calibration + args.validation} runs of {args.stop_time:g} s in {sim_time:.0f} s",
              file=sys.stderr)

    level = 2.0 * args.confidence - 1.0
    # Bonferroni: a rule's predictions are checked on this many agents together.
    agents = {rule: sum(1 for r in rows if r[1] == rule and r[4].interval is not None) for rule in args.rules}
    target_run = th.per_run_rate(args.rate, args.stop_time - 5.0, args.period or args.stop_time - 5.0)
    print(f"\ntarget: {args.rate:g} false alarms per agent per {args.period or args.stop_time - 5.0:g} s "
          f"(= {target_run:.3g} per run of {args.stop_time - 5.0:g} s after t_skip), confidence {args.confidence:g}; "
          f"order-statistic bound needs {th.runs_needed(target_run, args.confidence)} runs; "
          f"{args.validation} validation runs per scenario; {time.monotonic() - started:.0f} s in all; "
          f"interval levels: p and count {100 * level:g} %, Bonferroni count "
          + ", ".join(f"{rule} {100 * (1 - (1 - level) / m):g} %" for rule, m in agents.items() if m) + "\n")
    print("| scenario | rule | K | agent | J_th | model | predicted per run [interval] | measured | "
          "Clopper-Pearson | measured inside predicted | intervals overlap | predicted count | inside | "
          "Bonferroni count | inside | <= target |")
    print("|---|---|---:|---:|---:|---|---|---:|---|---|---|---|---|---|---|---|")
    tally = {}
    for sc, rule, K, i, c, k, n, target in rows:
        lo, hi = th.clopper_pearson(k, n, args.confidence)
        pmf = th.count_distribution(c, n)
        counts = None if pmf is None else th.count_interval(pmf, level)
        family = None if pmf is None else th.count_interval(pmf, 1.0 - (1.0 - level) / agents[rule])
        checks = {"p interval": None if c.interval is None else c.interval[0] <= k / n <= c.interval[1],
                  "overlap": None if c.interval is None else lo <= c.interval[1] and c.interval[0] <= hi,
                  "count": None if counts is None else counts[0] <= k <= counts[1],
                  "Bonferroni": None if family is None else family[0] <= k <= family[1],
                  "target": None if target is None else k / n <= target}
        t = tally.setdefault(rule, {"n": 0, "expected": 0.0, "k": 0, "runs": 0, "mean": 0.0, **{x: 0 for x in checks}})
        t["n"] += 1
        t["k"] += k
        t["runs"] += n
        for x, ok in checks.items():
            t[x] += bool(ok)
        if pmf is not None:
            t["expected"] += float(pmf[counts[0]:counts[1] + 1].sum())
            t["mean"] += float(np.dot(np.arange(n + 1), pmf)) / n
        model = c.model or {}
        desc = (f"Gumbel({model['loc']:.4g}, {model['scale']:.3g})" if model.get("distribution") == "gumbel_r"
                else f"GEV(c={model['shape']:.2f}, {model['loc']:.4g}, {model['scale']:.3g})"
                if model.get("distribution") == "genextreme"
                else f"order {model['order']} of {model['runs']}" if "order" in model else "-")
        pred = f"{c.predicted:.3g} [{c.interval[0]:.3g}, {c.interval[1]:.3g}]" if c.interval else "-"

        def yes(ok):
            return "-" if ok is None else "yes" if ok else "NO"
        print(f"| {sc} | {rule} | {K} | {i} | {c.threshold:.4g} | {desc} | {pred} | {k}/{n} = {k / n:.3f} | "
              f"[{lo:.3f}, {hi:.3f}] | {yes(checks['p interval'])} | {yes(checks['overlap'])} | "
              f"{'-' if counts is None else f'[{counts[0]}, {counts[1]}]'} | {yes(checks['count'])} | "
              f"{'-' if family is None else f'[{family[0]}, {family[1]}]'} | {yes(checks['Bonferroni'])} | "
              f"{yes(checks['target'])} |")
    print()
    for rule, t in tally.items():
        if rule == "margin":
            print(f"{rule}: states no rate; measured {t['k']}/{t['runs']} = {t['k'] / t['runs']:.4f} pooled")
            continue
        print(f"{rule}: of {t['n']} agents, <= target {t['target']}, inside the predicted interval of p "
              f"{t['p interval']}, intervals overlap {t['overlap']}, inside the {100 * level:g} % count interval "
              f"{t['count']} (expected {t['expected']:.1f} if the predictions are right), all inside the "
              f"Bonferroni count intervals: {'yes' if t['Bonferroni'] == t['n'] else 'NO'} ({t['Bonferroni']}); "
              f"pooled measured {t['k']}/{t['runs']} = {t['k'] / t['runs']:.4f}, predicted mean "
              f"{t['mean'] / t['n']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
