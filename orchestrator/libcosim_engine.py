"""Run an SSP archive through libcosim (Open Simulation Platform, via libcosimpy).

``run_libcosim(ssp_path, step=..., stop=..., record=[(instance, variable), ...])`` loads
the archive with ``CosimExecution.from_ssp_file`` (libcosim applies the SSP parameter
bindings itself), applies extra ``parameters`` as initial values, runs libcosim's
fixed-step (Jacobi) algorithm and returns ``{"time": t, "instance.variable": array, ...}``
with one sample per communication step, ``t_k = start + k*step`` for k = 0..n
(k = 0 is the state after initialisation).

``run_network_libcosim(network_dir, ...)`` exports the network's SSP first
(:func:`masfdi.build_fmus.ssp.export_ssp`) and runs it.

Everything that goes wrong is raised as :class:`LibcosimError` (engine failures, with
libcosim's own last error message) or :class:`masfdi.errors.SSPError` (the archive is
broken, found by :func:`masfdi.build_fmus.ssp.check_ssp` before libcosim sees it).

libcosim runs the pythonfmu FMUs inside this interpreter; in a Python host no
``LD_PRELOAD`` of libpython is needed (see docs/libcosim-notes.md).
"""
from __future__ import annotations

import csv
import ctypes
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

# The SSP exporter is the reader's reference: the same value expansion and typing both ways.
from masfdi.build_fmus.ssp import NS, SSD_NAME, _format_value, check_ssp, export_ssp, known_parameters, merge_parameters
from masfdi.errors import LibcosimError, NetworkError, SSPError, shown
from masfdi.files import scratch
from masfdi.network import read_network
from masfdi.results import Results

_NS = 1_000_000_000


# The same results object as the fmpy master's.
LibcosimResults = Results


def _lib():
    try:
        from libcosimpy._internal import libcosimc, get_last_error_message, wrap_function
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] == "libcosimpy":
            raise LibcosimError("libcosimpy is not installed: pip install 'masfdi[libcosim]'") from None
        raise
    return libcosimc, get_last_error_message, wrap_function


def _last_error() -> str:
    _, last, _ = _lib()
    try:
        msg = last()
    except Exception:  # pragma: no cover
        msg = ""
    return msg or "no message from libcosim"


def _to_ns(value: float, what: str) -> int:
    ns = round(float(value) * _NS)
    if abs(float(value) * _NS - ns) > 1e-3:
        raise NetworkError("libcosim", what, f"{shown(value)} s is not a whole number of nanoseconds (libcosim's time unit)")
    return ns


def _set_log_level(level: str) -> None:
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

    log_output_level(CosimLogLevel[level.upper()])


def _samples(observer, slave: int, ref: int, n: int, integer: bool):
    """All n samples of one variable from step 0, via libcosimc directly: the libcosimpy
    wrapper trims its result by counting step numbers equal to 0 and so drops one."""
    libcosimc, _, wrap = _lib()
    from libcosimpy.CosimObserver import CosimObserver

    ctype = ctypes.c_int if integer else ctypes.c_double
    values = (ctype * n)()
    steps = (ctypes.c_int64 * n)()
    times = (ctypes.c_int64 * n)()
    fn = wrap(libcosimc(), "cosim_observer_slave_get_integer_samples" if integer else "cosim_observer_slave_get_real_samples",
              restype=ctypes.c_int64,
              argtypes=[ctypes.POINTER(CosimObserver), ctypes.c_int, ctypes.c_uint32, ctypes.c_int64, ctypes.c_size_t,
                        ctype * n, ctypes.c_int64 * n, ctypes.c_int64 * n])
    got = fn(observer.ptr(), slave, ref, 0, n, values, steps, times)
    if got < 0:
        raise LibcosimError(f"cannot read samples of slave {slave} variable {ref}: {_last_error()}")
    dtype = np.int64 if integer else np.float64
    return (np.frombuffer(values, dtype=np.intc if integer else np.float64)[:got].astype(dtype),
            np.frombuffer(steps, dtype=np.int64)[:got].copy(), np.frombuffer(times, dtype=np.int64)[:got].copy())


def _ssd_root(ssp_path: Path):
    """The parsed SystemStructure.ssd of an archive, folder or .ssd file (None if unreadable)."""
    import zipfile

    from lxml import etree

    try:
        if ssp_path.is_dir():
            data = (ssp_path / SSD_NAME).read_bytes()
        elif zipfile.is_zipfile(ssp_path):
            with zipfile.ZipFile(ssp_path) as zf:
                data = zf.read(SSD_NAME)
        else:
            data = ssp_path.read_bytes()
        return etree.fromstring(data)
    except Exception:  # noqa: BLE001 - libcosim parses the file itself and reports problems
        return None


