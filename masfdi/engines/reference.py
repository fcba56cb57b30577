"""In-process numpy reference of the co-simulated network.

It follows the FMUs' conventions (docs/architecture.md) under Jacobi coupling:
in step k every component advances [t_k, t_{k+1}) with the values that were
on the connections at t_k. So it is both the floor for the co-simulation
benchmark and an independent check of the orchestrator's results.

Signals are named like the co-simulation's records, ``agent1_observer.J[2]``.
"""
from __future__ import annotations

import dataclasses
import re

import numpy as np

from masfdi.contract import renamed, unknown_variable
from masfdi.design.synthesis import Design
from masfdi.errors import InputError, SpecError, shown
from masfdi.network import NO_THRESHOLD, component_name, run_parameters
from masfdi.results import Results
from masfdi.model.decision_rules import DECISION_RULES
from masfdi.runtime import (Absorber, BandLimitedNoise, Confirmation, WindowedRMS, block_margins, block_pattern,
                            first_step, operating_input, rule_function, steps_per, window_samples, zoh)


def simulate(design: Design, *, thresholds: dict[int, float] | None = None, seed: int | None = None,
             stop_time: float | None = None, faults: bool = True,
             fault_amplitudes: dict[int, np.ndarray] | None = None,
             max_mismatched_blocks: dict[int, int] | None = None,
             decision_rule: dict[int, int] | None = None) -> Results:
    """Simulate the whole network with exact discretisation at the spec's step.

    This is the in-process numpy reference of the co-simulated network: it follows the FMUs'
    conventions under Jacobi coupling (in step k every component advances with the values on the
    connections at t_k), so it checks the FMU engines' results and is the floor of the co-simulation
    benchmark. It simulates the spec's matrices: a network with plant FMUs of the user's
    (``[agents.plant]``) is refused, since their plants are not those matrices (run it through the
    fmpy master).

    Parameters
    ----------
    design : Design
        The design whose network runs.
    thresholds : dict of int to float, optional
        Agent id -> J_th; an agent not listed (every agent by default) gets NO_THRESHOLD and raises
        no flag.
    seed : int, optional
        The noise seed (default: the spec's ``simulation.seed``).
    stop_time : float, optional
        Stop time in s (default: the spec's ``simulation.stop_time``).
    faults : bool, optional
        True (default): the faults of the spec act as specified; False: not at all.
    fault_amplitudes : dict of int to ndarray, optional
        Index into ``spec.faults`` -> amplitude vector; faults not listed are off. This is how
        ``masfdi.network.run_parameters`` sets them in the FMUs.
    max_mismatched_blocks : dict of int to int, optional
        Agent -> the decision rule's block budget, as the observer FMUs' parameter of that name
        (default: the spec's rule for every agent).
    decision_rule : dict of int to int, optional
        Agent -> the decision function (an index into masfdi.runtime.RULE_FUNCTIONS), as the observer
        FMUs' parameter of that name (default: the spec's rule's for every agent).

    Returns
    -------
    Results
        Every signal at every step from 0 to ``stop_time``, named like the co-simulation's records
        (``agent1_observer.J[2]``): the stimuli's u and f, the plants' y and x, the observers'
        xhat, r, J, flag and decision.

    Raises
    ------
    SpecError
        The network has plant FMUs of the user's.
    ValueError
        ``evaluation.window`` is shorter than one step.
    """
    spec = design.spec
    if spec.external:
        first = next(a for a in spec.agents if a.plant is not None)
        raise SpecError(spec.source, f"{first.plant.where}.fmu", f"agents {list(spec.external)} run on plant FMUs, "
                        "which the numpy reference cannot run (it simulates the spec's matrices): co-simulate them "
                        "with the fmpy master (or libcosim)")
    if spec.controlled:
        first = next(a for a in spec.agents if a.controller is not None)
        raise SpecError(spec.source, f"{first.controller.where}.fmu", f"agents {list(spec.controlled)} have a "
                        "controller FMU in the loop, which the numpy reference cannot run (it simulates the spec's "
                        "matrices): co-simulate them with the fmpy master (or libcosim)")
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
    code = {i: DECISION_RULES[spec.evaluation.decision_rule].code for i in spec.ids}
    code.update(decision_rule or {})
    rule = {i: rule_function(c) for i, c in code.items()}
    ids = spec.ids
    time = np.arange(steps + 1) * h
    plants = _plants(spec, h, seed)
    observers = _observers(design, h, window, confirm, thresholds)
    pulses = _fault_pulses(spec, h, faults, fault_amplitudes)
    y = _first_outputs(plants, pulses, h)

    rec: dict[str, list] = {}
    out = {i: dict(r=np.zeros(o["model"].nz), J=np.zeros(o["model"].nz), decision=0) for i, o in observers.items()}
    for k in range(steps + 1):
        now = {i: _inputs(pulses[i], k, h) for i in ids}  # (u, f) at t_k, read by the record and the step alike
        _record_step(rec, ids, now, y, plants, observers, out)
        if k == steps:
            break
        # Jacobi: everything below reads the values at t_k only.
        flags_now = {i: observers[i]["flag"].copy() for i in ids}
        y_next = {}
        for i in ids:
            y_next[i] = _plant_step(plants[i], *now[i], k // per_sample)
        for i in ids:
            o = observers[i]
            m = o["model"]
            z = np.concatenate([y[i] - y[j] for j in m.neighbors])
            r = z - m.C @ o["xhat"]
            uN = np.concatenate([now[j][0] for j in m.members])
            J_th, absorber = o["J_th"], o["absorber"]
            if absorber is not None:   # the same operations in the same order as the observer FMU's
                if absorber.offsets:
                    r = r - absorber.offset(uN)
                J_th = absorber.threshold(J_th, uN) if absorber.slope > 0 else J_th
            J = o["rms"].push(r)
            flag = (J > J_th).astype(float) if k >= armed_from else np.zeros(m.nz)
            patterns = {i: (m.members, block_pattern(flag, m.ny))}
            for j in m.neighbors:
                patterns[j] = (observers[j]["model"].members, block_pattern(flags_now[j], m.ny))
            # against the threshold the flags compare with (an adaptive one included): > 0 exactly where fired
            margins = {i: block_margins(J, J_th, m.ny)} if code[i] else None  # decide (0) reads none
            out[i] = dict(r=r, J=J, decision=o["confirmation"].update(rule[i](patterns, budget[i], margins)))
            o["flag"] = flag
            o["xhat"] = o["Phi"] @ o["xhat"] + o["Gam"] @ np.concatenate([uN, z])
        y = y_next
    return Results(time, {name: np.asarray(v) for name, v in rec.items()})


def plant_signals(spec, *, seed: int | None = None, stop_time: float | None = None) -> Results:
    """The stimuli's u and f and the plants' y and x of :func:`simulate`, the same values bit for bit,
    without a design: the plants do not depend on the observers, so what they record can be measured
    before designing (the conformance kit's sizes, masfdi.conformance.kit.check_export)."""
    h = spec.simulation.step
    stop = spec.simulation.stop_time if stop_time is None else stop_time
    steps = int(round(stop / h))
    per_sample = steps_per(spec.disturbance.correlation_time, h, "disturbance.correlation_time")
    plants = _plants(spec, h, spec.simulation.seed if seed is None else seed)
    pulses = _fault_pulses(spec, h, True, None)
    y = _first_outputs(plants, pulses, h)
    rec: dict[str, list] = {}
    for k in range(steps + 1):
        for i, p in plants.items():
            u, f = _inputs(pulses[i], k, h)
            _record(rec, f"agent{i}_stimulus.u", u)
            _record(rec, f"agent{i}_stimulus.f", f)
            _record(rec, f"agent{i}_plant.y", y[i])
            _record(rec, f"agent{i}_plant.x", p["x"])
            if k < steps:
                y[i] = _plant_step(p, u, f, k // per_sample)
    return Results(np.arange(steps + 1) * h, {name: np.asarray(v) for name, v in rec.items()})


def _first_outputs(plants: dict, pulses: dict, h: float) -> dict[int, np.ndarray]:
    """Agent -> the plant's y at t_0."""
    y = {}
    for i, p in plants.items():
        a = p["agent"]
        _, f0 = _inputs(pulses[i], 0, h)
        y[i] = a.C @ p["x"] + a.Df @ f0 + a.Dd @ p["noise"].sample(0)
    return y


def _plant_step(p: dict, u: np.ndarray, f: np.ndarray, sample: int) -> np.ndarray:
    """One step of plant ``p`` (of :func:`_plants`) with u, f and noise sample ``sample`` held; its y after it."""
    a = p["agent"]
    d = p["noise"].sample(sample)
    p["x"] = p["Phi"] @ p["x"] + p["Gam"] @ np.concatenate([u, f, d])
    return a.C @ p["x"] + a.Df @ f + a.Dd @ d


def _plants(spec, h: float, seed: int) -> dict[int, dict]:
    """Agent -> its plant: the discretised matrices, the state x0 and the noise generator."""
    plants = {}
    for a in spec.agents:
        Phi, Gam = zoh(a.A, np.hstack([a.B, a.Bf, a.Bd]), h)
        plants[a.id] = dict(agent=a, Phi=Phi, Gam=Gam, x=a.x0.copy(),
                            noise=BandLimitedNoise(spec.disturbance.power, spec.disturbance.correlation_time,
                                                   seed, a.id, a.nd))
    return plants


def _observers(design: Design, h: float, window: int, confirm: int, thresholds: dict[int, float]) -> dict[int, dict]:
    """Agent -> its observer: the discretised matrices, the state, the residual evaluator, flags and decision."""
    observers = {}
    for ad in design.agents:
        m = ad.model
        Phi, Gam = zoh(m.A - ad.L @ m.C, np.hstack([m.Bu, ad.L]), h)
        K = design.offsets.get(m.agent, np.zeros((m.nz, m.n + sum(m.input_sizes) + 1)))
        slope = design.slopes.get(m.agent, 0.0)
        absorber = Absorber(m.A, m.Bu, K, slope, window, h) if slope > 0 or np.any(K) else None
        observers[m.agent] = dict(model=m, Phi=Phi, Gam=Gam, xhat=np.zeros(m.n), absorber=absorber,
                                  rms=WindowedRMS(window, m.nz), flag=np.zeros(m.nz),
                                  confirmation=Confirmation(confirm),
                                  J_th=thresholds.get(m.agent, NO_THRESHOLD))
    return observers


def _fault_pulses(spec, h: float, faults: bool, fault_amplitudes: dict[int, np.ndarray] | None) -> dict:
    """Agent -> (the agent, its own pulses as (first step, first step after, vector)): each agent's input
    looked up once, so that per step the cost stays linear in N."""
    if not faults:
        fault_amplitudes = {}
    vectors = {n: (fl.vector(spec.agent(fl.agent).nf) if fault_amplitudes is None
                   else np.asarray(fault_amplitudes.get(n, np.zeros(spec.agent(fl.agent).nf)), dtype=float))
               for n, fl in enumerate(spec.faults)}
    return {a.id: (a, [(first_step(fl.start, h), first_step(fl.stop, h), vectors[n])
                       for n, fl in enumerate(spec.faults) if fl.agent == a.id])
            for a in spec.agents}


def _inputs(agent_pulses, k: int, h: float):
    """(u, f) of an agent at step k, from its entry of :func:`_fault_pulses`."""
    a, own = agent_pulses
    f = np.zeros(a.nf)
    for on, off, vector in own:
        if on <= k < off:
            f = f + vector
    if a.u_step is None:
        return a.u.copy(), f
    return np.array(operating_input(k, h, 0.0, a.u, a.u_step[0], a.u_step[1])), f


def _record_step(rec: dict[str, list], ids, now: dict, y: dict, plants: dict, observers: dict, out: dict) -> None:
    """Every signal at t_k appended to ``rec``, named like the co-simulation's records."""
    for i in ids:
        u, f = now[i]
        _record(rec, f"agent{i}_stimulus.u", u)
        _record(rec, f"agent{i}_stimulus.f", f)
        _record(rec, f"agent{i}_plant.y", y[i])
        _record(rec, f"agent{i}_plant.x", plants[i]["x"])
        o = observers[i]
        _record(rec, f"agent{i}_observer.xhat", o["xhat"])
        _record(rec, f"agent{i}_observer.r", out[i]["r"])
        _record(rec, f"agent{i}_observer.J", out[i]["J"])
        _record(rec, f"agent{i}_observer.flag", o["flag"])
        rec.setdefault(f"agent{i}_observer.decision", []).append(out[i]["decision"])


def _record(rec: dict[str, list], name: str, values) -> None:
    for k, v in enumerate(np.atleast_1d(values), start=1):
        rec.setdefault(f"{name}[{k}]", []).append(float(v))


def run(*, design: Design, network_dir=None, parameters=None, stop_time=None, step=None, record=None, csv_path=None,
        progress=None) -> Results:
    """The numpy engine's one run (masfdi.engines.registry): the FMU parameters read back as
    :func:`simulate`'s arguments, the record kept to what was asked."""
    if csv_path is not None:
        raise InputError("--engine", "numpy", "the numpy reference records no results.csv; use fmpy or libcosim")
    if step is not None and step != design.spec.simulation.step:
        raise InputError("--step", repr(step), "the numpy reference runs at the spec's step only")
    res = simulate(design, stop_time=stop_time, **numpy_arguments(design, parameters or {}))
    if progress is not None:
        progress(res.time[-1], res.time[-1])
    if record is not None:
        keep = {f"{i}.{v}" for i, v in record}
        res = dataclasses.replace(res, signals={k: v for k, v in res.signals.items() if k in keep})
    return res


# set by run_parameters from the design and the spec, which the reference reads directly
_FROM_DESIGN = {"observer": ("offset_gain", "threshold_slope"), "stimulus": ("u_step_time", "u_step_amplitude")}
_DEFAULTS = {"offset_gain": 0.0, "threshold_slope": 0.0, "u_step_time": -1.0}
_AMPLITUDE = re.compile(r"^fault_amplitude_(\d+)\[(\d+)\]$")  # contract.episode, contract.element


def numpy_arguments(design, parameters: dict[str, dict]) -> dict:
    """masfdi.network.run_parameters read back as the numpy reference's arguments (seed, thresholds,
    fault_amplitudes, the observers' max_mismatched_blocks and decision_rule); a parameter it cannot honour is an
    InputError, never silently dropped."""
    spec = design.spec
    seeds, thresholds, amplitudes, budgets, rules = set(), {}, None, {}, {}
    own = {a.id: [n for n, f in enumerate(spec.faults) if f.agent == a.id] for a in spec.agents}
    known = {component_name(a.id, role): (a, role) for a in spec.agents for role in ("plant", "observer", "stimulus")}
    for instance, values in parameters.items():
        if instance not in known:
            raise InputError("parameters", instance, "no component of that name in the network")
        agent, role = known[instance]
        for variable, value in values.items():
            match = _AMPLITUDE.match(variable)
            if role == "plant" and variable == "noise_seed":
                seeds.add(int(value))
            elif role == "observer" and variable == "J_th":
                if value < NO_THRESHOLD:
                    thresholds[agent.id] = float(value)
            elif role == "observer" and variable == "max_mismatched_blocks":
                if isinstance(value, bool) or int(value) != value or value < 0:
                    raise InputError("parameters", f"{instance}.{variable}", f"must be an integer >= 0, got {shown(value)}")
                budgets[agent.id] = int(value)
            elif role == "observer" and variable == "decision_rule":
                try:
                    rule_function(value if not isinstance(value, bool) and int(value) == value else -1)
                except ValueError as exc:
                    raise InputError("parameters", f"{instance}.{variable}", str(exc)) from None
                rules[agent.id] = int(value)
            elif role == "stimulus" and match and int(match[1]) <= len(own[agent.id]) \
                    and int(match[2]) <= agent.nf:
                if amplitudes is None:
                    amplitudes = {n: fault.vector(spec.agent(fault.agent).nf).copy()
                                  for n, fault in enumerate(spec.faults)}
                amplitudes[own[agent.id][int(match[1]) - 1]][int(match[2]) - 1] = float(value)
            elif variable in _FROM_DESIGN.get(role, ()) or variable.split("[")[0] in _FROM_DESIGN.get(role, ()):
                expected = run_parameters(design, seed=0, thresholds=None, faults=False).get(instance, {})
                if expected.get(variable, _DEFAULTS.get(variable.split("[")[0])) != value:
                    raise InputError("parameters", f"{instance}.{variable}", f"the numpy reference takes it from the "
                                     f"design and the spec ({shown(expected.get(variable))}), got {shown(value)}")
            elif renamed(variable):
                raise InputError("parameters", f"{instance}.{variable}", unknown_variable(variable))
            else:
                raise InputError("parameters", f"{instance}.{variable}",
                                 "the numpy reference cannot set this; run the FMUs (engine fmpy or libcosim)")
    if len(seeds) > 1:
        raise InputError("parameters", "noise_seed", f"the numpy reference draws every agent's noise from one seed, "
                                                     f"got {sorted(seeds)}")
    out: dict = {"thresholds": thresholds}
    if budgets:
        out["max_mismatched_blocks"] = budgets
    if rules:
        out["decision_rule"] = rules
    if seeds:
        out["seed"] = seeds.pop()
    if amplitudes is not None:
        out["fault_amplitudes"] = {n: np.asarray(v) for n, v in amplitudes.items()}
    return out
