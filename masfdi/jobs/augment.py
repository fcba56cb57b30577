"""``masfdi augment SYSTEM.ssp --out DIR``: the user's own system (an SSP archive of their plant FMUs,
controllers and wiring) in, the same system with masfdi's fault detection and isolation out.

A short TOML beside the archive (``SYSTEM.toml``, or ``--config``) names the components that are the
agents' plants and the neighbour graph, and lists the actuator faults to run::

    [[agents]]
    id = 1
    component = "plant1"      # the SSP component that is agent 1's plant
    neighbors = [2, 3, 4]
    # u = ["u[1]"]            # its control inputs; default: its inputs that a connection feeds
    # y = ["y[1]", "y[2]"]    # its measured outputs; default: its output connectors, in the SSP's order

    [[faults]]                # actuator faults: added to the control input on its way to the plant
    agent = 1
    amplitude = -0.25
    start = 3.0
    stop = 5.0

``[simulation]`` (step, stop_time: default the archive's DefaultExperiment), ``[evaluation]``,
``[design]`` and ``[disturbance]`` (the design's noise model; no noise is added to the user's system)
are the spec's sections (docs/spec.md).

What it does, in order: unpack the archive (masfdi.build_fmus.ssp.network_from_ssp: components,
connections, parameter bindings); each agent's model by linearising its plant FMU with its bindings
(masfdi.plants.linearize, model exchange) and the plant check of that FMU against it
(masfdi.plants.check); the design (masfdi.design); the observers, thresholds
baked in, and one fault-injection FMU per agent (fmus/masfdi_injector.py) on the wire from whatever
feeds the plant's control input (the user's controller) to the plant; calibration of the thresholds
on the user's whole system fault-free, controllers in the loop and bindings applied, run twice (as
delivered, and with the injectors in place at zero fault: the injector adds one communication step
between controller and plant, so both loops are covered); one run with every listed fault; the
evaluation (masfdi.evaluation.isolation) from the observers' per-step decisions. The observers are
fed the u the plant really receives (the injector's ``u_pass``: the controller's output, with the
injector's step, without the fault).

What it writes: ``system.ssp`` (the user's archive, every member and every element of its
SystemStructure.ssd kept, with the observer FMUs (and, with ``--injectors``, the injectors) added and
wired, and a system connector for every decision, J and flag), ``observers.fmu`` (the observers as
one FMU, as ``masfdi fmu --observers-only`` makes it, when FMU Manipulation Toolbox is installed),
``report.json`` and ``report.html``.

Not done (said in the report and refused in one line where it applies): sensor faults (an injector on
a plant output adds a step of delay between the plant and the observers under Jacobi coupling, so
the observers would compare y(t_k) with their estimate at t_(k+1)); plant FMUs without model exchange.
"""
from __future__ import annotations

import json
import re
import shutil
import tomllib
import zipfile
from pathlib import Path
from typing import Callable
from xml.etree import ElementTree as ET

import numpy as np

from masfdi.errors import AugmentError, InputError, shown
from masfdi.files import atomic_write, read_text, scratch_folder, write_json, zip_bytes
from masfdi.network import NETWORK_FILE, NETWORK_FORMAT, dumps_network, signal_key
from masfdi.build_fmus.builder import build_network, write_injector
from masfdi.build_fmus.ssp import NS, SSD_NAME, check_ssp, network_from_ssp
from masfdi.model.spec import parse_spec
from masfdi.design.synthesis import design_network
from masfdi.evaluation import thresholds as th
from masfdi.evaluation.isolation import ISOLATION_RULE, armed_maxima, evaluate
from masfdi.orchestrator.master import run_network
from masfdi.plants.linearize import linearize
from masfdi.jobs.workflow import check_plants

AUGMENT_OUTPUTS = ("system.ssp", "observers.fmu", "report.json", "report.html")
CONFIG_KEYS = {"simulation", "evaluation", "design", "disturbance", "agents", "faults", "name"}
AGENT_KEYS = {"id", "component", "neighbors", "u", "y", "Bd", "Dd"}
FAULT_KEYS = {"agent", "amplitude", "start", "stop", "kind"}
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
        for key in ("u", "y"):
            if key in a and not (isinstance(a[key], list) and a[key] and all(isinstance(v, str) for v in a[key])):
                problems.append(f"{where}.{key}: must be a non-empty list of connector names")
    for k, f in enumerate(data.get("faults", [])):
        where = f"{path}: faults[{k}]"
        problems += [f"{where}.{key}: unknown key (expected one of {', '.join(sorted(FAULT_KEYS))})"
                     for key in f if key not in FAULT_KEYS]
        if f.get("kind", "actuator") != "actuator":
            problems.append(f"{where}.kind: {shown(f.get('kind'))}: masfdi augment injects actuator faults only (a "
                            "component on a plant output adds a communication step between the plant and the "
                            "observers under Jacobi coupling, so they would compare y(t_k) with their estimate "
                            "of t_(k+1))")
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


# --------------------------------------------------------------------------- the model and the design

