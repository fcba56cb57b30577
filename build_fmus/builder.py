"""Design -> FMUs: ``build_network(design, out_dir)`` writes ``agent{i}_{role}.fmu`` and ``network.json``.

Each FMU is a pythonfmu 0.7 co-simulation FMU assembled here from pythonfmu's pieces (its wrapper
binaries, its Python package, the ``modelDescription.xml`` its ``Fmi2Slave.to_xml`` produces) rather
than through ``FmuBuilder.build_FMU``, because that is both faster (no temp copies per FMU) and needed for
byte-identical output:

* zip members in a fixed order with a fixed timestamp and permissions;
* the GUID is a hash of the FMU's script, its support modules (``masfdi_runtime.py``, ``masfdi_contract.py``,
  ``masfdi_slave.py``) and its JSON data;
* ``generationDateAndTime`` is dropped; Real start values are written with ``repr`` (exact round trip);
* ``unit`` attributes and ``<UnitDefinitions>`` are added (pythonfmu writes neither); ``<InitialUnknowns>``
  is added for outputs whose ``initial`` is not ``exact`` (none in these scripts).

The linux64 binary is pythonfmu's export library compiled from its source without its abort at process
exit (``export_library.py``, cached per machine), or pythonfmu's prebuilt one, with a warning, where it cannot
be compiled.

An agent whose plant is an FMU of the user's (``[agents.plant]``) gets that FMU, copied byte for byte, as
``agent{i}_plant.fmu`` (marked ``"external": true`` in network.json, with its start values as parameters);
its stimulus then also makes the disturbance (outputs ``d[k]``, the plant's noise generator and
conventions) and feeds each mapped FMU input the sum of the channels mapped to it (``plant_input[m]``).
The resolved mappings come in as ``plants`` (:func:`masfdi.plants.mapping.resolve_plants`).
An agent with a controller FMU of the user's (``[agents.controller]``, checked by
:func:`masfdi.plants.mapping.resolve_controllers`) gets it, copied byte for byte, as ``agent{i}_controller.fmu``
(external, no role): the plant's outputs feed its inputs, and its outputs feed the plant's u and every
observer's u of that agent in place of the stimulus's u. Where the plant is an FMU of the user's too, the
controller feeds the stimulus's ``u_in`` instead, the stimulus sums it with f and d into ``plant_input`` and
its ``u`` (what the plant receives, one step later) feeds the observers.

The whole set is first written into a temporary directory beside ``out_dir`` and moved in only when every
file is complete, so an error never leaves a half-written network behind.
"""
from __future__ import annotations

import hashlib
import math
import os
import re
import shutil
import sys
import tempfile
import types
import uuid
import zipfile
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pythonfmu

from masfdi.errors import BuildError, ContractError, shown
from masfdi.files import json_bytes, remove_dead, replace_entries, zip_bytes
from masfdi.contract import RESOURCE_FORMAT, member
from masfdi.network import FMU_NAME, NETWORK_FILE, NETWORK_FORMAT, NO_THRESHOLD, ROLES, component_name, contract_problems, dumps_network, element
from masfdi.network import observers_only as observers_only_network
from masfdi.model.decision_rules import DECISION_RULES, DEFAULT as DEFAULT_DECISION_RULE
from masfdi.model.relative import relative_model

from masfdi.build_fmus import export_library
from masfdi.build_fmus.backends import DEFAULT, check_backend, fmi_versions

