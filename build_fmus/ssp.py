"""SSP 1.0 export of a built network, and a reader-side check of an SSP archive.

``export_ssp(network_dir, out_file)`` reads ``network_dir/network.json`` (written by
``build_fmus.builder.build_network``) and writes one ``.ssp`` archive:

* ``SystemStructure.ssd`` at the root of the zip, every FMU under ``resources/``;
* one ``ssd:Component`` per FMU with its connectors typed (``<ssc:Real/>`` ...):
  every input and output of the FMU plus the parameters that are bound;
* every connection of ``network.json`` as a plain output-to-input ``ssd:Connection``;
* ``ssd:ParameterBindings`` with an inline ``ssv:ParameterSet`` per component holding
  the values a run needs (``network.json`` "parameters", overridden by ``parameters=``);
* ``ssd:DefaultExperiment`` (startTime, stopTime) with the Open Simulation Platform
  annotation ``osp:FixedStepAlgorithm baseStepSize``.

Two forms (docs/fmi-tools.md has what each engine did with each):

* the default, a closed system: components, their wiring and bindings, no connector of the system
  itself. Ecos 0.7.2 stops at the first connection without ``startElement``/``endElement`` ("No
  element named: ..."), and libcosim 0.0.6 wants both on every connection, so the form every engine
  runs as it is has none;
* ``interface=True`` (always for ``observers_only``): the system's connectors of
  build_fmus/interface.py, each connected to its component by a connection without
  ``startElement``/``endElement`` (SSP 1.0's way of naming the system's own connector), for an importer
  that embeds the archive as a subsystem, and for FMU Manipulation Toolbox's SSP reader, which makes
  its container's ports from exactly those connections.

Every component's parameters are in a parameter set of the same name, :data:`PARAMETER_SET`: Ecos
applies the bindings only of the set it is told to (``--parameterSet masfdi``) and collects the sets
by name across components, so one name per component would let it apply one component's only.

The namespace prefixes are exactly ``ssd:``, ``ssc:``, ``ssv:`` and ``osp:``, because
libcosim's parser matches the prefixed tag names literally. The bytes are deterministic
(fixed zip timestamps and permissions, fixed member order) and the file is written
atomically (temporary file in the same folder, then ``os.replace``).

``check_ssp(path)`` returns a list of one-line problems (empty when the archive is
fine): schema validation with ``fmpy.ssp`` plus the cross references a simulator
needs (components, connectors, sources, parameter names, connection kinds and types).
"""
from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

from masfdi.contract import renamed
from masfdi.errors import NetworkError, SSPError
from masfdi.files import atomic_write, zip_bytes, zip_damage
from masfdi.network import NETWORK_FILE, NETWORK_FORMAT, dumps_network, read_network
from masfdi.network import observers_only as network_observers_only
from masfdi.build_fmus.interface import read_description, system_interface
from masfdi.build_fmus.values import coerce, setting

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}
OSP_ANNOTATION_TYPE = "com.opensimulationplatform"
FMU_MIME = "application/x-fmu-sharedlibrary"
PARAMETER_SET_MIME = "application/x-ssp-parameter-set"
SSD_NAME = "SystemStructure.ssd"
PARAMETER_SET = "masfdi"
# What the two forms need from the engines masfdi was measured with (docs/fmi-tools.md).
INTERFACE_NOTE = ("the system's connectors are wired by connections without startElement/endElement, which "
                  "Ecos 0.7.2 refuses ('No element named') and libcosim 0.0.6 cannot parse (masfdi's libcosim "
                  "engine drops them first); for those engines use the default archive (no --interface)")

_TYPES = ("Real", "Integer", "Boolean", "String", "Enumeration")


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


# --------------------------------------------------------------------------- values

def _format_value(vtype: str, value) -> str:
    """``value`` as an SSP binding of a ``vtype`` variable, checked by the one parser of set values
    (:func:`masfdi.build_fmus.values.coerce`)."""
    if vtype == "String":
        return str(value)
    value = coerce(vtype, value)
    if vtype == "Boolean":
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)  # repr: the exact double comes back


