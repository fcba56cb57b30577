"""The FMUs of a run as the master steps them: FMI 2.0 and FMI 3.0 co-simulation instances driven
through the ctypes functions fmpy loaded, with preallocated buffers (fmpy's Python wrappers cost more
than the FMUs' own work at these model sizes), one loaded copy of each distinct binary, and the
process's one FMI logger.

:class:`Instance2` and :class:`Instance3` have the same hot-loop interface: ``bind`` lays the outputs
into the record vector, ``wire`` the inputs' sources, then per step ``write``, ``do_step``, ``read``.
FMI 3.0 arrays appear element by element under the names of :mod:`masfdi.orchestrator.fmi`.
"""
from __future__ import annotations

import hashlib
import zipfile
import zlib
from collections import deque
from ctypes import CDLL, POINTER, byref, c_bool, c_double, c_float, c_int, c_int8, c_int16, c_int32, c_int64, c_uint, \
    c_uint8, c_uint16, c_uint32, c_uint64
from dataclasses import dataclass
from math import prod
from pathlib import Path

import numpy as np
from fmpy import extract, sharedLibraryExtension
from fmpy import platform as fmpy_platform
from fmpy.fmi1 import FMICallException, calloc, free, printLogMessage
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.fmi3 import FMU3Slave
from fmpy.logging import addLoggerProxy

from masfdi.build_fmus.interface import loadable_problem, read_description
from masfdi.build_fmus.values import setting
from masfdi.errors import CosimError, NetworkError
from masfdi.contract import unknown_variable
from masfdi.orchestrator.fmi import FMI3_PLATFORM, DescriptionError, describe, parse_value

STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")


@dataclass
class Var:
    name: str
    vr: int
    type: str       # Real, Integer, Boolean
    causality: str


_TYPES = ("Real", "Integer", "Boolean")


class Instance2:
    """One FMU instance with its buffers for the hot loop."""

    def __init__(self, name: str, unzipdir: str, md, log: "LogRouter", libraries: "Libraries"):
        self.name = name
        self.messages = log.register(name)
        self.variables = {v.name: Var(v.name, v.valueReference, v.type, v.causality) for v in md.modelVariables}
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
            checked(name, fn(self.c, vr_ptr, n, buf_ptr))
            if buf.dtype != np.float64:
                out_vector[offset:offset + n] = buf

    def wire(self, ports: list[Var], sources: list[int]) -> None:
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
            checked(name, fn(self.c, vr_ptr, n, buf_ptr))

    def set_parameter(self, var: str, value) -> None:
        v = self.variables.get(var)
        if v is None:
            raise NetworkError("parameters", f"{self.name}.{var}", unknown_variable(var))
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
class Element:
    """One scalar of an FMI 3.0 FMU: a scalar variable or one element of an array."""
    name: str
    vr: int
    type: str
    causality: str
    index: int      # flat (row-major) index in the variable; 0 for a scalar
    size: int       # elements of the variable


class Instance3:
    """One FMI 3.0 co-simulation instance, with the same hot-loop interface as :class:`Instance2`.

    Arrays are read and set whole (FMI 3.0 has no per-element access): a read fills a buffer per
    type and scatters the wanted elements into the record vector; a write keeps a full buffer per
    input array (start values where nothing is connected) and overwrites the connected elements.
    """

    def __init__(self, name: str, unzipdir: str, md, description, log: "LogRouter", parameters: dict):
        self.name = name
        self.messages = log.register(name)
        self.description = description
        self.described = {v.name: v for v in md.modelVariables}
        self.sizes = description.sizes(parameters)
        self.variables: dict[str, Element] = {}
        self._start: dict[int, np.ndarray] = {}
        for v in description.variables.values():
            if v.type not in _FMI3_TYPES:
                continue
            size = prod(description.shape(v, self.sizes)) if v.is_array else 1
            for k, element in enumerate(description.elements(v, self.sizes)):
                self.variables[element] = Element(element, v.vr, v.type, v.causality, k, size)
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
            problem = unknown_variable(var) if v is None else f"has type {v.type}, which cannot be set"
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

    def _groups(self, elements: list[Element]):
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
            checked(name, fn(self.c, vr_ptr, nvr, buf_ptr, total))
            out_vector[offset:offset + picks.size] = buf[picks]

    def wire(self, ports: list[Element], sources: list[int]) -> None:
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
            checked(name, fn(self.c, vr_ptr, nvr, buf_ptr, total))