# The slave scripts are package data of masfdi.fmus, found through the package (never by a path
# relative to this file, and never by importing a top-level ``fmus`` that a user's folder could shadow).
FMU_SCRIPTS = resources.files("masfdi.fmus")
# role -> (script file, class name, resource file read by the class)
SCRIPTS = {
    "stimulus": ("masfdi_stimulus.py", "MasfdiStimulus", "stimulus.json"),
    "plant": ("masfdi_plant.py", "MasfdiPlant", "plant.json"),
    "observer": ("masfdi_observer.py", "MasfdiObserver", "observer.json"),
}
assert tuple(SCRIPTS) == ROLES
# Kinds that no spec network has, only a system masfdi augments (masfdi/jobs/augment.py).
AUGMENT_SCRIPTS = {"injector": ("masfdi_injector.py", "MasfdiInjector", "injector.json")}
_ALL_SCRIPTS = {**SCRIPTS, **AUGMENT_SCRIPTS}
# Modules every FMU carries beside its script: resource name -> source.
SUPPORT = {"masfdi_runtime.py": resources.files("masfdi").joinpath("runtime.py"),
           "masfdi_contract.py": resources.files("masfdi").joinpath("contract.py"),
           "masfdi_slave.py": FMU_SCRIPTS.joinpath("masfdi_slave.py")}
PYTHONFMU_DIR = Path(pythonfmu.__file__).resolve().parent

# --------------------------------------------------------------------------- the data of each FMU

def _matrix(a) -> list:
    return np.asarray(a, dtype=float).tolist()


def _check_design(design) -> None:
    spec = getattr(design, "spec", None)
    agents = getattr(design, "agents", None)
    if spec is None or agents is None:
        raise BuildError("design", "(object)", f"expected a masfdi Design (with .spec and .agents), got {type(design).__name__}")
    if spec.scenario is None:
        raise BuildError("design", "spec.scenario", "no scenario applied (spec.for_scenario(...))")
    ids = [a.model.agent for a in agents]
    if sorted(ids) != sorted(spec.ids) or len(set(ids)) != len(ids):
        raise BuildError("design", "agents", f"the design has agents {sorted(ids)} but the spec has {sorted(spec.ids)}")
    for a in agents:
        i, m = a.model.agent, a.model
        expected = relative_model(spec, i)
        if m.members != expected.members:
            raise BuildError("design", f"agent {i}", f"the relative model is over agents {m.members}, "
                             f"but the spec's graph gives {expected.members}")
        for name in ("A", "Bu", "C"):
            got, want = getattr(m, name), getattr(expected, name)
            if got.shape != want.shape or not np.allclose(got, want, rtol=1e-12, atol=1e-12):
                raise BuildError("design", f"agent {i}.{name}", "the relative model does not match the spec "
                                 "(was the design made for another spec or scenario?)")
        L = np.asarray(a.L, dtype=float)
        if L.shape != (m.n, m.nz):
            raise BuildError("design", f"agent {i}.gain", f"L is {L.shape[0]}x{L.shape[1]}, "
                             f"expected {m.n}x{m.nz}")
        if not np.all(np.isfinite(L)):
            raise BuildError("design", f"agent {i}.gain", "L has NaN or infinite entries")


def _check_thresholds(thresholds, ids) -> dict[int, float]:
    if thresholds is None:
        return {}
    if not isinstance(thresholds, Mapping):
        raise BuildError("thresholds", "(object)", f"must map agent id -> J_th, got {type(thresholds).__name__}")
    out = {}
    for key, value in thresholds.items():
        if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or int(key) not in ids:
            raise BuildError("thresholds", f"[{key!r}]", f"is not an agent of the network (agents {sorted(ids)})")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise BuildError("thresholds", f"[{key}]", f"must be a number, got {shown(value)}") from None
        if not (math.isfinite(v) and v > 0):
            raise BuildError("thresholds", f"[{key}]", f"must be finite and > 0, got {shown(value)}")
        out[int(key)] = v
    return out


def _check_plants(spec, plants) -> dict:
    plants = dict(plants or {})
    missing = [i for i in spec.external if i not in plants]
    if missing:
        raise BuildError("plants", f"agent {missing[0]}", "the plant is an FMU of the user's: pass its resolved "
                         "mapping, plants=masfdi.plants.mapping.resolve_plants(spec)")
    return plants


