"""Run what was built, as it is: a network folder (``masfdi build``, or a run's ``<scenario>/fmus``)
or an SSP archive, with its own connections and parameter bindings; no design, no calibration.

This is what a user with recorded thresholds, or with their own plant FMUs wired to masfdi
observers in an SSP, runs: ``masfdi cosim NETWORK_DIR|ARCHIVE.ssp --out DIR``.
"""
from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from masfdi.contract import renamed
from masfdi.build_fmus.interface import loadable_problem, observer_agent, read_descriptions, system_interface
from masfdi.build_fmus.ssp import network_from_ssp
from masfdi.build_fmus.values import coerce, setting
from masfdi.errors import InputError, shown
from masfdi.files import check_output_folder, scratch, write_json
from masfdi.network import NETWORK_FILE, grid_problem, read_network, record_size_problem, run_steps, step_problems
from masfdi.engines.registry import check_engine, cosimulate as run_engine, fmu_engines
from masfdi.results import Results
from masfdi.jobs.workflow import run_folder



@dataclass
class CosimRun:
    results: Results
    decisions: dict[str, list[dict]]  # observer -> intervals in which it named an agent
    source: str
    engine: str


def parse_assignment(text: str) -> tuple[str, str, str]:
    """``instance.variable=value`` as (instance, variable, value text). The value is typed later, by
    the variable's declared type and range in its FMU (:func:`check_parameters`): what ``1.5`` means
    depends on whether the variable is an Integer."""
    target, sep, raw = text.partition("=")
    instance, dot, variable = target.strip().partition(".")
    if not (sep and dot and instance and variable.strip() and raw.strip()):
        raise InputError("--set", text, "expected instance.variable=value, e.g. agent1_observer.J_th=0.05")
    return instance, variable.strip(), raw.strip()


def decision_intervals(results: Results) -> dict[str, list[dict]]:
    """For every recorded ``<observer>.decision``: the intervals [start, stop) in which it named an agent."""
    out = {}
    t = results.time
    for name, values in results.signals.items():
        if not name.endswith(".decision"):
            continue
        named = np.rint(values).astype(int)
        edges = np.flatnonzero(np.diff(named)) + 1
        starts = np.concatenate([[0], edges])
        stops = np.concatenate([edges, [len(named)]])
        out[name.rsplit(".", 1)[0]] = [
            {"start": float(t[a]), "stop": float(t[b]) if b < len(t) else float(t[-1]), "names": int(named[a])}
            for a, b in zip(starts, stops) if named[a] != 0]
    return out


def _kind(source: Path) -> str:
    if not source.exists():
        raise InputError(source, "(source)", "no such file or folder")
    if source.is_dir() and (source / NETWORK_FILE).is_file():
        return "network"
    if source.is_file() and zipfile.is_zipfile(source):
        return "ssp"
    if source.is_file() and source.suffix.lower() == ".ssp":
        raise InputError(source, "(source)", "is not a zip archive, as an SSP archive is: truncated or damaged?")
    raise InputError(source, "(source)", "is neither a network folder (with network.json) nor an SSP archive")


# What the options of a run are called where the user gave them (the command line: --stop, --step, --set,
# --record); the Python API's defaults are its argument names.
_OPTIONS = {"stop_time": "stop_time", "step": "step", "parameters": "parameters", "record": "record"}


