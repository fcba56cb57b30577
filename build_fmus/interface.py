"""The network's interface to a system around it: what an SSP importer or a one-FMU container
shows at its boundary.

Outputs, per observer of agent i (``m = b*ny + k`` as in the observer FMU, block b = the b-th
neighbour j_b, channel k, 1-based):

* ``agent{i}.decision`` (Integer): the agent observer i names faulty, 0 = none;
* ``agent{i}.neighbor{j_b}.J[k]`` (Real): the evaluation J[m] of the residual ``y{i}[k] - y{j_b}[k]``;
* ``agent{i}.neighbor{j_b}.flag[k]`` (Real 0/1): its flag.

Inputs: every observer input that no component of the network feeds, which is what the plant
side gives an observers-only network: ``agent{j}.y[k]`` and ``agent{j}.u[k]``, each feeding the
``y{j}[k]`` / ``u{j}[k]`` inputs of every observer that reads agent j. And every input of a masfdi
plant that nothing feeds: its disturbance ``agent{i}.d[k]``, which the plant reads only while its
``internal_noise`` is false (by default it makes its own noise). Exposed rather than left dangling, so
that an importer (FMU Manipulation Toolbox reports every unconnected input as an error) sees every
input of every component either connected or offered, with what it does in the description.

No network-level summary (e.g. "agents currently named") is offered: an SSP connection carries a
value and computes nothing, so a summary would need one more FMU, and under Jacobi coupling it would
lag the decisions by one step; the decisions are the summary.

Everything is derived from network.json and the observers' model descriptions (their variable
names), so a network unpacked from an SSP archive has the same interface as the one built.
"""
from __future__ import annotations

import re
import zipfile
import zlib
from dataclasses import dataclass
from xml.etree import ElementTree as ET

import numpy as np

from masfdi.errors import NetworkError

_OBSERVER = re.compile(r"^agent(\d+)_observer$")
_PLANT = re.compile(r"^agent(\d+)_plant$")
_SIGNAL = re.compile(r"^(y|u)(\d+)\[(\d+)\]$")
_FLAGS = re.compile(r"^flags(\d+)\[(\d+)\]$")
_CHANNEL = re.compile(r"^(J|flag)\[(\d+)\]$")


@dataclass(frozen=True)
class Port:
    """One connector of the system: ``kind`` "input" feeds every (component, variable) in ``ends``;
    "output" is fed by its single end."""
    name: str
    kind: str
    type: str
    ends: tuple[tuple[str, str], ...]
    description: str = ""


def observer_agent(component: dict) -> int | None:
    """The agent of an observer component of network.json, None for other roles."""
    if "role" in component:
        return int(component["agent"]) if component["role"] == "observer" else None
    match = _OBSERVER.match(component["name"])  # a network unpacked from an SSP has names only
    return int(match.group(1)) if match else None


def plant_agent(component: dict) -> int | None:
    """The agent of a masfdi plant component of network.json (not a plant FMU of the user's), else None."""
    if component.get("external"):
        return None
    if "role" in component:
        return int(component["agent"]) if component["role"] == "plant" else None
    match = _PLANT.match(component["name"])
    return int(match.group(1)) if match else None