def _flatten(name: str, value, variables: dict) -> dict:
    """Expand a list value onto FMI structured names: x0=[a, b] -> x0[1], x0[2]; a matrix onto
    m[1,1], m[2,1] ... (no masfdi FMU declares one; a user's FMU may)."""
    if not isinstance(value, (list, tuple)):
        return {name: value}
    try:
        import numpy as np

        arr = np.asarray(value, dtype=object)
    except Exception:  # pragma: no cover - ragged lists
        arr = None
    out = {}
    if arr is None or arr.ndim == 0:
        return {name: value}
    for idx in np.ndindex(arr.shape):
        out[f"{name}[{','.join(str(i + 1) for i in idx)}]"] = arr[idx]
    if not all(k in variables for k in out) and arr.ndim == 1:
        # a vector stored against 2-D names with one column, e.g. m[e,1]
        alt = {f"{name}[{i + 1},1]": arr[i] for i in range(arr.shape[0])}
        if all(k in variables for k in alt):
            return alt
    return out


def known_parameters(where: str, inst: str, values: dict, variables: dict, problems: list[str]) -> dict:
    """``values`` of component ``inst`` expanded onto structured names (``_flatten``), keeping
    the names ``variables`` has and reporting the others into ``problems``."""
    flat = {}
    for name, value in values.items():
        if isinstance(value, (list, tuple)) and name in variables:   # else J_th[1], J_th[2]: "no variable"
            problems.append(f"{where}: parameters: '{inst}.{name}' is a scalar: give one value, not a list")
            continue
        flat.update(_flatten(name, value, variables))
    known = {}
    for name, value in flat.items():
        if name in variables:
            known[name] = value
        else:
            new = renamed(name)
            problems.append(f"{where}: parameters: '{inst}' has no variable '{name}'" + (f" (it is {new} now)" if new else ""))
    return known


def merge_parameters(base: dict | None, override: dict | None) -> dict[str, dict]:
    """{instance: {variable: value}} from network.json merged with an override.

    The override may be nested ({"agent1_observer": {"J_th": 0.1}}) or flat
    ({"agent1_observer.J_th": 0.1}); later values win."""
    merged: dict[str, dict] = {k: dict(v) for k, v in (base or {}).items()}
    for key, value in (override or {}).items():
        if isinstance(value, dict):
            merged.setdefault(key, {}).update(value)
        else:
            if "." not in key:
                raise SSPError.collected([f"parameters: '{key}': expected 'instance.variable' or a dict per instance"])
            inst, var = key.split(".", 1)
            merged.setdefault(inst, {})[var] = value
    return merged


# --------------------------------------------------------------------------- network

def _variables(md) -> dict:
    """name -> (causality, type, variability) from an fmpy ModelDescription."""
    return {v.name: (v.causality, v.type, v.variability) for v in md.modelVariables}


# FMI 3.0 types by the SSP 1.0 connector type that carries them
_SSP_TYPES = {"Float64": "Real", "Float32": "Real", "Int8": "Integer", "UInt8": "Integer", "Int16": "Integer",
              "UInt16": "Integer", "Int32": "Integer", "UInt32": "Integer", "Int64": "Integer", "UInt64": "Integer"}
_ELEMENT = re.compile(r"^(.+)\[(\d+(?:,\d+)*)\]$")


class _Connectable:
    """name -> (causality, SSP type, variability) of an FMU as an SSP names its variables: FMI 2.0's as they
    are; an FMI 3.0 array by its elements (``y[1]``, ``A[1,2]``: 1-based, row-major, as the master and
    network.json name them; SSP 1.0 has no arrays), its type as the SSP type that carries it."""

    def __init__(self, md):
        self.fmi3 = str(md.fmiVersion).startswith("3")
        self.plain = {v.name: (v.causality, _SSP_TYPES.get(v.type, v.type), v.variability) for v in md.modelVariables}
        self.arrays = {v.name: len(v.dimensions) for v in md.modelVariables if self.fmi3 and getattr(v, "dimensions", None)}

    def get(self, name: str):
        if name in self.plain and name not in self.arrays:
            return self.plain[name]
        hit = _ELEMENT.match(name)
        if hit and self.arrays.get(hit.group(1)) == hit.group(2).count(",") + 1:
            return self.plain[hit.group(1)]
        return None

    def __contains__(self, name: str) -> bool:
        return self.get(name) is not None

    def __getitem__(self, name: str):
        return self.get(name)


# --------------------------------------------------------------------------- export

