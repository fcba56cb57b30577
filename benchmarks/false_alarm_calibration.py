"""Do the thresholds keep the false-alarm rate they promise? Predicted against measured, per agent.

    python benchmarks/false_alarm_calibration.py [--calibration 50] [--validation 5000] [--stop-time 25]
        [--rates 0.05,0.01,0.001] [--period 20] [--confidence 0.9] [--engine batch] [--workers 2]

For each paper scenario: K fault-free calibration runs and N held-out
fault-free validation runs (other noise seeds), each ``--stop-time`` seconds
long, so ``stop-time - t_skip`` seconds count, their maxima by
``masfdi.evaluation.calibration.fault_free_maxima`` on the batched engine ``masfdi.engines.batch``
(``--engine batch``, the default; equal to the per-run numpy reference to
1e-12, tested) or on the per-run numpy reference ``masfdi.engines.reference.simulate``
(``--engine numpy``, equal to the FMU co-simulation, tested). For every target
of ``--rates`` (false alarms per agent per ``--period`` seconds, at
``--confidence``) the thresholds come from
``masfdi.evaluation.calibration.choose_thresholds`` by the GEV, Gumbel and order-statistic
rules on the K runs (the order statistic only where K is enough for the
target); the margin rule (1.2 on the first 5 runs, `masfdi run`'s default
without a target) states no rate and is measured once. A validation run has
a false alarm of agent i when its J exceeds J_th,i after t_skip.

Prints a markdown table per agent: the target per run, the predicted per-run
rate with its (1 - c, c) interval, the measured k of N with its
Clopper-Pearson interval (at the same confidence), and four checks: k/N
inside the predicted interval of p (which leaves out the binomial noise of N
runs), the Clopper-Pearson interval meeting it, k inside the predicted count
interval (Binomial(N, p) mixed over the prediction's distribution of p, same
level 2c - 1), and k inside the count interval at level 1 - (2 - 2c)/m, m
the number of agents a rule is checked on at that target (Bonferroni: then
all m are inside together with probability >= 2c - 1 if the predictions are
right), k/N <= target, and whether the rule's own upper bound on p at its
threshold is the target or below (a fitted rule whose bound cannot come down
to the target returns a threshold anyway). Then one line per rule and target
with the counts.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from masfdi.evaluation import thresholds as th  # noqa: E402
from masfdi.evaluation.calibration import choose_thresholds, fault_free_maxima, per_run_target  # noqa: E402
from masfdi.design.synthesis import design_network  # noqa: E402
from masfdi.executor import Executor  # noqa: E402
from masfdi.model.spec import default_spec  # noqa: E402


def maxima_over(design, seeds, stop_time, engine, executor) -> dict[int, np.ndarray]:
    """masfdi.evaluation.calibration's own fault-free maxima of runs of ``stop_time`` seconds."""
    spec = design.spec
    short = replace(design, spec=replace(spec, simulation=replace(spec.simulation, stop_time=stop_time)))
    return fault_free_maxima(short, seeds, engine=engine, executor=executor)


