"""A campaign's cases (every fault x amplitude factor x noise seed, and the fault-free runs), their FMU
parameters and stop times, and each case's per-agent metrics from its alarms and decisions."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace

import numpy as np

from masfdi.design.synthesis import Design
from masfdi.evaluation.isolation import agent_episode, output_rows
from masfdi.network import grid_problem, run_parameters
from masfdi.runtime import first_step
from masfdi.model.spec import Fault, Spec



# ---------------------------------------------------------------------------- cases

@dataclass(frozen=True)
class Case:
    id: str
    fault_index: int | None    # index into the scenario's faults; None: fault-free
    factor: float | None       # amplitude factor relative to the spec's amplitude
    seed_index: int
    noise_seed: int


def case_seed(spec: Spec, fault_index: int | None, seed_index: int) -> int:
    """Noise seed of a case: a hash of the spec's seed, the fault and the seed index (a valid fmi2Integer)."""
    key = f"masfdi-campaign|{spec.simulation.seed}|{'none' if fault_index is None else fault_index}|{seed_index}"
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:4], "big") % (2 ** 31 - 1) + 1


def make_cases(spec: Spec, seeds: int, amplitudes: tuple[float, ...]) -> list[Case]:
    cases = [Case(f"nofault_s{k}", None, None, k, case_seed(spec, None, k)) for k in range(1, seeds + 1)]
    for n, f in enumerate(spec.faults):
        for a in amplitudes:
            for k in range(1, seeds + 1):
                cases.append(Case(f"f{n + 1}-agent{f.agent}_x{a!r}_s{k}", n, a, k, case_seed(spec, n, k)))
    return cases


def scaled_fault(fault: Fault, factor: float, nf: int) -> Fault:
    return replace(fault, amplitude=tuple(float(v) * factor for v in fault.vector(nf)))


def case_parameters(design: Design, case: Case, thresholds: dict[int, float] | None) -> dict:
    """FMU parameters of a case: its noise seed, the thresholds, only its own fault pulse switched on."""
    spec = design.spec
    amplitudes = {}
    if case.fault_index is not None:
        f = spec.faults[case.fault_index]
        amplitudes[case.fault_index] = scaled_fault(f, case.factor, spec.agent(f.agent).nf).vector(spec.agent(f.agent).nf)
    return run_parameters(design, seed=case.noise_seed, thresholds=thresholds, fault_amplitudes=amplitudes)


def case_stop_time(spec: Spec, case: Case) -> float:
    if case.fault_index is None:
        return spec.simulation.stop_time
    f = spec.faults[case.fault_index]
    end, h = f.stop + spec.evaluation.tail, spec.simulation.step
    if grid_problem(end, h):  # every engine runs whole steps: the first one at or after the fault's end + tail
        end = first_step(end, h) * h
    return min(spec.simulation.stop_time, end)


# ---------------------------------------------------------------------------- per-case metrics

def _held_longest(named: np.ndarray) -> int | None:
    values, counts = np.unique(named[named > 0], return_counts=True)
    return int(values[np.argmax(counts)]) if values.size else None


def case_metrics(t: np.ndarray, h: float, alarms: dict[int, np.ndarray], named: dict[int, np.ndarray],
                 fault: Fault | None, t_skip: float, tail: float, reach: dict[int, bool] | None = None) -> dict:
    """What a case contributes to the statistics, per agent, from its flags and decisions.

    ``alarms[i][k]``: any flag of agent i in row k; ``named[i][k]``: the agent i names (0: nobody).
    Fault-free: any alarm / the agent named longest in the rows after t_skip. With a fault: the
    report's episode metrics (masfdi.evaluation.isolation.agent_episode); ``reach[i]``: whether agent i can
    name the faulty agent at all (masfdi.evaluation.isolation.in_reach).
    """
    out = {}
    for i in alarms:
        a, d = alarms[i], named[i].astype(int)
        if fault is None:
            keep = output_rows(t, h, t_skip)
            out[str(i)] = {"alarm": bool(a[keep].any()), "decision": _held_longest(d[keep])}
            continue
        m = agent_episode(t, h, d, a, fault, tail, reachable=True if reach is None else reach[i])
        out[str(i)] = {
            "alarm": m.alarm,
            "detection_delay": m.detection_delay,
            "decision": m.most_named,
            "isolation_delay": m.isolation_delay,
            "named_right": round(m.named_faulty, 10),
            "named_nobody": round(m.named_nobody, 10),
            "named_other": round(m.named_other, 10),
            "verdict": m.verdict,
            "isolated": m.isolated,
        }
    return out