def _build_ssd(net: dict, mds: dict, params: dict, start: float, stop: float | None, step: float | None,
               name: str, worker_threads: int | None = None, ports=(), unfed: dict | None = None) -> bytes:
    """``unfed``: (component, input) -> why nothing feeds it, written as the connector's description."""
    unfed = unfed or {}
    for p, uri in NS.items():
        ET.register_namespace(p, uri)
    root = ET.Element(_q("ssd", "SystemStructureDescription"),
                      {"name": name, "version": "1.0", "generationTool": "masfdi build_fmus.ssp"})
    system = ET.SubElement(root, _q("ssd", "System"), {"name": name})
    if ports:
        # The system's own connectors (build_fmus/interface.py): what an importer embedding it sees.
        sys_conns = ET.SubElement(system, _q("ssd", "Connectors"))
        for port in ports:
            attrs = {"name": port.name, "kind": port.kind}
            if port.description:
                attrs["description"] = port.description
            c = ET.SubElement(sys_conns, _q("ssd", "Connector"), attrs)
            ET.SubElement(c, _q("ssc", port.type))
    elements = ET.SubElement(system, _q("ssd", "Elements"))
    kinds = {}
    for comp in net["components"]:
        inst = comp["name"]
        variables = _variables(mds[inst])
        bound = params.get(inst, {})
        el = ET.SubElement(elements, _q("ssd", "Component"),
                           {"name": inst, "type": FMU_MIME, "source": f"resources/{Path(comp['fmu']).name}"})
        conns = ET.SubElement(el, _q("ssd", "Connectors"))
        for vname, (caus, vtype, _var) in variables.items():
            if caus in ("input", "output") or (caus == "parameter" and vname in bound):
                attrs = {"name": vname, "kind": caus}
                if (inst, vname) in unfed:
                    attrs["description"] = unfed[(inst, vname)]
                c = ET.SubElement(conns, _q("ssd", "Connector"), attrs)
                ET.SubElement(c, _q("ssc", vtype))
                kinds[(inst, vname)] = (caus, vtype)
        if bound:
            pbs = ET.SubElement(el, _q("ssd", "ParameterBindings"))
            pb = ET.SubElement(pbs, _q("ssd", "ParameterBinding"), {"type": PARAMETER_SET_MIME})
            pv = ET.SubElement(pb, _q("ssd", "ParameterValues"))
            ps = ET.SubElement(pv, _q("ssv", "ParameterSet"), {"version": "1.0", "name": PARAMETER_SET})
            plist = ET.SubElement(ps, _q("ssv", "Parameters"))
            for vname, value in bound.items():  # already validated and in FMU order
                vtype = variables[vname][1]
                p = ET.SubElement(plist, _q("ssv", "Parameter"), {"name": vname})
                ET.SubElement(p, _q("ssv", vtype), {"value": _format_value(vtype, value)})
    connections = ET.SubElement(system, _q("ssd", "Connections"))
    for c in net.get("connections", []):
        (a, av), (b, bv) = c["from"], c["to"]
        ET.SubElement(connections, _q("ssd", "Connection"),
                      {"startElement": a, "startConnector": av, "endElement": b, "endConnector": bv})
    # A connection without startElement (endElement) starts (ends) at a connector of the system itself.
    for port in ports:
        for comp, var in port.ends:
            attrs = ({"startConnector": port.name, "endElement": comp, "endConnector": var} if port.kind == "input"
                     else {"startElement": comp, "startConnector": var, "endConnector": port.name})
            ET.SubElement(connections, _q("ssd", "Connection"), attrs)
    if not len(connections):
        system.remove(connections)
    exp_attrs = {"startTime": _format_value("Real", start)}
    if stop is not None:
        exp_attrs["stopTime"] = _format_value("Real", stop)
    exp = ET.SubElement(root, _q("ssd", "DefaultExperiment"), exp_attrs)
    if step is not None:
        anns = ET.SubElement(exp, _q("ssd", "Annotations"))
        ann = ET.SubElement(anns, _q("ssc", "Annotation"), {"type": OSP_ANNOTATION_TYPE})
        alg = ET.SubElement(ann, _q("osp", "Algorithm"))
        attrs = {"baseStepSize": _format_value("Real", step)}
        if worker_threads is not None:
            attrs["numWorkerThreads"] = str(int(worker_threads))
        ET.SubElement(alg, _q("osp", "FixedStepAlgorithm"), attrs)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def _check_export(net: dict, mds: dict, params: dict, where: str) -> dict:
    """Validate connections and parameters against the FMUs; return parameters expanded
    onto FMU variable names, in the FMU's variable order."""
    problems = []
    for k, c in enumerate(net.get("connections", [])):
        (a, av), (b, bv) = c["from"], c["to"]
        va, vb = _variables(mds[a]), _variables(mds[b])
        label = f"{where}: connections[{k}] {a}.{av} -> {b}.{bv}"
        if av not in va:
            problems.append(f"{label}: '{a}' has no variable '{av}'")
        elif va[av][0] != "output":
            problems.append(f"{label}: '{a}.{av}' is a {va[av][0]}, not an output")
        if bv not in vb:
            problems.append(f"{label}: '{b}' has no variable '{bv}'")
        elif vb[bv][0] != "input":
            problems.append(f"{label}: '{b}.{bv}' is a {vb[bv][0]}, not an input")
        if av in va and bv in vb and va[av][1] != vb[bv][1]:
            problems.append(f"{label}: type mismatch {va[av][1]} -> {vb[bv][1]}")
    out = {}
    for inst, values in params.items():
        if inst not in mds:
            problems.append(f"{where}: parameters: no component named '{inst}'")
            continue
        variables = _variables(mds[inst])
        described = {v.name: v for v in mds[inst].modelVariables}
        flat = known_parameters(where, inst, values, variables, problems)
        for name, value in flat.items():
            caus, vtype, variability = variables[name]
            if caus not in ("parameter", "input") or variability == "constant":
                problems.append(f"{where}: parameters: '{inst}.{name}' is a {variability} {caus}, cannot be bound")
                continue
            if vtype not in _TYPES[:4]:
                problems.append(f"{where}: parameters: '{inst}.{name}' has unsupported type {vtype}")
                continue
            try:
                flat[name] = setting(described[name], value) if vtype != "String" else value
            except ValueError as exc:
                problems.append(f"{where}: parameters: '{inst}.{name}' {exc}")
        order = list(variables)
        out[inst] = {n: flat[n] for n in sorted(flat, key=order.index)}
    if problems:
        raise SSPError.collected(problems)
    return {k: v for k, v in out.items() if v}


