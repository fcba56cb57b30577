"""Fixed-step co-simulation master: load the FMUs of a network with fmpy, wire
them per ``network.json``, step them, record every output.

Coupling is Jacobi, the algorithm libcosim uses too: in step k every FMU
advances [t_k, t_k + h) with the inputs that were on its connections at t_k.
The master takes the FMUs one after the other: set its inputs from the
outputs held at t_k (a copy made before the step), step it, read its outputs.
So each connection carries one communication step of delay, and because no
FMU's inputs come from an output of the current step, results do not depend
on the order of components or connections. With the masfdi FMUs, whose
outputs at t_k depend only on their state and the inputs held during the last
step, a Jacobi step is the exact sampled-data system (see docs/architecture.md).

Time is ``k*h`` with an integer k, never an accumulated sum.

The stepping loop calls the FMI functions through the ctypes functions that
fmpy loaded, with preallocated buffers, and checks each status itself: fmpy's
Python wrappers cost more than the FMUs' own work at these model sizes.
"""
from __future__ import annotations

import csv
import hashlib
import io
import math
import shutil
import signal
import threading
import zipfile
from collections import deque
from contextlib import contextmanager
from ctypes import POINTER, byref, c_double, c_int, c_uint
from dataclasses import dataclass
from xml.etree import ElementTree as ET
from pathlib import Path
from typing import Callable

import numpy as np
from fmpy import extract, read_model_description, sharedLibraryExtension
from fmpy import platform as fmpy_platform
from fmpy.fmi1 import FMICallException, calloc, free, printLogMessage
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.logging import addLoggerProxy

from ..errors import CosimError, NetworkError
from ..network import NETWORK_FILE, read_network, record_size_problem
from ..results import Results
from .unpack import unpack_dir, unpacked_size

STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")
_CSV_CHUNK = 500  # rows kept in memory before they are appended to the CSV file


@dataclass
class _Var:
    name: str
    vr: int
    type: str       # Real, Integer, Boolean
    causality: str


_TYPES = ("Real", "Integer", "Boolean")


class _Instance:
    """One FMU instance with its buffers for the hot loop."""

    def __init__(self, name: str, unzipdir: str, md, log: "_LogRouter", libraries: "_Libraries"):
        self.name = name
        self.messages = log.register(name)
        self.variables = {v.name: _Var(v.name, v.valueReference, v.type, v.causality) for v in md.modelVariables}
        # Outputs grouped by type; the record columns follow this order.
        self.outputs = [v for t in _TYPES for v in self.variables.values()
                        if v.causality == "output" and v.type == t]
        self.inputs = {v.name: v for v in self.variables.values() if v.causality == "input"}
        self.callbacks = log.callbacks
        library = libraries.path(unzipdir, md.coSimulation.modelIdentifier)
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, libraryPath=library,
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self.functions = libraries.functions(library, self.fmu._functions)

    def bind(self, out_vector: np.ndarray, offset: int) -> int:
        """Point the output buffers at ``out_vector[offset:...]``; return the next offset."""
        f = self.functions
        self.c = self.fmu.component
        self.do_step = f["fmi2DoStep"]
        self.reads = []
        for t, getter, ctype in (("Real", "fmi2GetReal", c_double), ("Integer", "fmi2GetInteger", c_int),
                                 ("Boolean", "fmi2GetBoolean", c_int)):
            vrs = np.array([v.vr for v in self.outputs if v.type == t], dtype=np.uint32)
            if not vrs.size:
                continue
            if t == "Real":
                buf = out_vector[offset:offset + vrs.size]  # the FMU writes straight into the record vector
            else:
                buf = np.zeros(vrs.size, dtype=np.int32)
            self.reads.append((getter, f[getter], vrs, vrs.ctypes.data_as(POINTER(c_uint)), vrs.size, buf,
                               buf.ctypes.data_as(POINTER(ctype)), offset))
            offset += vrs.size
        return offset

    def read(self, out_vector: np.ndarray) -> None:
        for name, fn, _vrs, vr_ptr, n, buf, buf_ptr, offset in self.reads:
            status = fn(self.c, vr_ptr, n, buf_ptr)
            if status > 1:
                raise FMICallException(name, status)
            if buf.dtype != np.float64:
                out_vector[offset:offset + n] = buf

    def wire(self, ports: list[_Var], sources: list[int]) -> None:
        f = self.functions
        self.writes = []
        for t, setter, ctype, dtype in (("Real", "fmi2SetReal", c_double, np.float64),
                                        ("Integer", "fmi2SetInteger", c_int, np.int32),
                                        ("Boolean", "fmi2SetBoolean", c_int, np.int32)):
            pick = [k for k, p in enumerate(ports) if p.type == t]
            if not pick:
                continue
            vrs = np.array([ports[k].vr for k in pick], dtype=np.uint32)
            src = np.array([sources[k] for k in pick], dtype=np.intp)
            buf = np.zeros(vrs.size, dtype=dtype)
            self.writes.append((setter, f[setter], vrs, vrs.ctypes.data_as(POINTER(c_uint)), vrs.size, src, buf,
                                buf.ctypes.data_as(POINTER(ctype))))

    def write(self, out_vector: np.ndarray) -> None:
        for name, fn, _vrs, vr_ptr, n, src, buf, buf_ptr in self.writes:
            if buf.dtype == np.float64:
                np.take(out_vector, src, out=buf)
            else:
                buf[:] = np.rint(out_vector[src])
            status = fn(self.c, vr_ptr, n, buf_ptr)
            if status > 1:
                raise FMICallException(name, status)

    def set_parameter(self, var: str, value) -> None:
        v = self.variables.get(var)
        if v is None:
            raise NetworkError("parameters", f"{self.name}.{var}", "no such variable")
        if v.type == "Real":
            self.fmu.setReal([v.vr], [float(value)])
        elif v.type == "Integer":
            self.fmu.setInteger([v.vr], [int(value)])
        elif v.type == "Boolean":
            self.fmu.setBoolean([v.vr], [bool(value)])
        else:
            raise NetworkError("parameters", f"{self.name}.{var}", f"has type {v.type}, which cannot be set")


