"""An agent's ``[agents.plant]`` table against its FMU: every problem found, then the resolved mapping.

:func:`resolve_plants` checks every external plant of a spec (with its scenario applied) against the
FMU's model description and raises one :class:`SpecError` listing every problem as
``file: agents[k].plant.field: problem``: a missing or unreadable FMU, an FMI version or interface
masfdi cannot run, no binary for this platform, an unknown variable, a wrong causality or type, a
start value of the wrong kind or size, a mapping that gives another number of channels than the
model has, a fault that cannot be injected. Nothing runs an FMU here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from math import prod
from pathlib import Path

import numpy as np

from masfdi.build_fmus.values import coerce, settable_problem
from masfdi.errors import SpecError
from masfdi.orchestrator.fmi import Description, DescriptionError, describe, range_problem
from masfdi.model.spec import Agent, Spec

GROUPS = ("u", "f", "d")
SETTABLE = ("parameter", "structuralParameter", "input")


@dataclass
class PlantMap:
    """What the builder, the plant check and linearize need of an external plant."""

    agent: int
    path: Path
    description: Description
    sizes: dict[int, int]                        # structural parameters by value reference
    channels: dict[str, list[str]]               # "u"/"f"/"d" -> the FMU input (element) of each channel
    outputs: list[str]                           # the FMU output (element) of each y channel
    start: dict[str, object]
    tolerance: float
    warn: float
    where: str
    inputs: list[str] = field(default_factory=list)               # distinct FMU inputs masfdi feeds
    feeds: list[list[tuple[str, int]]] = field(default_factory=list)  # per input, the channels added into it

    def __post_init__(self):
        order: dict[str, list[tuple[str, int]]] = {}
        for group in GROUPS:
            for k, name in enumerate(self.channels.get(group, [])):
                order.setdefault(name, []).append((group, k))
        self.inputs = list(order)
        self.feeds = list(order.values())

    @property
    def fmi(self) -> int:
        return self.description.fmi


def _elements(desc: Description, ref: str, sizes: dict[int, int]) -> list[str]:
    """The element names ``ref`` stands for (a scalar, one array element, or a whole array's elements)."""
    pairs = desc.resolve(ref, sizes)
    var = pairs[0][0]
    if not var.is_array:
        return [var.name]
    names = desc.elements(var, sizes)
    return [names[k] for _, k in pairs]


def _check_start(desc: Description, where: str, start: dict, problem) -> None:
    sizes = desc.sizes(start)
    for name, value in start.items():
        field_ = f"{where}.start.{name}"
        var = desc.variables.get(name)
        if var is None:
            base = desc.variables.get(name.split("[")[0])
            problem(field_, "is one element of an FMI 3.0 array: give the whole array (a list)"
                    if "[" in name and base is not None and base.is_array else f"no variable {name!r} in {desc.path.name}")
            continue
        # The one rule of what can be set (build_fmus/values.py, which cosim and the master apply to the
        # network this start value goes into): an output is the FMU's to compute, whatever its initial says.
        refused = settable_problem(var.causality, var.variability)
        if refused is None and var.causality == "local" and var.initial not in ("exact", "approx"):
            refused = "is a calculated local of the FMU, which cannot be set"
        if refused is None and var.causality not in (*SETTABLE, "local"):
            refused = f"is a {var.causality}, which cannot be set"
        if refused:
            problem(field_, refused)
            continue
        if var.kind == "other":
            problem(field_, f"has type {var.type}, which masfdi cannot set")
            continue
        count = prod(desc.shape(var, sizes)) if var.is_array else 1
        flat = np.asarray(value, dtype=object).ravel().tolist() if isinstance(value, list) else [value]
        if isinstance(value, list) and not var.is_array:
            problem(field_, f"is a scalar {var.type}, got a list of {len(flat)}")
            continue
        if var.is_array and not isinstance(value, list):
            problem(field_, f"is an array of {count} ({'x'.join(map(str, desc.shape(var, sizes)))}): give a list")
            continue
        if len(flat) != count:
            shape = "x".join(map(str, desc.shape(var, sizes))) if var.is_array else "1"
            problem(field_, f"needs {count} value(s) (shape {shape} with the structural parameters given), "
                            f"got {len(flat)}")
            continue
        if var.kind == "bool" and not all(isinstance(v, bool) for v in flat):
            problem(field_, f"is a {var.type}: give true or false")
        elif var.kind == "int" and not all(isinstance(v, int) and not isinstance(v, bool) for v in flat):
            problem(field_, f"is of type {var.type}: give whole numbers")
        elif var.kind == "float" and not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat):
            problem(field_, f"is of type {var.type}: give numbers")
        elif var.causality == "structuralParameter" and any(v < 0 for v in flat):
            problem(field_, "a structural parameter (a size) must be >= 0")
        elif var.kind == "int":
            for v in flat:   # the range of its type (a 32-bit Integer, a UInt8, ...): else wrapped on its way in
                try:
                    coerce(var.type, v)
                except ValueError as exc:
                    problem(field_, str(exc))
                    break
            else:   # within its type: then within the range it declares
                if range_problem(var, flat):
                    problem(field_, range_problem(var, flat) + f" in {desc.path.name}")
        elif range_problem(var, flat):
            problem(field_, range_problem(var, flat) + f" in {desc.path.name}")