def export_ssp(network_dir: Path, out_file: Path, *, parameters: dict | None = None, start: float = 0.0,
               stop: float | None = None, step: float | None = None, worker_threads: int | None = 1,
               observers_only: bool = False, interface: bool | None = None) -> Path:
    """Write ``out_file`` (an SSP 1.0 archive) for the network in ``network_dir``.

    The archive holds the system structure (SystemStructure.ssd: components, connections, parameter
    bindings, the run's start and stop time, and the step in the OSP annotation) and the network's
    FMUs, so other FMI tools run the same network. By default it is a closed system, the form Ecos
    and libcosim run as it is (module docstring); with ``interface`` it also has the system's own
    connectors. Only FMI 2.0 FMUs are taken. The file is written atomically: a refused export writes
    nothing.

    Parameters
    ----------
    network_dir : Path
        A network folder of ``build_network`` (network.json and its FMUs).
    out_file : Path
        The archive to write (``.ssp``); its folder is created if missing.
    parameters : dict, optional
        ``{instance: {variable: value}}`` or ``{"instance.variable": value}``, overriding
        ``network.json`` "parameters"; list values are expanded onto FMI structured names.
    start : float, optional
        Start time of the run in s (default 0).
    stop : float, optional
        Stop time in s, > ``start``; default ``network.json`` "stop_time".
    step : float, optional
        Communication step in s, > 0; default ``network.json`` "step".
    worker_threads : int or None, optional
        Goes into the OSP annotation (``numWorkerThreads``, an OSP extension that other tools
        ignore), >= 1; default 1: pythonfmu FMUs serialise on the host's GIL, so more worker threads
        cannot step them in parallel (libcosim's default is one per core). None leaves it out.
    observers_only : bool, optional
        Only the observers (their FMUs and the connections between them); the system's inputs are
        what the plant side gives them (each agent's y and u).
    interface : bool or None, optional
        The system's own connectors, those of ``masfdi.build_fmus.interface.system_interface`` (each
        observer's decision, J and flags; the plants' disturbance inputs; the plant-side inputs of an
        observers-only network), each connected to its components. Default (None): only for
        ``observers_only``, whose inputs are its reason to exist. Without it an input nothing feeds
        says so in its connector's description.

    Returns
    -------
    Path
        ``out_file``.

    Raises
    ------
    SSPError
        Naming the file, the element and the problem: a bad ``step``, ``stop`` or
        ``worker_threads``; parameters for components an observers-only archive leaves out, or that
        the FMUs do not declare or cannot bind; an FMU that cannot be read, or of FMI 3.0; two
        different FMUs with one file name; connections or a system interface that do not fit the
        FMUs.
    NetworkError
        ``network_dir`` holds no network.json, or one inconsistent with its FMUs.
    """

    network_dir, out_file = Path(network_dir), Path(out_file)
    net = read_network(network_dir)
    where = str(network_dir / "network.json")
    if observers_only:
        full, net = net, network_observers_only(net)
        dropped = {c["name"] for c in full["components"]} - {c["name"] for c in net["components"]}
        asked = sorted({key.split(".", 1)[0] for key in (parameters or {})} & dropped)
        if asked:
            raise SSPError.collected([f"{where}: parameters: '{name}': an observers-only archive carries no plants "
                                      "or stimuli (their signals are its inputs)" for name in asked])
    stop = net.get("stop_time") if stop is None else stop
    step = net.get("step") if step is None else step
    if step is not None and not float(step) > 0:
        raise SSPError.collected([f"{where}: step: must be > 0, got {step}"])
    if stop is not None and not float(stop) > float(start):
        raise SSPError.collected([f"{where}: stop_time: must be > start ({start}), got {stop}"])
    mds, blobs = {}, {}
    for comp in net["components"]:
        fmu = network_dir / comp["fmu"]
        mds[comp["name"]] = read_description(fmu, comp["name"], error=SSPError)
        arc = f"resources/{fmu.name}"
        if arc in blobs and blobs[arc][0] != fmu.resolve():
            raise SSPError.collected([f"{where}: components: two different FMUs share the file name '{fmu.name}'"])
        blobs[arc] = (fmu.resolve(), fmu.read_bytes())
    newer = [c for c in net["components"] if not str(mds[c["name"]].fmiVersion).startswith("2")]
    if newer:   # one line for the network: the reason is the same for each of its FMUs
        first = newer[0]
        raise SSPError.collected([
            f"{network_dir / first['fmu']}: (FMU): {first['name']} is an FMI {mds[first['name']].fmiVersion} FMU "
            f"({len(newer)} of the network's {len(net['components'])} are); the SSP export and the libcosim engine "
            "(which runs the export) take FMI 2.0 FMUs only: SSP 1.0 connects scalars, not FMI 3.0 arrays, and no "
            "engine measured runs such an archive (Ecos 0.7.2 loads it but reads and passes every array as 0.0; "
            "libcosim and FMU Manipulation Toolbox take FMI 2.0 only): run it with the fmpy engine"])
    params = _check_export(net, mds, merge_parameters(net.get("parameters"), parameters), where)
    try:
        ports = system_interface(net, mds, where)
    except NetworkError as exc:
        raise SSPError.collected(exc.problems) from None
    if interface is None:
        interface = observers_only
    elif observers_only and not interface:
        raise SSPError.collected([f"{where}: interface: an observers-only archive is its interface (its inputs "
                                  "are the plant side's signals); it cannot be written without it"])
    unfed = {end: port.description for port in ports if port.kind == "input" and port.description
             for end in port.ends}
    name = re.sub(r"[^A-Za-z0-9_]", "_", f"masfdi_{net.get('scenario', 'network')}")
    if worker_threads is not None and int(worker_threads) < 1:
        raise SSPError.collected([f"{where}: worker_threads: must be >= 1, got {worker_threads}"])
    ssd = _build_ssd(net, mds, params, float(start), None if stop is None else float(stop),
                     None if step is None else float(step), name, worker_threads,
                     ports if interface else (), {} if interface else unfed)
    members = [(SSD_NAME, ssd)] + [(arc, blobs[arc][1]) for arc in sorted(blobs)]
    atomic_write(out_file, zip_bytes(members))
    return out_file


