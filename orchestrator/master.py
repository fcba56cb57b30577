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

FMI 2.0 and FMI 3.0 co-simulation FMUs run side by side. An FMI 3.0 FMU's arrays appear element by
element under the names of :mod:`masfdi.orchestrator.fmi` (``y[1]``, ``A[1,2]``, 1-based, row-major),
in connections and records alike; its structural parameters (in ``parameters``) are set in
configuration mode, before the others, and fix the array sizes. A parameter that is an array takes a
list (nested lists row-major). An input array with some elements unconnected gets those from its start
value (or its parameter value) at every step: FMI 3.0 sets arrays whole. Model-exchange-only FMUs are
refused (no integrator here: see docs/own-plants.md).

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
import zlib
from collections import deque
from contextlib import contextmanager
from ctypes import POINTER, byref, c_bool, c_double, c_float, c_int, c_int8, c_int16, c_int32, c_int64, c_uint, \
    c_uint8, c_uint16, c_uint32, c_uint64
from math import prod
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from fmpy import extract, sharedLibraryExtension
from fmpy import platform as fmpy_platform
from fmpy.fmi1 import FMICallException, calloc, free, printLogMessage
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.fmi3 import FMU3Slave
from fmpy.logging import addLoggerProxy

from ..build_fmus.interface import loadable_problem, read_description
from ..build_fmus.values import setting
from ..errors import STOP_SIGNALS, CosimError, NetworkError
from ..network import NETWORK_FILE, grid_problem, read_network, record_size_problem, run_steps
from ..results import Results
from .fmi import FMI3_PLATFORM, DescriptionError, describe, parse_value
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
        self.described = {v.name: v for v in md.modelVariables}
        # Outputs grouped by type; the record columns follow this order.
        self.outputs = [v for t in _TYPES for v in self.variables.values()
                        if v.causality == "output" and v.type == t]
        self.inputs = {v.name: v for v in self.variables.values() if v.causality == "input"}
        self.callbacks = log.callbacks
        library = libraries.path(unzipdir, md.coSimulation.modelIdentifier)
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, libraryPath=library,
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self.functions = libraries.functions(library, self.fmu._functions)
        self.fmu.instantiate(callbacks=self.callbacks, loggingOn=True)
        # Only what explains a failure: pythonfmu forwards nothing unless logging is on. Categories an FMU
        # does not declare are an error for some (the Reference FMUs'), so only declared ones are asked for.
        declared = {c.name for c in md.logCategories}
        wanted = [c for c in ("logStatusWarning", "logStatusError", "logStatusFatal") if c in declared]
        if wanted:
            self.fmu.setDebugLogging(True, wanted)

    def initialise(self, parameters: dict, stop: float) -> None:
        for var, value in parameters.items():
            self.set_parameter(var, value)
        self.fmu.setupExperiment(startTime=0.0, stopTime=stop)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()

    def free(self) -> None:
        self.fmu.fmi2FreeInstance(self.fmu.component)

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
        try:  # the one parser of set values: never a value ctypes would wrap or int() truncate
            value = setting(self.described[var], value)
        except ValueError as exc:
            raise NetworkError("parameters", f"{self.name}.{var}", str(exc)) from None
        setter = {"Real": self.fmu.setReal, "Boolean": self.fmu.setBoolean}.get(v.type, self.fmu.setInteger)
        setter([v.vr], [value])


# FMI 3.0 type -> (ctypes element type, numpy dtype, fmpy setter) for the types the master moves.
_FMI3_TYPES = {"Float64": (c_double, np.float64), "Float32": (c_float, np.float32),
               "Int8": (c_int8, np.int8), "UInt8": (c_uint8, np.uint8), "Int16": (c_int16, np.int16),
               "UInt16": (c_uint16, np.uint16), "Int32": (c_int32, np.int32), "UInt32": (c_uint32, np.uint32),
               "Int64": (c_int64, np.int64), "UInt64": (c_uint64, np.uint64), "Enumeration": (c_int64, np.int64),
               "Boolean": (c_bool, np.bool_)}


