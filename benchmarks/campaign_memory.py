"""Peak memory and wall time of a large ``masfdi campaign`` (batch engine), the whole process tree.

    python benchmarks/campaign_memory.py [--seeds 1000] [--amplitudes 0.5,1,2] [--workers 2] [--out DIR]

Runs ``masfdi campaign --seeds K --amplitudes ... --workers W --no-plots`` on the paper network
(actuator scenario): K fault-free cases and K per fault and amplitude (3 faults x 3 factors x
1000 + 1000 = 10 000 cases by default), plus K calibration runs. Every 0.1 s it reads the
proportional set size (PSS, /proc/PID/smaps_rollup: shared pages split among the processes that
map them, so the sum over processes is the memory the campaign takes) of the masfdi process and
all its descendants (the Dask scheduler's and workers' processes), and prints the peak of the sum,
each process's peak, and the time.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _pss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1000)
    p.add_argument("--amplitudes", default="0.5,1,2")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=None, help="campaign folder (default: a temporary one)")
    args = p.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="masfdi_mem_")) / "camp"
    cmd = [sys.executable, "-m", "masfdi", "campaign", "--seeds", str(args.seeds), "--amplitudes", args.amplitudes,
           "--workers", str(args.workers), "--no-plots", "--out", str(out)]
    load0 = os.getloadavg()
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak, per = [0], {}
    done = threading.Event()

    def sample():
        while not done.is_set():
            total = 0
            for q in _tree(proc.pid):
                v = _pss_kib(q)
                total += v
                per[q] = max(per.get(q, 0), v)
            peak[0] = max(peak[0], total)
            time.sleep(0.1)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    stdout, stderr = proc.communicate()
    done.set()
    th.join()
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"campaign failed ({proc.returncode}):\n{stderr}")
    cases = len(list((out / "cases").glob("*.json")))
    print(f"`{' '.join(['masfdi', *cmd[3:-2]])}`, paper network; load average {load0[0]:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end ({os.cpu_count()} cores); PSS sampled every 0.1 s\n")
    print("| cases | calibration runs | workers | wall [s] | peak PSS, process tree [MiB] | peak PSS per process [MiB] |")
    print("|---:|---:|---:|---:|---:|---|")
    print(f"| {cases} | {args.seeds} | {args.workers} | {wall:.0f} | {peak[0] / 1024:.0f} | "
          f"{', '.join(f'{v / 1024:.0f}' for v in sorted(per.values(), reverse=True) if v > 1024)} |")
    print("\n" + "\n".join(line for line in stdout.splitlines() if line.startswith(("campaign:", "wrote"))))
    if args.out is None:
        shutil.rmtree(out.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
