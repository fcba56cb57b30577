"""The batched engine against the per-run numpy reference and a compiled-C program of the same arithmetic.

    python benchmarks/batch_throughput.py [--runs 1000] [--stop 80] [--reference-runs 3] [--c-runs 200]

All rows: the paper network (actuator scenario), fault-free runs of ``--stop`` simulated seconds,
fixed thresholds (so the flags are evaluated), one core (BLAS limited to one thread, set before
numpy is imported), measured in this one run, wall and CPU time of this process:

* numpy reference: ``masfdi.engines.reference.simulate``, one run after the other (it records every signal);
* batch: ``masfdi.engines.batch.Network.run`` on R runs at once (also R = 100 and 500), what campaigns and
  calibrations use; its per-run maxima of J are the reference's to 1e-12 (checked here on the
  reference runs);
* C: a program generated here from the same discretised matrices and compiled with the system C
  compiler (``-O3 -march=native``): per run and step every plant update (Φ x + Γ [u, 0, d]), output
  (C x + D_d d), relative output z, residual (z - C̄ x̂), windowed RMS (a circular buffer of squares
  and a running sum), flag comparison, sup of J after t_skip, and observer update (Φ_o x̂ + Γ_o [u_N, z]),
  dense loops over the same matrices, with the noise drawn by the native FMUs' transcription of numpy's
  PCG64 and ziggurat (``build_fmus/native_c/masfdi_rng.c``, so the same noise). It leaves out Algorithm 1's
  decisions (the batch and the reference make them). Its maxima are checked against the batch's too.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: before numpy loads its BLAS

import argparse  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from masfdi.engines.batch import Network, Run  # noqa: E402
from masfdi.design.synthesis import design_network  # noqa: E402
from masfdi.evaluation.isolation import run_maxima  # noqa: E402
from masfdi.runtime import first_step, steps_per, window_samples, zoh  # noqa: E402
from masfdi.engines.reference import simulate  # noqa: E402
from masfdi.model.spec import default_spec  # noqa: E402

THRESHOLDS = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.0094}   # the paper run's (README), fixed inputs
RNG_C = Path(__file__).resolve().parents[1] / "build_fmus" / "native_c"


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def _array(name: str, M) -> str:
    flat = np.asarray(M, dtype=float).ravel()
    body = ", ".join(repr(float(v)) for v in flat) if flat.size else "0.0"
    return f"static const double {name}[{max(flat.size, 1)}] = {{{body}}};\n"


def c_program(design, thresholds: dict[int, float], stop: float) -> str:
    """A C program of the per-step arithmetic of the network (see the module docstring)."""
    spec = design.spec
    h = spec.simulation.step
    ps = steps_per(spec.disturbance.correlation_time, h, "correlation time")
    W = window_samples(spec.evaluation.window, h)
    steps = int(round(stop / h))
    skip = first_step(spec.evaluation.t_skip, h)  # the first step whose flags count (and its J the maxima)
    ids = list(spec.ids)
    idx = {a.id: k for k, a in enumerate(spec.agents)}
    src = ['#include <math.h>\n#include <stdio.h>\n#include <stdlib.h>\n#include <string.h>\n#include "masfdi_rng.h"\n']
    decl, init, body_plants, body_obs = [], [], [], []
    scale = float(np.sqrt(spec.disturbance.power / spec.disturbance.correlation_time))
    for a in spec.agents:
        k = idx[a.id]
        Phi, Gam = zoh(a.A, np.hstack([a.B, a.Bf, a.Bd]), h)
        src += [_array(f"P{k}", Phi), _array(f"c{k}", Gam[:, :a.nu] @ a.u), _array(f"Gd{k}", Gam[:, a.nu + a.nf:]),
                _array(f"C{k}", a.C), _array(f"Dd{k}", a.Dd), _array(f"x0_{k}", a.x0)]
        decl.append(f"double x{k}[{a.n}], xn{k}[{a.n}], y{k}[{a.ny}], yn{k}[{a.ny}], d{k}[{a.nd}]; masfdi_pcg64 g{k};")
        init.append(f"""{{ uint32_t w[4]; int n = masfdi_int_words((uint64_t)seed, w); n += masfdi_int_words({a.id}u, w + n);
      masfdi_pcg64_seed(&g{k}, w, n); }}
    for (int j = 0; j < {a.nd}; j++) d{k}[j] = {scale!r} * masfdi_standard_normal(&g{k});
    memcpy(x{k}, x0_{k}, sizeof x{k});
    for (int i = 0; i < {a.ny}; i++) {{ double s = 0; for (int j = 0; j < {a.n}; j++) s += C{k}[i*{a.n}+j]*x{k}[j];
      for (int j = 0; j < {a.nd}; j++) s += Dd{k}[i*{a.nd}+j]*d{k}[j]; y{k}[i] = s; }}""")
        body_plants.append(f"""for (int i = 0; i < {a.n}; i++) {{ double s = c{k}[i];
        for (int j = 0; j < {a.n}; j++) s += P{k}[i*{a.n}+j]*x{k}[j];
        for (int j = 0; j < {a.nd}; j++) s += Gd{k}[i*{a.nd}+j]*d{k}[j]; xn{k}[i] = s; }}
      for (int i = 0; i < {a.ny}; i++) {{ double s = 0;
        for (int j = 0; j < {a.n}; j++) s += C{k}[i*{a.n}+j]*xn{k}[j];
        for (int j = 0; j < {a.nd}; j++) s += Dd{k}[i*{a.nd}+j]*d{k}[j]; yn{k}[i] = s; }}""")
    for ad in design.agents:
        m = ad.model
        k = ids.index(m.agent)
        Phi, Gam = zoh(m.A - ad.L @ m.C, np.hstack([m.Bu, ad.L]), h)
        nu = m.Bu.shape[1]
        uN = np.concatenate([spec.agent(j).u for j in m.members])
        src += [_array(f"O{k}", Phi), _array(f"oc{k}", Gam[:, :nu] @ uN), _array(f"Gz{k}", Gam[:, nu:]),
                _array(f"Cb{k}", m.C)]
        decl.append(f"double xh{k}[{m.n}], xhn{k}[{m.n}], z{k}[{m.nz}], buf{k}[{W}][{m.nz}], sum{k}[{m.nz}], "
                    f"mx{k} = 0; int flags{k} = 0;")
        init.append(f"memset(xh{k}, 0, sizeof xh{k}); memset(buf{k}, 0, sizeof buf{k}); memset(sum{k}, 0, sizeof sum{k}); "
                    f"mx{k} = 0; flags{k} = 0;")
        zs = "\n".join(f"      for (int i = 0; i < {spec.agent(m.agent).ny}; i++) z{k}[{b * m.ny} + i] = "
                       f"y{idx[m.agent]}[i] - y{idx[j]}[i];" for b, j in enumerate(m.neighbors))
        th2 = (thresholds[m.agent] ** 2) * W
        body_obs.append(f"""{zs}
      for (int i = 0; i < {m.nz}; i++) {{ double r = z{k}[i];
        for (int j = 0; j < {m.n}; j++) r -= Cb{k}[i*{m.n}+j]*xh{k}[j];
        double q = r*r; sum{k}[i] += q - buf{k}[pos][i]; buf{k}[pos][i] = q;
        if (k >= {skip} && sum{k}[i] > mx{k}) mx{k} = sum{k}[i];
        if (k >= {skip} && sum{k}[i] > {th2!r}) flags{k}++; }}
      for (int i = 0; i < {m.n}; i++) {{ double s = oc{k}[i];
        for (int j = 0; j < {m.n}; j++) s += O{k}[i*{m.n}+j]*xh{k}[j];
        for (int j = 0; j < {m.nz}; j++) s += Gz{k}[i*{m.nz}+j]*z{k}[j]; xhn{k}[i] = s; }}
      memcpy(xh{k}, xhn{k}, sizeof xh{k});""")
    swap = "\n".join(f"      memcpy(x{k}, xn{k}, sizeof x{k}); memcpy(y{k}, yn{k}, sizeof y{k});" for k in range(len(ids)))
    draws = "\n".join(f"        for (int j = 0; j < {a.nd}; j++) d{idx[a.id]}[j] = {scale!r} * "
                      f"masfdi_standard_normal(&g{idx[a.id]});" for a in spec.agents)
    maxima = " ".join(f'printf("%.17g ", sqrt(mx{k} / {W}.0));' for k in range(len(ids)))
    src.append(f"""