def _component_order(root) -> list[str]:
    """Component names in the order of the SSD (libcosim's own slave order is arbitrary)."""
    if root is None:
        return []
    ssd = f"{{{NS['ssd']}}}"
    return [c.get("name") for c in root.iterfind(f"{ssd}System/{ssd}Elements/{ssd}Component")]


def _annotated_step_ns(root) -> int | None:
    """baseStepSize of the OSP fixed-step annotation of the default experiment, in ns."""
    if root is None:
        return None
    el = root.find(f"{{{NS['ssd']}}}DefaultExperiment/{{{NS['ssd']}}}Annotations/{{{NS['ssc']}}}Annotation/"
                   f"{{{NS['osp']}}}Algorithm/{{{NS['osp']}}}FixedStepAlgorithm")
    try:
        return round(float(el.get("baseStepSize")) * _NS) if el is not None else None
    except (TypeError, ValueError):
        return None


def _without_boundary(ssp_path: Path, root, tmp: Path) -> Path:
    """``ssp_path``, or where it has connections to the system's own connectors (masfdi's system
    interface, build_fmus/interface.py), a copy in ``tmp`` without them: libcosim's parser (0.0.6)
    wants a startElement and an endElement on every connection. The top-level system of a libcosim
    run has nothing outside it, so those connections carry nothing there."""
    import zipfile

    from lxml import etree

    ssd = f"{{{NS['ssd']}}}"
    boundary = [] if root is None else [c for c in root.iterfind(f"{ssd}System/{ssd}Connections/{ssd}Connection")
                                        if c.get("startElement") is None or c.get("endElement") is None]
    if not boundary or not (ssp_path.is_file() and zipfile.is_zipfile(ssp_path)):
        return ssp_path
    for con in boundary:
        con.getparent().remove(con)
    target = tmp / ssp_path.name
    with zipfile.ZipFile(ssp_path) as zin, zipfile.ZipFile(target, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == SSD_NAME:
                data = etree.tostring(root, xml_declaration=True, encoding="UTF-8")
            zout.writestr(info, data)
    return target


def _apply_parameters(ex, slaves: dict, parameters: dict, where: str) -> None:

    problems = []
    calls = []
    for inst, values in merge_parameters(None, parameters).items():
        if inst not in slaves:
            problems.append(f"{where}: parameters: no component named '{inst}' (have: {', '.join(sorted(slaves))})")
            continue
        index, variables = slaves[inst]
        for name, value in known_parameters(where, inst, values, variables, problems).items():
            ref, vtype, _caus = variables[name]
            try:
                text = _format_value(vtype, value)
            except ValueError as exc:
                problems.append(f"{where}: parameters: '{inst}.{name}' {exc}")
                continue
            calls.append((inst, name, index, ref, vtype, text))
    if problems:
        raise SSPError.collected(problems)
    for inst, name, index, ref, vtype, text in calls:
        if vtype == "Real":
            ok = ex.real_initial_value(index, ref, float(text))
        elif vtype == "Integer":
            ok = ex.integer_initial_value(index, ref, int(text))
        elif vtype == "Boolean":
            ok = ex.boolean_initial_value(index, ref, text == "true")
        else:
            ok = ex.string_initial_value(index, ref, text)
        if not ok:
            raise LibcosimError(f"{where}: cannot set initial value {inst}.{name} = {text}: {_last_error()}")


def run_libcosim(ssp_path, *, step: float, stop: float, record: Iterable[tuple[str, str]] | None = None,
                 parameters: dict | None = None, start: float = 0.0, check: bool = True,
                 log_level: str = "error",
                 progress: Callable[[float, float], None] | None = None, label: str | None = None) -> dict[str, np.ndarray]:
    """Run ``ssp_path`` (an ``.ssp`` archive, an unpacked folder or a ``.ssd``) in libcosim.

    step, stop, start: seconds (whole nanoseconds); the run has n = round((stop-start)/step)
    steps. record: (instance, variable) pairs; None records every output of every
    component (Real and Integer only). parameters: {instance: {variable: value}} or {"instance.variable": value},
    applied as initial values on top of the archive's parameter bindings.
    progress: called as ``progress(t, stop)`` about a hundred times a run.
    label: what messages call the run (default: ``ssp_path``; the network folder an archive was made from).
    Returns {"time": (n+1,), "instance.variable": (n+1,)...}: Real as float64, Integer
    as int64.
    """
    causality, variable_type, execution, observer = _libcosimpy()
    ssp_path = Path(ssp_path)
    where = label or str(ssp_path)
    if not ssp_path.exists():
        raise LibcosimError(f"run_libcosim: {where}: not found")
    if check and ssp_path.is_file() and ssp_path.suffix.lower() == ".ssp":
        problems = check_ssp(ssp_path)
        if problems:
            raise SSPError.collected(problems)
    step_ns, start_ns, nsteps = _step_grid(step, stop, start)
    _set_log_level(log_level)
    root = _ssd_root(ssp_path)
    ex = _load(execution, ssp_path, root, step_ns, where)
    slaves = _slave_variables(ex, variable_type, causality)
    record = _checked_record(record, slaves, root, where)
    if parameters:
        _apply_parameters(ex, slaves, parameters, where)
    series = _observe(ex, observer, variable_type, slaves, record, nsteps, where)
    _run_steps(ex, nsteps, step, stop, start, progress, where)
    return _read_series(series, slaves, record, nsteps, step, start, step_ns, start_ns, where)


def _libcosimpy():
    """(CosimVariableCausality, CosimVariableType, CosimExecution, CosimObserver)."""
    try:  # an optional dependency: without it, this engine says what to install
        from libcosimpy.CosimEnums import CosimVariableCausality, CosimVariableType
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimObserver import CosimObserver
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] == "libcosimpy":
            raise LibcosimError("libcosimpy is not installed: pip install 'masfdi[libcosim]'") from None
        raise
    return CosimVariableCausality, CosimVariableType, CosimExecution, CosimObserver


