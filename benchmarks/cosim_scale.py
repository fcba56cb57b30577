"""Co-simulation cost versus network size: generated networks through the FMUs.

    python benchmarks/cosim_scale.py [--sizes 4 16 64 128] [--stop 10] [--workers 2] [--seed 0]

For each N: a generated network (benchmarks/design_scaling.py's generator: random stable
agents of order 1-4, 2 outputs, a ring plus random chords, degree <= 4; actuator preset),
designed through masfdi.executor (per-agent designs in parallel), built into 3N FMUs, and
co-simulated for ``--stop`` simulated seconds by the fmpy master (every output recorded
every step, thresholds off); the numpy reference of the same network beside it. The cost
per agent-step is the co-simulation wall time / (N x steps); "stepping only" leaves out
loading and unpacking the FMUs (timed between the first and the last progress report).
Prints a markdown table.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from design_scaling import random_spec  # noqa: E402

from masfdi.build_fmus.builder import build_network  # noqa: E402
from masfdi.design import design_network, load_design, save_design  # noqa: E402
from masfdi.executor import Executor  # noqa: E402
from masfdi.orchestrator.master import run_network  # noqa: E402
from masfdi.simulate import simulate  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64, 128])
    p.add_argument("--stop", type=float, default=10.0, help="simulated seconds (default 10)")
    p.add_argument("--workers", type=int, default=2, help="design workers (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-numpy", action="store_true", help="skip the numpy reference")
    p.add_argument("--design-cache", type=Path, help="folder to keep the designs in and reuse them from "
                   "(the design column is then the time of reading them)")
    args = p.parse_args()
    rows = []
    with Executor(workers=args.workers) as ex, tempfile.TemporaryDirectory(prefix="masfdi_scale_") as tmp:
        for n in args.sizes:
            spec = random_spec(n, args.seed).for_scenario("actuator")
            t0 = time.perf_counter()
            cached = args.design_cache / f"design_random{n}_seed{args.seed}.json" if args.design_cache else None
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
            stamps = []   # (simulated t, wall time) about a hundred times a run: the stepping alone
            res = run_network(net, stop_time=args.stop, progress=lambda t, _stop: stamps.append((t, time.perf_counter())))
            t3 = time.perf_counter()
            steps = len(res.time) - 1
            h = spec.simulation.step
            stepping = 1e6 * (stamps[-1][1] - stamps[0][1]) / (n * round((stamps[-1][0] - stamps[0][0]) / h))
            ref = None
            if not args.no_numpy:
                s = time.perf_counter()
                simulate(design, stop_time=args.stop)
                ref = time.perf_counter() - s
            degree = sum(len(a.neighbors) for a in spec.agents) / n
            outputs = sum(1 for k in res.signals) / n
            rows.append((n, 3 * n, degree, outputs, t1 - t0, t2 - t1, t3 - t2, 1e6 * (t3 - t2) / (n * steps), stepping,
                         None if ref is None else 1e6 * ref / (n * steps)))
            print(f"N={n}: design {t1 - t0:.1f} s, build {t2 - t1:.1f} s, co-simulation {t3 - t2:.1f} s",
                  file=sys.stderr, flush=True)
    base, base_step = rows[0][7], rows[0][8]
    print(f"\n{args.stop:g} s simulated, step {spec.simulation.step:g} s; design on {args.workers} workers\n")
    print("| N | FMUs | mean degree | outputs per agent | design [s] | build [s] | co-simulation [s] | "
          "us per agent-step | ratio to first | stepping only, us per agent-step | ratio to first | "
          "numpy reference us per agent-step |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, fmus, deg, outs, d, b, c, per, stepping, ref in rows:
        print(f"| {n} | {fmus} | {deg:.2f} | {outs:.0f} | {d:.1f} | {b:.1f} | {c:.2f} | {per:.0f} | {per / base:.2f} | "
              f"{stepping:.0f} | {stepping / base_step:.2f} | "
              f"{'-' if ref is None else f'{ref:.0f}'} |")


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    import os
    os._exit(0)  # pythonfmu's export library may abort at interpreter exit (PythonFMU#228)