# --------------------------------------------------------------------------- check

def _schema_problems(path: Path) -> list[str]:
    from fmpy.ssp.ssd import read_ssd

    try:
        read_ssd(str(path), validate=True)
    except Exception as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        if lines and lines[0].startswith("Failed to validate"):
            lines = lines[1:] or lines
        return [f"{path}: {SSD_NAME}: schema: {ln}" for ln in lines] or [f"{path}: {SSD_NAME}: {exc!r}"]
    return []


def check_ssp(path) -> list[str]:
    """Problems with an SSP archive (empty list = fine), one line each, naming the file,
    the element and the problem: SSP 1.0 schema validity (via ``fmpy.ssp``), namespace
    prefixes libcosim needs, component sources present in the archive, connectors typed
    and present in the FMU, connections between existing output and input connectors of
    equal type, and bound parameters that exist in the FMU."""
    from lxml import etree
    from fmpy import read_model_description

    path = Path(path)
    if not path.is_file():
        return [f"{path}: not found"]
    if not zipfile.is_zipfile(path):
        return [f"{path}: not a zip archive (an .ssp file is a zip with {SSD_NAME} at its root)"]
    damage = zip_damage(path)
    if damage:
        return [f"{path}: {damage}"]
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        if SSD_NAME not in names:
            return [f"{path}: {SSD_NAME} missing at the root of the archive"]
        try:
            root = etree.fromstring(zf.read(SSD_NAME))
        except etree.XMLSyntaxError as exc:
            return [f"{path}: {SSD_NAME}: not well-formed XML: {exc}"]
        problems = _schema_problems(path)

        # prefixes: libcosim matches 'ssd:Component' etc. literally
        for el in root.iter():
            if not isinstance(el.tag, str):
                continue
            for p, uri in NS.items():
                if el.tag.startswith(f"{{{uri}}}") and el.prefix != p:
                    problems.append(f"{path}: {SSD_NAME}: line {el.sourceline}: element "
                                    f"'{etree.QName(el).localname}' uses prefix '{el.prefix}', expected '{p}:'")
                    break

        ssd = f"{{{NS['ssd']}}}"
        system = root.find(f"{ssd}System")
        if system is None:
            return problems + [f"{path}: {SSD_NAME}: ssd:System missing"]
        connectors: dict[str, dict[str, tuple[str, str]]] = {}
        for comp in system.iterfind(f"{ssd}Elements/{ssd}Component"):
            cname = comp.get("name")
            label = f"{path}: {SSD_NAME}: ssd:Component '{cname}'"
            if cname in connectors:
                problems.append(f"{label}: duplicate component name")
            cons = {}
            for con in comp.iterfind(f"{ssd}Connectors/{ssd}Connector"):
                types = [etree.QName(ch).localname for ch in con
                         if isinstance(ch.tag, str) and ch.tag.startswith(f"{{{NS['ssc']}}}")
                         and etree.QName(ch).localname in _TYPES]
                if not types:
                    problems.append(f"{label}: ssd:Connector '{con.get('name')}': no type element (<ssc:Real/> ...)")
                cons[con.get("name")] = (con.get("kind"), types[0] if types else None)
            connectors[cname] = cons
            src = comp.get("source")
            ctype = comp.get("type")
            if ctype not in (None, FMU_MIME):
                problems.append(f"{label}: type '{ctype}' is not '{FMU_MIME}'")
            if not src:
                problems.append(f"{label}: no source attribute")
                continue
            member = _member(src)
            if member not in names:
                problems.append(f"{label}: source '{src}' not found in the archive")
                continue
            try:
                md = read_model_description(io.BytesIO(zf.read(member)), validate=False)
            except Exception as exc:
                problems.append(f"{label}: source '{src}': cannot read modelDescription.xml: {exc}")
                continue
            variables = _Connectable(md)
            for cn, (kind, vtype) in cons.items():
                if cn not in variables:
                    problems.append(f"{label}: ssd:Connector '{cn}': no such variable in {src}")
                elif vtype and variables[cn][1] != vtype:
                    problems.append(f"{label}: ssd:Connector '{cn}': typed {vtype}, the FMU says {variables[cn][1]}")
                elif kind and kind != variables[cn][0] and kind in ("input", "output", "parameter") \
                        and not (kind == "parameter" and variables[cn][0] == "structuralParameter"):
                    problems.append(f"{label}: ssd:Connector '{cn}': kind '{kind}', the FMU says '{variables[cn][0]}'")
            for par in comp.iterfind(f"{ssd}ParameterBindings/{ssd}ParameterBinding/{ssd}ParameterValues/"
                                     f"{{{NS['ssv']}}}ParameterSet/{{{NS['ssv']}}}Parameters/{{{NS['ssv']}}}Parameter"):
                pn = par.get("name")
                if pn not in variables:
                    problems.append(f"{label}: ssv:Parameter '{pn}': no such variable in {src}")
                    continue
                kinds = [etree.QName(ch).localname for ch in par if isinstance(ch.tag, str)]
                if kinds and kinds[0] != variables[pn][1]:
                    problems.append(f"{label}: ssv:Parameter '{pn}': typed {kinds[0]}, the FMU says {variables[pn][1]}")
            for pb in comp.iterfind(f"{ssd}ParameterBindings/{ssd}ParameterBinding"):
                if pb.get("source") and pb.get("source") not in names:
                    problems.append(f"{label}: ssd:ParameterBinding source '{pb.get('source')}' not found in the archive")

        # The system's own connectors: a system input is a source inside, a system output a sink.
        boundary: dict[str, tuple[str, str]] = {}
        for con in system.iterfind(f"{ssd}Connectors/{ssd}Connector"):
            types = [etree.QName(ch).localname for ch in con
                     if isinstance(ch.tag, str) and ch.tag.startswith(f"{{{NS['ssc']}}}")
                     and etree.QName(ch).localname in _TYPES]
            label = f"{path}: {SSD_NAME}: ssd:System connector '{con.get('name')}'"
            if not types:
                problems.append(f"{label}: no type element (<ssc:Real/> ...)")
            if con.get("kind") not in ("input", "output"):
                problems.append(f"{label}: kind '{con.get('kind')}' (a system connector here is an input or an output)")
            if con.get("name") in boundary:
                problems.append(f"{label}: duplicate system connector")
            boundary[con.get("name")] = (con.get("kind"), types[0] if types else None)
        uses = {name: 0 for name in boundary}
        for k, con in enumerate(system.iterfind(f"{ssd}Connections/{ssd}Connection")):
            a, av, b, bv = (con.get(x) for x in ("startElement", "startConnector", "endElement", "endConnector"))
            label = (f"{path}: {SSD_NAME}: ssd:Connection[{k}] {a + '.' if a else '(system).'}{av} -> "
                     f"{b + '.' if b else '(system).'}{bv}")
            ends = []
            for el, cn, want in ((a, av, "output"), (b, bv, "input")):
                if el is None:
                    sys_kind = "input" if want == "output" else "output"
                    if cn not in boundary:
                        problems.append(f"{label}: the system has no connector '{cn}'")
                        ends.append(None)
                        continue
                    uses[cn] += 1
                    kind, vtype = boundary[cn]
                    if kind != sys_kind:
                        problems.append(f"{label}: system connector '{cn}' is kind '{kind}', expected '{sys_kind}'")
                    ends.append(vtype)
                elif el not in connectors:
                    problems.append(f"{label}: no component named '{el}'")
                    ends.append(None)
                elif cn not in connectors[el]:
                    problems.append(f"{label}: component '{el}' has no connector '{cn}'")
                    ends.append(None)
                else:
                    kind, vtype = connectors[el][cn]
                    if kind != want and not (want == "output" and kind == "parameter"):
                        problems.append(f"{label}: '{el}.{cn}' is kind '{kind}', expected '{want}'")
                    ends.append(vtype)
            if a is None and b is None:
                problems.append(f"{label}: connects the system to itself")
            if ends[0] and ends[1] and ends[0] != ends[1]:
                problems.append(f"{label}: type mismatch {ends[0]} -> {ends[1]}")
        for name, count in uses.items():
            kind = boundary[name][0]
            if count == 0:
                problems.append(f"{path}: {SSD_NAME}: ssd:System connector '{name}': connected to nothing")
            elif kind == "output" and count > 1:
                problems.append(f"{path}: {SSD_NAME}: ssd:System connector '{name}': an output fed by {count} "
                                "connections")
    return problems