class _Libraries:
    """One loaded copy of each distinct FMU binary of a run.

    Every pythonfmu FMU carries the same export library under its own name. Loaded once per FMU,
    a network of N agents has 3N copies of its code, and every step runs through all of them: at
    N = 128 they caused 40 % of a step's cache misses (callgrind's cache simulation). So an FMU
    whose binary is byte for byte one loaded before gets that one, and its ctypes functions, which
    call the same code. A library tells its instances apart by what fmi2Instantiate gives each
    (GUID, resource location, instance name), as pythonfmu's does; one that found its resources
    from its own file's path instead would see the first FMU's.
    """

    def __init__(self):
        self._by_content: dict[bytes, str] = {}
        self._functions: dict[str, dict] = {}

    def path(self, unzipdir: str, model_identifier: str) -> str:
        path = str(Path(unzipdir).resolve() / "binaries" / fmpy_platform / f"{model_identifier}{sharedLibraryExtension}")
        try:
            content = Path(path).read_bytes()
        except OSError:
            return path  # fmpy says what is missing
        return self._by_content.setdefault(hashlib.sha256(content).digest(), path)

    def functions(self, path: str, loaded: dict) -> dict:
        """The FMI functions of the library at ``path``: those of its first instance."""
        return self._functions.setdefault(path, loaded)


def _this_platform(name: str) -> bool:
    """What to unpack of an FMU: all but the binaries of other platforms (a third of a pythonfmu
    FMU's bytes), because every instance's FMU is unpacked anew in every run."""
    return not name.startswith("binaries/") or name.startswith(f"binaries/{fmpy_platform}/")


class _LogRouter:
    """The FMI logger: each message goes to the run's record of the instance that logged it.

    fmpy's native logger proxy is one per process: every ``addLoggerProxy`` replaces the Python
    function behind it, also for fmpy's own default callbacks, and an FMU that logs after that
    function has been garbage-collected jumps into freed memory. So there is exactly one router per
    process, created on first use and never freed; runs register their instances with it, and a
    message of an instance no run has registered (an FMU simulated by fmpy itself, later in the same
    process) goes to fmpy's own printer, as it would without masfdi.
    """

    _process_router = None

    @classmethod
    def get(cls) -> "_LogRouter":
        """The process's router, (re)installed behind fmpy's proxy: any other ``addLoggerProxy``
        since the last run (fmpy's ``simulate_fmu`` with a logger makes one) has replaced it."""
        if cls._process_router is None:
            cls._process_router = cls()
        cls._process_router._install()
        return cls._process_router

    def __init__(self):
        self.by_instance: dict[str, deque[str]] = {}

        def log(component, instance, status, category, message):
            name = instance.decode("utf-8", "replace") if instance else ""
            record = self.by_instance.get(name)
            if record is None:
                printLogMessage(component, instance, status, category, message)
                return
            text = message.decode("utf-8", "replace") if message else ""
            record.append(f"[{STATUS[status] if 0 <= status < 6 else status}] {text}")

        # The C function the proxy calls: alive as long as the process, like the proxy's pointer to it.
        self._function = fmi2CallbackLoggerTYPE(log)
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)

    def _install(self) -> None:
        # addLoggerProxy keeps callbacks.logger as its target and puts the proxy in its place.
        self.callbacks.logger = self._function
        addLoggerProxy(byref(self.callbacks))

    def register(self, name: str) -> deque[str]:
        """A fresh record for instance ``name`` of the run that starts now."""
        self.by_instance[name] = deque(maxlen=20)
        return self.by_instance[name]

    def release(self, names) -> None:
        for name in names:
            self.by_instance.pop(name, None)


