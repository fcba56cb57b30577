"""Generated heterogeneous networks shared by the benchmarks (deterministic per seed).

``random_spec(n_agents, seed)``: random stable agents of order 1-4 (1 input,
2 outputs, 1 disturbance), a ring plus random chords (degree <= 4).
``random_fault_spec(n_agents, seed, ...)``: the same network with rectangular
faults on several distinct agents, one after the other, amplitudes log-uniform.
"""
from __future__ import annotations

import numpy as np

from masfdi.model.spec import Spec, parse_spec


def random_graph(n_agents: int, rng: np.random.Generator, max_degree: int = 4) -> list[list[int]]:
    """Ring 1-2-...-N-1 (connected, degree 2) plus random chords while the degrees allow."""
    nbrs = [set() for _ in range(n_agents)]
    for k in range(n_agents):
        j = (k + 1) % n_agents
        if j != k:
            nbrs[k].add(j)
            nbrs[j].add(k)
    for _ in range(n_agents):
        a, b = (int(v) for v in rng.integers(0, n_agents, 2))
        if a != b and b not in nbrs[a] and len(nbrs[a]) < max_degree and len(nbrs[b]) < max_degree:
            nbrs[a].add(b)
            nbrs[b].add(a)
    return [sorted(s) for s in nbrs]


def random_agent(order: int, rng: np.random.Generator) -> dict:
    M = rng.standard_normal((order, order))
    shift = max(np.linalg.eigvals(M).real.max(), 0.0) + rng.uniform(0.5, 3.0)
    A = M - shift * np.eye(order)
    return {"A": A.tolist(), "B": rng.standard_normal((order, 1)).tolist(),
            "C": rng.standard_normal((2, order)).tolist(),
            "Bf": rng.standard_normal((order, 1)).tolist(), "Bd": (0.3 * rng.standard_normal((order, 1))).tolist(),
            "Df": (0.3 * rng.standard_normal((2, 1))).tolist(), "Dd": (0.3 * rng.standard_normal((2, 1))).tolist()}


def _agents(n_agents: int, rng: np.random.Generator, max_degree: int = 4) -> list[dict]:
    graph = random_graph(n_agents, rng, max_degree)
    agents = []
    for k in range(n_agents):
        a = random_agent(int(rng.integers(1, 5)), rng)
        agents.append({"id": k + 1, "neighbors": [j + 1 for j in graph[k]], **a})
    return agents


def random_spec(n_agents: int, seed: int, max_degree: int = 4) -> Spec:
    """``max_degree=2`` leaves the ring alone: the same agents (the chords' draws are still made, and all
    refused), every agent with two neighbours whatever N."""
    rng = np.random.default_rng(seed)
    return parse_spec({"name": f"random{n_agents}", "agents": _agents(n_agents, rng, max_degree)},
                      f"<random N={n_agents} seed={seed} max_degree={max_degree}>")


def random_fault_spec(n_agents: int, seed: int, *, n_faults: int = 3, duration: float = 6.0, gap: float = 6.0,
                      t_first: float = 10.0, amplitudes: tuple[float, float] = (0.02, 1.0),
                      extra: dict | None = None) -> Spec:
    """``random_spec``'s network (same agents for the same seed) with ``n_faults`` pulses of both kinds.

    Fault k (k = 0, 1, ...) of a distinct random agent runs on
    [t_first + k (duration + gap), + duration); its amplitude is log-uniform in
    ``amplitudes`` and is listed for the actuator and the sensor scenario alike.
    ``extra`` adds top-level tables (e.g. ``{"design": {...}}``).
    """
    rng = np.random.default_rng(seed)
    agents = _agents(n_agents, rng)
    frng = np.random.default_rng([seed, 1])  # separate stream: the agents equal random_spec's
    who = frng.choice(n_agents, size=min(n_faults, n_agents), replace=False)
    lo, hi = np.log(amplitudes[0]), np.log(amplitudes[1])
    faults = []
    for k, a in enumerate(who):
        amp = float(np.exp(frng.uniform(lo, hi)) * frng.choice([-1.0, 1.0]))
        start = t_first + k * (duration + gap)
        for kind in ("actuator", "sensor"):
            faults.append({"agent": int(a) + 1, "kind": kind, "amplitude": amp, "start": start,
                           "stop": start + duration})
    stop = t_first + len(who) * (duration + gap)
    data = {"name": f"random{n_agents}", "agents": agents, "faults": faults,
            "simulation": {"stop_time": stop}, **(extra or {})}
    return parse_spec(data, f"<random N={n_agents} seed={seed} with faults>")


def grid_fault_spec(rows: int, cols: int, seed: int, faults: dict[int, float], *, duration: float = 10.0,
                    gap: float = 10.0, t_first: float = 10.0, extra: dict | None = None) -> Spec:
    """A rows x cols grid (4-neighbourhood), agents numbered row by row from 1, of random order 1-4 as in
    ``random_agent``; ``faults`` maps agent -> amplitude, one pulse each in that order, listed for both
    scenarios. A corner has 2 neighbours, an edge agent 3, an inner one 4. ``extra`` adds or replaces
    top-level tables (``simulation`` included)."""
    rng = np.random.default_rng(seed)
    agents = []
    for r in range(rows):
        for c in range(cols):
            near = [(r + dr, c + dc) for dr, dc in ((-1, 0), (0, -1), (0, 1), (1, 0))
                    if 0 <= r + dr < rows and 0 <= c + dc < cols]
            a = random_agent(int(rng.integers(1, 5)), rng)
            agents.append({"id": r * cols + c + 1, "neighbors": [rr * cols + cc + 1 for rr, cc in near], **a})
    pulses = []
    for k, (agent, amp) in enumerate(faults.items()):
        start = t_first + k * (duration + gap)
        for kind in ("actuator", "sensor"):
            pulses.append({"agent": int(agent), "kind": kind, "amplitude": float(amp), "start": start,
                           "stop": start + duration})
    stop = t_first + len(faults) * (duration + gap)
    data = {"name": f"grid{rows}x{cols}", "agents": agents, "faults": pulses, "simulation": {"stop_time": stop}}
    for key, table in (extra or {}).items():
        data[key] = {**data[key], **table} if isinstance(data.get(key), dict) else table
    return parse_spec(data, f"<grid {rows}x{cols} seed={seed}>")