def cosimulate(source: str | Path, out_dir: str | Path, *, stop_time: float | None = None, step: float | None = None,
               parameters: dict[str, dict] | None = None, record: list[str] | None = None, engine: str = "fmpy",
               progress: Callable[[float, float], None] | None = None, out_option: str = "out_dir",
               options: dict[str, str] | None = None) -> CosimRun:
    """Co-simulate ``source`` and write ``out_dir/results.csv``, ``decisions.json`` and ``status.json``.

    This is ``masfdi cosim``: the network runs as it was built, with its own connections and
    parameter bindings; no design, no calibration. An SSP archive is unpacked into a network folder
    with its bindings first, so both engines run it the same way. Every input is checked (the FMUs'
    model descriptions, the step grid, the values, the record) before anything is written: a refused
    run leaves ``out_dir`` as it was. ``status.json`` says "running", then "complete",
    "interrupted" or "failed".

    Parameters
    ----------
    source : str or Path
        A network folder (``masfdi build``, or a run's ``<scenario>/fmus``) or an SSP archive.
    out_dir : str or Path
        The folder to write into; created if missing.
    stop_time : float, optional
        Stop time in s, on the step grid (default: the network's).
    step : float, optional
        Communication step in s (default: the network's).
    parameters : dict, optional
        ``{instance: {variable: value}}`` over the network's bindings. Values may be the text a user
        typed (``"0.05"``): each is typed by its variable's declaration.
    record : list of str, optional
        The outputs to record, ``"instance.variable"``; None records every output.
    engine : str, optional
        An engine that runs FMUs: ``"fmpy"`` (default) or ``"libcosim"``.
    progress : callable, optional
        ``progress(t, stop)``, called as the run goes.
    out_option : str, optional
        What ``out_dir`` is called in messages (default ``"out_dir"``; the command line's ``--out``).
    options : dict of str to str, optional
        Names the arguments in the caller's terms (``{"stop_time": "--stop", ...}``) for the
        messages; the defaults are the argument names.

    Returns
    -------
    CosimRun
        ``results`` (the recorded signals), ``decisions`` (per observer, the intervals
        ``[start, stop)`` in which it named an agent, as in decisions.json), ``source`` and
        ``engine``.

    Raises
    ------
    InputError
        Naming the argument or file: an unknown engine or one that runs no FMUs; a source that is
        neither a network folder nor an SSP archive, or an archive that cannot be unpacked
        (``SSPError``); an output folder that cannot be used; an FMU
        this process cannot load; an observers-only network (its plant-side inputs would read 0);
        a step or stop time off the grid, or one a masfdi FMU would refuse; a parameter or record
        entry the FMUs do not have, or a value out of its declaration; a record too large for memory.
    NetworkError
        The network folder's network.json is missing or inconsistent with its FMUs.
    CosimError
        An FMU returned an error status during the run (``status.json`` says "failed").
    KeyboardInterrupt
        The run was interrupted; the results so far are in results.csv and ``status.json`` says
        "interrupted".
    """
    source = Path(source)
    words = {**_OPTIONS, **(options or {})}
    check_engine(engine, allowed=fmu_engines())
    kind = _kind(source)
    out_dir = check_output_folder(out_dir, out_option)
    with scratch("cosim") as tmp:
        network_dir = source
        if kind == "ssp":
            # One way to run an archive in both engines: unpacked into a network folder with its bindings.
            network_dir = network_from_ssp(source, Path(tmp) / "network", step=step, stop_time=stop_time)
        net = read_network(network_dir)
        # the network's own file, or the archive it came from (its unpacked network.json is ours, not the user's)
        where = str(network_dir / NETWORK_FILE) if kind == "network" else str(source)
        descriptions = read_descriptions(network_dir, net)
        for comp in net["components"]:  # what would crash this process (either engine) rather than fail
            problem = loadable_problem(network_dir / comp["fmu"], descriptions[comp["name"]])
            if problem:
                raise InputError(Path(source) / comp["fmu"] if kind == "network" else f"{source}: {comp['fmu']}",
                                 comp["name"], problem)
        _refuse_observers_only(source, net, descriptions, where)
        h, stop = _check_time(net, step, stop_time, where, words)
        values = check_parameters(net, descriptions, parameters, where, words["parameters"])
        _check_step(net, values, parameters, h, stop, step, where, words)
        _check_record(record, descriptions, run_steps(stop, h), stop_time, words, where)
        with run_folder(out_dir, ("results.csv", "decisions.json")):
            results, decisions = _cosimulate(network_dir, out_dir, stop, h, values["given"], record, engine,
                                             progress)
    return CosimRun(results, decisions, str(source), engine)


def _refuse_observers_only(source, net, descriptions, where):
    observers = {c["name"]: descriptions[c["name"]] for c in net["components"] if observer_agent(c) is not None}
    inputs = [p.name for p in system_interface(net, observers, where) if p.kind == "input"]
    if inputs:
        # Run alone, the observers would read 0 for every plant signal and report nothing, silently.
        raise InputError(source, "components", f"an observers-only network: its inputs {', '.join(inputs[:3])}"
                         f"{', ...' if len(inputs) > 3 else ''} come from the plant side, which it does not "
                         "carry; wire it into a system that has the plants (docs/embedding.md)")


def _check_time(net, step, stop_time, where, words) -> tuple[float, float]:
    """The step and stop time of the run (given, else the network's), on the step grid."""
    h = float(net["step"] if step is None else step)
    stop = float(net["stop_time"] if stop_time is None else stop_time)
    if not (math.isfinite(h) and h > 0):
        raise InputError(where if step is None else words["step"], "step" if step is None else f"{step:.12g}",
                         "must be a positive number of seconds")
    problem = grid_problem(stop, h)
    if problem:
        if stop_time is not None:
            raise InputError(words["stop_time"], f"{stop_time:.12g}", problem)
        if step is not None:
            raise InputError(words["step"], f"{step:.12g}", f"the network's stop time: {problem}; give "
                             f"{words['stop_time']} too, or another step")
        raise InputError(where, "stop_time", problem)
    return h, stop


