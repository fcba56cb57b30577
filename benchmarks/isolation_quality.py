"""Isolation quality of L0, ΔL (dc-ratio), the structured and the auto design on generated networks.

    python benchmarks/isolation_quality.py [--networks 10] [--designs L0,dL,auto] [--quick] [--workers 2]
                                           [--json cases.json]

Networks from benchmarks/networks.py (N = 6..12 agents, seeds 0..networks-1,
3 faults on distinct agents, amplitudes log-uniform in [0.02, 1]), each in the
actuator and the sensor scenario, co-simulated with the numpy reference
(masfdi.simulate; the FMU path is proven equal to it). Per design the same
rule sets the thresholds: J_th,i = threshold_margin (1.2) x sup of J_i over
``--cal-seeds`` fault-free runs after t_skip; the false-alarm rate is measured
on as many other fault-free seeds (share of (run, agent) pairs with any
J > J_th after t_skip, with its 90 % Clopper-Pearson interval): the same rule
gives every design the same false-alarm rate up to that interval.

A case is (network, fault, agent within two hops of the faulty agent).
*Isolated*: the agent names the faulty agent at some time in the fault
interval (isolation delay finite) and for >= 90 % of the rest of the interval.
*In range*: the fault's amplitude lies inside the certified isolation range
(masfdi.structure.isolation_range, with that design's calibrated thresholds:
above a_detect, below a_leak and below a_leak_pulse, the pulse transient's
leak limit) of every agent whose pattern the case's agent reads (itself and its
neighbours) and that sees the fault in its residual; a row also counts the
cases in range by the steady-state ends alone (a_leak, not a_leak_pulse); the table also counts the
cases at least 1.5x inside (amplitude >= 1.5 a_detect and <= a_leak / 1.5),
since J adds the noise to the steady-state effect that the range compares.
Prints a markdown table (rows = metrics, columns = designs).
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

from masfdi.design import AgentDesign, Design, design_network  # noqa: E402
from masfdi.calibration import choose_thresholds, fault_free_maxima  # noqa: E402
from masfdi.simulate import simulate  # noqa: E402
from masfdi.spec import SpecError  # noqa: E402
from masfdi.structure import network_ranges  # noqa: E402
from masfdi.thresholds import clopper_pearson  # noqa: E402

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


def l0_design(d: Design) -> Design:
    return Design(d.spec, tuple(AgentDesign(a.model, a.L0, a.L0) for a in d.agents))


def evaluate_design(d: Design, cal_seeds, val_seeds, cal_stop: float) -> dict:
    spec = d.spec
    ev = spec.evaluation
    models = [a.model for a in d.agents]
    short = replace(d, spec=replace(spec, simulation=replace(spec.simulation, stop_time=cal_stop)))
    maxima = fault_free_maxima(short, list(cal_seeds) + list(val_seeds), engine="numpy", workers=1)
    k = len(cal_seeds)
    thresholds = {i: c.threshold for i, c in choose_thresholds(spec, {i: m[:k] for i, m in maxima.items()}).items()}
    alarms = sum(int(np.count_nonzero(maxima[m.agent][k:] > thresholds[m.agent])) for m in models)
    fa = alarms / (len(val_seeds) * len(models))
    res = simulate(d, thresholds=thresholds)
    t, h = res.time, spec.simulation.step
    ranges = {(r.fault_agent, r.agent): r for r in network_ranges(d, thresholds)}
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
            cases.append(dict(fault=j, agent=i, amplitude=amp, isolated=isolated, share=share, delay=delay,
                              detect=det, in_range=depth > 1, depth=depth, in_range_dc=depth_dc > 1))
        if any_flag:
            detected_amps.append(amp)
    return dict(cases=cases, fa=fa, alarms=alarms, pairs=len(val_seeds) * len(models), detected=detected_amps,
                thresholds=thresholds)


MODES = {"dL": "dc-ratio", "structured": "structured", "auto": "auto"}


def run_network(job) -> dict:
    seed, scenario, n_cal, cal_stop, names = job
    n = 6 + seed % 7
    spec = random_fault_spec(n, seed).for_scenario(scenario)
    t0 = time.perf_counter()
    try:
        designs = {name: design_network(replace(spec, design=replace(spec.design, isolation=MODES[name])))
                   for name in names if name != "L0"}
    except SpecError as exc:  # a design that cannot be certified: reported, not counted
        return dict(seed=seed, n=n, scenario=scenario, error=str(exc), seconds=time.perf_counter() - t0)
    if "L0" in names:
        designs = {"L0": l0_design(next(iter(designs.values()))), **designs}
    cal_seeds = [1000 + k for k in range(n_cal)]
    val_seeds = [2000 + k for k in range(n_cal)]
    out = {}
    for name, d in designs.items():
        # Equal gains give equal runs (the simulation is deterministic per seed): reuse them.
        same = next((o for o in out if all(np.array_equal(a.L, b.L) for a, b in zip(d.agents, designs[o].agents))),
                    None)
        out[name] = out[same] if same else evaluate_design(d, cal_seeds, val_seeds, cal_stop)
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


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--networks", type=int, default=10)
    p.add_argument("--designs", default="L0,dL,auto",
                   help=f"comma-separated, of {', '.join(DESIGNS)} (default L0,dL,auto)")
    p.add_argument("--cal-seeds", type=int, default=3)
    p.add_argument("--cal-stop", type=float, default=20.0, help="length of a fault-free run (s)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="4 networks, 2 calibration seeds")
    p.add_argument("--json", type=Path, help="write every case of every design to this file")
    p.add_argument("--from-json", type=Path, help="tabulate a --json file of an earlier run (no simulation)")
    args = p.parse_args(argv)
    names = tuple(args.designs.split(","))
    if not names or any(n not in DESIGNS for n in names):
        p.error(f"--designs: expected names of {', '.join(DESIGNS)}, got {args.designs!r}")
    if args.quick:
        args.networks, args.cal_seeds = 4, 2
    jobs = [(seed, sc, args.cal_seeds, args.cal_stop, names) for seed in range(args.networks)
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
    print(f"\nboth scenarios\n\n{table(rows, names)}\n\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
