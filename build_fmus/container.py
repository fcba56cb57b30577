"""One FMI 2.0 co-simulation FMU holding a whole network: ``export_fmu(network_dir, out_file)``.

The FMU is an FMU container made by FMU Manipulation Toolbox (Renault, BSD-2-Clause, on PyPI as
``fmu_manipulation_toolbox``, pinned in pyproject.toml): a prebuilt C runtime (linux64, win64,
darwin64) that loads the network's FMUs from its ``resources/`` and steps them, behind the FMI 2.0
interface of one FMU. It is used rather than generating a container here because it is a
maintained importer in C that runs both backends' FMUs (pythonfmu and native) in any FMI 2.0 host;
the native backend could only have merged its own C models.

What masfdi decides and the tool does not:

* the wiring is network.json's (not the tool's SSP reader, which ignores parameter bindings and the
  step annotation), the interface is :func:`masfdi.build_fmus.interface.system_interface` (each
  observer's decision, J and flags; the plants' disturbance inputs; an observers-only network's y and u
  inputs), nothing else is exposed;
* the parameters of network.json (thresholds, windows, noise seeds...) are bound as the container's
  start values of the embedded FMUs, written with ``repr`` (exact);
* the runtime's parallel mode, without threads: every FMU's inputs set from the values held at t_k,
  every FMU stepped [t_k, t_k + h), then every output read. That is Jacobi coupling, the masfdi
  master's, on the container's clock t_k = t_0 + k h; the tool's sequential mode (Gauss-Seidel)
  would not be;
* the archive is made deterministic: the tool's random GUID, build date and user name are replaced
  (a GUID hashed from the content; the runtime compares it with nothing), members sorted, fixed
  dates. The same network gives the same bytes.
"""
from __future__ import annotations

import hashlib
import logging
import re
import shutil
import uuid
import zipfile
from contextlib import contextmanager
from pathlib import Path
from xml.etree import ElementTree as ET

from masfdi.errors import BuildError, NetworkError
from masfdi.files import atomic_write, scratch, zip_bytes
from masfdi.network import NETWORK_FILE, NO_THRESHOLD, read_network
from masfdi.network import observers_only as network_observers_only
from masfdi.build_fmus.interface import observer_agent, read_descriptions, system_interface
from masfdi.build_fmus.ssp import _format_value, _variables, known_parameters, merge_parameters
from masfdi.build_fmus.values import setting

TOOL = "fmu_manipulation_toolbox"


def _tool():
    try:
        from fmu_manipulation_toolbox.container import FMUContainer, FMUContainerError
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] == TOOL:
            raise BuildError("masfdi fmu", "(tool)", f"{TOOL} is not installed: pip install 'masfdi[fmu]'") from None
        raise
    return FMUContainer, FMUContainerError


def _not_unfed_input(record: logging.LogRecord) -> bool:
    """False for the tool's "Input '...' is not connected": by then every input of masfdi's FMUs is known to be
    fed or exposed (read_descriptions refuses the network otherwise), so the input is one of the user's
    components (an augmented system's) that their own system leaves at its start value, as every engine does."""
    return not (record.getMessage().startswith("Input '") and record.getMessage().endswith("' is not connected"))


@contextmanager
def _quiet():
    """The tool logs a warning per unexposed output (hundreds); masfdi reports what it exposes itself.
    Its other errors still show, since one would be news."""
    log = logging.getLogger(TOOL)
    level, propagate = log.level, log.propagate
    log.setLevel(logging.ERROR)
    log.addFilter(_not_unfed_input)
    try:
        yield
    finally:
        log.removeFilter(_not_unfed_input)
        log.setLevel(level)
        log.propagate = propagate


