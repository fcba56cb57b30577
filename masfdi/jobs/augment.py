"""``masfdi augment SYSTEM.ssp --out DIR``: the user's own system (an SSP archive of their plant FMUs,
controllers and wiring) in, the same system with masfdi's fault detection and isolation out.

A short TOML beside the archive (``SYSTEM.toml``, or ``--config``) names the components that are the
agents' plants and the neighbour graph, and lists the faults to run::

    [[agents]]
    id = 1
    component = "plant1"      # the SSP component that is agent 1's plant
    neighbors = [2, 3, 4]
    # u = ["u[1]"]            # its control inputs; default: its inputs that a connection feeds
    # y = ["y[1]", "y[2]"]    # its measured outputs; default: its output connectors, in the SSP's order
    # model = "identify"      # or "linearize"; default: linearize where the FMU has model exchange, else identify
    # order = 2               # identify only: the model's number of states (default: from the singular values)
    # A = [[-5.0, 0.05], [0.0, -13.0]]   # or the model by hand (A, B, C, optionally x0), in the plant's own basis
    # B = [[1.0], [0.0]]
    # C = [[3.0, 0.0], [0.01, 0.1]]

    [[faults]]                # actuator faults: added to the control input on its way to the plant
    agent = 1
    amplitude = -0.25
    start = 3.0
    stop = 5.0

    [[faults]]                # sensor faults: added to the measured outputs on their way to their readers
    agent = 2
    kind = "sensor"
    amplitude = 0.3           # every output, or one value per output
    start = 6.0
    stop = 8.0

``[simulation]`` (step, stop_time: default the archive's DefaultExperiment), ``[evaluation]``,
``[design]`` and ``[disturbance]`` (the design's noise model; no noise is added to the user's system)
are the spec's sections (docs/spec.md).

What it does, in order: unpack the archive (masfdi.build_fmus.ssp.network_from_ssp: components,
connections, parameter bindings); each agent's model from its plant FMU with its bindings as start
values: linearised (masfdi.plants.linearize) where the FMU has model exchange, else identified by
experiments on its co-simulation interface at the system's step (masfdi.plants.identify: the order
and the held-out error said on the console and in report.json); the plant check of that FMU against
it (masfdi.plants.check); the design (masfdi.design); the observers, thresholds
baked in, and one fault-injection FMU per agent (fmus/masfdi_injector.py) on the wire from whatever
feeds the plant's control input (the user's controller) to the plant; calibration of the thresholds
on the user's whole system fault-free, controllers in the loop and bindings applied, run twice (as
delivered, and with the injectors in place at zero fault: the injector adds one communication step
between controller and plant, so both loops are covered); one run with every listed fault; the
evaluation (masfdi.evaluation.isolation) from the observers' per-step decisions. The observers are
fed the u the plant really receives (the injector's ``u_pass``: the controller's output, with the
injector's step, without the fault).

Sensor faults: with any listed, every agent also gets a sensor injector (the same FMU, its channels
``[y; u]``) that passes the plant's y plus the sensor fault, and the u the plant receives, on one
communication step later. The user's components that read y read it through it where the agent has
sensor faults (one step added in that loop), and every observer reads every member's y and u through
them: both one step late together, so the observer's update with (u_(k-1), y_(k-1)) at t_k is exact
and its estimate and decisions are one step (h) late. The spec's fault channels: the sensor preset
(B_f = 0, D_f = I) with sensor faults only, [B, 0] and [0, I] with both kinds. The plant check runs
on the actuator form (the user's plant takes u only).

What it writes: ``system.ssp`` (the user's archive, every member and every element of its
SystemStructure.ssd kept, with the observer FMUs (and, with ``--injectors``, the injectors) added and
wired, and a system connector for every decision, J and flag), ``observers.fmu`` (the observers as
one FMU, as ``masfdi fmu --observers-only`` makes it, when FMU Manipulation Toolbox is installed),
``report.json`` and ``report.html``.
"""
from __future__ import annotations

import json
import re
import shutil
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable
from xml.etree import ElementTree as ET

import numpy as np

from masfdi.errors import AugmentError, InputError, SpecError, shown
from masfdi.files import atomic_write, read_text, scratch_folder, write_json, zip_bytes
from masfdi.network import NETWORK_FILE, NETWORK_FORMAT, dumps_network, signal_key
from masfdi.build_fmus.builder import build_network, write_injector
from masfdi.build_fmus.ssp import NS, SSD_NAME, check_ssp, network_from_ssp
from masfdi.model.spec import _Reader, parse_spec
from masfdi.design.synthesis import design_network
from masfdi.evaluation import thresholds as th
from masfdi.evaluation.isolation import ISOLATION_RULE, armed_maxima, evaluate
from masfdi.orchestrator.master import run_network
from masfdi.plants.linearize import linearize
from masfdi.jobs.workflow import check_plants

AUGMENT_OUTPUTS = ("system.ssp", "observers.fmu", "report.json", "report.html")
CONFIG_KEYS = {"simulation", "evaluation", "design", "disturbance", "agents", "faults", "name"}
AGENT_KEYS = {"id", "component", "neighbors", "u", "y", "Bd", "Dd", "model", "order", "A", "B", "C", "x0"}
MODELS = ("linearize", "identify")
GIVEN = ("A", "B", "C")   # an agent's model given by hand, in its plant's own state basis
FAULT_KEYS = {"agent", "amplitude", "start", "stop", "kind"}
FAULT_KINDS = ("actuator", "sensor")
# What the engines that are not masfdi's do with an FMI 3.0 array (measured with ecospy 0.7.2, libcosimpy 0.0.6)
ENGINE_NOTES = {
    "fmi3": ("Ecos 0.7.2 refuses the archive ('No such real property: <component>::y[1]': it addresses an FMI 3.0 array "
             "variable as one scalar, so no element of one can be connected), libcosim 0.0.6 takes FMI 2.0 FMUs only, "
             "and FMU Manipulation Toolbox 2.0 links whole variables ('Cannot link y[1] -> u[1]: Port "
             "'plant1.fmu/y[1]' does not exist'), so masfdi fmu refuses the archive: a system with FMI 3.0 "
             "components runs in masfdi's master (masfdi cosim system.ssp)"),
    "fmi2": {"ecos": "runs system.ssp written with --no-interface (Ecos 0.7.2 refuses a connection to a system "
                     "connector: 'No element named'); tell it the parameter set of your bindings, masfdi's "
                     "components have none (their values are their start values)",
             "libcosim": "runs system.ssp (masfdi cosim system.ssp --engine libcosim)",
             "FMU Manipulation Toolbox": "masfdi fmu system.ssp packs the whole system into one FMI 2.0 FMU (an FMU "
                                         "Container of FMU Manipulation Toolbox 2.0) with the master's decisions"},
}


