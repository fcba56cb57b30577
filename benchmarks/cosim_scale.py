"""Co-simulation cost versus network size: generated networks through the FMUs.

    python benchmarks/cosim_scale.py [--sizes 4 16 64 128] [--stop 10] [--workers 2] [--seed 0]
                                     [--max-degree 4] [--repeat 1] [--design-cache DIR] [--no-numpy]

For each N: a generated network (benchmarks/networks.py's generator: random stable agents of
order 1-4, 2 outputs, a ring plus random chords, degree <= ``--max-degree``; actuator preset),
designed through masfdi.executor (per-agent designs in parallel), built into 3N FMUs, and
co-simulated for ``--stop`` simulated seconds by the fmpy master (every output recorded every
step, thresholds off); the numpy reference of the same network beside it.

Two tables. The first is the headline: co-simulation wall time (loading, stepping, freeing)
/ (N x steps), the cost per agent-step. The second is the stepping alone (between the first
and the last progress report, so without loading, unpacking and freeing the FMUs), in wall and
in CPU time of this process (less sensitive to the other jobs on a shared machine), and per
scalar moved: the generator's mean degree grows with N (2.0 at N=4, 3.3 at N >= 64) and every
neighbour adds inputs and outputs to an agent, so the work of an agent-step grows with N too.
``--max-degree 2`` keeps every agent at degree 2 (the ring alone, the same agents) whatever N.
With ``--repeat R`` each co-simulation runs R times and the fastest run is reported.
Prints markdown tables.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from networks import random_spec  # noqa: E402

from masfdi.build_fmus.builder import build_network  # noqa: E402
from masfdi.design.synthesis import design_network, load_design, save_design  # noqa: E402
from masfdi.executor import Executor  # noqa: E402
from masfdi.network import NETWORK_FILE  # noqa: E402
from masfdi.orchestrator.master import run_network  # noqa: E402
from masfdi.engines.reference import simulate  # noqa: E402


def cosimulate(net: Path, stop: float, h: float) -> dict:
    """One run: wall and CPU time of the whole run, of the stepping alone, and the loading before it."""
    stamps = []  # (simulated t, wall, CPU) about a hundred times a run

    def progress(t, _stop):
        stamps.append((t, time.perf_counter(), time.process_time()))

    start = time.perf_counter()
    res = run_network(net, stop_time=stop, progress=progress)
    total = time.perf_counter() - start
    (t0, w0, c0), (t1, w1, c1) = stamps[0], stamps[-1]
    steps = round((t1 - t0) / h)
    per_step = (w1 - w0) / steps
    return {"total": total, "steps": len(res.time) - 1, "outputs": len(res.signals),
            "wall": per_step, "cpu": (c1 - c0) / steps,
            # before the first report: loading and instantiating, then t0/h steps
            "loading": w0 - start - round(t0 / h) * per_step}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64, 128])
    p.add_argument("--stop", type=float, default=10.0, help="simulated seconds (default 10)")
    p.add_argument("--workers", type=int, default=2, help="design workers (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-degree", type=int, default=4,
                   help="most neighbours of an agent (default 4; 2: the ring alone, degree 2 whatever N)")
    p.add_argument("--repeat", type=int, default=1, help="co-simulations per N; the fastest is reported")
    p.add_argument("--no-numpy", action="store_true", help="skip the numpy reference")
    p.add_argument("--design-cache", type=Path, help="folder to keep the designs in and reuse them from "
                   "(the design column is then the time of reading them)")
    args = p.parse_args()
    rows = []
    with Executor(workers=args.workers) as ex, tempfile.TemporaryDirectory(prefix="masfdi_scale_") as tmp:
        for n in args.sizes:
            spec = random_spec(n, args.seed, args.max_degree).for_scenario("actuator")
            h = spec.simulation.step
            t0 = time.perf_counter()
            degree_tag = "" if args.max_degree == 4 else f"_deg{args.max_degree}"
            cached = (args.design_cache / f"design_random{n}{degree_tag}_seed{args.seed}.json"
                      if args.design_cache else None)
            if cached is not None and cached.exists():
                design = load_design(cached)
            else:
                design = design_network(spec, executor=ex)
                if cached is not None:
                    cached.parent.mkdir(parents=True, exist_ok=True)
                    save_design(design, cached)
            t1 = time.perf_counter()
            net = build_network(design, Path(tmp) / f"n{n}")
            t2 = time.perf_counter()
            run = min((cosimulate(net, args.stop, h) for _ in range(args.repeat)), key=lambda r: r["total"])
            ref = None
            if not args.no_numpy:
                times = []
                for _ in range(args.repeat):
                    s = time.perf_counter()
                    simulate(design, stop_time=args.stop)
                    times.append(time.perf_counter() - s)
                ref = min(times)
            connections = len(json.loads((net / NETWORK_FILE).read_text(encoding="utf-8"))["connections"])
            rows.append({"n": n, "degree": sum(len(a.neighbors) for a in spec.agents) / n,
                         # every output is read and every connection set once a step
                         "scalars": (run["outputs"] + connections) / n,
                         "design": t1 - t0, "build": t2 - t1, "ref": ref, **run})
            print(f"N={n}: design {t1 - t0:.1f} s, build {t2 - t1:.1f} s, co-simulation {run['total']:.1f} s",
                  file=sys.stderr, flush=True)
    first = rows[0]
    print(f"\n{args.stop:g} s simulated, step {h:g} s; design on {args.workers} workers; generator degree <= "
          f"{args.max_degree}; fastest of {args.repeat} co-simulation run(s) per N\n")
    print("| N | FMUs | mean degree | design [s] | build [s] | co-simulation [s] | of which loading [s] | "
          "us per agent-step | ratio to first | numpy reference us per agent-step | ratio to first |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        per = 1e6 * r["total"] / (r["n"] * r["steps"])
        base = 1e6 * first["total"] / (first["n"] * first["steps"])
        ref = "- | -" if r["ref"] is None else \
            f"{1e6 * r['ref'] / (r['n'] * r['steps']):.0f} | {r['ref'] * first['n'] / (first['ref'] * r['n']):.2f}"
        print(f"| {r['n']} | {3 * r['n']} | {r['degree']:.2f} | {r['design']:.1f} | {r['build']:.1f} | "
              f"{r['total']:.2f} | {r['loading']:.2f} | {per:.0f} | {per / base:.2f} | {ref} |")
    print("\nStepping only (without loading and freeing):\n")
    print("| N | scalars moved per agent-step | wall us per agent-step | ratio to first | "
          "CPU us per agent-step | ratio to first | wall ns per scalar moved | ratio to first |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        wall, cpu = 1e6 * r["wall"] / r["n"], 1e6 * r["cpu"] / r["n"]
        bw, bc = 1e6 * first["wall"] / first["n"], 1e6 * first["cpu"] / first["n"]
        ns, bns = 1e3 * wall / r["scalars"], 1e3 * bw / first["scalars"]
        print(f"| {r['n']} | {r['scalars']:.1f} | {wall:.0f} | {wall / bw:.2f} | {cpu:.0f} | {cpu / bc:.2f} | "
              f"{ns:.0f} | {ns / bns:.2f} |")


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    import os
    os._exit(0)  # pythonfmu's export library may abort at interpreter exit (PythonFMU#228)