def _fmi3_function(type_: str) -> str:
    return "Int64" if type_ == "Enumeration" else type_


@dataclass
class _Element:
    """One scalar of an FMI 3.0 FMU: a scalar variable or one element of an array."""
    name: str
    vr: int
    type: str
    causality: str
    index: int      # flat (row-major) index in the variable; 0 for a scalar
    size: int       # elements of the variable


class _Instance3:
    """One FMI 3.0 co-simulation instance, with the same hot-loop interface as :class:`_Instance`.

    Arrays are read and set whole (FMI 3.0 has no per-element access): a read fills a buffer per
    type and scatters the wanted elements into the record vector; a write keeps a full buffer per
    input array (start values where nothing is connected) and overwrites the connected elements.
    """

    def __init__(self, name: str, unzipdir: str, md, description, log: "_LogRouter", parameters: dict):
        self.name = name
        self.messages = log.register(name)
        self.description = description
        self.described = {v.name: v for v in md.modelVariables}
        self.sizes = description.sizes(parameters)
        self.variables: dict[str, _Element] = {}
        self._start: dict[int, np.ndarray] = {}
        for v in description.variables.values():
            if v.type not in _FMI3_TYPES:
                continue
            size = prod(description.shape(v, self.sizes)) if v.is_array else 1
            for k, element in enumerate(description.elements(v, self.sizes)):
                self.variables[element] = _Element(element, v.vr, v.type, v.causality, k, size)
            if v.causality == "input":
                start = np.zeros(size, dtype=_FMI3_TYPES[v.type][1])
                tokens = [parse_value(v, t) for t in v.start]
                if len(tokens) == 1:
                    start[:] = tokens[0]
                elif tokens:
                    start[:min(size, len(tokens))] = tokens[:size]
                if v.name in parameters:
                    start[:] = np.asarray(parameters[v.name], dtype=start.dtype).ravel()[:size]
                self._start[v.vr] = start
        self._size = {e.vr: e.size for e in self.variables.values()}
        self.outputs = [e for t in _FMI3_TYPES for e in self.variables.values() if e.causality == "output" and e.type == t]
        self.inputs = {e.name: e for e in self.variables.values() if e.causality == "input"}

        def logger(environment, status, category, message):
            text = message.decode("utf-8", "replace") if message else ""
            self.messages.append(f"[{STATUS[status] if 0 <= status < 6 else status}] {text}")

        self.fmu = FMU3Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                             instanceName=name)
        self.functions = self.fmu._functions
        self.fmu.instantiate(loggingOn=True, logMessage=logger)
        self.c = self.fmu.component
        flags = [c_bool() for _ in range(3)]
        last = c_double()
        refs = [byref(f) for f in flags] + [byref(last)]
        raw_step = self.functions["fmi3DoStep"]
        terminate = flags[1]

        def do_step(c, t, h, _no_prior_state):
            status = raw_step(c, t, h, True, *refs)
            if status <= 1 and terminate.value:
                self.messages.append(f"[error] the FMU asked to terminate the simulation at t = {last.value:.6g} s")
                return 3
            return status

        self.do_step = do_step

    def initialise(self, parameters: dict, stop: float) -> None:
        structural = {k: v for k, v in parameters.items() if k in self.description.structural()}
        if structural:
            self.fmu.enterConfigurationMode()
            for var, value in structural.items():
                self.set_parameter(var, value)
            self.fmu.exitConfigurationMode()
        for var, value in parameters.items():
            if var not in structural:
                self.set_parameter(var, value)
        self.fmu.enterInitializationMode(startTime=0.0, stopTime=stop)
        self.fmu.exitInitializationMode()

    def free(self) -> None:
        self.fmu.fmi3FreeInstance(self.fmu.component)

    def set_parameter(self, var: str, value) -> None:
        v = self.description.variables.get(var)
        if v is None or v.type not in _FMI3_TYPES:
            problem = "no such variable" if v is None else f"has type {v.type}, which cannot be set"
            if v is None and var in self.variables:
                problem = "is one element of an FMI 3.0 array: give the whole array (a list)"
            raise NetworkError("parameters", f"{self.name}.{var}", problem)
        size = prod(self.description.shape(v, self.sizes)) if v.is_array else 1
        try:
            value = setting(self.described[var], value)
        except ValueError as exc:
            raise NetworkError("parameters", f"{self.name}.{var}", str(exc)) from None
        values = np.asarray(value, dtype=_FMI3_TYPES[v.type][1]).ravel()
        if values.size != size:
            raise NetworkError("parameters", f"{self.name}.{var}", f"needs {size} value(s), got {values.size}")
        getattr(self.fmu, f"set{_fmi3_function(v.type)}")([v.vr], values.tolist())

    def _groups(self, elements: list[_Element]):
        """Per type: the distinct variables of ``elements`` in order, and where each element sits in
        the concatenation of those variables' values."""
        for t in _FMI3_TYPES:
            mine = [e for e in elements if e.type == t]
            if not mine:
                continue
            vrs, base = [], {}
            for e in mine:
                if e.vr not in base:
                    base[e.vr] = sum(self._size[vr] for vr in vrs)
                    vrs.append(e.vr)
            total = sum(self._size[vr] for vr in vrs)
            yield t, np.array(vrs, dtype=np.uint32), total, np.array([base[e.vr] + e.index for e in mine], dtype=np.intp)

    def bind(self, out_vector: np.ndarray, offset: int) -> int:
        self.reads = []
        for t, vrs, total, picks in self._groups(self.outputs):
            ctype, dtype = _FMI3_TYPES[t]
            buf = np.zeros(total, dtype=dtype)
            name = f"fmi3Get{_fmi3_function(t)}"
            self.reads.append((name, self.functions[name], vrs, vrs.ctypes.data_as(POINTER(c_uint)), vrs.size, buf,
                               buf.ctypes.data_as(POINTER(ctype)), total, picks, offset))
            offset += picks.size
        return offset

    def read(self, out_vector: np.ndarray) -> None:
        for name, fn, _vrs, vr_ptr, nvr, buf, buf_ptr, total, picks, offset in self.reads:
            status = fn(self.c, vr_ptr, nvr, buf_ptr, total)
            if status > 1:
                raise FMICallException(name, status)
            out_vector[offset:offset + picks.size] = buf[picks]

    def wire(self, ports: list[_Element], sources: list[int]) -> None:
        self.writes = []
        for t, vrs, total, picks in self._groups(ports):
            ctype, dtype = _FMI3_TYPES[t]
            buf = np.concatenate([self._start[int(vr)] for vr in vrs]).astype(dtype)
            src = np.array([sources[k] for k, p in enumerate(ports) if p.type == t], dtype=np.intp)
            name = f"fmi3Set{_fmi3_function(t)}"
            self.writes.append((name, self.functions[name], vrs, vrs.ctypes.data_as(POINTER(c_uint)), vrs.size, src,
                                picks, buf, buf.ctypes.data_as(POINTER(ctype)), total))

    def write(self, out_vector: np.ndarray) -> None:
        for name, fn, _vrs, vr_ptr, nvr, src, picks, buf, buf_ptr, total in self.writes:
            if buf.dtype.kind == "f":
                buf[picks] = out_vector[src]
            else:
                buf[picks] = np.rint(out_vector[src])
            status = fn(self.c, vr_ptr, nvr, buf_ptr, total)
            if status > 1:
                raise FMICallException(name, status)