def system_interface(net: dict, descriptions: dict, where: str = "network.json") -> list[Port]:
    """The system's inputs (first) and outputs of network ``net``; ``descriptions`` maps component name ->
    fmpy ModelDescription. Raises :class:`NetworkError` for an observer input that neither a component
    nor the plant side can feed (a neighbour's flags without that neighbour's observer)."""
    fed = {tuple(c["to"]) for c in net["connections"]}
    inputs: dict[str, list] = {}
    input_types: dict[str, str] = {}
    outputs: list[Port] = []
    problems = []
    disturbances: list[Port] = []
    for comp in net["components"]:
        plant = plant_agent(comp) if comp["name"] in descriptions else None
        if plant is not None:
            for v in _scalars(descriptions[comp["name"]]):
                if v.causality == "input" and (comp["name"], v.name) not in fed:
                    disturbances.append(Port(
                        f"agent{plant}.{v.name}", "input", v.type, ((comp["name"], v.name),),
                        f"{comp['name']}.{v.name}: read only while its internal_noise is false (by default the "
                        "plant makes its own noise and this input is left at its start value)"))
        agent = observer_agent(comp)
        if agent is None:
            continue
        name = comp["name"]
        variables = _scalars(descriptions[name])
        members: list[int] = []
        ny = 0
        for v in variables:
            match = _SIGNAL.match(v.name) if v.causality == "input" else None
            if match and match.group(1) == "y":
                j = int(match.group(2))
                if j not in members:
                    members.append(j)
                ny += j == agent
            if v.causality != "input" or (name, v.name) in fed:
                continue
            if match:
                signal = f"agent{match.group(2)}.{match.group(1)}[{match.group(3)}]"
                inputs.setdefault(signal, []).append((name, v.name))
                input_types[signal] = v.type
            elif _FLAGS.match(v.name):
                problems.append(f"{where}: connections: {name}.{v.name} is fed by nothing (the observer of agent "
                                f"{_FLAGS.match(v.name).group(1)} is not in the network)")
        if not members or members[0] != agent or ny == 0:
            problems.append(f"{where}: components: {name} has no inputs y{agent}[k] of its own agent")
            continue
        first = len(outputs)
        for v in variables:
            if v.causality != "output":
                continue
            if v.name == "decision":  # first: the one output most users read
                outputs.insert(first, Port(f"agent{agent}.decision", "output", v.type, ((name, v.name),)))
                continue
            match = _CHANNEL.match(v.name)
            if not match:
                continue
            m = int(match.group(2)) - 1
            block, k = divmod(m, ny)
            if block + 1 >= len(members):
                problems.append(f"{where}: components: {name}.{v.name} has no neighbour block "
                                f"({len(members) - 1} neighbours of {ny} channels)")
                continue
            outputs.append(Port(f"agent{agent}.neighbor{members[block + 1]}.{match.group(1)}[{k + 1}]", "output",
                                v.type, ((name, v.name),)))
    if problems:
        raise NetworkError.collected(problems)
    ins = [Port(n, "input", input_types[n], tuple(ends)) for n, ends in sorted(inputs.items(), key=_input_order)]
    return ins + disturbances + outputs


@dataclass(frozen=True)
class _Scalar:
    name: str
    causality: str
    type: str


_FMI2_TYPE = {"Float64": "Real", "Float32": "Real", "Int32": "Integer", "Boolean": "Boolean"}


def _scalars(md) -> list[_Scalar]:
    """The variables of an fmpy ModelDescription as FMI 2.0 scalars: an FMI 3.0 array ``y`` of fixed size
    n becomes ``y[1]`` ... ``y[n]`` (the names the master and network.json use), its type FMI 2.0's."""
    out = []
    for v in md.modelVariables:
        dims = [int(d.start) for d in getattr(v, "dimensions", None) or [] if d.start is not None]
        vtype = _FMI2_TYPE.get(v.type, v.type)
        if not dims:
            out.append(_Scalar(v.name, v.causality, vtype))
            continue
        for index in np.ndindex(*dims):
            out.append(_Scalar(f"{v.name}[{','.join(str(i + 1) for i in index)}]", v.causality, vtype))
    return out


def _input_order(item) -> tuple:
    """agent, then y before u, then channel."""
    match = re.match(r"^agent(\d+)\.(y|u)\[(\d+)\]$", item[0])
    return int(match.group(1)), match.group(2) == "u", int(match.group(3))


def read_description(fmu_path, component: str, *, validate: bool = False, error=NetworkError):
    """The model description of ``component``'s FMU at ``fmu_path``. The one place that says which FMU
    of a network cannot be read: a truncated or damaged archive, a missing or malformed
    modelDescription.xml is the input's problem (``error``, an InputError), named by the component
    and its file, never by the component read before it."""
    from fmpy import read_model_description

    try:
        return read_model_description(str(fmu_path), validate=validate)
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, ET.ParseError, KeyError) as exc:
        raise error(fmu_path, component, f"is not a readable FMU ({exc})") from None
    except Exception as exc:  # fmpy's and lxml's checks of the XML raise plain Exceptions in their own words
        raise error(fmu_path, component, f"is not a usable FMU: {exc}") from None