def _step_grid(step: float, stop: float, start: float) -> tuple[int, int, int]:
    """(the step and the start in ns, the number of steps), checked."""
    step_ns = _to_ns(step, "step")
    start_ns = _to_ns(start, "start")
    if step_ns <= 0:
        raise NetworkError("libcosim", "step", f"must be > 0, got {shown(step)}")
    n_float = (float(stop) - float(start)) / float(step)
    nsteps = round(n_float)
    if nsteps < 1 or abs(n_float - nsteps) > 1e-9 * max(1.0, n_float):
        raise NetworkError("libcosim", "stop_time", f"stop - start = {float(stop) - float(start):g} s is not a positive "
                                                    f"whole number of steps of {step:g} s")
    if start_ns != 0:
        raise NetworkError("libcosim", "start", "a start time other than 0 is not supported by libcosim's "
                                                "CosimExecution.from_ssp_file (it always starts at 0)")
    return step_ns, start_ns, nsteps


def _load(execution, ssp_path: Path, root, step_ns: int, where: str):
    """The archive as a CosimExecution, at ``step_ns``."""
    with scratch("libcosim") as tmp:
        loadable = _without_boundary(ssp_path, root, Path(tmp))
        try:
            if _annotated_step_ns(root) == step_ns:
                # use the archive's own algorithm annotation (it may set numWorkerThreads)
                ex = execution.from_ssp_file(str(loadable))
            else:
                ex = execution.from_ssp_file(str(loadable), step_ns)
        except AssertionError:
            raise LibcosimError(f"libcosim cannot load {where}: {_last_error()}") from None
    if not getattr(ex, "_CosimExecution__ptr", True):  # under python -O the wrapper's assert is gone
        raise LibcosimError(f"libcosim cannot load {where}: {_last_error()}")
    return ex


def _slave_variables(ex, variable_type, causality) -> dict[str, tuple[int, dict]]:
    """Instance name -> (its slave index, variable name -> (reference, type name, causality name))."""
    type_names = {variable_type.REAL.value: "Real", variable_type.INTEGER.value: "Integer",
                  variable_type.BOOLEAN.value: "Boolean", variable_type.STRING.value: "String"}
    slaves: dict[str, tuple[int, dict]] = {}
    for info in ex.slave_infos():
        variables = {}
        for v in ex.slave_variables(info.index):
            variables[v.name.decode()] = (v.reference, type_names[v.type], causality(v.causality).name)
        slaves[info.name.decode()] = (info.index, variables)
    return slaves


def _checked_record(record, slaves: dict, root, where: str) -> list[tuple[str, str]]:
    """The (instance, variable) pairs to record (None: every Real and Integer output), each one libcosim can."""
    if record is None:  # every output, in the system description's component order
        order = _component_order(root)
        names = sorted(slaves, key=lambda n: (order.index(n) if n in order else len(order), n))
        record = [(inst, name) for inst in names for name, (_, t, c) in slaves[inst][1].items()
                  if c == "OUTPUT" and t in ("Real", "Integer")]
    record = [tuple(r) for r in record]
    problems = []
    for inst, name in record:
        if inst not in slaves:
            problems.append(f"{where}: record: no component named '{inst}' (have: {', '.join(sorted(slaves))})")
        elif name not in slaves[inst][1]:
            problems.append(f"{where}: record: component '{inst}' has no variable '{name}'")
        elif slaves[inst][1][name][1] not in ("Real", "Integer"):
            problems.append(f"{where}: record: '{inst}.{name}' is a {slaves[inst][1][name][1]}; libcosim's "
                            "time-series observer records only Real and Integer variables")
    if problems:
        raise LibcosimError("\n".join(problems))
    return record