def _member(source: str) -> str:
    """The archive member a component's ``source`` names (``file:./resources/x.fmu`` -> ``resources/x.fmu``)."""
    member = source[len("file:"):] if source.startswith("file:") else source
    return member[2:] if member.startswith("./") else member


def _unique(name: str, taken: set[str]) -> str:
    """``name``, or ``stem_2.fmu``, ``stem_3.fmu``, ... when a file of that name is taken already."""
    stem, suffix = Path(name).stem, Path(name).suffix
    k, candidate = 1, name
    while candidate in taken:
        k += 1
        candidate = f"{stem}_{k}{suffix}"
    return candidate


def _parse_value(vtype: str, text: str):
    if vtype == "Real":
        return float(text)
    if vtype == "Integer":
        return int(text)
    if vtype == "Boolean":
        return text.strip().lower() in ("true", "1")
    return text


def _whole_arrays(where, component: str, values: dict, variables: _Connectable) -> dict:
    """An FMI 3.0 FMU's array parameters bound element by element (``A[1,2]``) as the whole arrays the
    master sets (nested lists, row-major); every element of the array must be bound."""
    if not variables.fmi3:
        return values
    out, arrays = {}, {}
    for name, value in values.items():
        hit = _ELEMENT.match(name)
        if hit and hit.group(1) in variables.arrays:
            arrays.setdefault(hit.group(1), {})[tuple(int(k) - 1 for k in hit.group(2).split(","))] = value
        else:
            out[name] = value
    for base, elements in arrays.items():
        import numpy as np

        shape = tuple(max(index[d] for index in elements) + 1 for d in range(variables.arrays[base]))
        if len(elements) != int(np.prod(shape)):
            missing = next(i for i in np.ndindex(shape) if i not in elements)
            raise SSPError(where, f"{component}.{base}", f"binds {len(elements)} of the {int(np.prod(shape))} elements "
                           f"of the FMI 3.0 array {base} (shape {'x'.join(map(str, shape))}); "
                           f"{base}[{','.join(str(k + 1) for k in missing)}] is not bound: bind all of them")
        full = np.empty(shape, dtype=object)
        for index, value in elements.items():
            full[index] = value
        out[base] = full.tolist()
    return out


