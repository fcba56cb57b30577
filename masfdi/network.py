"""The network contract: what the builder writes next to the FMUs (``network.json``) and what the
master, the SSP exporter and the libcosim engine read.

``network.json``::

    {"format": "masfdi-network/1", "scenario": "actuator", "step": 0.01, "stop_time": 80.0,
     "components": [{"name": "agent1_plant", "fmu": "agent1_plant.fmu", "role": "plant", "agent": 1}, ...],
     "connections": [{"from": ["agent1_stimulus", "u[1]"], "to": ["agent1_plant", "u[1]"]}, ...],
     "parameters": {"agent1_observer": {"J_th": 0.03, "window": 1.0}, ...}}

Components are named ``agent{i}_{role}`` and live in ``agent{i}_{role}.fmu``.
"""
from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np

from masfdi import contract
from masfdi.contract import ROLES, element  # noqa: F401 - the contract's names, re-exported
from masfdi.errors import NetworkError, SpecError, shown
from masfdi.files import read_json
from masfdi.runtime import steps_per, window_samples

NETWORK_FORMAT = "masfdi-network/1"
NETWORK_FILE = "network.json"
# An observer's J_th when none has been calibrated: J never exceeds it, so the observer never alarms.
NO_THRESHOLD = 1.0e30
FMU_NAME = re.compile(r"^agent(\d+)_(stimulus|plant|observer|controller)\.fmu$")  # controller: the user's, copied in


component_name = contract.component
signal_key = contract.key


def observer_name(agent: int) -> str:
    return component_name(agent, "observer")


def contract_problems(network: dict, variables: dict[str, dict[str, tuple[str, str]]]) -> list[str]:
    """Where the FMUs of ``network`` (``variables``: instance -> variable -> (causality, type), read from
    their model descriptions) break the contract: a variable the role does not declare, or with another
    causality or type; a connection that does not join an output to an input of the same type; an input
    of an observer that nothing feeds (it would silently keep its start value)."""
    problems = []
    roles = {c["name"]: c.get("role") for c in network["components"]}
    theirs = {c["name"] for c in network["components"] if c.get("external")}  # a user's plant FMU: its own names
    for instance, declared in variables.items():
        if instance in theirs:
            continue
        allowed = contract.VARIABLES.get(roles.get(instance), {})
        for name, (causality, kind) in declared.items():
            want = allowed.get(contract.base_name(name))
            if want is None:
                new = contract.renamed(name)
                problems.append(f"{instance}: {name}: not a variable of the {roles.get(instance)} contract"
                                + (f" (it is {new} now: rebuild the FMUs)" if new else ""))
            elif want != (causality, kind):
                problems.append(f"{instance}: {name}: is {causality} {kind}, the contract says {want[0]} {want[1]}")
    fed = set()
    for c in network["connections"]:
        (src, out), (dst, inp) = c["from"], c["to"]
        if (dst, inp) in fed:
            problems.append(f"connection {src}.{out} -> {dst}.{inp}: {dst}.{inp} is fed twice")
        fed.add((dst, inp))
        if src in theirs or dst in theirs:  # a user's FMU: its mapping was checked against it (masfdi.plants)
            continue
        a, b = variables.get(src, {}).get(out), variables.get(dst, {}).get(inp)
        if a is None or a[0] != "output":
            problems.append(f"connection {src}.{out} -> {dst}.{inp}: {src} has no output {out}")
        if b is None or b[0] != "input":
            problems.append(f"connection {src}.{out} -> {dst}.{inp}: {dst} has no input {inp}")
        elif a is not None and a[1] != b[1]:
            problems.append(f"connection {src}.{out} -> {dst}.{inp}: joins {a[1]} to {b[1]}")
    problems += [f"{instance}: {name}: an input no connection feeds" for instance, name in unfed_inputs(network, variables)]
    return problems