def loadable_problem(fmu_path, md) -> str | None:
    """Why the co-simulation binary of the FMU at ``fmu_path`` (model description ``md``) would crash the
    process that loads it rather than fail, or None: a shared library cut short (loading a truncated
    ELF file dies of SIGBUS) or, in a pythonfmu FMU, a slave module its resources do not hold (its
    wrapper then crashes); and a binary for this platform that is missing."""
    import struct

    from fmpy import platform, platform_tuple, sharedLibraryExtension

    if md.coSimulation is None:
        return None
    here = platform_tuple if str(md.fmiVersion).startswith("3") else platform
    binary = f"binaries/{here}/{md.coSimulation.modelIdentifier}{sharedLibraryExtension}"
    try:
        with zipfile.ZipFile(fmu_path) as zf:
            names = set(zf.namelist())
            blob = zf.read(binary) if binary in names else None
            module = zf.read("resources/slavemodule.txt").decode("utf-8", "replace").strip() \
                if "resources/slavemodule.txt" in names else None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        return f"is not a readable FMU ({exc})"
    if blob is None:
        return f"has no binary for this platform ({binary} is missing)"
    if module is not None and f"resources/{module}" not in names and f"resources/{module}.py" not in names:
        return f"is a pythonfmu FMU without its slave module (resources/{module} is missing)"
    if blob[:4] == b"\x7fELF" and blob[4:6] == b"\x02\x01":  # 64-bit little-endian ELF
        size = len(blob)
        cut = size < 64
        if not cut:
            phoff, shoff = struct.unpack_from("<QQ", blob, 0x20)
            phentsize, phnum, shentsize, shnum = struct.unpack_from("<HHHH", blob, 0x36)
            cut = phoff + phnum * phentsize > size or shoff + shnum * shentsize > size
            for k in range(0 if cut else phnum):
                offset, filesz = struct.unpack_from("<QQ", blob, phoff + k * phentsize + 8)[0], \
                    struct.unpack_from("<Q", blob, phoff + k * phentsize + 32)[0]
                cut = cut or offset + filesz > size
        if cut:
            return f"has a truncated binary ({binary}, {size} bytes)"
    return None


def read_descriptions(network_dir, net: dict, components=None) -> dict:
    """``{component: model description}`` of ``net``'s ``components`` (default: all), read from
    ``network_dir`` by :func:`read_description`."""
    from pathlib import Path

    from masfdi.network import NETWORK_FILE, unfed_inputs

    network_dir = Path(network_dir)
    found = {c["name"]: read_description(network_dir / c["fmu"], c["name"]) for c in net["components"]
             if components is None or c["name"] in components}
    if components is None:
        # An input of a masfdi FMU that nothing feeds would run on its start value: a silently wrong network.
        unfed = unfed_inputs(net, {name: declared_elements(md) for name, md in found.items()})
        if unfed:
            raise NetworkError.collected([f"{network_dir / NETWORK_FILE}: connections: no connection feeds "
                                          f"{inst}.{var}, an input of a masfdi FMU (it would keep its start value)"
                                          for inst, var in unfed])
    return found


def declared_elements(md) -> dict[str, tuple[str, str]]:
    """variable -> (causality, type) of an fmpy model description, an FMI 3.0 array by element (``y[1]``, ...,
    as connections name them) where its sizes are fixed or given by a structural parameter's start."""
    start = {v.valueReference: v.start for v in md.modelVariables}
    out = {}
    for v in md.modelVariables:
        dims = getattr(v, "dimensions", None) or []
        try:
            sizes = [int(d.start if d.start is not None else start[d.valueReference]) for d in dims]
        except (KeyError, TypeError, ValueError):
            continue   # a size this description does not say: not one of masfdi's FMUs
        if not sizes:
            out[v.name] = (v.causality, v.type)
        for index in np.ndindex(*sizes) if sizes else ():
            out[f"{v.name}[{','.join(str(k + 1) for k in index)}]"] = (v.causality, v.type)
    return out


def read_interface(network_dir, net: dict | None = None) -> list[Port]:
    """:func:`system_interface` of the network folder ``network_dir`` (its network.json unless ``net``
    is given), reading the observers' model descriptions."""
    from pathlib import Path

    from masfdi.network import read_network

    network_dir = Path(network_dir)
    net = read_network(network_dir) if net is None else net
    descriptions = read_descriptions(network_dir, net, {c["name"] for c in net["components"]
                                                        if observer_agent(c) is not None or plant_agent(c) is not None})
    return system_interface(net, descriptions, str(network_dir / "network.json"))
