"""Fixed-step co-simulation master: load the FMUs of a network with fmpy, wire
them per ``network.json``, step them, record every output.

Coupling is Jacobi, the algorithm libcosim uses too: in step k every FMU
advances [t_k, t_k + h) with the inputs that were on its connections at t_k;
then every output is read and every connection transferred. So each
connection carries exactly one communication step of delay, and because all
outputs are read before any input is written, results do not depend on the
order of components or connections. With the masfdi FMUs, whose outputs at
t_k depend only on their state and the inputs held during the last step, a
Jacobi step is the exact sampled-data system (see docs/architecture.md).

Time is ``t0 + k*h`` with an integer k, never an accumulated sum.
"""
from __future__ import annotations

import csv
import json
import math
import shutil
import tempfile
from ctypes import byref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi1 import calloc, free
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

NETWORK_FORMAT = "masfdi-network/1"
STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")


class CosimError(RuntimeError):
    """An FMU failed during a run: which instance, at what time, with which status."""

    def __init__(self, instance: str, time: float, function: str, status: str, messages: list[str],
                 results: "Results | None" = None):
        self.instance, self.time, self.function, self.status = instance, time, function, status
        self.results = results  # what was recorded before the failure
        said = f"; it said: {messages[-1]}" if messages else ""
        super().__init__(f"{instance}: {function} at t = {time:.6g} s returned {status}{said}")


class NetworkError(ValueError):
    """network.json is missing or inconsistent with its FMUs."""


@dataclass
class Results:
    """Recorded outputs: ``time[k]`` and ``signals["instance.variable"][k]``.

    ``complete`` is False when the run stopped early (an FMU failed or the run
    was interrupted); what was recorded until then is kept.
    """

    time: np.ndarray
    signals: dict[str, np.ndarray]
    complete: bool = True
    error: str | None = None

    def block(self, instance: str, variable: str, size: int) -> np.ndarray:
        return np.column_stack([self.signals[f"{instance}.{variable}[{m + 1}]"] for m in range(size)])


@dataclass
class _Port:
    name: str
    vr: int
    type: str  # Real, Integer, Boolean
    causality: str


@dataclass
class _Instance:
    name: str
    fmu: FMU2Slave
    outputs: list[_Port]
    inputs: dict[str, _Port]
    variables: dict[str, _Port]
    messages: list[str] = field(default_factory=list)