def _ssd(ssp: Path) -> ET.Element:
    with zipfile.ZipFile(ssp) as zf:
        return ET.fromstring(zf.read(SSD_NAME))


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


# --------------------------------------------------------------------------- the TOML beside the archive


def read_config(path: Path, ssp: Path) -> dict:
    """The augment TOML, checked: the agents' components exist in ``ssp``; one ``file: field: problem``
    line per problem, all of them at once."""
    text = read_text(path, AugmentError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise AugmentError(path, "(file)", f"not valid TOML: {exc}") from None
    problems = [f"{path}: {k}: unknown key (expected one of {', '.join(sorted(CONFIG_KEYS))})"
                for k in data if k not in CONFIG_KEYS]
    system = _ssd(ssp).find(_q("ssd", "System"))
    components = {c.get("name"): c for c in system.iterfind(f"{_q('ssd', 'Elements')}/{_q('ssd', 'Component')}")}
    agents = data.get("agents")
    if not isinstance(agents, list) or not agents:
        problems.append(f"{path}: agents: missing: name each agent's plant component ([[agents]] id, component, neighbors)")
        agents = []
    seen = set()
    for k, a in enumerate(agents):
        where = f"{path}: agents[{k}]"
        if not isinstance(a, dict):
            problems.append(f"{where}: must be a table")
            continue
        problems += [f"{where}.{key}: unknown key (expected one of {', '.join(sorted(AGENT_KEYS))})"
                     for key in a if key not in AGENT_KEYS]
        comp = a.get("component")
        if not isinstance(comp, str):
            problems.append(f"{where}.component: missing: the name of the SSP component that is this agent's plant")
        elif comp not in components:
            problems.append(f"{where}.component: {shown(comp)} is no component of {ssp.name} "
                            f"(it has: {', '.join(components)})")
        elif comp in seen:
            problems.append(f"{where}.component: {shown(comp)} is the plant of another agent already")
        seen.add(comp)
        if "model" in a and a["model"] not in MODELS:
            problems.append(f"{where}.model: {shown(a['model'])}: expected \"linearize\" (the plant's model exchange "
                            "interface) or \"identify\" (experiments on its co-simulation interface); default: "
                            "linearize where the FMU has model exchange, else identify")
        given = [key for key in GIVEN if key in a]
        if given:
            if len(given) < len(GIVEN):
                problems.append(f"{where}.{next(k for k in GIVEN if k not in a)}: missing: a model given by hand "
                                "takes A, B and C together")
            if "model" in a or "order" in a:
                problems.append(f"{where}.{'model' if 'model' in a else 'order'}: the agent's A, B, C are its model; "
                                "leave model and order out, or leave out the matrices")
            reader = _Reader(str(path), a, f"agents[{k}]", set(a))   # the spec's own matrix check, its words
            for key in given:
                try:
                    reader.matrix(key)
                except SpecError as exc:
                    problems += exc.problems
        elif "x0" in a:
            problems.append(f"{where}.x0: only meaningful with A, B, C given by hand (a linearised or identified "
                            "model takes its own)")
        if "order" in a:
            if not (isinstance(a["order"], int) and not isinstance(a["order"], bool) and a["order"] >= 1):
                problems.append(f"{where}.order: {shown(a['order'])}: must be a whole number >= 1 (the identified "
                                "model's number of states)")
            elif a.get("model") == "linearize":
                problems.append(f"{where}.order: only meaningful with model = \"identify\" (a linearised model has "
                                "the FMU's states)")
        for key in ("u", "y"):
            if key in a and not (isinstance(a[key], list) and a[key] and all(isinstance(v, str) for v in a[key])):
                problems.append(f"{where}.{key}: must be a non-empty list of connector names")
    for k, f in enumerate(data.get("faults", [])):
        where = f"{path}: faults[{k}]"
        problems += [f"{where}.{key}: unknown key (expected one of {', '.join(sorted(FAULT_KEYS))})"
                     for key in f if key not in FAULT_KEYS]
        if f.get("kind", "actuator") not in FAULT_KINDS:
            problems.append(f"{where}.kind: {shown(f.get('kind'))}: expected \"actuator\" (added to the control "
                            "input on its way to the plant) or \"sensor\" (added to the measured output on its way "
                            "to the controller and the observers)")
    if problems:
        raise AugmentError.collected(problems)
    return data


def _connectors(component: ET.Element, kind: str) -> list[str]:
    return [c.get("name") for c in component.iterfind(f"{_q('ssd', 'Connectors')}/{_q('ssd', 'Connector')}")
            if c.get("kind") == kind]


def _wiring(config: dict, path: Path, ssp: Path, network: dict) -> dict[int, dict]:
    """Per agent: its plant component, its u and y connectors, and what feeds each u (``(component,
    connector)`` of the connection into it)."""
    system = _ssd(ssp).find(_q("ssd", "System"))
    components = {c.get("name"): c for c in system.iterfind(f"{_q('ssd', 'Elements')}/{_q('ssd', 'Component')}")}
    feeds = {tuple(c["to"]): tuple(c["from"]) for c in network["connections"]}
    out, problems = {}, []
    for k, a in enumerate(config["agents"]):
        comp = a["component"]
        where = f"{path}: agents[{k}]"
        u = a.get("u") or [name for name in _connectors(components[comp], "input") if (comp, name) in feeds]
        y = a.get("y") or _connectors(components[comp], "output")
        if not u:
            problems.append(f"{where}.u: {comp} has no input that a connection feeds: name its control inputs (u = [...])")
        if not y:
            problems.append(f"{where}.y: {comp} declares no output connector: name its measured outputs (y = [...])")
        unfed = [name for name in u if (comp, name) not in feeds]
        if unfed:
            problems.append(f"{where}.u: {', '.join(unfed)} of {comp}: no connection feeds it, so there is no control "
                            "input to take the fault and to give the observers")
        out[int(a.get("id", k + 1))] = {"component": comp, "u": list(u), "y": list(y),
                                        "sources": [feeds.get((comp, name)) for name in u]}
    if problems:
        raise AugmentError.collected(problems)
    return out


def _check_faults(config: dict, path: Path, wiring: dict) -> None:
    """Each fault names an agent, and an amplitude list has one entry per control input (actuator) or
    measured output (sensor) of it: before any work."""
    problems = []
    for k, f in enumerate(config.get("faults", [])):
        where = f"{path}: faults[{k}]"
        if f.get("agent") not in wiring:
            problems.append(f"{where}.agent: {shown(f.get('agent'))} is no agent of {path.name} "
                            f"(it has: {', '.join(map(str, wiring))})")
            continue
        sensor = f.get("kind", "actuator") == "sensor"
        want = len(wiring[f["agent"]]["y" if sensor else "u"])
        amp = f.get("amplitude")
        if isinstance(amp, list) and len(amp) != want:
            problems.append(f"{where}.amplitude: has {len(amp)} entries but agent {f['agent']} has {want} "
                            + ("measured outputs" if sensor else "control inputs") + " (or give one number for all)")
    if problems:
        raise AugmentError.collected(problems)


# --------------------------------------------------------------------------- the model and the design

@dataclass
class AgentModel:
    """An agent's matrices as augment took them: from its plant FMU (linearised or identified) or from the TOML."""
    matrices: dict
    x0: np.ndarray
    method: str
    fmi: int
    taken: str                       # "linearize", "identify" or "given"
    identification: dict | None = None


def _given(fmu: Path, w: dict, table: dict, where: str, log, agent: int) -> AgentModel:
    """Agent ``agent``'s model as the augment TOML gives it (A, B, C, optionally x0), its sizes checked against
    the plant's wiring."""
    from masfdi.orchestrator.fmi import DescriptionError, describe

    A, B, C = (np.array(table[k], dtype=float) for k in GIVEN)   # read_config checked them as matrices
    n, nu, ny = A.shape[0], len(w["u"]), len(w["y"])
    x0 = np.array(table.get("x0", [0.0] * n), dtype=float) if isinstance(table.get("x0", []), list) else None
    problems = []
    if A.shape != (n, n):
        problems.append(f"{where}.A: is {A.shape[0]} x {A.shape[1]}: must be square")
    if B.shape != (n, nu):
        problems.append(f"{where}.B: is {B.shape[0]} x {B.shape[1]}: must be {n} x {nu} (A's states x the plant's "
                        f"control inputs {', '.join(w['u'])})")
    if C.shape != (ny, n):
        problems.append(f"{where}.C: is {C.shape[0]} x {C.shape[1]}: must be {ny} x {n} (the plant's measured "
                        f"outputs {', '.join(w['y'])} x A's states)")
    if x0 is None or x0.shape != (n,) or not np.isfinite(x0).all():
        problems.append(f"{where}.x0: must be a list of {n} numbers (the plant's state at the start, in the basis of A)")
    if problems:
        raise AugmentError.collected(problems)
    try:
        fmi = describe(fmu).fmi
    except DescriptionError as exc:
        raise AugmentError.collected([f"{where}.component: {w['component']}: {exc}"]) from None
    log(f"agent {agent}: {w['component']}: model given by hand, {n} states, u = {', '.join(w['u'])}, "
        f"y = {', '.join(w['y'])}")
    return AgentModel({"A": A, "B": B, "C": C}, x0, "given in the augment TOML", fmi, "given")


def _model(fmu: Path, w: dict, start: dict, how: str | None, step: float, stop_time: float, where: str, log,
           agent: int, order: int | None = None) -> AgentModel:
    """Agent ``agent``'s model from its plant FMU: linearised where the FMU has model exchange (or ``how`` says
    so), else identified from experiments on it at the system's step, of the ``order`` given or the one the
    singular values show."""
    from masfdi.orchestrator.fmi import DescriptionError, describe
    from masfdi.plants.identify import DURATION, identify

    if how is None:
        try:
            how = "identify" if describe(fmu).me is None else "linearize"
        except DescriptionError:
            how = "linearize"   # linearize says what is wrong with the FMU, in one line
    if how == "linearize" and order is not None:
        raise AugmentError.collected([f"{where.rsplit('.', 1)[0]}.order: only meaningful for a model identified from "
                                      f"experiments; {w['component']} is linearised (it has model exchange: give "
                                      "model = \"identify\" to identify it anyway)"])
    try:
        if how == "linearize":
            lin = linearize(fmu, u=w["u"], y=w["y"], start=start)
            log(f"agent {agent}: {w['component']} linearised ({lin.method}): {lin.matrices['A'].shape[0]} states, "
                f"u = {', '.join(w['u'])}, y = {', '.join(w['y'])}")
            return AgentModel(lin.matrices, lin.x, lin.method, lin.fmi, how)
        duration = min(DURATION, stop_time)
        idn = identify(fmu, u=w["u"], y=w["y"], start=start, step=step, duration=duration, order=order)
    except InputError as exc:   # said of the agent's component, and without the advice meant for a spec
        raise AugmentError.collected([f"{where}: {w['component']}: "
                                      f"{re.split('; (?:give the agent|take a model|take its matrices)', line.split(': ', 2)[-1])[0]}"
                                      + ('; give model = "identify" (or leave model out) to take it from experiments '
                                         'on the FMU' if "model-exchange" in line else "")
                                      + ('; give model = "linearize" (or leave model out) to take it from its model '
                                         'exchange interface' if "co-simulation interface" in line else "")
                                      + (f" (experiments of {duration:g} s, the shorter of {DURATION:g} s and the "
                                         f"system's stop time, at its step)" if exc.source.startswith("--") else "")
                                      for line in exc.problems]) from None
    log(f"agent {agent}: {w['component']} identified (FMI {idn.fmi}.0, co-simulation): order {idn.order}, "
        f"u = {', '.join(w['u'])}, y = {', '.join(w['y'])}; {idn.method}; {idn.summary()}")
    for note in idn.notes:
        log(f"agent {agent}: note: {note}")
    return AgentModel(idn.matrices, idn.x0, idn.method, idn.fmi, how, idn.to_json())


def _spec(config: dict, path: Path, wiring: dict, network: dict, folder: Path, log) -> tuple:
    """The masfdi spec of the system: each agent's matrices from its plant FMU (with the archive's bindings:
    linearised, or identified from experiments on a co-simulation-only FMU), its neighbours, the faults,
    the sections of the TOML."""
    models = {}
    for k, (i, w) in enumerate(wiring.items()):
        comp = next(c for c in network["components"] if c["name"] == w["component"])
        table = config["agents"][k]
        if "A" in table:
            models[i] = _given(folder / comp["fmu"], w, table, f"{path}: agents[{k}]", log, i)
            continue
        models[i] = _model(folder / comp["fmu"], w, network["parameters"].get(w["component"], {}),
                           table.get("model"), network["step"], network["stop_time"],
                           f"{path}: agents[{k}].component", log, i, table.get("order"))
    comp_fmu = {i: next(c["fmu"] for c in network["components"] if c["name"] == w["component"])
                for i, w in wiring.items()}
    data = {k: v for k, v in config.items() if k in ("name", "evaluation", "design", "disturbance")}
    data.setdefault("name", path.stem)
    data["simulation"] = {"step": network["step"], "stop_time": network["stop_time"], "seed": 1,
                          **config.get("simulation", {})}
    agents = []
    for k, a in enumerate(config["agents"]):
        i = int(a.get("id", k + 1))
        m = models[i].matrices
        ny, nu = m["C"].shape[0], m["B"].shape[1]
        agents.append({"id": i, "neighbors": a.get("neighbors", []), "A": m["A"].tolist(), "B": m["B"].tolist(),
                       "C": m["C"].tolist(), "Bf": m["B"].tolist(),
                       # the design's noise model: by default, noise enters as the control input does
                       "Bd": a.get("Bd", m["B"].tolist()), "Df": np.zeros((ny, nu)).tolist(),
                       "Dd": a.get("Dd", np.zeros((ny, np.array(a.get("Bd", m["B"])).shape[1])).tolist()),
                       "x0": models[i].x0.tolist(), "u": [0.0] * nu,
                       # the plant check drives this FMU, with the archive's bindings, against the model
                       "plant": {"fmu": str((folder / comp_fmu[i]).resolve()), "u": wiring[i]["u"],
                                 "y": wiring[i]["y"], "start": network["parameters"].get(wiring[i]["component"], {})}})
    data["agents"] = agents
    faults = config.get("faults", [])
    kinds = {f.get("kind", "actuator") for f in faults}
    scenario = "sensor" if kinds == {"sensor"} else "as-given" if len(kinds) > 1 else "actuator"

    def spec_of(scenario, kept):
        data["faults"] = [{"agent": f["agent"], "kind": f.get("kind", "actuator"), "amplitude": f["amplitude"],
                           "start": f["start"], "stop": f["stop"]} for f in faults if f.get("kind", "actuator") in kept]
        return parse_spec(data, str(path)).for_scenario(scenario)

    # the plant check drives the user's plant through u alone: the actuator form of the spec says it
    checked = spec_of("actuator", ("actuator",))
    if scenario == "actuator":
        return checked, checked, models
    if scenario == "sensor":
        return spec_of("sensor", ("sensor",)), checked, models
    # both kinds: fault channels [u; y], the actuator faults entering as u does, the sensor faults on y
    for a in agents:
        n, nu, ny = len(a["A"]), len(a["B"][0]), len(a["C"])
        a["Bf"] = np.hstack([np.array(a["B"]), np.zeros((n, ny))]).tolist()
        a["Df"] = np.hstack([np.zeros((ny, nu)), np.eye(ny)]).tolist()
    sizes = {a["id"]: (len(a["B"][0]), len(a["C"])) for a in agents}
    widened = []
    for f in faults:   # their lengths checked by _check_faults
        nu, ny = sizes[f["agent"]]
        kind = f.get("kind", "actuator")
        amp = list(f["amplitude"]) if isinstance(f["amplitude"], list) else [f["amplitude"]] * (nu if kind == "actuator" else ny)
        widened.append(dict(f, amplitude=amp + [0.0] * ny if kind == "actuator" else [0.0] * nu + amp))
    faults = widened
    return spec_of("as-given", FAULT_KINDS), checked, models


def _pulses(spec, i: int, kind: str) -> list[dict]:
    """The fault episodes of agent ``i`` of ``kind`` as its injector takes them: the amplitude on the
    injector's channels (actuator: u; sensor: y, then u at zero)."""
    a = spec.agent(i)
    out = []
    for f in spec.faults:
        if f.agent == i and f.kind == kind:
            v = f.vector(a.nf)
            if spec.scenario == "as-given":   # fault channels [u; y]
                v = v[:a.nu] if kind == "actuator" else v[a.nu:]
            out.append({"start": f.start, "stop": f.stop,
                        "amplitude": v.tolist() + ([0.0] * a.nu if kind == "sensor" else [])})
    return out


# --------------------------------------------------------------------------- the augmented network

def _network(system: dict, wiring: dict, design, observers: dict, injectors: bool,
             sensors: dict[int, bool] | None = None) -> dict:
    """The user's network with the observers (and the injectors) added and wired. ``sensors`` (with the
    injectors): per agent, whether it has sensor faults; every agent then gets a sensor injector through
    which the observers read its y and u one step late, and the user's readers of its y read them through
    it where the agent has sensor faults."""
    components = [dict(c, external=True) for c in system["components"]] + list(observers["components"])
    connections = [c for c in system["connections"]]
    members = {a.model.agent: a.model for a in design.agents}
    sensors = sensors if injectors else None
    if injectors:
        cut = {(w["component"], name) for w in wiring.values() for name in w["u"]}
        connections = [c for c in connections if tuple(c["to"]) not in cut]
    rerouted = {}
    if sensors is not None:
        faulty_y = {(w["component"], name): (i, k) for i, w in wiring.items() if sensors[i] for k, name in enumerate(w["y"])}
        for c in connections:
            if tuple(c["from"]) in faulty_y:
                rerouted.setdefault(faulty_y[tuple(c["from"])][0], []).append((faulty_y[tuple(c["from"])][1], c["to"]))
        connections = [c for c in connections if tuple(c["from"]) not in faulty_y]
    for i, w in wiring.items():
        readers = [j for j, m in members.items() if i in m.members]
        ny, sen = len(w["y"]), f"agent{i}_sensor"
        if injectors:
            components.append({"name": f"agent{i}_injector", "fmu": f"agent{i}_injector.fmu"})
        if sensors is not None:
            components.append({"name": sen, "fmu": f"{sen}.fmu"})
        for k, (name, source) in enumerate(zip(w["u"], w["sources"])):
            u_for_observers = list(source)
            if injectors:
                inj = f"agent{i}_injector"
                connections.append({"from": list(source), "to": [inj, f"u_in[{k + 1}]"]})
                connections.append({"from": [inj, f"u_out[{k + 1}]"], "to": [w["component"], name]})
                u_for_observers = [inj, f"u_pass[{k + 1}]"]
            if sensors is not None:
                connections.append({"from": u_for_observers, "to": [sen, f"u_in[{ny + k + 1}]"]})
                u_for_observers = [sen, f"u_out[{ny + k + 1}]"]
            for j in readers:
                connections.append({"from": u_for_observers, "to": [f"agent{j}_observer", f"u{i}[{k + 1}]"]})
        for k, name in enumerate(w["y"]):
            y_for_observers = [w["component"], name]
            if sensors is not None:
                connections.append({"from": [w["component"], name], "to": [sen, f"u_in[{k + 1}]"]})
                y_for_observers = [sen, f"u_out[{k + 1}]"]
            for j in readers:
                connections.append({"from": y_for_observers, "to": [f"agent{j}_observer", f"y{i}[{k + 1}]"]})
        for k, to in rerouted.get(i, []):
            connections.append({"from": [sen, f"u_out[{k + 1}]"], "to": to})
    connections += observers["connections"]
    return {"format": NETWORK_FORMAT, "scenario": "actuator", "step": system["step"], "stop_time": system["stop_time"],
            "components": components, "connections": connections,
            "parameters": {**system.get("parameters", {}), **observers.get("parameters", {})}}


def _write_network(folder: Path, network: dict, files: dict[str, Path]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, src in files.items():
        shutil.copyfile(src, folder / name)
    (folder / NETWORK_FILE).write_text(dumps_network(network), encoding="utf-8")
    return folder


def _record(design) -> list[str]:
    return [signal_key(f"agent{a.model.agent}_observer", f"{v}[{k + 1}]") for a in design.agents
            for v in ("J", "flag") for k in range(a.model.nz)] + \
           [signal_key(f"agent{a.model.agent}_observer", "decision") for a in design.agents]


def calibration_seeds(seed: int, count: int) -> list[int]:
    """The disturbance seeds of the fault-free runs: never the fault run's own."""
    return [seed + 1 + k for k in range(count)]


def _calibration_parameters(spec, ids, seed: int, sensors: bool = False) -> dict:
    out = {}
    for i in ids:
        episodes = _pulses(spec, i, "actuator")
        nu = spec.agent(i).nu
        out[f"agent{i}_injector"] = {"noise_seed": int(seed), **{f"fault_amplitude_{e + 1}[{k + 1}]": 0.0
                                                                for e in range(len(episodes)) for k in range(nu)}}
        if sensors:
            out[f"agent{i}_sensor"] = {f"fault_amplitude_{e + 1}[{k + 1}]": 0.0
                                       for e, ep in enumerate(_pulses(spec, i, "sensor")) for k in range(len(ep["amplitude"]))}
    return out


# --------------------------------------------------------------------------- the archive

def _augmented_ssp(ssp: Path, out: Path, added: list[dict], connections: list[dict], files: dict[str, Path],
                   system_outputs: list[tuple[str, str, str, str]]) -> Path:
    """``ssp`` with the components ``added`` ({"name", "fmu", "connectors": [(name, kind, type)]}), the
    ``connections`` between components and the system's output connectors ``system_outputs``
    ((connector, type, component, variable)) added to its SystemStructure.ssd; every other member of
    the archive and every element of its SSD as they were."""
    for p, uri in NS.items():
        ET.register_namespace(p, uri)
    with zipfile.ZipFile(ssp) as zf:
        members = {name: zf.read(name) for name in zf.namelist()}
    root = ET.fromstring(members[SSD_NAME])
    system = root.find(_q("ssd", "System"))
    elements = system.find(_q("ssd", "Elements"))
    taken = set(members)
    for comp in added:
        source = f"resources/{comp['fmu']}"
        if source in taken:
            raise AugmentError(ssp, source, "the archive has a member of that name already (masfdi's "
                               "observers and injectors are resources/agent<i>_<role>.fmu)")
        el = ET.SubElement(elements, _q("ssd", "Component"),
                           {"name": comp["name"], "type": "application/x-fmu-sharedlibrary", "source": source})
        conns = ET.SubElement(el, _q("ssd", "Connectors"))
        for name, kind, vtype in comp["connectors"]:
            c = ET.SubElement(conns, _q("ssd", "Connector"), {"name": name, "kind": kind})
            ET.SubElement(c, _q("ssc", vtype))
        members[source] = files[comp["fmu"]].read_bytes()
    connectors = system.find(_q("ssd", "Connectors"))
    if connectors is None and system_outputs:
        connectors = ET.Element(_q("ssd", "Connectors"))
        system.insert(0, connectors)
    for name, vtype, _comp, _var in system_outputs:
        c = ET.SubElement(connectors, _q("ssd", "Connector"), {"name": name, "kind": "output"})
        ET.SubElement(c, _q("ssc", vtype))
    wires = system.find(_q("ssd", "Connections"))
    if wires is None:
        wires = ET.SubElement(system, _q("ssd", "Connections"))
    kept = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector")): c
            for c in wires}
    for key, c in kept.items():   # a wire an injector now sits on: controller -> injector -> plant
        if key[2] is not None and not any([key[2], key[3]] == w["to"] and [key[0], key[1]] == w["from"]
                                          for w in connections):
            if any([key[2], key[3]] == w["to"] for w in connections):
                wires.remove(c)
    for c in connections:
        key = (c["from"][0], c["from"][1], c["to"][0], c["to"][1])
        if key not in kept:
            ET.SubElement(wires, _q("ssd", "Connection"), dict(zip(("startElement", "startConnector", "endElement",
                                                                     "endConnector"), key)))
    for name, _vtype, comp, var in system_outputs:
        ET.SubElement(wires, _q("ssd", "Connection"), {"startElement": comp, "startConnector": var, "endConnector": name})
    ET.indent(root, space="  ")
    members[SSD_NAME] = ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"
    atomic_write(out, zip_bytes(sorted(members.items(), key=lambda kv: (kv[0] != SSD_NAME, kv[0]))))
    return out


def _connectors_of(fmu: Path) -> list[tuple[str, str, str]]:
    from fmpy import read_model_description

    md = read_model_description(str(fmu), validate=False)
    return [(v.name, v.causality, v.type) for v in md.modelVariables if v.causality in ("input", "output")]


# --------------------------------------------------------------------------- the job

def augment(ssp, out_dir, *, config=None, injectors: bool = False, backend: str = "pythonfmu", seeds: int = 3,
            interface: bool = True, log: Callable[[str], None] = print) -> dict:
    """Augment the user's system ``ssp`` with FDI into ``out_dir``; returns report.json's content."""
    ssp, out_dir = Path(ssp), Path(out_dir)
    config_path = Path(config) if config is not None else ssp.with_suffix(".toml")
    if not ssp.is_file():
        raise AugmentError(ssp, "(file)", "not found")
    problems = check_ssp(ssp)
    if problems:
        raise AugmentError.collected(problems)
    if not config_path.is_file():
        raise AugmentError(config_path, "(file)", f"not found: masfdi augment reads the agents' plant components and "
                           f"the neighbour graph from it (or give --config)")
    cfg = read_config(config_path, ssp)
    work = scratch_folder("augment")
    try:
        sys_dir = network_from_ssp(ssp, work / "system")
        system = json.loads((sys_dir / NETWORK_FILE).read_text(encoding="utf-8"))
        if "simulation" in cfg:
            system["step"] = float(cfg["simulation"].get("step", system["step"]))
            system["stop_time"] = float(cfg["simulation"].get("stop_time", system["stop_time"]))
        wiring = _wiring(cfg, config_path, ssp, system)
        _check_faults(cfg, config_path, wiring)
        taken = {c["name"] for c in system["components"]}
        clash = sorted(taken & {f"agent{i}_{r}" for i in wiring for r in ("observer", "injector", "sensor")})
        if clash:
            raise AugmentError(ssp, "ssd:Component", f"{', '.join(clash)}: names masfdi gives its own components")
        spec, checked, models = _spec(cfg, config_path, wiring, system, sys_dir, log)
        plants, checks = check_plants(checked, log)
        for i, c in checks.items():
            log(f"agent {i}: plant check {c.verdict}: largest relative mismatch {c.largest_mismatch:.3g} "
                f"(tolerance {c.tolerance:g})")
        design = design_network(spec)
        dms = [a.model for a in design.agents]
        gains = {a.model.agent: a.L for a in design.agents}
        h, t_skip = spec.simulation.step, spec.evaluation.t_skip
        user_files = {c["fmu"]: sys_dir / c["fmu"] for c in system["components"]}

        def observers(thresholds):
            folder = build_network(design, work / "observers", backend=backend, observers_only=True, thresholds=thresholds,
                                   plants=plants)
            net = json.loads((folder / NETWORK_FILE).read_text(encoding="utf-8"))
            return net, {c["fmu"]: folder / c["fmu"] for c in net["components"]}

        injector_files = {}
        # with sensor faults, per agent: does it have any (its y readers then read through its sensor injector)
        sensors = {i: bool(_pulses(spec, i, "sensor")) for i in wiring} if any(f.kind == "sensor" for f in spec.faults) else None
        for i in wiring:
            injector_files[f"agent{i}_injector.fmu"] = write_injector(
                i, spec.agent(i).nu, _pulses(spec, i, "actuator"), work / f"agent{i}_injector.fmu", step=h,
                stop_time=spec.simulation.stop_time,
                noise={"power": spec.disturbance.power, "correlation_time": spec.disturbance.correlation_time,
                       "seed": spec.simulation.seed})
            if sensors is not None:   # no disturbance of its own: the design's noise enters as u does
                a = spec.agent(i)
                injector_files[f"agent{i}_sensor.fmu"] = write_injector(
                    i, a.ny + a.nu, _pulses(spec, i, "sensor"), work / f"agent{i}_sensor.fmu", step=h,
                    stop_time=spec.simulation.stop_time, outputs=a.ny,
                    noise={"power": 0.0, "correlation_time": spec.disturbance.correlation_time, "seed": 0})

        # calibration: the system as delivered, then with the injectors in place at zero fault, one run per seed
        obs_net, obs_files = observers(None)
        record = _record(design)
        maxima = {}
        runs = [None] + calibration_seeds(spec.simulation.seed, seeds)
        for seed in runs:
            form = seed is not None
            net = _network(system, wiring, design, obs_net, form, sensors)
            folder = _write_network(work / f"calibration-{seed}", net,
                                    {**user_files, **obs_files, **(injector_files if form else {})})
            res = run_network(folder, record=record, parameters=_calibration_parameters(spec, wiring, seed, sensors is not None)
                              if form else None)
            for i, v in armed_maxima(res, dms, t_skip, h).items():
                maxima.setdefault(i, []).append(v)
        maxima = {i: np.array(v) for i, v in maxima.items()}
        choices = {i: th.choose(m, "margin", margin=spec.evaluation.threshold_margin) for i, m in maxima.items()}
        thresholds = {i: c.threshold for i, c in choices.items()}
        log("thresholds: " + ", ".join(f"J_th,{i} = {v:.4g}" for i, v in thresholds.items()))

        # the fault run, thresholds baked into the observers
        obs_net, obs_files = observers(thresholds)
        net = _network(system, wiring, design, obs_net, True, sensors)
        folder = _write_network(work / "faults", net, {**user_files, **obs_files, **injector_files})
        res = run_network(folder, record=record)
        evaluation = evaluate(res, spec, dms, gains, thresholds)

        report = _report(spec, wiring, models, maxima, thresholds, evaluation, ssp, injectors, runs, sensors)
        sources = {c.get("name"): c.get("source") for c in _ssd(ssp).iter(_q("ssd", "Component"))}
        for i, c in checks.items():   # the FMU as the archive names it, not masfdi's unpacked copy
            report["agents"][str(i)]["plant_check"] = dict(c.to_json(), fmu=f"{ssp.name}: {sources[wiring[i]['component']]}")
        out_dir.mkdir(parents=True, exist_ok=True)
        delivered = _network(system, wiring, design, obs_net, injectors, sensors)
        added = [{"name": c["name"], "fmu": c["fmu"], "connectors": _connectors_of(files[c["fmu"]])}
                 for files in ({**obs_files, **injector_files},)
                 for c in delivered["components"] if not c.get("external")]
        outputs = [(f"agent{a.model.agent}.{label}", vtype, f"agent{a.model.agent}_observer", var)
                   for a in design.agents for label, vtype, var in _decision_ports(a.model)]
        _augmented_ssp(ssp, out_dir / "system.ssp", added, delivered["connections"],
                       {**obs_files, **injector_files}, outputs if interface else [])
        report["files"] = {"system.ssp": "the user's archive with the observers"
                           + (" and the fault injectors" if injectors else "") + " added and wired"}
        if _observers_fmu(work / "observers", out_dir / "observers.fmu", log):
            report["files"]["observers.fmu"] = "the observers as one FMI 2.0 FMU (y and u inputs)"
        write_json(out_dir / "report.json", report)
        _html(out_dir / "report.html", report)
        report["results"] = res
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _decision_ports(model):
    """(connector label, type, observer variable) of one observer's outputs at the system's boundary, named
    as build_fmus/interface.py names them."""
    out = [("decision", "Integer", "decision")]
    for b, j in enumerate(model.neighbors):
        for k in range(model.ny):
            m = b * model.ny + k + 1
            out.append((f"neighbor{j}.J[{k + 1}]", "Real", f"J[{m}]"))
            out.append((f"neighbor{j}.flag[{k + 1}]", "Real", f"flag[{m}]"))
    return out


def _observers_fmu(network_dir: Path, out: Path, log) -> bool:
    from masfdi.build_fmus.container import export_fmu

    try:
        export_fmu(network_dir, out, observers_only=True)
    except ImportError as exc:
        log(f"observers.fmu not written: {exc}")
        return False
    return True


def _injection(spec, sensors: dict | None) -> str:
    actuator = ("actuator faults through one injector per agent between the component that feeds its control input "
                "and the plant; the injector adds one communication step there (Jacobi coupling)")
    if sensors is None:
        return actuator + ("; sensor faults are not injected (none listed; an injector on a plant output adds a "
                           "communication step between the plant and its readers)")
    h = spec.simulation.step
    faulty = [i for i, v in sensors.items() if v]
    return (actuator + f"; sensor faults through one sensor injector per agent on the plant's outputs, to the "
            f"components that read them (agent{'s' if len(faulty) > 1 else ''} {', '.join(map(str, faulty))}: one communication step, {h * 1e3:g} ms, "
            f"added between the plant and the controller) and to the observers; the observers read every agent's "
            f"y and u through these, one step late together, so their estimate is exact and their decisions "
            f"{h * 1e3:g} ms late (a sensor fault reaches them at its start, on the injector's clock; an actuator "
            f"fault one step later than without sensor injectors); calibrated with the sensor injectors in place")


def _report(spec, wiring, models, maxima, thresholds, evaluation, ssp: Path, injectors: bool, runs: list,
            sensors: dict | None = None) -> dict:
    fmi3 = any(m.fmi == 3 for m in models.values())
    episodes = []
    for ep in evaluation.episodes:
        episodes.append({
            "fault_agent": ep.fault.agent, "kind": ep.fault.kind, "start": ep.fault.start, "stop": ep.fault.stop,
            "amplitude": list(np.atleast_1d(ep.fault.amplitude).tolist()),
            "patterns": {str(i): p for i, p in ep.patterns.items()},
            "verdict": {str(i): a.verdict for i, a in ep.agents.items()},
            "isolated": {str(i): a.isolated for i, a in ep.agents.items()},
            "in_reach": {str(i): a.reachable for i, a in ep.agents.items()},
            "detection_delay": {str(i): a.detection_delay for i, a in ep.agents.items()},
            "isolation_delay": {str(i): a.isolation_delay for i, a in ep.agents.items()},
        })
    pairs = [(ep["fault_agent"], i) for ep in episodes for i, ok in ep["isolated"].items() if ep["in_reach"][i]]
    done = sum(1 for ep in episodes for i, ok in ep["isolated"].items() if ep["in_reach"][i] and ok)
    return {
        "format": "masfdi-augment/1", "system": ssp.name, "step": spec.simulation.step,
        "stop_time": spec.simulation.stop_time, "t_skip": spec.evaluation.t_skip, "tail": spec.evaluation.tail,
        "agents": {str(i): {"plant": w["component"], "u": w["u"], "y": w["y"],
                            "u_from": [list(s) for s in w["sources"]],
                            "model": {"taken_by": models[i].taken, "method": models[i].method, "fmi": models[i].fmi,
                                      **{k: models[i].matrices[k].tolist() for k in ("A", "B", "C")},
                                      **({"identification": models[i].identification}
                                         if models[i].identification is not None else {})},
                            "neighbors": list(spec.agent(i).neighbors)} for i, w in wiring.items()},
        "thresholds": {str(i): v for i, v in thresholds.items()},
        "calibration": {"runs": ["the system as delivered" if s is None else
                                 f"with the injectors at zero fault, disturbance seed {s}" for s in runs],
                        "disturbance": {"power": spec.disturbance.power,
                                        "correlation_time": spec.disturbance.correlation_time,
                                        "fault_run_seed": spec.simulation.seed},
                        "threshold_rule": f"margin {spec.evaluation.threshold_margin:g} x sup of J after t_skip "
                                          f"({spec.evaluation.t_skip:g} s) over these runs",
                        "sup_J": {str(i): m.tolist() for i, m in maxima.items()}},
        "isolation_rule": ISOLATION_RULE,
        "isolated": {"count": done, "of": len(pairs)},
        "episodes": episodes,
        "outside_episodes": {"false_alarm_time": {str(i): v for i, v in evaluation.false_alarm_time.items()},
                             "wrong_naming_time": {str(i): v for i, v in evaluation.wrong_naming_time.items()}},
        "injection": _injection(spec, sensors),
        "injectors_in_archive": injectors,
        "engines": {"masfdi": "runs system.ssp (masfdi cosim system.ssp)",
                    **({"other engines": ENGINE_NOTES["fmi3"]} if fmi3 else ENGINE_NOTES["fmi2"])},
    }


def quiet_line(report: dict) -> str:
    """What the observers did outside the faults, per agent: the time with a flag up and the time naming anyone."""
    out = report["outside_episodes"]
    return "; ".join(f"agent {i}: a flag up {out['false_alarm_time'][i]:g} s, naming someone {out['wrong_naming_time'][i]:g} s"
                     for i in out["false_alarm_time"])


def _model_cell(model: dict) -> str:
    idn = model.get("identification")
    if model.get("taken_by") == "given":
        return "given by hand"
    if idn is None:
        return "linearised"
    return f"identified: order {idn['order']}, held-out relative error up to {idn['largest_error']:.2g}"


def _check_cell(check: dict | None) -> str:
    """The plant check's verdict and largest relative mismatch (FMU against the agent's model)."""
    from masfdi.report.html import esc
    if not check:
        return "–"
    return esc(f"{check['verdict']}, largest mismatch {check['largest_mismatch']:.2g}")


def _html(path: Path, report: dict) -> Path:
    from masfdi.report.html import esc, num

    rows = []
    for ep in report["episodes"]:
        for i, v in ep["verdict"].items():
            delay = ep["isolation_delay"][i]
            rows.append(f"<tr><td>{'sensor fault of ' if ep['kind'] == 'sensor' else ''}agent {ep['fault_agent']} on "
                        f"[{ep['start']:g}, {ep['stop']:g}) s</td><td>{esc(i)}</td>"
                        f"<td>{esc(v)}</td><td>{'–' if delay is None else num(delay, 3) + ' s'}</td></tr>")
    agents = "".join(f"<tr><td>{esc(i)}</td><td>{esc(a['plant'])}</td><td>{esc(', '.join(a['u']))} from "
                     f"{esc(', '.join('.'.join(s) for s in a['u_from']))}</td><td>{esc(', '.join(a['y']))}</td>"
                     f"<td>{esc(a['neighbors'])}</td><td>{esc(_model_cell(a['model']))}</td>"
                     f"<td>{_check_cell(a.get('plant_check'))}</td><td>{num(report['thresholds'][i])}</td></tr>"
                     for i, a in report["agents"].items())
    iso = report["isolated"]
    engines = "".join(f"<li><b>{esc(k)}</b>: {esc(v)}</li>" for k, v in report["engines"].items())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>masfdi augment: {esc(report['system'])}</title></head>
<body><h1>masfdi augment: {esc(report['system'])}</h1>
<p><b>isolated: {iso['count']} of {iso['of']} (fault, agent) pairs in reach</b>; {esc(report['isolation_rule'])}</p>
<h2>Agents</h2><table id="agents"><tr><th>agent</th><th>plant</th><th>u</th><th>y</th><th>neighbours</th><th>model</th><th>plant check</th><th>J_th</th></tr>{agents}</table>
<p>{esc(report['calibration']['threshold_rule'])}.</p>
<h2>Faults</h2><table id="faults"><tr><th>fault</th><th>agent</th><th>verdict</th><th>isolated after</th></tr>{''.join(rows)}</table>
<p>Outside the faults (after t_skip, each fault's tail of {report['tail']:g} s excluded): {esc(quiet_line(report))}.</p>
<h2>Fault injection</h2><p>{esc(report['injection'])}.</p>
<h2>Engines</h2><ul>{engines}</ul>
</body></html>
"""
    return atomic_write(path, page)