def unfed_inputs(network: dict, variables: dict[str, dict[str, tuple[str, str]]]) -> list[tuple[str, str]]:
    """(instance, input) of every input of a masfdi component (not a user's FMU) that no connection of
    ``network`` feeds although what feeds it is in the network: it would silently keep its start value
    (a plant without its u, an observer without a neighbour's y). One whose source is not in the network
    (an observers-only network) is the system's input; a plant's d is read only when its internal_noise
    is false (network.json's parameters say so)."""
    comps = [c for c in network["components"] if isinstance(c, dict)]
    roles = {c["name"]: c.get("role", _role_of(c["name"])) for c in comps}
    theirs = {c["name"] for c in comps if c.get("external")}
    fed = {(c["to"][0], c["to"][1]) for c in network["connections"]}
    source = {"y": "plant", "u": "stimulus", "flags": "observer"}
    out = []
    for instance, declared in variables.items():
        role = roles.get(instance)
        if instance in theirs or role not in ("plant", "observer"):
            continue
        own = re.match(r"^agent(\d+)_", instance)
        noise = network.get("parameters", {}).get(instance, {}).get("internal_noise", True)
        for name, (causality, _) in declared.items():
            if causality != "input" or (instance, name) in fed:
                continue
            vector, agent = contract.split_member(name)
            if role == "observer":
                feeder = component_name(agent, source[vector]) if agent is not None and vector in source else None
            elif vector == "d" and noise is not False:
                feeder = None
            else:
                feeder = component_name(int(own.group(1)), "stimulus") if own else None
            if feeder in roles:
                out.append((instance, name))
    return out


def run_parameters(design, *, seed: int, thresholds: dict[int, float] | None, faults: bool = True,
                   fault_amplitudes: dict[int, np.ndarray] | None = None) -> dict[str, dict[str, float]]:
    """FMU parameters of one run of ``design``'s network, for any engine.

    They are every plant's noise seed (on the stimulus, for a plant FMU of the user's with a
    disturbance input), every observer's J_th, and the fault pulses. Every engine takes these, the
    numpy reference included, so one run is described the same way whichever engine makes it.

    Parameters
    ----------
    design : Design
        The design whose network runs.
    seed : int
        The noise seed of every plant.
    thresholds : dict of int to float or None
        Agent id -> J_th, one for every agent; None sets NO_THRESHOLD (1e30) everywhere, so no flag is
        raised (the fault-free calibration runs).
    faults : bool, optional
        True (default): the fault pulses as built (the spec's amplitudes); False: all off.
    fault_amplitudes : dict of int to ndarray, optional
        Index into ``spec.faults`` -> amplitude vector; the faults not listed are off. Ignored when
        ``faults`` is False.

    Returns
    -------
    dict
        ``{instance: {variable: value}}``, e.g. ``{"agent1_observer": {"J_th": 0.0221}, ...}``.

    Raises
    ------
    KeyError
        ``thresholds`` has no entry for an agent of the network.
    """
    spec = design.spec
    if not faults:
        fault_amplitudes = {}
    params: dict[str, dict[str, float]] = {}
    for a in spec.agents:
        stim = {}
        if getattr(a, "plant", None) is None:
            params[component_name(a.id, "plant")] = {"noise_seed": int(seed)}
        elif a.plant.d is not None:  # the stimulus makes the disturbance of a plant FMU of the user's
            stim["noise_seed"] = int(seed)
        obs = params[component_name(a.id, "observer")] = {"J_th": NO_THRESHOLD if thresholds is None
                                                          else thresholds[a.id]}
        K = getattr(design, "offsets", {}).get(a.id)
        if K is not None:
            obs.update({element("offset_gain", k + 1): float(v) for k, v in enumerate(np.ravel(K))})
        if getattr(design, "slopes", {}).get(a.id):
            obs["threshold_slope"] = float(design.slopes[a.id])
        if a.u_step is not None:
            stim["u_step_time"] = float(a.u_step[0])
            stim.update({element("u_step_amplitude", k + 1): float(v) for k, v in enumerate(a.u_step[1])})
        own = [n for n, f in enumerate(spec.faults) if f.agent == a.id] if fault_amplitudes is not None else []
        for e, n in enumerate(own):
            vector = fault_amplitudes.get(n, np.zeros(a.nf))
            stim.update({element(contract.episode("fault_amplitude", e + 1), k + 1): float(vector[k])
                         for k in range(a.nf)})
        if stim:
            params[component_name(a.id, "stimulus")] = stim
    return params


