"""Campaign throughput per engine: cases per second on 1 and 2 Dask workers, and Dask's overhead per case.

    python benchmarks/campaign_throughput.py [--cases 12] [--batch-cases 2000] [--stop 10]
        [--engines batch,numpy,fmpy,fmpy-native]

The cases are campaign cases of the paper network (actuator scenario, fault f1 at the
amplitude factors 1 and 2 and fault-free runs, ``--stop`` simulated seconds each,
thresholds fixed so nothing is calibrated). Engines:

* batch: ``masfdi.campaign.batched.run_chunk`` on the cases' chunks (``--batch-cases`` of them, so
  that there is something to batch; chunks of ``masfdi.engines.batch.CHUNK``);
* numpy: ``masfdi.campaign.runner.run_case`` with the per-run numpy reference;
* fmpy: ``run_case`` through the fmpy master on pythonfmu FMUs; fmpy-native: on native FMUs.

Each on three executors:

* plain loop: ``Executor(workers=1)``, the jobs one after the other in this process;
* Dask, 1 worker: a LocalCluster of one worker process;
* Dask, 2 workers: a LocalCluster of two worker processes (the default on this machine).

BLAS runs one thread per process (as in Dask's workers), so a worker is one core.
The Dask overhead per case is (Dask 1 worker - plain loop) / cases. Each cluster is started once and
runs every engine in turn; its start-up is timed apart (the same figure on each engine's row) and not
counted in the rates. Also a no-op task's round trip.
Every executor's results are checked equal to the plain loop's.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core per process, as Dask's workers have it: before numpy loads its BLAS

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

from masfdi.build_fmus.builder import build_network  # noqa: E402
from masfdi.campaign.cases import Case, case_seed  # noqa: E402
from masfdi.campaign.runner import case_job, run_case  # noqa: E402
from masfdi.campaign.batched import case_chunks, chunk_job, run_chunk  # noqa: E402
from masfdi.design.synthesis import design_network  # noqa: E402
from masfdi.executor import Executor  # noqa: E402
from masfdi.model.spec import default_spec  # noqa: E402

THRESHOLDS = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.0094}   # the paper run's (README), fixed inputs


def _noop(x):
    return x


def _cases(spec, count: int) -> list[Case]:
    out = []
    for k in range(count):
        fault = None if k % 3 == 0 else 0
        factor = None if fault is None else float(1 + k % 2)
        out.append(Case(f"c{k}", fault, factor, k, case_seed(spec, fault, k)))
    return out


EXECUTORS = (("plain loop (in process)", 1), ("Dask, 1 worker", "dask1"), ("Dask, 2 workers", 2))


def _executor(workers):
    """(the executor, its cluster to close or None)."""
    if workers == "dask1":
        from distributed import LocalCluster
        cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                               memory_limit=0)
        return Executor(scheduler=cluster.scheduler_address), cluster
    return Executor(workers=workers), None


def _measure(engines: list[tuple]) -> list[tuple]:
    """Every engine's jobs on each executor: one cluster per executor for all engines (a cluster's start-up
    is the executor's, not the engine's), every engine's results checked against its plain loop."""
    rows, reference = [], {}
    for where, workers in EXECUTORS:
        t0 = time.perf_counter()
        ex, cluster = _executor(workers)
        ex.client
        startup = time.perf_counter() - t0
        noop = None
        if not ex.serial:
            ex.map(_noop, range(50))
            t = time.perf_counter()
            ex.map(_noop, range(200))
            noop = (time.perf_counter() - t) / 200
        for label, fn, jobs, cases, first in engines:
            ex.map(fn, [first])   # warm the workers (imports, first FMU load)
            t = time.perf_counter()
            out = ex.map(fn, jobs)
            wall = time.perf_counter() - t
            reference.setdefault(label, out)
            assert out == reference[label], f"{label}, {where}: results differ from the plain loop"
            rows.append((label, where, startup, wall, cases, cases / wall, noop))
            print(f"{label}, {where}: {wall:.1f} s", file=sys.stderr, flush=True)
        ex.close()
        if cluster is not None:
            cluster.close()
    order = [e[0] for e in engines]
    return sorted(rows, key=lambda r: order.index(r[0]))   # stable: the executors' order within an engine


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=12, help="cases for the per-case engines (default 12)")
    p.add_argument("--batch-cases", type=int, default=2000, help="cases for the batch engine (default 2000)")
    p.add_argument("--stop", type=float, default=10.0, help="simulated seconds per case (default 10)")
    p.add_argument("--engines", default="batch,numpy,fmpy,fmpy-native")
    args = p.parse_args()
    engines = [e for e in args.engines.split(",") if e]
    load0 = os.getloadavg()
    spec = default_spec().for_scenario("actuator")
    f1 = replace(spec.faults[0], start=6.0, stop=8.0)
    spec = replace(spec, faults=(f1,), simulation=replace(spec.simulation, stop_time=args.stop),
                   evaluation=replace(spec.evaluation, tail=min(2.0, args.stop - 8.0)))
    design = design_network(spec)
    measured = []
    with tempfile.TemporaryDirectory(prefix="masfdi_tp_") as tmp:
        for engine in engines:
            if engine == "batch":
                cases = _cases(spec, args.batch_cases)
                jobs = [chunk_job(design, part, THRESHOLDS) for part in case_chunks(cases)]
                first = chunk_job(design, cases[:1], THRESHOLDS)
                measured.append((f"batch (chunks of <= {max(len(j['runs']) for j in jobs)})", run_chunk, jobs,
                                 len(cases), first))
                continue
            backend = "native" if engine == "fmpy-native" else "pythonfmu"
            net = None if engine == "numpy" else build_network(design, Path(tmp) / backend, backend=backend)
            cases = _cases(spec, args.cases)
            kind = "numpy" if engine == "numpy" else "fmpy"
            jobs = [case_job(design, net, kind, c, THRESHOLDS) for c in cases]
            label = {"numpy": "numpy reference", "fmpy": "fmpy, pythonfmu FMUs", "fmpy-native": "fmpy, native FMUs"}
            measured.append((label[engine], run_case, jobs, len(cases), jobs[0]))
        rows = _measure(measured)
    load1 = os.getloadavg()
    print(f"\ncases of {args.stop:g} s simulated (1/3 fault-free, 2/3 fault f1 at factors 1 and 2), paper network; "
          f"results identical on all three executors per engine; load average {load0[0]:.1f} at the start, "
          f"{load1[0]:.1f} at the end ({os.cpu_count()} cores)\n")
    print("| engine | executor | cases | start-up [s] | wall [s] | cases/s | ratio to Dask 1 worker | "
          "no-op task round trip [ms] |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    one = {r[0]: r[5] for r in rows if r[1] == "Dask, 1 worker"}
    for label, where, startup, wall, n, rate, noop in rows:
        print(f"| {label} | {where} | {n} | {startup:.1f} | {wall:.1f} | {rate:.2f} | {rate / one[label]:.2f} | "
              f"{'-' if noop is None else f'{1e3 * noop:.1f}'} |")
    print()
    for label in one:
        loop, d1, d2 = [r for r in rows if r[0] == label]
        print(f"{label}: Dask overhead per case (1 worker - plain loop) {1e3 * (d1[3] - loop[3]) / d1[4]:.1f} ms; "
              f"2 workers / 1 worker = {d2[5] / d1[5]:.2f}")
    fastest = {r[0]: max(x[5] for x in rows if x[0] == r[0]) for r in rows}
    batch = next((v for k, v in fastest.items() if k.startswith("batch")), None)
    if batch is not None:
        print("batch engine against the others (best executor each): " +
              ", ".join(f"{batch / v:.0f}x {k}" for k, v in fastest.items() if not k.startswith("batch")))


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    os._exit(0)  # pythonfmu's export library may abort at interpreter exit (PythonFMU#228)