def _spec(config: dict, path: Path, wiring: dict, network: dict, folder: Path, log) -> tuple:
    """The masfdi spec of the system: each agent's matrices linearised from its plant FMU (with the
    archive's bindings), its neighbours, the faults (actuator), the sections of the TOML."""
    models = {}
    for k, (i, w) in enumerate(wiring.items()):
        comp = next(c for c in network["components"] if c["name"] == w["component"])
        try:
            lin = linearize(folder / comp["fmu"], u=w["u"], y=w["y"], start=network["parameters"].get(w["component"], {}))
        except InputError as exc:   # said of the agent's component, and without linearize's advice for a spec
            raise AugmentError.collected([f"{path}: agents[{k}].component: {w['component']}: "
                                          f"{re.split('; (?:give the agent|take a model)', line.split(': ', 2)[-1])[0]}"
                                          + ("; masfdi augment takes each agent's model from its plant's model "
                                             "exchange interface" if "model-exchange" in line else "")
                                          for line in exc.problems]) from None
        models[i] = lin
        log(f"agent {i}: {w['component']} linearised ({lin.method}): {lin.matrices['A'].shape[0]} states, "
            f"u = {', '.join(w['u'])}, y = {', '.join(w['y'])}")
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
                       "x0": models[i].x.tolist(), "u": [0.0] * nu,
                       # the plant check drives this FMU, with the archive's bindings, against the model
                       "plant": {"fmu": str((folder / comp_fmu[i]).resolve()), "u": wiring[i]["u"],
                                 "y": wiring[i]["y"], "start": network["parameters"].get(wiring[i]["component"], {})}})
    data["agents"] = agents
    data["faults"] = [{"agent": f["agent"], "kind": "actuator", "amplitude": f["amplitude"], "start": f["start"],
                       "stop": f["stop"]} for f in config.get("faults", [])]
    spec = parse_spec(data, str(path)).for_scenario("actuator")
    return spec, models


# --------------------------------------------------------------------------- the augmented network

def _network(system: dict, wiring: dict, design, observers: dict, injectors: bool) -> dict:
    """The user's network with the observers (and the injectors) added and wired."""
    components = [dict(c, external=True) for c in system["components"]] + list(observers["components"])
    connections = [c for c in system["connections"]]
    members = {a.model.agent: a.model for a in design.agents}
    if injectors:
        cut = {(w["component"], name) for w in wiring.values() for name in w["u"]}
        connections = [c for c in connections if tuple(c["to"]) not in cut]
    for i, w in wiring.items():
        readers = [j for j, m in members.items() if i in m.members]
        if injectors:
            components.append({"name": f"agent{i}_injector", "fmu": f"agent{i}_injector.fmu"})
        for k, (name, source) in enumerate(zip(w["u"], w["sources"])):
            u_for_observers = list(source)
            if injectors:
                inj = f"agent{i}_injector"
                connections.append({"from": list(source), "to": [inj, f"u_in[{k + 1}]"]})
                connections.append({"from": [inj, f"u_out[{k + 1}]"], "to": [w["component"], name]})
                u_for_observers = [inj, f"u_pass[{k + 1}]"]
            for j in readers:
                connections.append({"from": u_for_observers, "to": [f"agent{j}_observer", f"u{i}[{k + 1}]"]})
        for k, name in enumerate(w["y"]):
            for j in readers:
                connections.append({"from": [w["component"], name], "to": [f"agent{j}_observer", f"y{i}[{k + 1}]"]})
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