def component_data(design, thresholds: Mapping[int, float] | None = None,
                   plants: Mapping | None = None) -> dict[str, tuple[str, dict]]:
    """``{component name: (role, resource data)}`` for every FMU of the network, in network order."""
    _check_design(design)
    spec = design.spec
    plants = _check_plants(spec, plants)
    th = _check_thresholds(thresholds, set(spec.ids))
    # Every FMU's DefaultExperiment is the network's (step and stop time), so a tool that takes an FMU's
    # default runs it as the network runs. (fmpy's simulate_fmu coarsens its output interval, and with
    # it the communication step, beyond 1000 steps unless output_interval is given.)
    step = float(spec.simulation.step)
    exp = {"start_time": 0.0, "stop_time": float(spec.simulation.stop_time), "step": step}
    out = {}
    for i in spec.ids:
        a = spec.agent(i)
        episodes = [{"start": float(f.start), "stop": float(f.stop), "amplitude": _matrix(f.vector(a.nf))}
                    for f in spec.faults if f.agent == i]
        stimulus = {"format": RESOURCE_FORMAT, "agent": i, "experiment": exp, "nu": a.nu, "nf": a.nf,
                    "u_amplitude": _matrix(a.u), "episodes": episodes}
        if a.u_step is not None:
            stimulus["u_step"] = {"time": float(a.u_step[0]), "amplitude": _matrix(a.u_step[1])}
        if i in plants:
            if a.controller is not None:   # the controller's u reaches the plant FMU summed with f and d
                stimulus["u_input"] = True
            stimulus["plant_inputs"] = [{"name": name, "channels": [[g, k] for g, k in feed]}
                                        for name, feed in zip(plants[i].inputs, plants[i].feeds)]
            if "d" in plants[i].channels:
                stimulus["noise"] = {"nd": a.nd, "power": float(spec.disturbance.power),
                                     "correlation_time": float(spec.disturbance.correlation_time),
                                     "seed": int(spec.simulation.seed)}
        out[component_name(i, "stimulus")] = ("stimulus", stimulus)
    for i in spec.ids:
        a = spec.agent(i)
        if i in plants:
            out[component_name(i, "plant")] = ("plant", {"agent": i, "external": str(plants[i].path),
                                                         "inputs": plants[i].inputs, "outputs": plants[i].outputs,
                                                         "start": plants[i].start})
            continue
        out[component_name(i, "plant")] = ("plant", {
            "format": RESOURCE_FORMAT, "agent": i, "experiment": exp,
            **{k: _matrix(getattr(a, k)) for k in ("A", "B", "Bf", "Bd", "C", "Df", "Dd")},
            "x0": _matrix(a.x0), "internal_noise": True, "noise_power": float(spec.disturbance.power),
            "noise_correlation_time": float(spec.disturbance.correlation_time),
            "noise_seed": int(spec.simulation.seed)})
    for i in spec.ids:
        c = spec.agent(i).controller
        if c is not None:   # the user's controller in the agent's loop, as it is
            out[f"agent{i}_controller"] = ("controller", {"agent": i, "external": c.fmu, "start": dict(c.start)})
    for i in spec.ids:
        ad = design.agent(i)
        m = ad.model
        out[component_name(i, "observer")] = ("observer", {
            "format": RESOURCE_FORMAT, "agent": i, "experiment": exp, "members": list(m.members), "ny": int(m.ny),
            "input_sizes": [int(s) for s in m.input_sizes],
            "neighbor_members": {str(j): list(design.agent(j).model.members) for j in m.neighbors},
            "A": _matrix(m.A), "Bu": _matrix(m.Bu), "C": _matrix(m.C), "L": _matrix(ad.L),
            "J_th": th.get(i, NO_THRESHOLD), "no_threshold": NO_THRESHOLD, "window": float(spec.evaluation.window),
            "t_skip": float(spec.evaluation.t_skip),
            "confirm_time": float(getattr(spec.evaluation, "confirm_time", spec.simulation.step)),
            "max_mismatched_blocks": int(spec.evaluation.block_budget),
            "decision_rule": DECISION_RULES[spec.evaluation.decision_rule].code, "xhat0": [0.0] * m.n,
            **({"offset_gain": _matrix(np.ravel(design.offsets[i]))} if i in design.offsets else {}),
            **({"threshold_slope": float(design.slopes[i])} if design.slopes.get(i) else {})})
    return out