def _map_group(desc: Description, where: str, key: str, refs, count: int, causality: str, sizes, problem):
    """The elements a mapping entry names, checked; None when it has a problem."""
    names: list[str] = []
    ok = True
    for ref in refs:
        try:
            elements = _elements(desc, ref, sizes)
        except KeyError as exc:
            problem(f"{where}.{key}", f"{exc.args[0]} in {desc.path.name}")
            ok = False
            continue
        var = desc.resolve(ref, sizes)[0][0]
        if var.causality != causality:
            problem(f"{where}.{key}", f"{ref!r} is a{'n' if var.causality[0] in 'aeiou' else ''} {var.causality} "
                                      f"of the FMU, not an {causality}")
            ok = False
        elif var.kind != "float":
            problem(f"{where}.{key}", f"{ref!r} has type {var.type}; masfdi exchanges real values "
                                      f"({'Real' if desc.fmi == 2 else 'Float64 or Float32'})")
            ok = False
        names += elements
    if ok and len(names) != count:
        problem(f"{where}.{key}", f"maps {len(names)} FMU {causality}(s) ({', '.join(names)}) but the agent's model has "
                                  f"{count} {key} channel(s)")
        ok = False
    return names if ok else None


def _co_simulated(path, field_: str, problem, advice: str) -> Description | None:
    """The description of an FMU of the user's that masfdi co-simulates; ``problem(field_, ...)`` for one it cannot
    read (then None), without a co-simulation interface (``advice``: what masfdi co-simulates it as, and what to
    do) or without a binary for this platform."""
    try:
        desc = describe(path)
    except DescriptionError as exc:
        problem(field_, f"{path}: {exc}")
        return None
    if desc.cs is None:
        problem(field_, f"{desc.path.name} is a model-exchange-only FMU (FMI {desc.fmi}.0); masfdi co-simulates {advice}")
    if not desc.runs_here:
        found = ", ".join(desc.platforms) or "none"
        problem(field_, f"{desc.path.name} has no binary for this platform ({desc.platform}); it has: {found}")
    return desc


def resolve_agent(spec: Spec, agent: Agent, problems: list[str]) -> PlantMap | None:
    """The agent's plant mapping resolved against its FMU; problems are appended (``file: field: problem``)."""
    p = agent.plant
    where = p.where
    before = len(problems)

    def problem(field_, text):
        problems.append(f"{spec.source}: {field_}: {text}")

    desc = _co_simulated(p.fmu, f"{where}.fmu", problem, "plants: export it with a co-simulation interface, or "
                                                              "take its matrices with masfdi linearize")
    if desc is None:
        return None
    start = p.start_values
    _check_start(desc, where, start, problem)
    sizes = desc.sizes(start)
    counts = {"u": agent.nu, "f": agent.nf, "d": agent.nd}
    channels = {}
    for key in GROUPS:
        refs = getattr(p, key)
        if refs is None or (key == "f" and refs == p.u and "u" not in channels):  # f = u: said once, for u
            continue
        got = _map_group(desc, where, key, refs, counts[key], "input", sizes, problem)
        if got is not None:
            channels[key] = got
    outputs = _map_group(desc, where, "y", p.y, agent.ny, "output", sizes, problem)
    if outputs is not None and len(set(outputs)) != len(outputs):
        dup = sorted({o for o in outputs if outputs.count(o) > 1})
        problem(f"{where}.y", f"maps the FMU output {dup[0]} to more than one output channel")
    if p.f is None:
        for f in spec.faults:
            if f.agent == agent.id:
                problem(f"{where}.f", f"missing: the fault of agent {agent.id} on [{f.start:g}, {f.stop:g}) s "
                                      f"(scenario {spec.scenario}) needs FMU inputs to enter the plant")
                break
    if len(problems) > before:
        return None
    return PlantMap(agent.id, desc.path, desc, sizes, channels, outputs, start, p.tolerance, p.warn, where)


