"""Do the thresholds keep the false-alarm rate they promise? Predicted against measured, per agent.

    python benchmarks/false_alarm_calibration.py [--calibration 50] [--validation 200] [--stop-time 25]
        [--rate 0.05] [--period 20] [--confidence 0.9] [--workers 2]

For each paper scenario: K fault-free calibration runs and N held-out
fault-free validation runs (other noise seeds) of the numpy reference
``masfdi.simulate.simulate`` (equal to the FMU co-simulation, tested), each
``--stop-time`` seconds long, so ``stop-time - t_skip`` seconds count. The
thresholds come from ``masfdi.workflow.choose_thresholds`` for the target
(``--rate`` false alarms per agent per ``--period`` seconds, at
``--confidence``) by the Gumbel and the order-statistic rules on the K runs,
and by today's default (margin 1.2 on the first 5 runs). A validation run has a
false alarm of agent i when its J exceeds J_th,i after t_skip. Prints a
markdown table: predicted per-run rate with its interval, measured rate on the
N runs with its Clopper-Pearson interval (at the same confidence), whether the
measured rate lies inside the predicted interval and is at most the target.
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

from masfdi import thresholds as th  # noqa: E402
from masfdi.design import design_network  # noqa: E402
from masfdi.isolation import run_maxima  # noqa: E402
from masfdi.simulate import simulate  # noqa: E402
from masfdi.spec import default_spec  # noqa: E402
from masfdi.workflow import choose_thresholds, per_run_target  # noqa: E402

_DESIGN = {}


def _init(design):
    _DESIGN["d"] = design


def _maxima_of_run(args):
    seed, stop_time = args
    d = _DESIGN["d"]
    res = simulate(d, seed=seed, stop_time=stop_time, faults=False)
    return {i: float(v[0]) for i, v in run_maxima([res], [a.model for a in d.agents], d.spec.evaluation.t_skip).items()}


def maxima_over(design, seeds, stop_time, workers) -> dict[int, np.ndarray]:
    with ProcessPoolExecutor(max_workers=workers, initializer=_init, initargs=(design,)) as pool:
        rows = list(pool.map(_maxima_of_run, [(s, stop_time) for s in seeds], chunksize=4))
    return {i: np.array([r[i] for r in rows]) for i in rows[0]}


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
    p.add_argument("--rules", nargs="+", default=["gumbel", "gev", "order-statistic", "margin"])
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
                n = m_val[i].size
                lo, hi = th.clopper_pearson(k, n, args.confidence)
                inside = None if c.interval is None else c.interval[0] <= k / n <= c.interval[1]
                overlap = None if c.interval is None else lo <= c.interval[1] and c.interval[0] <= hi
                rows.append((scenario, rule, len(next(iter(used.values()))), i, c, k, n, (lo, hi), inside, overlap,
                             None if target is None else k / n <= target))
        print(f"[{scenario}] {args.calibration + args.validation} runs of {args.stop_time:g} s in {sim_time:.0f} s",
              file=sys.stderr)

    target_run = th.per_run_rate(args.rate, args.stop_time - 5.0, args.period or args.stop_time - 5.0)
    print(f"\ntarget: {args.rate:g} false alarms per agent per {args.period or args.stop_time - 5.0:g} s "
          f"(= {target_run:.3g} per run of {args.stop_time - 5.0:g} s after t_skip), confidence {args.confidence:g}; "
          f"order-statistic bound needs {th.runs_needed(target_run, args.confidence)} runs; "
          f"{args.validation} validation runs per scenario; {time.monotonic() - started:.0f} s in all\n")
    print("| scenario | rule | K | agent | J_th | model | predicted per run [interval] | measured | "
          "Clopper-Pearson | measured inside predicted | intervals overlap | <= target |")
    print("|---|---|---:|---:|---:|---|---|---:|---|---|---|---|")
    for sc, rule, K, i, c, k, n, (lo, hi), inside, overlap, ok in rows:
        model = c.model or {}
        desc = (f"Gumbel({model['loc']:.4g}, {model['scale']:.3g})" if model.get("distribution") == "gumbel_r"
                else f"GEV(c={model['shape']:.2f}, {model['loc']:.4g}, {model['scale']:.3g})"
                if model.get("distribution") == "genextreme"
                else f"order {model['order']} of {model['runs']}" if "order" in model else "-")
        pred = f"{c.predicted:.3g} [{c.interval[0]:.3g}, {c.interval[1]:.3g}]" if c.interval else "-"
        print(f"| {sc} | {rule} | {K} | {i} | {c.threshold:.4g} | {desc} | {pred} | {k}/{n} = {k / n:.3f} | "
              f"[{lo:.3f}, {hi:.3f}] | {'-' if inside is None else 'yes' if inside else 'NO'} | "
              f"{'-' if overlap is None else 'yes' if overlap else 'NO'} | {'-' if ok is None else 'yes' if ok else 'NO'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