def threshold_problem(net: dict, where: str, descriptions: dict | None = None) -> str | None:
    """The one line saying which observers of ``net`` have no calibrated threshold, or None: the J_th of
    network.json, else the observer FMU's own start value (``descriptions``: component -> model
    description), which is where ``masfdi augment`` puts the calibrated ones."""
    missing = []
    for comp in net["components"]:
        if observer_agent(comp) is None:
            continue
        th = net.get("parameters", {}).get(comp["name"], {}).get("J_th")
        if th is None and descriptions is not None:
            th = next((v.start for v in descriptions[comp["name"]].modelVariables if v.name == "J_th"), None)
        if th is None or float(th) >= NO_THRESHOLD:
            missing.append(comp["name"])
    if not missing:
        return None
    return (f"{where}: parameters: no threshold J_th for {', '.join(missing)}, so the one FMU would never alarm; "
            "build the network with --thresholds-from REPORT (a report.json of masfdi run)")


# Measured with fmpy's simulate_fmu on masfdi's containers: the runtime's one message at error status
# on every instantiation, while every call returns fmi2OK and the results equal the master's.
CONTAINER_NOTE = ("when instantiated, the container's runtime (FMU Manipulation Toolbox 2.0) logs "
                  "'Solver configure....' at status fmi2Error; it is a progress message, not an error: every "
                  "call returns fmi2OK")


def export_fmu(network_dir, out_file, *, observers_only: bool = False, allow_no_thresholds: bool = False,
               parameters: dict | None = None, source: str | Path | None = None) -> Path:
    """Write ``out_file``: one FMI 2.0 co-simulation FMU of the network in ``network_dir``.

    The FMU is an FMU container of FMU Manipulation Toolbox (``pip install 'masfdi[fmu]'``) that
    holds the network's FMUs and steps them under Jacobi coupling, as masfdi's master does. Its
    inputs and outputs are the system interface of build_fmus/interface.py (each observer's
    decision, J and flags; an observers-only network's y and u inputs), and network.json's
    parameters are bound as the embedded FMUs' start values. The same network gives the same bytes;
    a refused export writes nothing.

    Parameters
    ----------
    network_dir : str or Path
        A network folder of ``build_network`` (network.json and its FMI 2.0 FMUs).
    out_file : str or Path
        The FMU to write.
    observers_only : bool, optional
        Pack the observers only (full network by default); the plant side's y and u become the
        FMU's inputs.
    allow_no_thresholds : bool, optional
        Accept a network whose observers have no threshold in network.json (refused by default,
        since that one FMU would never alarm).
    parameters : dict, optional
        Overrides of network.json's parameters, as ``masfdi.build_fmus.ssp.export_ssp``'s:
        ``{instance: {variable: value}}`` or ``{"instance.variable": value}``.
    source : str or Path, optional
        The file the messages name (default ``network_dir/network.json``): the SSP archive a
        network was unpacked from, since the unpacked folder is gone when the user reads them.

    Returns
    -------
    Path
        ``out_file``.

    Raises
    ------
    BuildError
        FMU Manipulation Toolbox is not installed, or it refused the network.
    NetworkError
        ``network_dir`` holds no usable network.json; a parameter names no component, or a variable
        its FMU does not have or a value it does not take; an observer has no threshold (unless
        ``allow_no_thresholds``); a component is an FMI 3.0 FMU.
    """
    FMUContainer, FMUContainerError = _tool()
    network_dir, out_file = Path(network_dir), Path(out_file)
    net = read_network(network_dir)
    where = str(source or network_dir / NETWORK_FILE)
    if observers_only:
        net = network_observers_only(net)
    net = {**net, "parameters": merge_parameters(net.get("parameters"), parameters)}
    unknown = sorted(set(net["parameters"]) - {c["name"] for c in net["components"]})
    if unknown:
        raise NetworkError.collected([f"{where}: parameters: no component named '{name}'" for name in unknown])
    descriptions = read_descriptions(network_dir, net)
    # FMU Manipulation Toolbox 2.0 links whole variables: an FMI 3.0 array's element is no port of it ("Cannot
    # link y[1] -> u[1]: Port 'plant1.fmu/y[1]' does not exist"), and masfdi's wiring is by element
    hint = "build the network with --fmi 2" if source is None else \
        "FMU Manipulation Toolbox 2.0 links whole variables, not the elements of an FMI 3.0 array"
    newer = [f"{source or network_dir / c['fmu']}: (FMU): {c['name']} is an FMI {descriptions[c['name']].fmiVersion} "
             f"FMU; masfdi fmu packs FMI 2.0 FMUs only ({hint})"
             for c in net["components"] if not str(descriptions[c["name"]].fmiVersion).startswith("2")]
    if newer:
        raise NetworkError.collected(newer[:1])
    ports = system_interface(net, descriptions, where)
    problems: list[str] = []
    start_values = {}
    for inst, values in net.get("parameters", {}).items():
        variables = _variables(descriptions[inst])
        described = {v.name: v for v in descriptions[inst].modelVariables}
        for name, value in known_parameters(where, inst, values, variables, problems).items():
            try:
                if variables[name][1] != "String":
                    value = setting(described[name], value)
                start_values[(inst, name)] = _format_value(variables[name][1], value)
            except ValueError as exc:
                problems.append(f"{where}: parameters: '{inst}.{name}' {exc}")
    if problems:
        raise NetworkError.collected(problems)
    problem = None if allow_no_thresholds else threshold_problem(net, where, descriptions)   # values checked above
    if problem:
        raise NetworkError.collected([problem])
    observers = any(p.kind == "input" and any(observer_agent({"name": c}) is not None for c, _ in p.ends) for p in ports)
    identifier = re.sub(r"[^A-Za-z0-9_]", "_", f"masfdi_{net.get('scenario', 'network')}"
                        f"{'_observers' if observers else ''}")
    with scratch("container") as tmp, _quiet():
        work = Path(tmp)
        for comp in net["components"]:
            shutil.copyfile(network_dir / comp["fmu"], work / f"{comp['name']}.fmu")
        try:
            container = FMUContainer(identifier, work)
            container.start_time, container.stop_time = 0.0, float(net["stop_time"])
            for comp in net["components"]:
                container.get_fmu(f"{comp['name']}.fmu")
            for c in net["connections"]:
                (a, av), (b, bv) = c["from"], c["to"]
                container.add_link(f"{a}.fmu", av, f"{b}.fmu", bv)
            for port in ports:
                for comp, var in port.ends:
                    if port.kind == "input":
                        container.add_input(port.name, f"{comp}.fmu", var)
                    else:
                        container.add_output(f"{comp}.fmu", var, port.name)
            for (inst, name), text in start_values.items():
                container.add_start_value(f"{inst}.fmu", name, text)
            container.make_fmu(f"{identifier}.fmu", float(net["step"]), mt=False, profiling=False, sequential=False)
        except FMUContainerError as exc:
            raise BuildError(where, "(one FMU)", f"{TOOL} refused the network: {exc}") from None
        blob = _deterministic(work / f"{identifier}.fmu")
    atomic_write(out_file, blob)
    return out_file