def read_network(network_dir: str | Path) -> dict:
    """``network_dir/network.json``, checked against the contract and the FMUs in the folder.

    Every problem found is reported (``file: field: problem``, one per line) in one
    :class:`NetworkError`.
    """
    network_dir = Path(network_dir)
    path = network_dir / NETWORK_FILE
    net = read_json(path, NetworkError, "network description (JSON)", "build the FMUs first (masfdi build)")
    if not isinstance(net, dict):
        raise NetworkError(path, "(top level)", "must be a JSON object")
    problems = []

    def problem(field, text):
        problems.append(f"{path}: {field}: {text}")

    if net.get("format") != NETWORK_FORMAT:
        problem("format", f"expected {NETWORK_FORMAT!r}, found {net.get('format')!r}")
    for key in ("step", "stop_time"):
        value = net.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            problem(key, f"must be a positive number of seconds, found {shown(value)}")
    comps = net.get("components")
    names: set[str] = set()
    if not isinstance(comps, list) or not comps:
        problem("components", "missing or empty")
        comps = []
    for k, c in enumerate(comps):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str) or not isinstance(c.get("fmu"), str):
            problem(f"components[{k}]", "needs a 'name' and an 'fmu' (strings)")
            continue
        if c["name"] in names:
            problem(f"components[{k}]", f"duplicate name {c['name']!r}")
        names.add(c["name"])
        if not (network_dir / c["fmu"]).is_file():
            problem(f"components[{k}]", f"FMU file {c['fmu']!r} of {c['name']!r} not found in {network_dir}")
        if "role" in c and c["role"] not in ROLES:
            problem(f"components[{k}].role", f"expected one of {', '.join(ROLES)}, found {shown(c['role'])}")
        agent = c.get("agent")
        if ("role" in c or "agent" in c) and (isinstance(agent, bool) or not isinstance(agent, int) or agent < 1):
            # the agent says which observer reads whom (build_fmus/interface.py): a component with a role needs one
            problem(f"components[{k}].agent", f"must be the agent's id (a whole number >= 1), found {shown(agent)}")
        if not isinstance(c.get("external", False), bool):
            problem(f"components[{k}].external", f"must be true or false, found {shown(c['external'])}")
    connections = net.get("connections")
    if not isinstance(connections, list):
        problem("connections", "missing (a list of {'from': [instance, variable], 'to': [instance, variable]})")
        connections = []
    fed: dict[tuple, int] = {}   # input -> the connection that feeds it: an input takes one value per step
    for k, c in enumerate(connections):
        ends = (c.get("from"), c.get("to")) if isinstance(c, dict) else (None, None)
        if not all(isinstance(e, list) and len(e) == 2 and all(isinstance(x, str) for x in e) for e in ends):
            problem(f"connections[{k}]", "expected {'from': [instance, variable], 'to': [instance, variable]} "
                                         "(names as strings)")
            continue
        (a, av), (b, bv) = ends
        for inst in (a, b):
            if inst not in names:
                problem(f"connections[{k}]", f"{a}.{av} -> {b}.{bv}: no component named {inst!r}")
        first = fed.setdefault((str(b), str(bv)), k)
        if first != k:
            problem(f"connections[{k}]", f"{a}.{av} -> {b}.{bv}: {b}.{bv} is fed by connections[{first}] already; "
                                         "an input takes one connection")
    parameters = net.get("parameters", {})
    if not isinstance(parameters, dict):
        problem("parameters", "must be an object {instance: {variable: value}}")
    else:
        for inst, values in parameters.items():
            if inst not in names:
                problem("parameters", f"no component named {inst!r}")
            elif not isinstance(values, dict):
                problem(f"parameters.{inst}", "must be an object {variable: value}")
            else:
                for var, value in values.items():
                    if not _parameter_value(value):
                        problem(f"parameters.{inst}.{var}", "must be a number, true/false, a string or a list "
                                                            f"of numbers (an array), found {shown(value)}")
    if problems:
        raise NetworkError.collected(problems)
    return net