@contextmanager
def _interrupt_flag():
    """While stepping, Ctrl-C (and SIGTERM) sets a flag instead of raising KeyboardInterrupt.

    The FMUs run Python code inside this interpreter; an exception raised in a
    pythonfmu slave is fmi2Fatal and corrupts the host's heap (docs/architecture.md).
    The loop checks the flag between steps and stops cleanly there.
    """
    hit = {"sigint": False}
    if threading.current_thread() is not threading.main_thread():
        yield hit
        return

    def handler(signum, frame):
        hit["sigint"] = True

    # SIGTERM (a kill, a CI timeout) stops a run as cleanly as Ctrl-C: the rows so far are flushed.
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield hit
    finally:
        for sig, handler_before in previous.items():
            signal.signal(sig, handler_before)


class _Recorder:
    """Rows in memory, appended to a CSV file in chunks so an interrupted run keeps them."""

    def __init__(self, names: list[str], rows: int, csv_path: Path | None):
        self.names = names
        self.time = np.empty(rows)
        self.data = np.empty((rows, len(names)))
        self.count = 0
        self.flushed = 0
        self.handle = None
        if csv_path is not None:
            self.handle = open(csv_path, "w", newline="", encoding="utf-8")
            csv.writer(self.handle).writerow(["time", *names])
            self.handle.flush()  # a run killed before its first rows still leaves a file that says what it is

    def add(self, t: float, row: np.ndarray) -> None:
        self.time[self.count] = t
        self.data[self.count] = row
        self.count += 1
        if self.handle is not None and self.count - self.flushed >= _CSV_CHUNK:
            self.flush()

    def flush(self) -> None:
        if self.handle is None or self.flushed == self.count:
            return
        end = self.count
        text = io.StringIO()
        writer = csv.writer(text)
        for k in range(self.flushed, end):
            writer.writerow([repr(float(self.time[k])), *map(repr, self.data[k].tolist())])
        self.handle.write(text.getvalue())
        self.flushed = end
        self.handle.flush()

    def close(self) -> None:
        self.flush()
        if self.handle is not None:
            self.handle.close()
            self.handle = None

    def results(self, complete: bool, error: str | None = None) -> Results:
        n = self.count
        return Results(self.time[:n].copy(), {name: self.data[:n, k].copy() for k, name in enumerate(self.names)},
                       complete, error)


class _InstantiateFailed(Exception):
    """fmi2Instantiate gave no instance (fmpy raises a bare Exception for it)."""


def _load(name: str, fmu_path: Path, workdir: Path):
    """Unpack one FMU and read its model description; an FMU that cannot be read is the input's problem,
    named by the component it is for."""
    try:
        unzipdir = extract(str(fmu_path), unzipdir=str(workdir / fmu_path.stem), include=_this_platform)
        return unzipdir, read_model_description(str(fmu_path))
    except (OSError, zipfile.BadZipFile, ET.ParseError, KeyError) as exc:
        raise NetworkError(fmu_path, name, f"is not a readable FMU ({exc})") from None
    except Exception as exc:  # fmpy's model description checks raise plain Exception with its own words
        raise NetworkError(fmu_path, name, f"is not a usable FMU: {exc}") from None


def _instantiate(inst: "_Instance") -> None:
    try:
        inst.fmu.instantiate(callbacks=inst.callbacks, loggingOn=True)
    except FMICallException:
        raise
    except Exception as exc:
        raise _InstantiateFailed() from exc


