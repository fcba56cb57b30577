"""Campaign throughput: cases per second on 1 and 2 Dask workers, and Dask's overhead per case.

    python benchmarks/campaign_throughput.py [--cases 12] [--stop 10] [--engine fmpy]

The cases are campaign cases of the paper network (actuator scenario, fault f1 at the
amplitude factors 1 and 2 and fault-free runs, ``--stop`` simulated seconds each,
thresholds fixed so nothing is calibrated), run through ``masfdi.campaign.run_case``:

* plain loop: ``Executor(workers=1)``, the cases one after the other in this process;
* Dask, 1 worker: a LocalCluster of one worker process;
* Dask, 2 workers: a LocalCluster of two worker processes (the default on this machine).

The Dask overhead per case is (Dask 1 worker - plain loop) / cases; the cluster's
start-up is timed apart and not counted in the rates. Also a no-op task's round trip.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from masfdi.build_fmus.builder import build_network
from masfdi.campaign import Case, case_job, case_seed, run_case
from masfdi.design import design_network
from masfdi.executor import Executor
from masfdi.spec import default_spec

THRESHOLDS = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.0094}   # the paper run's (README), fixed inputs


def _noop(x):
    return x


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=12)
    p.add_argument("--stop", type=float, default=10.0, help="simulated seconds per case (default 10)")
    p.add_argument("--engine", default="fmpy", choices=("fmpy", "numpy"))
    args = p.parse_args()
    spec = default_spec().for_scenario("actuator")
    f1 = replace(spec.faults[0], start=6.0, stop=8.0)
    spec = replace(spec, faults=(f1,), simulation=replace(spec.simulation, stop_time=args.stop),
                   evaluation=replace(spec.evaluation, tail=min(2.0, args.stop - 8.0)))
    design = design_network(spec)
    with tempfile.TemporaryDirectory(prefix="masfdi_tp_") as tmp:
        net = build_network(design, Path(tmp) / "fmus")
        cases = []
        for k in range(args.cases):
            fault = None if k % 3 == 0 else 0
            factor = None if fault is None else float(1 + k % 2)
            cases.append(Case(f"c{k}", fault, factor, k, case_seed(spec, fault, k)))
        jobs = [case_job(design, net, args.engine, c, THRESHOLDS) for c in cases]
        rows = []
        reference = None
        for label, workers in (("plain loop (in process)", 1), ("Dask, 1 worker", "dask1"), ("Dask, 2 workers", 2)):
            if workers == "dask1":
                from distributed import LocalCluster
                t0 = time.perf_counter()
                cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                                       memory_limit=0)
                ex = Executor(scheduler=cluster.scheduler_address)
                ex.client
            else:
                cluster = None
                t0 = time.perf_counter()
                ex = Executor(workers=workers)
                ex.client
            startup = time.perf_counter() - t0
            ex.map(run_case, jobs[:1])   # warm the workers (imports, first FMU load)
            t = time.perf_counter()
            out = ex.map(run_case, jobs)
            wall = time.perf_counter() - t
            noop = None
            if not ex.serial:
                ex.map(_noop, range(50))
                t = time.perf_counter()
                ex.map(_noop, range(200))
                noop = (time.perf_counter() - t) / 200
            ex.close()
            if cluster is not None:
                cluster.close()
            if reference is None:
                reference = out
            assert out == reference, f"{label}: results differ from the plain loop"
            rows.append((label, startup, wall, len(jobs) / wall, noop))
            print(f"{label}: {wall:.1f} s", file=sys.stderr, flush=True)
    loop, one, two = rows
    print(f"\n{len(jobs)} cases of {args.stop:g} s simulated, engine {args.engine}; results identical on all three\n")
    print("| executor | start-up [s] | wall [s] | cases/s | ratio to Dask 1 worker | no-op task round trip [ms] |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, startup, wall, rate, noop in rows:
        print(f"| {label} | {startup:.1f} | {wall:.1f} | {rate:.2f} | {rate / one[3]:.2f} | "
              f"{'-' if noop is None else f'{1e3 * noop:.1f}'} |")
    print(f"\nDask overhead per case (1 worker - plain loop): {1e3 * (one[2] - loop[2]) / len(jobs):.0f} ms")


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    import os
    os._exit(0)  # pythonfmu's export library may abort at interpreter exit (PythonFMU#228)