def network_description(design, components: dict[str, tuple[str, dict]],
                        thresholds: Mapping[int, float] | None) -> dict:
    """The ``network.json`` of the contract (docs/architecture.md)."""
    spec = design.spec
    th = _check_thresholds(thresholds, set(spec.ids))
    conns = []

    def connect(src, out, dst, inp):
        conns.append({"from": [src, out], "to": [dst, inp]})

    def plant_output(j, k):  # the plant FMU's output of y channel k of agent j
        data = components[component_name(j, "plant")][1]
        return data["outputs"][k] if "external" in data else f"y[{k + 1}]"

    for i in spec.ids:
        a = spec.agent(i)
        plant = components[component_name(i, "plant")][1]
        if "external" in plant:
            # one connection per FMU input: the stimulus sums the u (the controller's, relayed), f and d mapped to it
            if a.controller is not None:
                for k in range(1, a.nu + 1):
                    connect(f"agent{i}_controller", a.controller.u[k - 1], component_name(i, "stimulus"),
                            element("u_in", k))
            for m, name in enumerate(plant["inputs"]):
                connect(component_name(i, "stimulus"), element("plant_input", m + 1), component_name(i, "plant"), name)
        else:
            for name, size in (("u", a.nu), ("f", a.nf)):
                for k in range(1, size + 1):
                    if name == "u" and a.controller is not None:
                        connect(f"agent{i}_controller", a.controller.u[k - 1], component_name(i, "plant"), element(name, k))
                    else:
                        connect(component_name(i, "stimulus"), element(name, k), component_name(i, "plant"), element(name, k))
        if a.controller is not None:
            for name, channel in a.controller.inputs:
                connect(component_name(i, "plant"), plant_output(i, channel - 1), f"agent{i}_controller", name)

    def control_input(j, k):
        """What the plant of agent j receives on control channel k: its controller's output, or the stimulus's
        u (the step; for a plant FMU of the user's under a controller, the controller's u as the stimulus relays it)."""
        c = spec.agent(j).controller
        if c is not None and "external" not in components[component_name(j, "plant")][1]:
            return f"agent{j}_controller", c.u[k - 1]
        return component_name(j, "stimulus"), element("u", k)

    for i in spec.ids:
        m = design.agent(i).model
        observer = component_name(i, "observer")
        for j in m.members:
            for k in range(spec.agent(j).ny):
                connect(component_name(j, "plant"), plant_output(j, k), observer, element(member("y", j), k + 1))
        for j in m.members:
            for k in range(1, spec.agent(j).nu + 1):
                connect(*control_input(j, k), observer, element(member("u", j), k))
        for j in m.neighbors:
            for k in range(1, design.agent(j).model.nz + 1):
                connect(component_name(j, "observer"), element("flag", k), observer, element(member("flags", j), k))
    params = {}
    for name, (role, data) in components.items():
        if role in ("plant", "controller") and "external" in data:
            if data["start"]:
                params[name] = dict(data["start"])
        elif role == "stimulus" and "noise" in data:
            noise = data["noise"]
            params[name] = {"noise_power": noise["power"], "noise_correlation_time": noise["correlation_time"],
                            "noise_seed": noise["seed"]}
        elif role == "plant":
            params[name] = {"internal_noise": data["internal_noise"], "noise_power": data["noise_power"],
                            "noise_correlation_time": data["noise_correlation_time"],
                            "noise_seed": data["noise_seed"]}
        elif role == "observer":
            p = {"window": data["window"], "t_skip": data["t_skip"], "confirm_time": data["confirm_time"],
                 "max_mismatched_blocks": data["max_mismatched_blocks"], "decision_rule": data["decision_rule"]}
            if data["agent"] in th:
                p = {"J_th": th[data["agent"]], **p}
            params[name] = p
    return {
        "format": NETWORK_FORMAT, "scenario": spec.scenario, "step": float(spec.simulation.step),
        "stop_time": float(spec.simulation.stop_time),
        # a controller has no role of the contract: the network names it, nothing reads it by its role
        "components": [{"name": name, "fmu": f"{name}.fmu",
                        **({"role": role, "agent": data["agent"]} if role != "controller" else {}),
                        **({"external": True, "source": data["external"]} if "external" in data else {})}
                       for name, (role, data) in components.items()],
        "connections": conns, "parameters": params,
    }