def _parameter_value(value) -> bool:
    """Whether ``value`` can be a parameter binding at all (its variable's type is checked where the FMU's
    model description is read): a scalar, or a non-empty (nested) list of numbers and booleans."""
    if isinstance(value, list):
        return bool(value) and all(isinstance(v, (bool, int, float, list)) and _parameter_value(v) for v in value)
    return isinstance(value, (bool, int, float, str))


def network_files(network_dir: str | Path) -> dict[str, Path]:
    """The files a command on the network folder ``network_dir`` reads, by the user's name for each
    (network.json and every component's FMU): an output must not replace one of them. Read leniently,
    without a refusal: a damaged network.json is :func:`read_network`'s to refuse, in its own words."""
    network_dir = Path(network_dir)
    files = {f"the network's {NETWORK_FILE}": network_dir / NETWORK_FILE}
    try:
        net = json.loads((network_dir / NETWORK_FILE).read_text(encoding="utf-8-sig"))
    except (OSError, ValueError):
        return files
    comps = net.get("components") if isinstance(net, dict) else None
    for c in comps if isinstance(comps, list) else []:
        if isinstance(c, dict) and isinstance(c.get("fmu"), str) and "\0" not in c["fmu"]:
            files[f"the network's FMU {c['fmu']}"] = network_dir / c["fmu"]
    return files


def dumps_network(network: dict) -> str:
    return json.dumps(network, indent=1) + "\n"


def recorded_outputs(spec) -> int:
    """How many outputs a co-simulation of ``spec`` (with its scenario applied) records per step:
    stimulus u, f; plant y, x; observer xhat, r, J, flag and decision (the FMUs' outputs)."""
    n = {a.id: a.n for a in spec.agents}
    total = 0
    for a in spec.agents:
        nz = a.ny * len(a.neighbors)
        total += a.nu + a.nf + a.ny + a.n + n[a.id] + sum(n[j] for j in a.neighbors) + 3 * nz + 1
    return total


def grid_problem(stop: float, h: float) -> str | None:
    """Why a run of steps ``h`` cannot end at ``stop`` (not a positive whole number of steps, the rule
    of masfdi.runtime.steps_per and of libcosim), naming the nearest stop times that are; or None."""
    if not (math.isfinite(h) and h > 0):
        return f"the step must be a positive number of seconds, got {h!r}"
    if not math.isfinite(stop):
        return f"must be finite, got {stop!r}"
    try:
        steps_per(stop, h, "stop_time")
        return None
    except ValueError:
        pass
    ratio = stop / h
    if ratio < 1:
        return f"{stop:g} s is shorter than one step ({h:g} s)"
    low = math.floor(ratio)
    return (f"{stop:.12g} s is not a whole number of steps of {h:g} s; the nearest that are: "
            f"{low * h:.12g} s and {(low + 1) * h:.12g} s")


def run_steps(stop: float, h: float) -> int:
    """The number of steps of a run to ``stop`` (on the grid: see :func:`grid_problem`)."""
    return int(round(stop / h))