def read_network(network_dir: str | Path) -> dict:
    path = Path(network_dir) / "network.json"
    try:
        network = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise NetworkError(f"{path}: (file): no such file; build the FMUs first (masfdi build)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise NetworkError(f"{path}: (file): cannot be read: {exc}") from None
    if network.get("format") != NETWORK_FORMAT:
        raise NetworkError(f"{path}: format: expected {NETWORK_FORMAT!r}, got {network.get('format')!r}")
    for key in ("components", "connections", "step", "stop_time"):
        if key not in network:
            raise NetworkError(f"{path}: {key}: missing")
    return network


class _Unpacked:
    """FMUs extracted once per run into one temporary folder."""

    def __init__(self):
        self.root = Path(tempfile.mkdtemp(prefix="masfdi_run_"))
        self._dirs: dict[Path, tuple[str, object]] = {}

    def get(self, fmu: Path):
        if fmu not in self._dirs:
            target = self.root / fmu.stem
            self._dirs[fmu] = (extract(str(fmu), unzipdir=str(target)), read_model_description(str(fmu)))
        return self._dirs[fmu]

    def close(self):
        shutil.rmtree(self.root, ignore_errors=True)


def _ports(md) -> dict[str, _Port]:
    return {v.name: _Port(v.name, v.valueReference, v.type, v.causality) for v in md.modelVariables}


def _get(fmu: FMU2Slave, ports: list[_Port]) -> list[float]:
    real = [p.vr for p in ports if p.type == "Real"]
    ints = [p.vr for p in ports if p.type == "Integer"]
    bools = [p.vr for p in ports if p.type == "Boolean"]
    values = dict(zip(real, fmu.getReal(real))) if real else {}
    if ints:
        values.update(zip(ints, fmu.getInteger(ints)))
    if bools:
        values.update(zip(bools, fmu.getBoolean(bools)))
    return [float(values[p.vr]) for p in ports]


def _set(fmu: FMU2Slave, ports: list[_Port], values: list[float]) -> None:
    by_type: dict[str, tuple[list, list]] = {}
    for p, v in zip(ports, values):
        vrs, vals = by_type.setdefault(p.type, ([], []))
        vrs.append(p.vr)
        vals.append(v)
    for kind, (vrs, vals) in by_type.items():
        if kind == "Real":
            fmu.setReal(vrs, vals)
        elif kind == "Integer":
            fmu.setInteger(vrs, [int(v) for v in vals])
        elif kind == "Boolean":
            fmu.setBoolean(vrs, [bool(v) for v in vals])
        else:
            raise NetworkError(f"variable type {kind} cannot be set")


def run_network(network_dir: str | Path, *, stop_time: float | None = None, step: float | None = None,
                parameters: dict[str, dict[str, float]] | None = None, record_every: int = 1,
                csv_path: str | Path | None = None,
                progress: Callable[[float, float], None] | None = None) -> Results:
    """Co-simulate the network in ``network_dir`` and record all outputs.

    Parameters
    ----------
    stop_time, step
        Default: the values in network.json (the spec's simulation settings).
    parameters
        ``{instance: {variable: value}}`` applied over network.json's own
        parameters before initialisation (thresholds, seeds, fault amplitudes).
    record_every
        Record every n-th communication point (1: all of them).
    csv_path
        If given, rows are written as they are recorded (one column per
        ``instance.variable``), so an interrupted run leaves what it had.
    progress
        Called as ``progress(t, stop_time)`` about a hundred times a run.
    """
    network_dir = Path(network_dir)
    network = read_network(network_dir)
    h = float(network["step"] if step is None else step)
    stop = float(network["stop_time"] if stop_time is None else stop_time)
    if not (math.isfinite(h) and h > 0):
        raise NetworkError(f"step: must be a positive number of seconds, got {h}")
    steps = int(round(stop / h))
    if steps < 1:
        raise NetworkError(f"stop_time: {stop:g} s is shorter than one step ({h:g} s)")
    params: dict[str, dict] = {name: dict(values) for name, values in network.get("parameters", {}).items()}
    for name, values in (parameters or {}).items():
        params.setdefault(name, {}).update(values)

    unpacked = _Unpacked()
    instances: list[_Instance] = []
    logger_refs = []
    t = 0.0
    current = None
    writer, handle = None, None
    rows: list[list[float]] = []
    times: list[float] = []
    names: list[str] = []
    try:
        for comp in network["components"]:
            fmu_path = network_dir / comp["fmu"]
            if not fmu_path.is_file():
                raise NetworkError(f"{network_dir / 'network.json'}: components: FMU {comp['fmu']} of "
                                   f"{comp['name']} does not exist")
            unzipdir, md = unpacked.get(fmu_path)
            ports = _ports(md)
            inst = _Instance(comp["name"], None, [p for p in ports.values() if p.causality == "output"],
                             {p.name: p for p in ports.values() if p.causality == "input"}, ports)
            callbacks, ref = _callbacks(inst.messages)
            logger_refs.append(ref)
            inst.fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                                 modelIdentifier=md.coSimulation.modelIdentifier, instanceName=comp["name"])
            current = inst
            inst.fmu.instantiate(callbacks=callbacks)
            instances.append(inst)
        by_name = {inst.name: inst for inst in instances}
        unknown = sorted(set(params) - set(by_name))
        if unknown:
            raise NetworkError(f"parameters: no component named {unknown[0]!r}")

        # Each connection: (source instance, source port) -> (target instance, target port).
        wiring: dict[str, tuple[list[_Port], list[tuple[int, int]]]] = {}
        sources = {inst.name: {p.name: k for k, p in enumerate(inst.outputs)} for inst in instances}
        for c in network["connections"]:
            (src, out), (dst, inp) = c["from"], c["to"]
            if src not in by_name or dst not in by_name:
                raise NetworkError(f"connections: {src}.{out} -> {dst}.{inp} names an unknown component")
            if out not in sources[src]:
                raise NetworkError(f"connections: {src} has no output {out!r}")
            if inp not in by_name[dst].inputs:
                raise NetworkError(f"connections: {dst} has no input {inp!r}")
            ports_, links = wiring.setdefault(dst, ([], []))
            ports_.append(by_name[dst].inputs[inp])
            links.append((instances.index(by_name[src]), sources[src][out]))

        for inst in instances:
            current = inst
            for var, value in params.get(inst.name, {}).items():
                if var not in inst.variables:
                    raise NetworkError(f"parameters: {inst.name} has no variable {var!r}")
                _set(inst.fmu, [inst.variables[var]], [value])
            inst.fmu.setupExperiment(startTime=0.0, stopTime=stop)
            inst.fmu.enterInitializationMode()
            inst.fmu.exitInitializationMode()

        names = [f"{inst.name}.{p.name}" for inst in instances for p in inst.outputs]
        if csv_path is not None:
            handle = open(csv_path, "w", newline="", encoding="utf-8")
            writer = csv.writer(handle)
            writer.writerow(["time", *names])

        def read_all() -> list[list[float]]:
            nonlocal current
            values = []
            for inst in instances:
                current = inst
                values.append(_get(inst.fmu, inst.outputs))
            return values

        def transfer(outputs: list[list[float]]) -> None:
            nonlocal current
            for dst, (ports_, links) in wiring.items():
                current = by_name[dst]
                _set(current.fmu, ports_, [outputs[i][k] for i, k in links])

        def record(k: int, outputs: list[list[float]]) -> None:
            row = [v for vals in outputs for v in vals]
            rows.append(row)
            times.append(k * h)
            if writer is not None:
                writer.writerow([repr(k * h), *map(repr, row)])

        outputs = read_all()
        transfer(outputs)
        record(0, outputs)
        report_every = max(1, steps // 100)
        for k in range(steps):
            t = k * h
            for inst in instances:
                current = inst
                inst.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            outputs = read_all()
            transfer(outputs)
            if (k + 1) % record_every == 0 or k + 1 == steps:
                record(k + 1, outputs)
            if progress is not None and (k + 1) % report_every == 0:
                progress((k + 1) * h, stop)
        for inst in instances:
            current = inst
            inst.fmu.terminate()
        return _results(times, names, rows, complete=True)
    except KeyboardInterrupt:
        return _results(times, names, rows, complete=False, error=f"interrupted at t = {t:.6g} s")
    except Exception as exc:  # an FMI call failed: keep what was recorded, say who and when
        from fmpy.fmi1 import FMICallException
        if isinstance(exc, FMICallException) and current is not None:
            partial = _results(times, names, rows, complete=False, error=str(exc))
            raise CosimError(current.name, t, exc.function, STATUS[exc.status] if exc.status < 6 else str(exc.status),
                             current.messages, partial) from None
        raise
    finally:
        if handle is not None:
            handle.close()
        for inst in instances:
            try:
                inst.fmu.freeInstance()
            except Exception:  # noqa: BLE001 - a failed FMU may not free cleanly; the run is over anyway
                pass
        unpacked.close()


def _results(times, names, rows, *, complete, error=None) -> Results:
    data = np.array(rows, dtype=float).reshape(len(rows), len(names))
    return Results(np.array(times), {n: data[:, k] for k, n in enumerate(names)}, complete, error)


def _callbacks(messages: list[str]):
    def log(component, instance, status, category, message):
        text = message.decode("utf-8", "replace") if message else ""
        messages.append(f"[{STATUS[status] if 0 <= status < 6 else status}] {text}")

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(log)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    from fmpy.logging import addLoggerProxy
    addLoggerProxy(byref(callbacks))
    return callbacks, (callbacks, log)