def _instance(name: str, unzipdir: str, md, fmu_path: Path, log: "_LogRouter", libraries: "_Libraries",
              parameters: dict):
    """The instance class of the FMU's FMI version; a model-exchange-only FMU is refused here."""
    if md.coSimulation is None:
        raise NetworkError(fmu_path, "(FMU)", f"{name} is a model-exchange-only FMU (FMI {md.fmiVersion}); "
                           "the master runs co-simulation FMUs: export it with a co-simulation interface")
    if md.fmiVersion.startswith("3"):
        try:
            description = describe(fmu_path)
        except DescriptionError as exc:
            raise NetworkError(fmu_path, "(FMU)", str(exc)) from None
        return _Instance3(name, unzipdir, md, description, log, parameters)
    if not md.fmiVersion.startswith("2"):
        raise NetworkError(fmu_path, "(FMU)", f"{name} is an FMI {md.fmiVersion} FMU; the master runs FMI 2.0 and 3.0")
    return _Instance(name, unzipdir, md, log, libraries)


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
    return not name.startswith("binaries/") or name.startswith((f"binaries/{fmpy_platform}/",
                                                                 f"binaries/{FMI3_PLATFORM}/"))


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
    """While stepping, Ctrl-C (and SIGTERM, SIGHUP) records the signal instead of raising KeyboardInterrupt.

    The FMUs run Python code inside this interpreter; an exception raised in a
    pythonfmu slave is fmi2Fatal and corrupts the host's heap (docs/architecture.md).
    The loop checks the flag between steps and stops cleanly there; the results say which
    signal stopped them (``Results.stopped_by``), so the caller stops as that signal does.
    """
    hit = {"signum": None}
    if threading.current_thread() is not threading.main_thread():
        yield hit
        return

    def handler(signum, frame):
        hit["signum"] = signum

    # A signal the process ignores (nohup's SIGHUP) stays ignored.
    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS if signal.getsignal(sig) is not signal.SIG_IGN}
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

    def results(self, complete: bool, error: str | None = None, stopped_by: int | None = None) -> Results:
        n = self.count
        return Results(self.time[:n].copy(), {name: self.data[:n, k].copy() for k, name in enumerate(self.names)},
                       complete, error, stopped_by)