def _choose(job):
    """One (scenario, rule, target) set of thresholds: the fits are the slow part, so they run in parallel."""
    spec, maxima = job
    return choose_thresholds(spec, maxima)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calibration", type=int, default=50, help="calibration runs K (default 50)")
    p.add_argument("--validation", type=int, default=5000, help="held-out validation runs N (default 5000)")
    p.add_argument("--stop-time", type=float, default=25.0, help="length of every run in s (default 25)")
    p.add_argument("--rates", default="0.05,0.01,0.001",
                   help="targets: false alarms per agent per period, comma-separated (default 0.05,0.01,0.001)")
    p.add_argument("--period", type=float, default=None, help="the targets' period in s (default: one run)")
    p.add_argument("--confidence", type=float, default=0.9)
    p.add_argument("--engine", choices=("batch", "numpy"), default="batch")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--scenarios", nargs="+", default=["actuator", "sensor"])
    p.add_argument("--rules", nargs="+", default=["gev", "gumbel", "order-statistic", "margin"])
    p.add_argument("--cache", type=Path, default=None,
                   help="an .npz of the runs' maxima: read if it exists (same arguments), else written")
    args = p.parse_args(argv)
    rates = [float(v) for v in args.rates.split(",") if v.strip()]
    if not 1 <= args.calibration <= 10_000 or args.validation < 1:
        p.error("need 1 <= --calibration <= 10000 (seeds 50001.. and 60001.. must not meet) and --validation >= 1")
    cache = dict(np.load(args.cache)) if args.cache and args.cache.exists() else {}

    rows, timings = [], []
    started = time.monotonic()
    load = os.getloadavg()
    executor = Executor(workers=args.workers)
    try:
        for scenario in args.scenarios:
            design = design_network(default_spec().for_scenario(scenario))
            spec = design.spec
            spec = replace(spec, simulation=replace(spec.simulation, stop_time=args.stop_time))
            cal = [50_000 + k for k in range(1, args.calibration + 1)]
            val = [60_000 + k for k in range(1, args.validation + 1)]
            key = f"{scenario}_{args.stop_time:g}_{args.calibration}_{args.validation}"
            if f"{key}_cal" in cache:
                m_cal = {i + 1: row for i, row in enumerate(cache[f"{key}_cal"])}
                m_val = {i + 1: row for i, row in enumerate(cache[f"{key}_val"])}
                timings.append((scenario, None, None))
            else:
                executor.map(abs, [0] * args.workers)  # the cluster started before the clock
                t0 = time.monotonic()
                m_cal = maxima_over(design, cal, args.stop_time, args.engine, executor)
                t1 = time.monotonic()
                m_val = maxima_over(design, val, args.stop_time, args.engine, executor)
                timings.append((scenario, t1 - t0, time.monotonic() - t1))
                cache[f"{key}_cal"] = np.array([m_cal[i] for i in sorted(m_cal)])
                cache[f"{key}_val"] = np.array([m_val[i] for i in sorted(m_val)])
                if args.cache:
                    np.savez(args.cache, **cache)
            sc, a, b = timings[-1]
            if a is not None:
                print(f"[{scenario}] {args.calibration} calibration runs in {a:.1f} s, {args.validation} validation "
                      f"runs in {b:.1f} s ({args.stop_time:g} s each, engine {args.engine}, {args.workers} workers)",
                      file=sys.stderr, flush=True)
            jobs, meta = [], []
            for rate in rates + [None]:
                for rule in args.rules:
                    if (rule == "margin") != (rate is None):
                        continue
                    ev = replace(spec.evaluation, threshold_rule=rule, false_alarm_rate=rate,
                                 false_alarm_period=None if rate is None else args.period,
                                 false_alarm_confidence=args.confidence)
                    s = replace(spec, evaluation=ev)
                    # The margin rule as `masfdi run` uses it without a target: 1.2 on 5 calibration runs.
                    used = {i: (m[:5] if rule == "margin" else m) for i, m in m_cal.items()}
                    if rule == "order-statistic" and args.calibration < th.runs_needed(per_run_target(s),
                                                                                      args.confidence):
                        continue
                    jobs.append((s, used))
                    meta.append((rule, rate, len(next(iter(used.values()))), per_run_target(s)))
            with ProcessPoolExecutor(max_workers=args.workers) as pool:
                chosen = list(pool.map(_choose, jobs))
            for (rule, rate, K, target), choices in zip(meta, chosen):
                for i, c in choices.items():
                    k = int(np.count_nonzero(m_val[i] > c.threshold))
                    rows.append((scenario, rule, rate, K, i, c, k, m_val[i].size, target))
    finally:
        executor.close()

    level = 2.0 * args.confidence - 1.0
    # Bonferroni: a rule's predictions at one target are checked on this many agents together.
    agents = {}
    for r in rows:
        if r[5].interval is not None:
            agents[(r[1], r[2])] = agents.get((r[1], r[2]), 0) + 1
    T = args.stop_time - 5.0
    period = args.period or T
    print(f"\ntargets: {', '.join(f'{r:g}' for r in rates)} false alarms per agent per {period:g} s "
          f"(per run of {T:g} s after t_skip: {', '.join(f'{th.per_run_rate(r, T, period):.3g}' for r in rates)}), "
          f"confidence {args.confidence:g}; order-statistic bound needs "
          f"{', '.join(str(th.runs_needed(th.per_run_rate(r, T, period), args.confidence)) for r in rates)} runs; "
          f"K = {args.calibration} calibration and N = {args.validation} validation runs per scenario, engine "
          f"{args.engine}, {args.workers} workers; {time.monotonic() - started:.0f} s in all; load average "
          f"{load[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; interval levels: p and count "
          f"{100 * level:g} %, Bonferroni count {100 * (1 - (1 - level) / max(agents.values(), default=1)):g} % "
          f"per agent\n")
    for sc, a, b in timings:
        if a is not None:
            print(f"- {sc}: {args.calibration} calibration runs in {a:.1f} s, {args.validation} validation runs in "
                  f"{b:.1f} s")
    print()
    print("| scenario | target per run | rule | K | agent | J_th | model | predicted per run [interval] | measured | "
          "Clopper-Pearson | measured inside predicted | intervals overlap | predicted count | inside | "
          "Bonferroni count | inside | <= target | stated bound <= target |")
    print("|---|---:|---|---:|---:|---:|---|---|---:|---|---|---|---|---|---|---|---|---|")
    tally = {}
    for sc, rule, rate, K, i, c, k, n, target in rows:
        lo, hi = th.clopper_pearson(k, n, args.confidence)
        pmf = th.count_distribution(c, n)
        counts = None if pmf is None else th.count_interval(pmf, level)
        family = None if pmf is None else th.count_interval(pmf, 1.0 - (1.0 - level) / agents[(rule, rate)])
        checks = {"p interval": None if c.interval is None else c.interval[0] <= k / n <= c.interval[1],
                  "overlap": None if c.interval is None else lo <= c.interval[1] and c.interval[0] <= hi,
                  "count": None if counts is None else counts[0] <= k <= counts[1],
                  "Bonferroni": None if family is None else family[0] <= k <= family[1],
                  "target": None if target is None else k / n <= target,
                  # The rule's own statement: its upper bound on p at the threshold is the target or below.
                  "stated": None if c.interval is None or target is None else c.interval[1] <= target * (1 + 1e-6)}
        t = tally.setdefault((rule, rate), {"n": 0, "expected": 0.0, "k": 0, "runs": 0, "mean": 0.0,
                                            **{x: 0 for x in checks}})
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
        print(f"| {sc} | {'-' if target is None else f'{target:.3g}'} | {rule} | {K} | {i} | {c.threshold:.4g} | "
              f"{desc} | {pred} | {k}/{n} = {k / n:.4f} | [{lo:.4f}, {hi:.4f}] | {yes(checks['p interval'])} | "
              f"{yes(checks['overlap'])} | {'-' if counts is None else f'[{counts[0]}, {counts[1]}]'} | "
              f"{yes(checks['count'])} | {'-' if family is None else f'[{family[0]}, {family[1]}]'} | "
              f"{yes(checks['Bonferroni'])} | {yes(checks['target'])} | {yes(checks['stated'])} |")
    print()
    for (rule, rate), t in tally.items():
        if rule == "margin":
            print(f"{rule}: states no rate; measured {t['k']}/{t['runs']} = {t['k'] / t['runs']:.4f} pooled")
            continue
        print(f"{rule} at {rate:g}: of {t['n']} agents, <= target {t['target']}, stated bound <= target "
              f"{t['stated']}, inside the predicted interval of p "
              f"{t['p interval']}, intervals overlap {t['overlap']}, inside the {100 * level:g} % count interval "
              f"{t['count']} (expected {t['expected']:.1f} if the predictions are right), all inside the "
              f"Bonferroni count intervals: {'yes' if t['Bonferroni'] == t['n'] else 'NO'} ({t['Bonferroni']}); "
              f"pooled measured {t['k']}/{t['runs']} = {t['k'] / t['runs']:.5f}, predicted mean "
              f"{t['mean'] / t['n']:.5f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