# --------------------------------------------------------------------------- one FMU

class _Kit:
    """Everything shared by the FMUs of one build: file contents and the loaded slave classes."""

    def __init__(self):
        self.support = {name: path.read_bytes() for name, path in SUPPORT.items()}
        self.scripts = {role: FMU_SCRIPTS.joinpath(script).read_bytes() for role, (script, _, _) in _ALL_SCRIPTS.items()}
        self.pythonfmu = sorted((f"resources/pythonfmu/{p.name}", p.read_bytes()) for p in PYTHONFMU_DIR.glob("*.py"))
        binaries = PYTHONFMU_DIR / "resources" / "binaries"
        self.binaries = sorted((p.relative_to(binaries).parent.as_posix(), p.suffix, p.read_bytes())
                               for ext in ("*.so", "*.dll", "*.dylib") for p in binaries.rglob(ext))
        fixed = export_library.linux64_binary()  # pythonfmu's own, rebuilt without its abort at exit
        if fixed is not None:
            self.binaries = [(platform, suffix, fixed if (platform, suffix) == ("linux64", ".so") else blob)
                             for platform, suffix, blob in self.binaries]
        self.resource_names = {role: resource for role, (_, _, resource) in _ALL_SCRIPTS.items()}
        self._classes = {}

    def slave_class(self, role):
        """The slave class of ``role``, loaded under a private module name with this build's runtime."""
        if role not in self._classes:
            script, cls_name, _ = _ALL_SCRIPTS[role]
            # The script imports its support modules by name: load this build's copies under
            # those names for the moment of the import, then put back whatever was there.
            saved = {name[:-3]: sys.modules.get(name[:-3]) for name in SUPPORT}
            try:
                for name in SUPPORT:
                    sys.modules[name[:-3]] = _module_from_source(name[:-3], name, self.support[name])
                module = _module_from_source(f"_masfdi_build_{role}", script, self.scripts[role])
            finally:
                for mod, previous in saved.items():
                    if previous is None:
                        sys.modules.pop(mod, None)
                    else:
                        sys.modules[mod] = previous
            self._classes[role] = getattr(module, cls_name)
        return self._classes[role]


def _module_from_source(name: str, filename: str, source: bytes) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__file__ = filename
    exec(compile(source, filename, "exec"), module.__dict__)
    return module


def _guid(kit: _Kit, role: str, data: dict) -> str:
    h = hashlib.sha256()
    for part in (pythonfmu.__version__.encode(), kit.scripts[role], *kit.support.values(), json_bytes(data)):
        h.update(hashlib.sha256(part).digest())
    return "{" + str(uuid.UUID(bytes=h.digest()[:16], version=5)) + "}"