def _calibration_parameters(spec, ids, seed: int) -> dict:
    out = {}
    for i in ids:
        episodes = [f for f in spec.faults if f.agent == i]
        nu = spec.agent(i).nu
        out[f"agent{i}_injector"] = {"noise_seed": int(seed), **{f"fault_amplitude_{e + 1}[{k + 1}]": 0.0
                                                                for e in range(len(episodes)) for k in range(nu)}}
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
        taken = {c["name"] for c in system["components"]}
        clash = sorted(taken & {f"agent{i}_{r}" for i in wiring for r in ("observer", "injector")})
        if clash:
            raise AugmentError(ssp, "ssd:Component", f"{', '.join(clash)}: names masfdi gives its own components")
        spec, models = _spec(cfg, config_path, wiring, system, sys_dir, log)
        plants, checks = check_plants(spec, log)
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
        for i in wiring:
            episodes = [{"start": f.start, "stop": f.stop, "amplitude": f.vector(spec.agent(i).nu).ravel().tolist()}
                        for f in spec.faults if f.agent == i]
            injector_files[f"agent{i}_injector.fmu"] = write_injector(
                i, spec.agent(i).nu, episodes, work / f"agent{i}_injector.fmu", step=h, stop_time=spec.simulation.stop_time,
                noise={"power": spec.disturbance.power, "correlation_time": spec.disturbance.correlation_time,
                       "seed": spec.simulation.seed})

        # calibration: the system as delivered, then with the injectors in place at zero fault, one run per seed
        obs_net, obs_files = observers(None)
        record = _record(design)
        maxima = {}
        runs = [None] + calibration_seeds(spec.simulation.seed, seeds)
        for seed in runs:
            form = seed is not None
            net = _network(system, wiring, design, obs_net, form)
            folder = _write_network(work / f"calibration-{seed}", net,
                                    {**user_files, **obs_files, **(injector_files if form else {})})
            res = run_network(folder, record=record, parameters=_calibration_parameters(spec, wiring, seed) if form else None)
            for i, v in armed_maxima(res, dms, t_skip, h).items():
                maxima.setdefault(i, []).append(v)
        maxima = {i: np.array(v) for i, v in maxima.items()}
        choices = {i: th.choose(m, "margin", margin=spec.evaluation.threshold_margin) for i, m in maxima.items()}
        thresholds = {i: c.threshold for i, c in choices.items()}
        log("thresholds: " + ", ".join(f"J_th,{i} = {v:.4g}" for i, v in thresholds.items()))

        # the fault run, thresholds baked into the observers
        obs_net, obs_files = observers(thresholds)
        net = _network(system, wiring, design, obs_net, True)
        folder = _write_network(work / "faults", net, {**user_files, **obs_files, **injector_files})
        res = run_network(folder, record=record)
        evaluation = evaluate(res, spec, dms, gains, thresholds)

        report = _report(spec, wiring, models, maxima, thresholds, evaluation, ssp, injectors, runs)
        sources = {c.get("name"): c.get("source") for c in _ssd(ssp).iter(_q("ssd", "Component"))}
        for i, c in checks.items():   # the FMU as the archive names it, not masfdi's unpacked copy
            report["agents"][str(i)]["plant_check"] = dict(c.to_json(), fmu=f"{ssp.name}: {sources[wiring[i]['component']]}")
        out_dir.mkdir(parents=True, exist_ok=True)
        delivered = _network(system, wiring, design, obs_net, injectors)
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


def _report(spec, wiring, models, maxima, thresholds, evaluation, ssp: Path, injectors: bool, runs: list) -> dict:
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
                            "model": {"method": models[i].method, "fmi": models[i].fmi,
                                      **{k: models[i].matrices[k].tolist() for k in ("A", "B", "C")}},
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
        "injection": ("actuator faults through one injector per agent between the component that feeds its "
                      "control input and the plant; the injector adds one communication step there (Jacobi "
                      "coupling); sensor faults are not injected (an injector on a plant output would delay "
                      "the observers' y by a step)"),
        "injectors_in_archive": injectors,
        "engines": {"masfdi": "runs system.ssp (masfdi cosim system.ssp)",
                    **({"other engines": ENGINE_NOTES["fmi3"]} if fmi3 else ENGINE_NOTES["fmi2"])},
    }


def quiet_line(report: dict) -> str:
    """What the observers did outside the faults, per agent: the time with a flag up and the time naming anyone."""
    out = report["outside_episodes"]
    return "; ".join(f"agent {i}: a flag up {out['false_alarm_time'][i]:g} s, naming someone {out['wrong_naming_time'][i]:g} s"
                     for i in out["false_alarm_time"])


def _html(path: Path, report: dict) -> Path:
    from masfdi.report.html import esc, num

    rows = []
    for ep in report["episodes"]:
        for i, v in ep["verdict"].items():
            delay = ep["isolation_delay"][i]
            rows.append(f"<tr><td>agent {ep['fault_agent']} on [{ep['start']:g}, {ep['stop']:g}) s</td><td>{esc(i)}</td>"
                        f"<td>{esc(v)}</td><td>{'–' if delay is None else num(delay, 3) + ' s'}</td></tr>")
    agents = "".join(f"<tr><td>{esc(i)}</td><td>{esc(a['plant'])}</td><td>{esc(', '.join(a['u']))} from "
                     f"{esc(', '.join('.'.join(s) for s in a['u_from']))}</td><td>{esc(', '.join(a['y']))}</td>"
                     f"<td>{esc(a['neighbors'])}</td><td>{num(report['thresholds'][i])}</td></tr>"
                     for i, a in report["agents"].items())
    iso = report["isolated"]
    engines = "".join(f"<li><b>{esc(k)}</b>: {esc(v)}</li>" for k, v in report["engines"].items())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>masfdi augment: {esc(report['system'])}</title></head>
<body><h1>masfdi augment: {esc(report['system'])}</h1>
<p><b>isolated: {iso['count']} of {iso['of']} (fault, agent) pairs in reach</b>; {esc(report['isolation_rule'])}</p>
<h2>Agents</h2><table id="agents"><tr><th>agent</th><th>plant</th><th>u</th><th>y</th><th>neighbours</th><th>J_th</th></tr>{agents}</table>
<p>{esc(report['calibration']['threshold_rule'])}.</p>
<h2>Faults</h2><table id="faults"><tr><th>fault</th><th>agent</th><th>verdict</th><th>isolated after</th></tr>{''.join(rows)}</table>
<p>Outside the faults (after t_skip, each fault's tail of {report['tail']:g} s excluded): {esc(quiet_line(report))}.</p>
<h2>Fault injection</h2><p>{esc(report['injection'])}.</p>
<h2>Engines</h2><ul>{engines}</ul>
</body></html>
"""
    return atomic_write(path, page)