def network_from_ssp(ssp_path, folder, *, step: float | None = None, stop_time: float | None = None) -> Path:
    """Unpack an SSP archive into ``folder`` as a network the fmpy master runs: its FMUs and a
    ``network.json`` with the archive's components, connections, inline parameter bindings and
    default experiment (stop time; step from the OSP fixed-step annotation, when present), unless
    ``step`` or ``stop_time`` are given.

    The archive is checked first (:func:`check_ssp`); raises :class:`SSPError` naming what is wrong.
    """
    ssp_path, folder = Path(ssp_path), Path(folder)
    problems = check_ssp(ssp_path)
    if problems:
        raise SSPError.collected(problems)
    folder.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(ssp_path) as zf:
        root = ET.fromstring(zf.read(SSD_NAME))
        components, parameters = [], {}
        files: dict[str, str] = {}   # archive member -> its file in ``folder``
        for comp in root.iterfind(f"{_q('ssd', 'System')}/{_q('ssd', 'Elements')}/{_q('ssd', 'Component')}"):
            name, member = comp.get("name"), _member(comp.get("source"))
            if member not in files:
                # resources/a/plant.fmu and resources/b/plant.fmu are two FMUs: one file each, never one
                # unpacked over the other
                files[member] = _unique(Path(member).name, {NETWORK_FILE, *files.values()})
                (folder / files[member]).write_bytes(zf.read(member))
            components.append({"name": name, "fmu": files[member]})
            for p in comp.iter(_q("ssv", "Parameter")):
                typed = next(iter(p), None)
                if typed is not None:
                    vtype = typed.tag.rsplit("}", 1)[-1]
                    parameters.setdefault(name, {})[p.get("name")] = _parse_value(vtype, typed.get("value"))
            if name in parameters:
                from fmpy import read_model_description

                md = read_model_description(io.BytesIO(zf.read(member)), validate=False)
                parameters[name] = _whole_arrays(ssp_path, name, parameters[name], _Connectable(md))
    # Connections to the system's own connectors are the boundary, not wires between components.
    connections = [{"from": [c.get("startElement"), c.get("startConnector")],
                    "to": [c.get("endElement"), c.get("endConnector")]}
                   for c in root.iter(_q("ssd", "Connection")) if c.get("startElement") and c.get("endElement")]
    exp = root.find(_q("ssd", "DefaultExperiment"))
    alg = None if exp is None else exp.find(f".//{_q('osp', 'FixedStepAlgorithm')}")
    if step is None and alg is None:
        raise SSPError(ssp_path, "DefaultExperiment", "has no osp:FixedStepAlgorithm baseStepSize; give the step")
    if stop_time is None and (exp is None or not exp.get("stopTime")):
        raise SSPError(ssp_path, "DefaultExperiment", "has no stopTime; give the stop time")
    network = {"format": NETWORK_FORMAT, "source": str(ssp_path),
               "step": float(alg.get("baseStepSize")) if step is None else float(step),
               "stop_time": float(exp.get("stopTime")) if stop_time is None else float(stop_time),
               "components": components, "connections": connections, "parameters": parameters}
    (folder / NETWORK_FILE).write_text(dumps_network(network), encoding="utf-8")
    return folder