def resolve_plants(spec: Spec) -> dict[int, PlantMap]:
    """Every external plant of ``spec`` (its scenario applied) resolved; one SpecError with every problem."""
    if spec.scenario is None and spec.external:
        raise SpecError(spec.source, "scenario", "apply a scenario first (spec.for_scenario): the plant mappings of "
                                                 "faults depend on it")
    problems: list[str] = []
    out = {}
    for agent in spec.agents:
        if agent.plant is not None:
            m = resolve_agent(spec, agent, problems)
            if m is not None:
                out[agent.id] = m
    if problems:
        raise SpecError.collected(problems)
    return out


def unmapped_disturbance(spec: Spec) -> list[str]:
    """One warning line per agent whose plant FMU gets no disturbance mapping while its model has d
    channels: masfdi's noise then never reaches that plant, which the console must say, since the
    calibration, the seeds and the plant check all silently change meaning for it."""
    lines = []
    for agent in spec.agents:
        p = agent.plant
        if p is not None and p.d is None and agent.nd and (np.any(agent.Bd) or np.any(agent.Dd)):
            lines.append(f"masfdi: warning: {spec.source}: {p.where}.d: not mapped: agent {agent.id}'s plant FMU gets "
                         "none of masfdi's disturbance, so its noise (if it makes its own) does not change with the "
                         "seeds, and the plant check does not check d")
    return lines


@dataclass
class ControllerMap:
    """An agent's controller FMU of the user's, resolved: what the builder and the exports need."""

    agent: int
    path: Path
    description: Description
    inputs: list[tuple[str, int]]   # (FMU input element, the agent's output channel it reads, 0-based)
    outputs: list[str]              # the FMU output element of each control channel
    start: dict[str, object]
    where: str

    @property
    def fmi(self) -> int:
        return self.description.fmi


def resolve_controller(spec: Spec, agent: Agent, problems: list[str]) -> ControllerMap | None:
    """The agent's ``[agents.controller]`` against its FMU; problems are appended (``file: field: problem``)."""
    c = agent.controller
    where = c.where
    before = len(problems)

    def problem(field_, text):
        problems.append(f"{spec.source}: {field_}: {text}")

    desc = _co_simulated(c.fmu, f"{where}.fmu", problem, "controllers: export it with a co-simulation interface")
    if desc is None:
        return None
    start = dict(c.start)
    _check_start(desc, where, start, problem)
    sizes = desc.sizes(start)
    def one(field_, name, causality):
        """The FMU variable ``name`` as one real element of ``causality``; None (and a problem) otherwise.
        The network wires the names as written, so a whole array stands for nothing here."""
        try:
            elements = _elements(desc, name, sizes)
        except KeyError as exc:
            problem(field_, f"{exc.args[0]} in {desc.path.name}")
            return None
        var = desc.resolve(name, sizes)[0][0]
        if var.causality != causality:
            problem(field_, f"{name!r} is a{'n' if var.causality[0] in 'aeiou' else ''} {var.causality} of "
                            f"{desc.path.name}, not an {causality}")
        elif var.kind != "float":
            problem(field_, f"{name!r} has type {var.type}; masfdi exchanges real values")
        elif elements != [name]:
            problem(field_, f"{name!r} is an array of {len(elements)} in {desc.path.name}: name one element "
                            f"({elements[0]}, ...)")
        else:
            return name
        return None

    inputs = [(name, channel - 1) for name, channel in c.inputs
              if one(f"{where}.inputs.{name}", name, "input") is not None]
    outputs = [name for k, name in enumerate(c.u) if one(f"{where}.u[{k}]", name, "output") is not None]
    if len(problems) > before:
        return None
    return ControllerMap(agent.id, desc.path, desc, inputs, outputs, start, where)


def resolve_controllers(spec: Spec) -> dict[int, ControllerMap]:
    """Every controller FMU of ``spec`` resolved; one SpecError with every problem."""
    problems: list[str] = []
    out = {}
    for agent in spec.agents:
        if agent.controller is not None:
            m = resolve_controller(spec, agent, problems)
            if m is not None:
                out[agent.id] = m
    if problems:
        raise SpecError.collected(problems)
    return out