def _load(name: str, fmu_path: Path, workdir: Path):
    """Unpack one FMU and read its model description; an FMU that cannot be read is the input's problem,
    named by the component it is for."""
    md = read_description(fmu_path, name, validate=True)
    problem = loadable_problem(fmu_path, md)
    if problem:
        raise NetworkError(fmu_path, name, problem)
    try:
        return extract(str(fmu_path), unzipdir=str(workdir / fmu_path.stem), include=_this_platform), md
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise NetworkError(fmu_path, name, f"is not a readable FMU ({exc})") from None


def _create(name: str, unzipdir: str, md, fmu_path: Path, log: "_LogRouter", libraries: "_Libraries",
            parameters: dict):
    """:func:`_instance`, with fmpy's bare Exceptions told apart: a binary that is missing or does not load
    (an FMU for another platform) is the input's problem; an fmi2Instantiate without an instance the FMU's."""
    try:
        return _instance(name, unzipdir, md, fmu_path, log, libraries, parameters)
    except (NetworkError, FMICallException):
        raise
    except Exception as exc:
        if "shared library" in str(exc):
            raise NetworkError(fmu_path, name, f"cannot be loaded: {exc}") from None
        raise CosimError(name, 0.0, "instantiate", f"failure ({exc})", list(log.by_instance.get(name, ()))) from exc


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
        raise NetworkError(network_dir / NETWORK_FILE if step is None else "run_network", "step",
                           f"must be a positive number of seconds, got {h}")
    off_grid = grid_problem(stop, h)
    if off_grid:  # never a run that silently ends elsewhere than asked
        raise NetworkError(network_dir / NETWORK_FILE if stop_time is None else "run_network", "stop_time", off_grid)
    steps = run_steps(stop, h)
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
    pending: str | None = None  # a component whose instance is being created
    t = 0.0
    try:
        descriptions = {}
        for comp in network["components"]:
            fmu_path = network_dir / comp["fmu"]
            if fmu_path not in descriptions:
                descriptions[fmu_path] = _load(comp["name"], fmu_path, workdir)
            unzipdir, md = descriptions[fmu_path]
            current, pending = None, comp["name"]
            current = _create(pending, unzipdir, md, fmu_path, log, libraries, params.get(pending, {}))
            instances.append(current)
        pending = None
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
            inst.initialise(params.get(inst.name, {}), stop)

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
            if interrupt["signum"] is not None:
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
        return recorder.results(complete=False, error=f"interrupted at t = {t:.6g} s",
                                stopped_by=interrupt["signum"] or signal.SIGINT)
    except FMICallException as exc:
        partial = None
        if recorder is not None:
            recorder.close()
            partial = recorder.results(complete=False, error=str(exc))
        status = STATUS[exc.status] if 0 <= exc.status < 6 else str(exc.status)
        name = current.name if current is not None else (pending or "?")
        raise CosimError(name, t, exc.function, status, list(log.by_instance.get(name, ())), partial) from None
    finally:
        if recorder is not None:
            recorder.close()
        for inst in instances:
            # fmi2FreeInstance, but no dlclose of the FMU's library: unloading pythonfmu's
            # export library inside a Python host corrupts the heap now and then
            # (PythonFMU#228, FMPy#147 suggests the same workaround).
            try:
                inst.free()
            except Exception:  # noqa: BLE001 - a failed FMU may not free cleanly; the run is over anyway
                pass
        log.release(inst.name for inst in instances)
        shutil.rmtree(workdir, ignore_errors=True)