def _deterministic(fmu: Path) -> bytes:
    """The container's bytes without its build date, user name and random GUID (the GUID becomes a hash
    of everything else), members sorted, fixed dates."""
    with zipfile.ZipFile(fmu) as zf:
        members = {name: zf.read(name) for name in zf.namelist() if not name.endswith("/")}
    root = ET.fromstring(members["modelDescription.xml"])
    root.attrib.pop("generationDateAndTime", None)
    # The tool lists every output among the InitialUnknowns; FMI 2.0 wants only those not initial="exact"
    # (the masfdi outputs all are), or fmpy's validation fails.
    variables = list(root.find("ModelVariables"))
    structure = root.find("ModelStructure")
    unknowns = structure.find("InitialUnknowns") if structure is not None else None
    if unknowns is not None:
        for u in list(unknowns):
            if variables[int(u.get("index")) - 1].get("initial") == "exact":
                unknowns.remove(u)
        if not len(unknowns):
            structure.remove(unknowns)
    root.set("author", "masfdi")
    root.set("license", "see the embedded FMUs")
    root.set("guid", "")
    h = hashlib.sha256()
    for name in sorted(members):
        h.update(name.encode())
        h.update(hashlib.sha256(ET.tostring(root) if name == "modelDescription.xml" else members[name]).digest())
    root.set("guid", "{" + str(uuid.UUID(bytes=h.digest()[:16], version=5)) + "}")
    ET.indent(root, space="  ")
    members["modelDescription.xml"] = ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"
    return zip_bytes(sorted(members.items()))