def _observe(ex, observer, variable_type, slaves: dict, record: list, nsteps: int, where: str):
    """A time-series observer of ``record``, added to ``ex``."""
    series = observer.create_time_series(nsteps + 1)
    if not ex.add_observer(series):
        raise LibcosimError(f"{where}: cannot add a time-series observer: {_last_error()}")
    for inst, name in record:
        index, variables = slaves[inst]
        ref, vtype, _ = variables[name]
        vt = variable_type.REAL if vtype == "Real" else variable_type.INTEGER
        if not series.start_time_series(index, ref, vt):
            raise LibcosimError(f"{where}: cannot observe {inst}.{name}: {_last_error()}")
    return series


def _run_steps(ex, nsteps: int, step: float, stop: float, start: float, progress, where: str) -> None:
    # Without progress to report, one call: libcosim runs every step without coming back to Python.
    chunk = nsteps if progress is None else max(1, nsteps // 100)
    done = 0
    while done < nsteps:
        n = min(chunk, nsteps - done)
        if not ex.step(n):
            status = ex.status()
            raise LibcosimError(f"libcosim failed running {where} ({nsteps} steps of {step} s), stopped at "
                                f"t = {status.current_time / _NS:g} s: {_last_error()}")
        done += n
        if progress is not None:
            progress(float(start) + done * float(step), float(stop))


def _read_series(series, slaves: dict, record: list, nsteps: int, step: float, start: float, step_ns: int,
                 start_ns: int, where: str) -> dict[str, np.ndarray]:
    """{"time": ..., "instance.variable": ...}: every recorded variable at every step, checked to be that."""
    out: dict[str, np.ndarray] = {"time": float(start) + np.arange(nsteps + 1) * float(step)}
    for inst, name in record:
        index, variables = slaves[inst]
        ref, vtype, _ = variables[name]
        key = f"{inst}.{name}"
        values, steps, times = _samples(series, index, ref, nsteps + 1, integer=(vtype == "Integer"))
        if len(values) != nsteps + 1 or not np.array_equal(steps, np.arange(nsteps + 1)):
            raise LibcosimError(f"{where}: libcosim returned {len(values)} samples of {key} (steps "
                                f"{steps[:1].tolist()}..{steps[-1:].tolist()}), expected steps 0..{nsteps}")
        if not np.array_equal(times, start_ns + np.arange(nsteps + 1, dtype=np.int64) * step_ns):
            raise LibcosimError(f"{where}: libcosim sample times of {key} are not k*{step} s")
        out[key] = values
    return out


def write_csv(path, result: dict[str, np.ndarray]) -> Path:
    """Write a run as CSV: a ``time`` column and one column per ``instance.variable``,
    every value as a float with ``repr`` (exact round trip), byte for byte the format of
    the fmpy master's ``csv_path`` (which records Integer outputs as floats too)."""
    path = Path(path)
    names = [k for k in result if k != "time"]
    cols = [result["time"]] + [result[k] for k in names]
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["time", *names])
        for row in zip(*(np.asarray(c, dtype=float).tolist() for c in cols)):
            writer.writerow([repr(v) for v in row])
    return path


def run_network_libcosim(network_dir, *, stop_time: float | None = None, step: float | None = None,
                         parameters: dict | None = None, record=None, ssp_out=None,
                         csv_path=None, progress: Callable[[float, float], None] | None = None,
                         log_level: str = "error") -> LibcosimResults:
    """Export ``network_dir`` (a builder output with network.json) to SSP and run it in
    libcosim, as a drop-in for ``masfdi.orchestrator.master.run_network``: returns
    :class:`LibcosimResults` (``.time``, ``.signals``). ``parameters`` go into the
    archive's parameter bindings; ``ssp_out`` keeps the archive (otherwise it lives in a
    temporary folder); ``csv_path`` writes the recorded signals as CSV."""

    network_dir = Path(network_dir)
    net = read_network(network_dir)
    step = float(net["step"] if step is None else step)
    stop_time = float(net["stop_time"] if stop_time is None else stop_time)

    def run(target: Path) -> dict[str, np.ndarray]:
        ssp = export_ssp(network_dir, target, parameters=parameters, stop=stop_time, step=step)
        return run_libcosim(ssp, step=step, stop=stop_time, record=record, log_level=log_level,
                            progress=progress, label=None if ssp_out is not None else str(network_dir))

    if ssp_out is not None:
        out = run(Path(ssp_out))
    else:
        with scratch("libcosimssp") as tmp:
            out = run(Path(tmp) / "network.ssp")
    if csv_path is not None:
        write_csv(csv_path, out)
    time_ = out.pop("time")
    return LibcosimResults(time_, out)