def drive_fmu(fmu_path: str | Path, runs: list[dict[str, np.ndarray]], outputs: list[str], *, step: float,
              parameters: dict | None = None, name: str = "plant") -> list[np.ndarray]:
    """Co-simulate one FMU on its own, once per entry of ``runs``: before step k (of [t_k, t_k + h)) each
    input ``v`` of the run is set to ``run[v][k]``; the ``outputs`` are read after initialisation and after
    every step. Returns per run an array (steps + 1, len(outputs)). A fresh instance per run, from one
    unpacked copy; ``parameters`` as in network.json. Raises CosimError (named ``name``) like
    :func:`run_network`."""
    fmu_path = Path(fmu_path)
    workdir = unpack_dir(unpacked_size({fmu_path}, _this_platform))
    log = _LogRouter.get()
    libraries = _Libraries()
    current = None
    k, h = 0, float(step)
    out = []
    try:
        unzipdir, md = _load(name, fmu_path, workdir)
        for run in runs:
            steps = min(len(v) for v in run.values()) if run else 0
            current = None
            current = _create(name, unzipdir, md, fmu_path, log, libraries, dict(parameters or {}))
            missing = [o for o in outputs if o not in {v.name for v in current.outputs}]
            if missing:
                raise NetworkError(fmu_path, "outputs", f"no output {missing[0]!r}")
            by_name = {v.name: v for v in current.outputs}
            current.outputs = [by_name[o] for o in outputs]
            values = np.zeros(len(outputs))
            current.bind(values, 0)
            names = list(run)
            unknown = [v for v in names if v not in current.inputs]
            if unknown:
                raise NetworkError(fmu_path, "inputs", f"no input {unknown[0]!r}")
            source = np.zeros(len(names))
            current.wire([current.inputs[v] for v in names], list(range(len(names))))
            table = np.column_stack([np.asarray(run[v], dtype=float)[:steps] for v in names]) if names else None
            current.initialise(dict(parameters or {}), steps * h)
            rows = np.empty((steps + 1, len(outputs)))
            current.read(values)
            rows[0] = values
            for k in range(steps):
                if table is not None:
                    source[:] = table[k]
                    current.write(source)
                status = current.do_step(current.c, k * h, h, 1)
                if status > 1:
                    raise FMICallException(f"fmi{md.fmiVersion[0]}DoStep", status)
                current.read(values)
                rows[k + 1] = values
            current.fmu.terminate()
            current.free()
            current = None
            out.append(rows)
        return out
    except FMICallException as exc:
        status = STATUS[exc.status] if 0 <= exc.status < 6 else str(exc.status)
        raise CosimError(name, k * h, exc.function, status, list(log.by_instance.get(name, ()))) from None
    finally:
        if current is not None:
            try:
                current.free()
            except Exception:  # noqa: BLE001 - a failed FMU may not free cleanly
                pass
        log.release([name])
        shutil.rmtree(workdir, ignore_errors=True)