def _model_description(instance) -> bytes:
    root = instance.to_xml(model_options=getattr(instance, "fmi_options", {}))
    root.attrib.pop("generationDateAndTime", None)
    units = getattr(instance, "units", {})
    minimum = getattr(instance, "minimum", {})
    by_name = {v.name: v for v in instance.vars.values()}
    variables = root.find("ModelVariables")
    for sv in variables:
        var = by_name[sv.get("name")]
        real = sv.find("Real")
        if real is not None and real.get("start") is not None:
            real.set("start", repr(float(var.getter())))
        if real is not None and var.name in units:
            real.set("unit", units[var.name])
        if var.name in minimum:  # the one parser of set values (build_fmus/values.py) reads it from here
            next(child for child in sv if child.tag in ("Real", "Integer")).set("min", repr(minimum[var.name]))
    if units:
        defs = ET.Element("UnitDefinitions")
        for unit in sorted(set(units.values())):
            u = ET.SubElement(defs, "Unit", name=unit)
            if unit == "s":
                ET.SubElement(u, "BaseUnit", s="1")
        root.insert(list(root).index(root.find("CoSimulation")) + 1, defs)
    structure = root.find("ModelStructure")
    calculated = [str(k + 1) for k, v in enumerate(instance.vars.values())
                  if v.causality == pythonfmu.Fmi2Causality.output and v.initial != pythonfmu.Fmi2Initial.exact]
    if calculated:
        init = ET.SubElement(structure, "InitialUnknowns")
        for index in calculated:
            ET.SubElement(init, "Unknown", index=index)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def _write_fmu(kit: _Kit, role: str, data: dict, dest: Path, staging: Path) -> None:
    script, _, resource_name = _ALL_SCRIPTS[role]
    data = dict(data, guid=_guid(kit, role, data))
    payload = json_bytes(data)
    staging.mkdir(parents=True, exist_ok=True)
    (staging / resource_name).write_bytes(payload)
    instance = kit.slave_class(role)(instance_name="masfdi-builder", resources=str(staging))
    model_identifier = instance.modelName
    members = [("modelDescription.xml", _model_description(instance))]
    for platform, suffix, blob in kit.binaries:
        members.append((f"binaries/{platform}/{model_identifier}{suffix}", blob))
    members += [(f"resources/{name}", blob) for name, blob in kit.support.items()]
    members += [(f"resources/{resource_name}", payload),
                (f"resources/{script}", kit.scripts[role]),
                ("resources/slavemodule.txt", Path(script).stem.encode())]
    members += kit.pythonfmu
    dest.write_bytes(zip_bytes(sorted(members)))


# --------------------------------------------------------------------------- the network

# FMI 3.0 types by the FMI 2.0 type the contract names them with
_FMI3_TYPES = {"Float64": "Real", "Float32": "Real", "Int32": "Integer", "Int64": "Integer", "Boolean": "Boolean"}


