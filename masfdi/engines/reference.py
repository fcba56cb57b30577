"""In-process numpy reference of the co-simulated network.

It follows the FMUs' conventions (docs/architecture.md) under Jacobi coupling:
in step k every component advances [t_k, t_{k+1}) with the values that were
on the connections at t_k. So it is both the floor for the co-simulation
benchmark and an independent check of the orchestrator's results.

Signals are named like the co-simulation's records, ``agent1_observer.J[2]``.
"""
from __future__ import annotations

import numpy as np

from masfdi.design.synthesis import Design
from masfdi.errors import SpecError
from masfdi.network import NO_THRESHOLD
from masfdi.results import Results
from masfdi.runtime import BandLimitedNoise, Confirmation, WindowedRMS, block_pattern, decide, first_step, steps_per, window_samples, zoh


def simulate(design: Design, *, thresholds: dict[int, float] | None = None, seed: int | None = None,
             stop_time: float | None = None, faults: bool = True,
             fault_amplitudes: dict[int, np.ndarray] | None = None,
             max_mismatched_blocks: dict[int, int] | None = None) -> Results:
    """Simulate the whole network with exact discretisation at the spec's step.

    The faults of the spec act as specified (``faults``), not at all (not ``faults``), or with
    ``fault_amplitudes`` (index into spec.faults -> amplitude vector; faults not listed are off), as
    masfdi.network.run_parameters sets them in the FMUs. ``max_mismatched_blocks``: agent -> the
    decision rule's block budget, as the observer FMUs' parameter of that name (default: the spec's
    rule for every agent). It simulates the spec's matrices: a network with plant FMUs of the user's
    (``[agents.plant]``) is refused, since their plants are not those matrices (run it through the
    fmpy master)."""
    spec = design.spec
    if spec.external:
        first = next(a for a in spec.agents if a.plant is not None)
        raise SpecError(spec.source, f"{first.plant.where}.fmu", f"agents {list(spec.external)} run on plant FMUs, "
                        "which the numpy reference cannot run (it simulates the spec's matrices): co-simulate them "
                        "with the fmpy master (or libcosim)")
    h = spec.simulation.step
    stop = spec.simulation.stop_time if stop_time is None else stop_time
    seed = spec.simulation.seed if seed is None else seed
    steps = int(round(stop / h))
    per_sample = steps_per(spec.disturbance.correlation_time, h, "disturbance.correlation_time")
    window = window_samples(spec.evaluation.window, h)
    if window < 1:
        raise ValueError(f"evaluation.window ({spec.evaluation.window:g} s) is shorter than one step ({h:g} s)")
    armed_from = first_step(spec.evaluation.t_skip, h)
    confirm = steps_per(spec.evaluation.confirm_time, h, "evaluation.confirm_time")
    thresholds = thresholds or {}
    budget = {i: spec.evaluation.block_budget for i in spec.ids}
    budget.update(max_mismatched_blocks or {})
    ids = spec.ids
    time = np.arange(steps + 1) * h

    plants, observers = {}, {}
    for a in spec.agents:
        Phi, Gam = zoh(a.A, np.hstack([a.B, a.Bf, a.Bd]), h)
        plants[a.id] = dict(agent=a, Phi=Phi, Gam=Gam, x=a.x0.copy(),
                            noise=BandLimitedNoise(spec.disturbance.power, spec.disturbance.correlation_time,
                                                   seed, a.id, a.nd))
    for ad in design.agents:
        m = ad.model
        Phi, Gam = zoh(m.A - ad.L @ m.C, np.hstack([m.Bu, ad.L]), h)
        observers[m.agent] = dict(model=m, Phi=Phi, Gam=Gam, xhat=np.zeros(m.n),
                                  rms=WindowedRMS(window, m.nz), flag=np.zeros(m.nz),
                                  confirmation=Confirmation(confirm),
                                  J_th=thresholds.get(m.agent, NO_THRESHOLD))

    # Each agent's input and its own fault pulses, looked up once: per step the cost stays linear in N.
    if not faults:
        fault_amplitudes = {}
    vectors = {n: (fl.vector(spec.agent(fl.agent).nf) if fault_amplitudes is None
                   else np.asarray(fault_amplitudes.get(n, np.zeros(spec.agent(fl.agent).nf)), dtype=float))
               for n, fl in enumerate(spec.faults)}
    pulses = {a.id: (a, [(first_step(fl.start, h), first_step(fl.stop, h), vectors[n])
                         for n, fl in enumerate(spec.faults) if fl.agent == a.id])
              for a in spec.agents}

    def inputs(i, k):
        a, own = pulses[i]
        f = np.zeros(a.nf)
        for on, off, vector in own:
            if on <= k < off:
                f = f + vector
        return a.u.copy(), f

    y = {}
    for i, p in plants.items():
        a = p["agent"]
        _, f0 = inputs(i, 0)
        y[i] = a.C @ p["x"] + a.Df @ f0 + a.Dd @ p["noise"].sample(0)

    rec: dict[str, list] = {}

    def record(name, values):
        for k, v in enumerate(np.atleast_1d(values), start=1):
            rec.setdefault(f"{name}[{k}]", []).append(float(v))

    out = {i: dict(r=np.zeros(o["model"].nz), J=np.zeros(o["model"].nz), decision=0) for i, o in observers.items()}
    for k in range(steps + 1):
        now = {i: inputs(i, k) for i in ids}  # (u, f) at t_k, read by the record and the step alike
        for i in ids:
            u, f = now[i]
            record(f"agent{i}_stimulus.u", u)
            record(f"agent{i}_stimulus.f", f)
            record(f"agent{i}_plant.y", y[i])
            record(f"agent{i}_plant.x", plants[i]["x"])
            o = observers[i]
            record(f"agent{i}_observer.xhat", o["xhat"])
            record(f"agent{i}_observer.r", out[i]["r"])
            record(f"agent{i}_observer.J", out[i]["J"])
            record(f"agent{i}_observer.flag", o["flag"])
            rec.setdefault(f"agent{i}_observer.decision", []).append(out[i]["decision"])
        if k == steps:
            break
        # Jacobi: everything below reads the values at t_k only.
        flags_now = {i: observers[i]["flag"].copy() for i in ids}
        y_next = {}
        for i in ids:
            p, a = plants[i], plants[i]["agent"]
            u, f = now[i]
            d = p["noise"].sample(k // per_sample)
            p["x"] = p["Phi"] @ p["x"] + p["Gam"] @ np.concatenate([u, f, d])
            y_next[i] = a.C @ p["x"] + a.Df @ f + a.Dd @ d
        for i in ids:
            o = observers[i]
            m = o["model"]
            z = np.concatenate([y[i] - y[j] for j in m.neighbors])
            r = z - m.C @ o["xhat"]
            J = o["rms"].push(r)
            flag = (J > o["J_th"]).astype(float) if k >= armed_from else np.zeros(m.nz)
            patterns = {i: (m.members, block_pattern(flag, m.ny))}
            for j in m.neighbors:
                patterns[j] = (observers[j]["model"].members, block_pattern(flags_now[j], m.ny))
            out[i] = dict(r=r, J=J, decision=o["confirmation"].update(decide(patterns, budget[i])))
            o["flag"] = flag
            uN = np.concatenate([now[j][0] for j in m.members])
            o["xhat"] = o["Phi"] @ o["xhat"] + o["Gam"] @ np.concatenate([uN, z])
        y = y_next
    return Results(time, {name: np.asarray(v) for name, v in rec.items()})
