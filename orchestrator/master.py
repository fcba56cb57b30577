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
fmpy loaded, with preallocated buffers, and checks each status itself
(:mod:`masfdi.orchestrator.instances`).
"""
from __future__ import annotations

import csv
import io
import math
import shutil
import signal
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
from fmpy.fmi1 import FMICallException

from masfdi.errors import STOP_SIGNALS, CosimError, NetworkError
from masfdi.network import NETWORK_FILE, grid_problem, read_network, record_size_problem, run_steps
from masfdi.results import Results
from masfdi.orchestrator.instances import STATUS, Instance2, Libraries, LogRouter, Var, checked, create, load, this_platform
from masfdi.orchestrator.unpack import unpack_dir, unpacked_size

_CSV_CHUNK = 500  # rows kept in memory before they are appended to the CSV file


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


class _Calls:
    """What a failure names: the instance called last, or the component whose instance is being created, and
    the time."""

    def __init__(self):
        self.instance: Instance2 | None = None
        self.pending: str | None = None
        self.t = 0.0

    def name(self) -> str:
        return self.instance.name if self.instance is not None else (self.pending or "?")


def _run(network, network_dir: Path, h: float, stop: float, steps: int, params: dict, record_every: int,
         record, csv_path, progress, interrupt: dict) -> Results:
    workdir = unpack_dir(unpacked_size({network_dir / c["fmu"] for c in network["components"]}, this_platform))
    log = LogRouter.get()
    libraries = Libraries()
    instances: list[Instance2] = []
    recorder: _Recorder | None = None
    calls = _Calls()
    try:
        _instantiate(network, network_dir, workdir, log, libraries, params, instances, calls)
        by_name = {inst.name: inst for inst in instances}
        unknown = sorted(set(params) - set(by_name))
        if unknown:
            raise NetworkError("parameters", unknown[0], "no component of that name in the network")
        wanted = None if record is None else _keep_recorded_outputs(network, instances, by_name, record)
        names, out_vector, column = _bind_outputs(instances)
        _wire(network, network_dir / NETWORK_FILE, instances, by_name, column)
        for inst in instances:
            calls.instance = inst
            inst.initialise(params.get(inst.name, {}), stop)
        recorder, record_row = _make_recorder(names, wanted, out_vector, steps, record_every, csv_path)
        _step_network(instances, out_vector, record_row, steps, h, stop, record_every, progress, interrupt, calls)
        for inst in instances:
            calls.instance = inst
            inst.fmu.terminate()
        recorder.close()
        return recorder.results(complete=True)
    except KeyboardInterrupt:
        if recorder is None:
            raise
        recorder.close()
        return recorder.results(complete=False, error=f"interrupted at t = {calls.t:.6g} s",
                                stopped_by=interrupt["signum"] or signal.SIGINT)
    except FMICallException as exc:
        partial = None
        if recorder is not None:
            recorder.close()
            partial = recorder.results(complete=False, error=str(exc))
        raise _call_failed(exc, calls.name(), calls.t, log, partial) from None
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


def _instantiate(network, network_dir: Path, workdir, log, libraries: Libraries, params: dict,
                 instances: list[Instance2], calls: _Calls) -> None:
    """Every component's instance, appended to ``instances`` as soon as it exists, so that a failure frees
    the ones made before it."""
    descriptions = {}
    for comp in network["components"]:
        fmu_path = network_dir / comp["fmu"]
        if fmu_path not in descriptions:
            descriptions[fmu_path] = load(comp["name"], fmu_path, workdir)
        unzipdir, md = descriptions[fmu_path]
        calls.instance, calls.pending = None, comp["name"]
        calls.instance = create(calls.pending, unzipdir, md, fmu_path, log, libraries, params.get(calls.pending, {}))
        instances.append(calls.instance)
    calls.pending = None


def _keep_recorded_outputs(network, instances: list[Instance2], by_name: dict, record) -> set[tuple[str, str]]:
    """The (instance, output) pairs asked for, checked; every instance keeps only those and its connected
    outputs (the others are never read)."""
    wanted = {(str(i), str(v)) for i, v in record}
    for i, v in sorted(wanted):
        if i not in by_name:
            raise NetworkError("run_network", "record", f"no component named {i!r}")
        if v not in {o.name for o in by_name[i].outputs}:
            raise NetworkError("run_network", "record", f"{i} has no output {v!r}")
    connected = {tuple(c["from"]) for c in network["connections"]}
    for inst in instances:
        inst.outputs = [o for o in inst.outputs if (inst.name, o.name) in wanted | connected]
    return wanted


def _bind_outputs(instances: list[Instance2]) -> tuple[list[str], np.ndarray, dict[tuple[str, str], int]]:
    """(every output's ``instance.variable`` name, the vector the FMUs write them into, (instance, output) ->
    its index there)."""
    names = [f"{inst.name}.{v.name}" for inst in instances for v in inst.outputs]
    out_vector = np.zeros(len(names))
    offset = 0
    column = {}
    for inst in instances:
        for k, v in enumerate(inst.outputs):  # bind() lays the outputs out in this order
            column[(inst.name, v.name)] = offset + k
        offset = inst.bind(out_vector, offset)
    return names, out_vector, column


def _wire(network, where: Path, instances: list[Instance2], by_name: dict, column: dict) -> None:
    """Each instance's inputs to the outputs of network.json's connections, checked."""
    wiring: dict[str, tuple[list[Var], list[int]]] = {inst.name: ([], []) for inst in instances}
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


def _make_recorder(names: list[str], wanted, out_vector: np.ndarray, steps: int, record_every: int, csv_path):
    """(the recorder of the outputs in ``wanted``, all if None, and ``record_row(t)``, which adds their
    values now in ``out_vector``)."""
    pick = None if wanted is None else np.array([k for k, n in enumerate(names) if tuple(n.split(".", 1)) in wanted],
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
    return recorder, record_row


def _step_network(instances: list[Instance2], out_vector: np.ndarray, record_row, steps: int, h: float, stop: float,
                  record_every: int, progress, interrupt: dict, calls: _Calls) -> None:
    """The run from t = 0 to ``steps * h``, recorded; ``calls`` says where it stopped if it did."""
    # Locals in the loop, handed to ``calls`` once on the way out: an attribute set per FMU and step would cost.
    current, t = calls.instance, calls.t
    try:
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
                checked("fmi2DoStep", inst.do_step(inst.c, t, h, 1))
                inst.read(out_vector)
            if (k + 1) % record_every == 0 or k + 1 == steps:
                record_row((k + 1) * h)
            if progress is not None and (k + 1) % report_every == 0:
                progress((k + 1) * h, stop)
    finally:
        calls.instance, calls.t = current, t


def drive_fmu(fmu_path: str | Path, runs: list[dict[str, np.ndarray]], outputs: list[str], *, step: float,
              parameters: dict | None = None, name: str = "plant") -> list[np.ndarray]:
    """Co-simulate one FMU on its own, once per entry of ``runs``: before step k (of [t_k, t_k + h)) each
    input ``v`` of the run is set to ``run[v][k]``; the ``outputs`` are read after initialisation and after
    every step. Returns per run an array (steps + 1, len(outputs)). A fresh instance per run, from one
    unpacked copy; ``parameters`` as in network.json. Raises CosimError (named ``name``) like
    :func:`run_network`."""
    fmu_path = Path(fmu_path)
    workdir = unpack_dir(unpacked_size({fmu_path}, this_platform))
    log = LogRouter.get()
    libraries = Libraries()
    current = None
    k, h = 0, float(step)
    out = []
    try:
        unzipdir, md = load(name, fmu_path, workdir)
        for run in runs:
            steps = min(len(v) for v in run.values()) if run else 0
            current = None
            current = create(name, unzipdir, md, fmu_path, log, libraries, dict(parameters or {}))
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
                checked(f"fmi{md.fmiVersion[0]}DoStep", current.do_step(current.c, k * h, h, 1))
                current.read(values)
                rows[k + 1] = values
            current.fmu.terminate()
            current.free()
            current = None
            out.append(rows)
        return out
    except FMICallException as exc:
        raise _call_failed(exc, name, k * h, log) from None
    finally:
        _release_alone(current, log, name, workdir)


def initial_values(fmu_path: str | Path, names: list[str], *, parameters: dict | None = None,
                   name: str = "plant") -> dict[str, list[float]]:
    """The values of the variables ``names`` (whole variables: an FMI 3.0 array in row-major order) of the
    FMU right after initialisation with ``parameters``: what it made of the start values it was given.
    Raises CosimError (named ``name``) like :func:`drive_fmu`."""
    fmu_path = Path(fmu_path)
    workdir = unpack_dir(unpacked_size({fmu_path}, this_platform))
    log = LogRouter.get()
    current = None
    try:
        unzipdir, md = load(name, fmu_path, workdir)
        current = create(name, unzipdir, md, fmu_path, log, Libraries(), dict(parameters or {}))
        current.initialise(dict(parameters or {}), 1.0)
        out = {}
        for var in names:
            if isinstance(current, Instance2):
                v = current.variables[var]
                getter = {"Real": current.fmu.getReal, "Boolean": current.fmu.getBoolean}.get(v.type,
                                                                                                current.fmu.getInteger)
                out[var] = [float(x) for x in getter([v.vr])]
            else:
                v = current.description.variables[var]
                size = int(np.prod(current.description.shape(v, current.sizes))) if v.is_array else 1
                getter = getattr(current.fmu, f"get{'Int64' if v.type == 'Enumeration' else v.type}")
                out[var] = [float(x) for x in getter([v.vr], size)] if size else []
        current.fmu.terminate()
        return out
    except FMICallException as exc:
        raise _call_failed(exc, name, 0.0, log) from None
    finally:
        _release_alone(current, log, name, workdir)


def _call_failed(exc: FMICallException, name: str, time: float, log: LogRouter, partial=None) -> CosimError:
    """A failed FMI call as the CosimError that names the instance, the time and what the FMU logged."""
    status = STATUS[exc.status] if 0 <= exc.status < 6 else str(exc.status)
    return CosimError(name, time, exc.function, status, list(log.by_instance.get(name, ())), partial)


def _release_alone(instance, log: LogRouter, name: str, workdir: Path) -> None:
    """What an FMU run on its own (``drive_fmu``, ``initial_values``) leaves: its instance, its log record and
    its unpacked copy."""
    if instance is not None:
        try:
            instance.free()
        except Exception:  # noqa: BLE001 - a failed FMU may not free cleanly
            pass
    log.release([name])
    shutil.rmtree(workdir, ignore_errors=True)