def _declared(fmu: Path) -> dict[str, tuple[str, str]]:
    """variable -> (causality, type) of the FMU just written, from its modelDescription.xml; an FMI 3.0
    array variable is listed by its elements (``y[1]``, ``y[2]``, as the network names them)."""
    with zipfile.ZipFile(fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    out = {}
    for sv in root.find("ModelVariables"):
        if sv.tag == "ScalarVariable":  # FMI 2.0
            kind = next(child.tag for child in sv if child.tag in ("Real", "Integer", "Boolean", "String", "Enumeration"))
            out[sv.get("name")] = (sv.get("causality", "local"), kind)
            continue
        kind, causality = _FMI3_TYPES.get(sv.tag, sv.tag), sv.get("causality", "local")
        if causality == "independent":  # FMI 3.0's time variable: every FMU has one
            continue
        dims = [int(d.get("start")) for d in sv.findall("Dimension") if d.get("start") is not None]
        if not dims:
            out[sv.get("name")] = (causality, kind)
            continue
        for index in np.ndindex(*dims):
            out[element(sv.get("name"), *(k + 1 for k in index))] = (causality, kind)
    return out


def write_injector(agent: int, nu: int, episodes: list[dict], dest: Path, *, step: float, stop_time: float,
                   noise: dict, outputs: int = 0) -> Path:
    """The fault-injection FMU of ``agent`` (fmus/masfdi_injector.py): ``nu`` channels, the fault
    ``episodes`` ({"start", "stop", "amplitude": [nu values]}) and the disturbance ``noise``
    ({"power", "correlation_time", "seed"}) as its parameters' start values. ``outputs`` > 0: a sensor
    injector, whose first ``outputs`` channels are the plant's measured outputs and the rest its
    control inputs."""
    data = {"format": RESOURCE_FORMAT, "agent": int(agent), "nu": int(nu), **({"outputs": int(outputs)} if outputs else {}),
            "noise": {"power": float(noise["power"]), "correlation_time": float(noise["correlation_time"]),
                      "seed": int(noise["seed"])},
            "experiment": {"start_time": 0.0, "stop_time": float(stop_time), "step": float(step)},
            "episodes": [{"start": float(e["start"]), "stop": float(e["stop"]),
                          "amplitude": [float(v) for v in e["amplitude"]]} for e in episodes]}
    with tempfile.TemporaryDirectory(prefix="masfdi_injector_") as staging:
        _write_fmu(_Kit(), "injector", data, Path(dest), Path(staging))
    problems = contract_problems({"components": [{"name": f"agent{agent}_injector", "role": "injector"}],
                                  "connections": []}, {f"agent{agent}_injector": _declared(Path(dest))})
    if problems:
        raise ContractError(problems)
    return Path(dest)


def write_pythonfmu(kit, components: dict, out: Path, staging: Path, *, step: float, fmi: int, prepared,
                    model_description) -> None:
    """The pythonfmu backend (masfdi.build_fmus.backends): one pythonfmu FMU per component."""
    for name, (role, data) in components.items():
        _write_fmu(kit, role, data, out / f"{name}.fmu", staging / name)


def replaced_files(out_dir, ids) -> tuple[str, ...]:
    """The names in ``out_dir`` that a build of agents ``ids`` replaces or removes: network.json, every
    agent's FMUs, and the FMUs of a previous, larger network (:func:`build_network` removes those)."""
    out = Path(out_dir)
    names = [NETWORK_FILE] + [f"{component_name(i, role)}.fmu" for i in ids for role in ROLES]
    try:
        names += sorted(p.name for p in out.iterdir() if FMU_NAME.match(p.name))
    except OSError:   # no folder yet: nothing in it to replace
        pass
    return tuple(dict.fromkeys(names))


def build_network(design, out_dir, *, thresholds: Mapping[int, float] | None = None,
                  backend: str = "pythonfmu", observers_only: bool = False, fmi: int = 2,
                  plants: Mapping | None = None) -> Path:
    """Write ``agent{i}_{stimulus,plant,observer}.fmu`` and ``network.json`` for ``design`` into ``out_dir``.

    The files are written into a staging folder beside ``out_dir`` and moved into place only once every
    FMU is written and the network passes its contract check, all of them or none (an error or a signal
    leaves the previous build as it was, never a mix of two); the FMUs of a previous, larger network in
    ``out_dir`` are removed. Same inputs give byte-identical files.

    Parameters
    ----------
    design : Design
        A design of ``design_network`` or ``load_design`` (its spec has a scenario applied).
    out_dir : str or Path
        The network folder; it is created if missing.
    thresholds : mapping of int to float, optional
        Agent id -> J_th, baked in as the observers' default and listed in network.json; each must be
        finite and > 0. An agent left out (all of them with None) gets the no-threshold value
        ``NO_THRESHOLD`` (1e30): its observer raises no flag until a run sets ``J_th``.
    backend : str, optional
        ``"pythonfmu"`` (default: Python slaves) or ``"native"`` (generated C compiled with the system C
        compiler, see build_fmus/native.py); both give the same variables and, bit for bit, the same
        noise.
    observers_only : bool, optional
        The observer FMUs only, and a network.json without stimuli and plants, whose observers get each
        agent's y and u from the plant side (the system's inputs, build_fmus/interface.py).
    fmi : int, optional
        2 (default), or 3 for FMI 3.0 co-simulation FMUs with array variables (native backend only; the
        same model and C code behind another interface layer, build_fmus/native_c/masfdi_fmi3.c).
    plants : mapping, optional
        The resolved mappings of the agents whose plant is an FMU of the user's
        (``masfdi.plants.mapping.resolve_plants``); required when the spec has such agents.

    Returns
    -------
    Path
        ``out_dir``.

    Raises
    ------
    BuildError
        A bad design (not a ``Design``, no scenario applied, agents or gains that do not match the spec),
        bad thresholds, an unknown FMI version or backend, a backend that cannot build this network (FMI
        3.0 from pythonfmu; plant FMUs of the user's, or a decision rule without a C implementation, on
        native; no C compiler for native), a missing plant mapping, or an unusable output directory.
    ContractError
        The FMUs written break the network contract: a bug of masfdi's, not of the input; nothing is
        written then.

    Examples
    --------
    >>> design = masfdi.design_network(masfdi.load_spec(None).for_scenario("actuator"))
    >>> net = masfdi.build_network(design, "out/fmus", thresholds={1: 0.0221, 2: 0.0200, 3: 0.0223, 4: 0.0104})
    >>> sorted(f.name for f in net.glob("agent1_*.fmu"))
    ['agent1_observer.fmu', 'agent1_plant.fmu', 'agent1_stimulus.fmu']
    >>> native = masfdi.build_network(design, "out/native", backend="native", fmi=3)
    """
    versions = list(fmi_versions())
    if fmi not in versions or isinstance(fmi, bool):
        raise BuildError("fmi", repr(fmi), f"unknown FMI version; expected one of {', '.join(map(str, versions))}")
    chosen = check_backend(backend, fmi=fmi)
    rule = getattr(getattr(getattr(design, "spec", None), "evaluation", None), "decision_rule", DEFAULT_DECISION_RULE)
    if chosen.decides_in_c and not DECISION_RULES[rule].c_twin:
        raise BuildError("backend", backend, f"the {rule} decision rule has no C implementation; "
                         f"build with --backend {DEFAULT}")
    prepared = chosen.function("prepare")() if chosen.prepare else None
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BuildError(out, "(folder)", "exists and is not a directory")
    components = component_data(design, thresholds, plants)
    network = network_description(design, components, thresholds)
    if observers_only:
        network = observers_only_network(network)
        components = {name: rc for name, rc in components.items() if rc[0] == "observer"}
    parent = out.resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        # A build killed outright (SIGKILL) leaves its staging folder behind: the next build of the
        # same folder removes it, unless the process that made it (its pid is in the name) still runs.
        remove_dead(parent, re.compile(rf"^\.{re.escape(out.name)}\.(\d+)\..*\.tmp$"))
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise BuildError(out, "(folder)", f"cannot be created: {exc}") from None
    try:
        kit = _Kit()
        staging = tmp / ".staging"
        ours = {name: rc for name, rc in components.items() if "external" not in rc[1]}
        for name in components.keys() - ours.keys():  # the user's FMU, as it is, whatever the backend
            shutil.copyfile(components[name][1]["external"], tmp / f"{name}.fmu")
        chosen.function("write")(kit, ours, tmp, staging, step=float(design.spec.simulation.step), fmi=fmi,
                                 prepared=prepared, model_description=_model_description)
        shutil.rmtree(staging)
        problems = contract_problems(network, {name: _declared(tmp / f"{name}.fmu") for name in ours})
        if problems:  # a bug of masfdi's, not of the input: say so and write nothing
            raise ContractError.collected(problems)
        (tmp / NETWORK_FILE).write_text(dumps_network(network), encoding="utf-8")
        if not out.exists():
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o777 & ~umask)
            os.rename(tmp, out)
        else:   # all or nothing: a failed move puts the previous build back, never half of each
            new = {f"{name}.fmu" for name in components}
            stale = tuple(old.name for old in out.iterdir()   # FMUs of a previous, larger network
                          if FMU_NAME.match(old.name) and old.name not in new)
            replace_entries(tmp, out, remove=stale)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