# What a masfdi FMU of each role needs of the communication step h, by parameter (the slaves' and the
# native FMUs' own rules, masfdi.runtime): a duration that must be a whole number of steps, and the
# RMS window that must hold at least one sample. Checked before a run, so that a step the FMUs would
# refuse at their first doStep is refused first, in the user's terms.
_WINDOW_SAMPLES = 10 ** 6  # a window longer than the run is refused above this many samples
_WHOLE_STEPS = {"observer": ("confirm_time",), "plant": ("noise_correlation_time",)}


def step_problems(network: dict, values: dict[str, dict], h: float, stop: float | None = None) -> list[str]:
    """``field: problem`` for every parameter of a masfdi component (not a user's FMU) that the step
    ``h`` (and a run to ``stop``) cannot serve; ``values``: instance -> variable -> value (the FMU's start
    values with the network's and the user's parameters over them)."""
    problems = []
    for comp in network["components"]:
        role = comp.get("role", _role_of(comp["name"]))
        if comp.get("external") or role not in ROLES:
            continue
        mine = values.get(comp["name"], {})
        for name in _WHOLE_STEPS.get(role, ()):
            if name not in mine or (role == "plant" and not mine.get("internal_noise", True)):
                continue
            try:
                steps_per(float(mine[name]), h, name)
            except ValueError as exc:
                problems.append(f"{comp['name']}.{name}: {exc}")
        if role == "observer" and "window" in mine:
            window = float(mine["window"])
            if window_samples(window, h) < 1:
                problems.append(f"{comp['name']}.window: {window:g} s is shorter than one step ({h:g} s)")
            elif stop is not None and window > stop and window_samples(window, h) > _WINDOW_SAMPLES:
                # the FMU holds every sample of the window: memory for samples the run never reaches
                problems.append(f"{comp['name']}.window: {window:g} s is longer than the run ({stop:g} s) and its "
                                f"{window_samples(window, h):.3g} samples would be held for nothing")
    return problems


def record_size_problem(steps: int, columns: int) -> str | None:
    """Why recording ``steps`` rows of ``columns`` outputs would not fit this machine, or None.

    A run holds its record twice (the recorder's table and the results' columns), and calibration
    runs go side by side in worker processes: a run may take a quarter of the physical memory.
    """
    need = 2 * 8 * (steps + 2) * (columns + 1)
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None
    if need <= memory / 4:
        return None
    count = steps if steps < 10 ** 15 else f"{steps:.3g}"   # a stop time of 1e300 s: not 300 digits
    return (f"{count} steps x {columns} outputs need {need / 2**30:.3g} GiB to record, more than a quarter of "
            f"this machine's memory ({memory / 2**30:.3g} GiB)")


def check_run_size(spec) -> None:
    """Refuse a spec (its scenario applied) whose run is too long to record on this machine (stop_time /
    step steps of every output, :func:`record_size_problem`), before any work: ``run`` checks it, and so
    does every design, whose certificates simulate the same run length."""
    sim = spec.simulation
    problem = record_size_problem(run_steps(sim.stop_time, sim.step), recorded_outputs(spec))
    if problem:
        raise SpecError(spec.source, "simulation.stop_time", f"{problem}; shorten the run or raise simulation.step")


def observers_only(network: dict) -> dict:
    """``network`` with its observers only: the stimuli and plants, their connections and parameters
    dropped. What the plants and stimuli fed the observers (each agent's y and u) becomes the
    system's inputs (build_fmus/interface.py)."""
    kept = [c for c in network["components"] if c.get("role", _role_of(c["name"])) == "observer"]
    names = {c["name"] for c in kept}
    return {**network, "components": kept,
            "connections": [c for c in network["connections"] if c["from"][0] in names and c["to"][0] in names],
            "parameters": {k: v for k, v in network.get("parameters", {}).items() if k in names}}


def _role_of(name: str) -> str | None:
    match = re.match(r"^agent\d+_(stimulus|plant|observer)$", name)
    return match.group(1) if match else None