def run_network(network_dir: str | Path, *, stop_time: float | None = None, step: float | None = None,
                parameters: dict[str, dict[str, float]] | None = None, record_every: int = 1,
                csv_path: str | Path | None = None, record: list[str] | list[tuple[str, str]] | None = None,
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
    record
        ``[(instance, variable), ...]`` or ``["instance.variable", ...]``: the outputs to record (as libcosim's ``record``);
        None: every output. Outputs that are neither recorded nor connected are not even
        read, which is what a campaign that needs only J, flags and decisions saves.
    csv_path
        If given, one column per ``instance.variable``, rows appended as the
        run goes, so an interrupted or failed run leaves what it had.
    progress
        Called as ``progress(t, stop_time)`` about a hundred times a run.

    Raises
    ------
    NetworkError
        network.json, a connection or a parameter does not match the FMUs.
    CosimError
        An FMU returned an error status; names the instance, the time and
        the status, and carries the results recorded until then.
    """
    network_dir = Path(network_dir)
    network = read_network(network_dir)
    h = float(network["step"] if step is None else step)
    stop = float(network["stop_time"] if stop_time is None else stop_time)
    if not (math.isfinite(h) and h > 0):
        raise NetworkError("run_network", "step", f"must be a positive number of seconds, got {h}")
    if not math.isfinite(stop):
        raise NetworkError("run_network", "stop_time", f"must be finite, got {stop}")
    steps = int(round(stop / h))
    if steps < 1:
        raise NetworkError("run_network", "stop_time", f"{stop:g} s is shorter than one step ({h:g} s)")
    if record_every < 1:
        raise NetworkError("run_network", "record_every", f"must be >= 1, got {record_every}")
    params: dict[str, dict] = {name: dict(values) for name, values in network.get("parameters", {}).items()}
    for name, values in (parameters or {}).items():
        params.setdefault(name, {}).update(values)

    if record is not None:
        record = [tuple(r.split(".", 1)) if isinstance(r, str) else tuple(r) for r in record]
    with _interrupt_flag() as interrupt:
        return _run(network, network_dir, h, stop, steps, params, record_every, record, csv_path, progress,
                    interrupt)


def _run(network, network_dir: Path, h: float, stop: float, steps: int, params: dict, record_every: int,
         record, csv_path, progress, interrupt: dict) -> Results:
    workdir = unpack_dir(unpacked_size({network_dir / c["fmu"] for c in network["components"]}, _this_platform))
    log = _LogRouter.get()
    libraries = _Libraries()
    instances: list[_Instance] = []
    recorder: _Recorder | None = None
    current: _Instance | None = None
    t = 0.0
    try:
        descriptions = {}
        for comp in network["components"]:
            fmu_path = network_dir / comp["fmu"]
            if fmu_path not in descriptions:
                descriptions[fmu_path] = _load(comp["name"], fmu_path, workdir)
            try:
                current = _Instance(comp["name"], *descriptions[fmu_path], log, libraries)
            except Exception as exc:  # fmpy: no binary for this platform, or one that does not load
                raise NetworkError(fmu_path, comp["name"], f"cannot be loaded: {exc}") from None
            _instantiate(current)
            # Only what explains a failure: pythonfmu forwards nothing unless logging is on.
            current.fmu.setDebugLogging(True, ["logStatusWarning", "logStatusError", "logStatusFatal"])
            instances.append(current)
        by_name = {inst.name: inst for inst in instances}
        where = network_dir / NETWORK_FILE
        unknown = sorted(set(params) - set(by_name))
        if unknown:
            raise NetworkError("parameters", unknown[0], "no component of that name in the network")

        if record is not None:
            wanted = {(str(i), str(v)) for i, v in record}
            for i, v in sorted(wanted):
                if i not in by_name:
                    raise NetworkError("run_network", "record", f"no component named {i!r}")
                if v not in {o.name for o in by_name[i].outputs}:
                    raise NetworkError("run_network", "record", f"{i} has no output {v!r}")
            connected = {tuple(c["from"]) for c in network["connections"]}
            for inst in instances:
                inst.outputs = [o for o in inst.outputs if (inst.name, o.name) in wanted | connected]
        names = [f"{inst.name}.{v.name}" for inst in instances for v in inst.outputs]
        out_vector = np.zeros(len(names))
        offset = 0
        column = {}
        for inst in instances:
            for k, v in enumerate(inst.outputs):  # bind() lays the outputs out in this order
                column[(inst.name, v.name)] = offset + k
            offset = inst.bind(out_vector, offset)

        wiring: dict[str, tuple[list[_Var], list[int]]] = {inst.name: ([], []) for inst in instances}
        for c in network["connections"]:
            (src, out), (dst, inp) = c["from"], c["to"]
            if src not in by_name or dst not in by_name:
                raise NetworkError(where, "connections", f"{src}.{out} -> {dst}.{inp} names an unknown component")
            if (src, out) not in column:
                raise NetworkError(where, "connections", f"{src} has no output {out!r}")
            if inp not in by_name[dst].inputs:
                raise NetworkError(where, "connections", f"{dst} has no input {inp!r}")
            wiring[dst][0].append(by_name[dst].inputs[inp])
            wiring[dst][1].append(column[(src, out)])
        for inst in instances:
            inst.wire(*wiring[inst.name])

        for inst in instances:
            current = inst
            for var, value in params.get(inst.name, {}).items():
                inst.set_parameter(var, value)
            inst.fmu.setupExperiment(startTime=0.0, stopTime=stop)
            inst.fmu.enterInitializationMode()
            inst.fmu.exitInitializationMode()

        pick = None if record is None else np.array([k for k, n in enumerate(names) if tuple(n.split(".", 1)) in wanted],
                                                    dtype=np.intp)
        kept = names if pick is None else [names[k] for k in pick]
        problem = record_size_problem(steps // record_every, len(kept))
        if problem:
            raise NetworkError("run_network", "stop_time", problem)
        recorder = _Recorder(kept, steps // record_every + 2, Path(csv_path) if csv_path else None)
        row = out_vector if pick is None else np.empty(len(pick))

        def record_row(t):
            if pick is not None:
                np.take(out_vector, pick, out=row)
            recorder.add(t, row)

        held = out_vector.copy()  # the outputs at t_k, which every FMU's inputs of step k come from
        for inst in instances:
            current = inst
            inst.read(out_vector)
        record_row(0.0)
        report_every = max(1, steps // 100)
        for k in range(steps):
            if interrupt["sigint"]:
                raise KeyboardInterrupt
            t = k * h
            held[:] = out_vector
            # Each FMU in turn: its inputs, its step, its outputs. Touching an FMU once per step rather
            # than in three sweeps over all of them finds its state still in the cache (at N = 128 a
            # step had a quarter fewer cache misses, callgrind); the inputs come from ``held``, so an
            # FMU never sees an output of this step.
            for inst in instances:
                current = inst
                inst.write(held)
                status = inst.do_step(inst.c, t, h, 1)
                if status > 1:
                    raise FMICallException("fmi2DoStep", status)
                inst.read(out_vector)
            if (k + 1) % record_every == 0 or k + 1 == steps:
                record_row((k + 1) * h)
            if progress is not None and (k + 1) % report_every == 0:
                progress((k + 1) * h, stop)
        for inst in instances:
            current = inst
            inst.fmu.terminate()
        recorder.close()
        return recorder.results(complete=True)
    except KeyboardInterrupt:
        if recorder is None:
            raise
        recorder.close()
        return recorder.results(complete=False, error=f"interrupted at t = {t:.6g} s")
    except FMICallException as exc:
        partial = None
        if recorder is not None:
            recorder.close()
            partial = recorder.results(complete=False, error=str(exc))
        status = STATUS[exc.status] if 0 <= exc.status < 6 else str(exc.status)
        raise CosimError(current.name if current else "?", t, exc.function, status,
                         list(current.messages) if current else [], partial) from None
    except _InstantiateFailed as exc:
        raise CosimError(current.name, t, "fmi2Instantiate", "failure (no instance)", list(current.messages)) \
            from exc.__cause__
    finally:
        if recorder is not None:
            recorder.close()
        for inst in instances:
            # fmi2FreeInstance, but no dlclose of the FMU's library: unloading pythonfmu's
            # export library inside a Python host corrupts the heap now and then
            # (PythonFMU#228, FMPy#147 suggests the same workaround).
            try:
                inst.fmu.fmi2FreeInstance(inst.fmu.component)
            except Exception:  # noqa: BLE001 - a failed FMU may not free cleanly; the run is over anyway
                pass
        log.release(inst.name for inst in instances)
        shutil.rmtree(workdir, ignore_errors=True)
