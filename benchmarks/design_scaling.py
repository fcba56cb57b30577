"""Design time of the certified H2/H- observers versus network size.

    python benchmarks/design_scaling.py [--sizes 10 50 200] [--scenario actuator] [--seed 0]

Rows: the paper's network (both scenarios) and generated heterogeneous networks
of N agents (random stable agents of order 1-4, 1 input, 2 outputs, 1
disturbance; a ring plus random chords, degree <= 4; seeded). For each the
per-agent design time (L0, ΔL iteration and both certificates) and the total,
and beside it the time of one centralised H2 observer: the filter Riccati
equation of the whole network with every relative measurement z_ij = y_i - y_j
(each edge once) stacked, skipped above ``--central-max-states`` states.
Prints a markdown table.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.linalg import block_diag, solve_continuous_are

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from masfdi.design.synthesis import design_network, noise_covariance  # noqa: E402
from masfdi.model.relative import RelativeModel  # noqa: E402
from masfdi.model.spec import Spec, default_spec  # noqa: E402

from networks import random_spec  # noqa: E402  (benchmarks/networks.py, shared with isolation_quality.py)


def central_model(spec: Spec) -> RelativeModel:
    """The whole network with every relative measurement once (edges i < j)."""
    agents = list(spec.agents)
    index = {a.id: k for k, a in enumerate(agents)}
    sizes = [a.n for a in agents]
    offsets = np.cumsum([0] + sizes)
    nd_off = np.cumsum([0] + [a.nd for a in agents])
    edges = [(a.id, j) for a in agents for j in a.neighbors if a.id < j]
    ny = agents[0].ny
    C = np.zeros((ny * len(edges), offsets[-1]))
    Dd = np.zeros((ny * len(edges), nd_off[-1]))
    for e, (i, j) in enumerate(edges):
        rows = slice(e * ny, (e + 1) * ny)
        ki, kj = index[i], index[j]
        C[rows, offsets[ki]:offsets[ki + 1]] = agents[ki].C
        C[rows, offsets[kj]:offsets[kj + 1]] = -agents[kj].C
        Dd[rows, nd_off[ki]:nd_off[ki + 1]] = agents[ki].Dd
        Dd[rows, nd_off[kj]:nd_off[kj + 1]] = -agents[kj].Dd
    Bd = block_diag(*[a.Bd for a in agents])
    n = offsets[-1]
    return RelativeModel(agent=0, members=(0,) + tuple(range(1, len(edges) + 1)), A=block_diag(*[a.A for a in agents]),
                         Bu=np.zeros((n, 0)), Bf=np.zeros((n, 0)), Bd=Bd, C=C, Df=np.zeros((C.shape[0], 0)), Dd=Dd,
                         state_sizes=(n,) + (0,) * len(edges), input_sizes=(0,) * (len(edges) + 1),
                         fault_sizes=(0,) * (len(edges) + 1), ny=ny)


def central_time(spec: Spec) -> tuple[float, int, int]:
    m = central_model(spec)
    t = time.perf_counter()
    R = noise_covariance(m, spec.design.noise_weight)
    S = m.Bd @ m.Dd.T
    Y = solve_continuous_are(m.A.T, m.C.T, m.Bd @ m.Bd.T, R, s=S)
    np.linalg.solve(R, (Y @ m.C.T + S).T)
    return time.perf_counter() - t, m.n, m.nz


def run(label: str, spec: Spec, central_max: int) -> dict:
    t = time.perf_counter()
    d = design_network(spec)
    total = time.perf_counter() - t
    improved = sum(a.certificate.objective > a.baseline.objective for a in d.agents)
    sizes = [a.model.n for a in d.agents]
    n_states = sum(a.n for a in spec.agents)
    if n_states <= central_max:
        tc, nc, mc = central_time(spec)
        central = f"{tc:.3f} s (n={nc}, m={mc})"
    else:
        central = "skipped"
    return {"network": label, "agents": len(d.agents), "states": n_states,
            "max_rel": max(sizes), "per_agent": total / len(d.agents), "total": total,
            "improved": f"{improved}/{len(d.agents)}", "central": central}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="*", default=[10, 50, 200])
    p.add_argument("--scenario", default="actuator", choices=["actuator", "sensor", "as-given"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--central-max-states", type=int, default=1000)
    args = p.parse_args(argv)
    rows = [run(f"paper ({sc})", default_spec().for_scenario(sc), args.central_max_states)
            for sc in ("actuator", "sensor")]
    print(_table(rows), flush=True)
    for n in args.sizes:
        rows.append(run(f"random N={n} ({args.scenario})", random_spec(n, args.seed + n).for_scenario(args.scenario),
                        args.central_max_states))
        print(f"done N={n}: {rows[-1]['total']:.1f} s", file=sys.stderr, flush=True)
    print()
    print(_table(rows))


def _table(rows) -> str:
    head = ("| network | agents | states | max relative order | design time / agent | total design time "
            "| improved over L0 | centralised H2 observer (Riccati) |")
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        lines.append(f"| {r['network']} | {r['agents']} | {r['states']} | {r['max_rel']} | {r['per_agent']:.3f} s "
                     f"| {r['total']:.2f} s | {r['improved']} | {r['central']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