def check_parameters(net: dict, descriptions: dict, parameters: dict[str, dict] | None, where: str,
                     option: str = "parameters") -> dict:
    """The network's parameter bindings and ``parameters`` (the user's, named ``option`` in messages)
    typed by their variables' declarations (masfdi.build_fmus.values.setting). Returns
    ``{"given": the user's, typed; "all": instance -> variable -> value, with the FMUs' start values
    under the bindings}``."""
    components = [c["name"] for c in net["components"]]
    given: dict[str, dict] = {}
    for label, bindings in ((where, net.get("parameters", {})), (option, parameters or {})):
        for inst, assigned in bindings.items():
            for var, value in assigned.items():
                field = f"{inst}.{var}" if label == option else f"parameters.{inst}.{var}"
                if inst not in descriptions:
                    raise InputError(label, field, f"no component {inst} in the network (it has "
                                     f"{_some(components)})")
                declared = {v.name: v for v in descriptions[inst].modelVariables}
                if var not in declared:
                    names = [v.name for v in descriptions[inst].modelVariables if v.causality == "parameter"]
                    new = renamed(var)
                    if new:
                        raise InputError(label, field, f"no such variable in {inst}: it is {new} now")
                    raise InputError(label, field, f"no such variable in {inst} (its parameters: {_some(names)})")
                if isinstance(value, (list, tuple)) and not getattr(declared[var], "dimensions", None):
                    raise InputError(label, field, f"is a scalar {declared[var].type}: give one value, not the "
                                     f"list {shown(value)}")
                if isinstance(value, (list, tuple)):
                    typed = value  # an FMI 3.0 array: the master checks it against its sizes
                else:
                    try:
                        typed = setting(declared[var], value)
                    except ValueError as exc:
                        raise InputError(label, field, str(exc)) from None
                if label == option:
                    given.setdefault(inst, {})[var] = typed
    everything: dict[str, dict] = {}
    for inst, md in descriptions.items():
        mine = everything.setdefault(inst, {})
        for v in md.modelVariables:
            if v.causality == "parameter" and v.start is not None:
                try:
                    mine[v.name] = coerce(v.type, v.start)
                except ValueError:
                    pass  # a start value that is not a number (a String): no step rule reads it
    for bindings in (net.get("parameters", {}), given):
        for inst, assigned in bindings.items():
            everything.setdefault(inst, {}).update(assigned)
    return {"given": given, "all": everything}


def _some(names: list[str], n: int = 8) -> str:
    return ", ".join(names[:n]) + (f", ... ({len(names)} in all)" if len(names) > n else "") if names else "none"


def _check_step(net, values, parameters, h, stop, step, where, words) -> None:
    """A step that a masfdi FMU would refuse at its first doStep (a confirm_time or a noise correlation
    time that is not a whole number of steps, an RMS window shorter than a step), refused now."""
    for problem in step_problems(net, values["all"], h, stop):
        field, _, text = problem.partition(": ")
        inst, var = field.split(".", 1)
        if var in (parameters or {}).get(inst, {}):
            raise InputError(words["parameters"], field, text)
        if step is not None:
            raise InputError(words["step"], f"{step:.12g}", f"{field}: {text}")
        raise InputError(where, "step", f"{field}: {text}")


def _check_record(record, descriptions, steps, stop_time, words, where) -> None:
    """Every ``instance.variable`` to record is an output of an FMI 2.0 component (the master checks an
    FMI 3.0 one's array elements itself), and the record fits in memory."""
    option = words["record"]
    columns = 0
    for item in record or []:
        inst, dot, var = str(item).partition(".")
        if inst not in descriptions:
            raise InputError(option, item, f"no component {inst} in the network (it has {_some(list(descriptions))})")
        md = descriptions[inst]
        if not str(md.fmiVersion).startswith("2"):
            continue
        outputs = [v.name for v in md.modelVariables if v.causality == "output"]
        if var not in outputs:
            raise InputError(option, item, f"{inst} has no output {var!r} (its outputs: {_some(outputs)})")
    if record is None:
        columns = sum(1 for md in descriptions.values() for v in md.modelVariables if v.causality == "output")
    else:
        columns = len(set(record))
    problem = record_size_problem(steps, columns)
    if problem:
        raise InputError(words["stop_time"] if stop_time is not None else where,
                         f"{stop_time:.12g}" if stop_time is not None else "stop_time",
                         f"{problem}; record fewer outputs ({option}) or run shorter")


def _cosimulate(network_dir, out_dir, stop_time, step, parameters, record, engine, progress):
    results = run_engine(engine, network_dir=network_dir, stop_time=stop_time, step=step, parameters=parameters,
                         record=record, csv_path=out_dir / "results.csv", progress=progress)
    results.raise_if_interrupted(f"the results so far are in {out_dir / 'results.csv'}")
    decisions = decision_intervals(results)
    write_json(out_dir / "decisions.json", decisions)
    return results, decisions