int main(int argc, char **argv) {{
  int runs = atoi(argv[1]); long first = atol(argv[2]); long flagged = 0;
  {" ".join(decl)}
  for (int run = 0; run < runs; run++) {{
    long seed = first + run;
    {chr(10).join(init)}
    for (int k = 0; k < {steps}; k++) {{
      int pos = k % {W};
      if (k > 0 && k % {ps} == 0) {{
{draws}
      }}
{chr(10).join(body_obs)}
{chr(10).join(body_plants)}
{swap}
    }}
    {maxima} printf("\\n");
    flagged += {" + ".join(f"flags{k}" for k in range(len(ids)))};
  }}
  fprintf(stderr, "flag-steps %ld\\n", flagged);
  return 0;
}}
""")
    return "".join(src)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1000, help="runs in the batch (default 1000)")
    p.add_argument("--stop", type=float, default=80.0, help="simulated seconds per run (default 80)")
    p.add_argument("--reference-runs", type=int, default=3, help="runs of the numpy reference (default 3)")
    p.add_argument("--c-runs", type=int, default=200, help="runs of the C program (default 200)")
    args = p.parse_args()
    load0 = os.getloadavg()
    design = design_network(default_spec().for_scenario("actuator"))
    seeds = [70_001 + k for k in range(args.runs)]
    rows = []

    # numpy reference, run by run
    refs = []
    w = c = 0.0
    for s in seeds[:args.reference_runs]:
        res, dw, dc = _timed(lambda: simulate(design, thresholds=THRESHOLDS, seed=s, stop_time=args.stop, faults=False))
        refs.append(res)
        w, c = w + dw, c + dc
    n_ref = args.reference_runs
    rows.append(("numpy reference (masfdi.engines.reference, per run)", n_ref, w, c))
    print(f"reference: {w / n_ref:.2f} s per run", file=sys.stderr, flush=True)

    # batch
    net = Network(design, THRESHOLDS)
    batch = {}
    for R in sorted({100, 500, args.runs}):
        if R > args.runs:
            continue
        res, dw, dc = _timed(lambda: net.run([Run(s, (), args.stop) for s in seeds[:R]]))
        batch[R] = res
        rows.append((f"batch, R = {R}", R, dw, dc))
        print(f"batch R={R}: {dw:.2f} s", file=sys.stderr, flush=True)
    big = batch[max(batch)]
    ref_max = run_maxima(refs, [a.model for a in design.agents], design.spec.evaluation.t_skip,
                         design.spec.simulation.step)
    err_ref = max(float(np.max(np.abs(big.maxima[i][:n_ref] - ref_max[i]))) for i in ref_max)

    # compiled C
    cc = shutil.which("cc") or shutil.which("gcc")
    err_c = None
    if cc is None:
        print("no C compiler: the C row is left out", file=sys.stderr)
    else:
        with tempfile.TemporaryDirectory(prefix="masfdi_c_") as tmp:
            src = Path(tmp) / "net.c"
            src.write_text(c_program(design, THRESHOLDS, args.stop))
            exe = Path(tmp) / "net"
            flags = ["-O3", "-march=native"]
            subprocess.run([cc, *flags, "-o", str(exe), str(src), str(RNG_C / "masfdi_rng.c"), f"-I{RNG_C}", "-lm"],
                           check=True)
            before = os.times()
            t = time.perf_counter()
            out = subprocess.run([str(exe), str(args.c_runs), str(seeds[0])], check=True, capture_output=True, text=True)
            dw = time.perf_counter() - t
            after = os.times()  # the program's CPU time: the children's, less the compiler's before it
            dc = (after.children_user + after.children_system) - (before.children_user + before.children_system)
            rows.append((f"C ({Path(cc).name} {' '.join(flags)}), per run", args.c_runs, dw, dc))
            cmax = np.array([[float(v) for v in line.split()] for line in out.stdout.splitlines()])
            n = min(args.c_runs, max(batch))
            err_c = float(np.max(np.abs(cmax[:n] - np.column_stack([big.maxima[i][:n] for i in design.spec.ids]))))

    load1 = os.getloadavg()
    print(f"\npaper network, actuator scenario, fault-free runs of {args.stop:g} s ({int(round(args.stop / 0.01))} "
          f"steps), thresholds set, one core (BLAS 1 thread); load average {load0[0]:.1f} at the start, "
          f"{load1[0]:.1f} at the end ({os.cpu_count()} cores)\n")
    print("| engine | runs | wall [s] | CPU [s] | ms per run (CPU) | runs/s (CPU) | x numpy reference | x C |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    # CPU time is counted in clock ticks: a smoke run's can be 0, and its rate is then not measured
    def per_cpu_second(n, dc):
        return n / dc if dc > 0 else float("nan")

    ref_rate = per_cpu_second(rows[0][1], rows[0][3])
    c_rate = next((per_cpu_second(r[1], r[3]) for r in rows if r[0].startswith("C ")), None)
    for label, n, dw, dc in rows:
        rate = per_cpu_second(n, dc)
        print(f"| {label} | {n} | {dw:.2f} | {dc:.2f} | {1e3 * dc / n:.2f} | {rate:.1f} | {rate / ref_rate:.0f} | "
              f"{'-' if c_rate is None else f'{rate / c_rate:.2f}'} |")
    print(f"\nbatch R = {max(batch)} maxima of J against the reference's (first {n_ref} runs): max |difference| "
          f"{err_ref:.1e}" + ("" if err_c is None else f"; against the C program's (first {min(args.c_runs, max(batch))} "
                                                       f"runs): {err_c:.1e}"))


if __name__ == "__main__":
    main()