def _instance(name: str, unzipdir: str, md, fmu_path: Path, log: "LogRouter", libraries: "Libraries",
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
        return Instance3(name, unzipdir, md, description, log, parameters)
    if not md.fmiVersion.startswith("2"):
        raise NetworkError(fmu_path, "(FMU)", f"{name} is an FMI {md.fmiVersion} FMU; the master runs FMI 2.0 and 3.0")
    return Instance2(name, unzipdir, md, log, libraries)


class Libraries:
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


def checked(function: str, status: int) -> int:
    """The one FMI status check: fmi2Error/fmi3Error and worse (> 1) raise fmpy's FMICallException, which
    the master turns into a CosimError naming the instance, the time and what the FMU logged."""
    if status > 1:
        raise FMICallException(function, status)
    return status


def loads(library: str, fmu_path: Path, name: str) -> None:
    """Refuse, as the input's problem, an FMU whose binary for this platform is missing or does not load
    (built for another platform, cut short), before fmpy loads it: fmpy says so only in a bare Exception."""
    if not Path(library).is_file():
        raise NetworkError(fmu_path, name, f"cannot be loaded: it has no binary for this platform ({library})")
    try:
        CDLL(library)
    except OSError as exc:
        raise NetworkError(fmu_path, name, f"cannot be loaded: {exc}") from None


def this_platform(name: str) -> bool:
    """What to unpack of an FMU: all but the binaries of other platforms (a third of a pythonfmu
    FMU's bytes), because every instance's FMU is unpacked anew in every run."""
    return not name.startswith("binaries/") or name.startswith((f"binaries/{fmpy_platform}/",
                                                                 f"binaries/{FMI3_PLATFORM}/"))


class LogRouter:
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
    def get(cls) -> "LogRouter":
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


def load(name: str, fmu_path: Path, workdir: Path):
    """Unpack one FMU and read its model description; an FMU that cannot be read is the input's problem,
    named by the component it is for."""
    md = read_description(fmu_path, name, validate=True)
    problem = loadable_problem(fmu_path, md)
    if problem:
        raise NetworkError(fmu_path, name, problem)
    try:
        return extract(str(fmu_path), unzipdir=str(workdir / fmu_path.stem), include=this_platform), md
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise NetworkError(fmu_path, name, f"is not a readable FMU ({exc})") from None


def create(name: str, unzipdir: str, md, fmu_path: Path, log: "LogRouter", libraries: "Libraries",
            parameters: dict):
    """:func:`_instance`, where a binary that is missing or does not load is the input's problem
    (:func:`loads`), and anything else fmpy raises while instantiating (a bare Exception: an
    fmi2Instantiate without an instance, a required function missing) the FMU's failure."""
    if md.coSimulation is not None:
        platform = fmpy_platform if md.fmiVersion.startswith("2") else FMI3_PLATFORM
        loads(str(Path(unzipdir).resolve() / "binaries" / platform / f"{md.coSimulation.modelIdentifier}"
                                                                     f"{sharedLibraryExtension}"), fmu_path, name)
    try:
        return _instance(name, unzipdir, md, fmu_path, log, libraries, parameters)
    except (NetworkError, FMICallException):
        raise
    except Exception as exc:  # fmpy's bare Exception: no narrower class exists to catch
        raise CosimError(name, 0.0, "instantiate", f"failure ({exc})", list(log.by_instance.get(name, ()))) from exc
