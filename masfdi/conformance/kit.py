"""A conformance kit in the FMI Cross-Check layout, and a checker for an importer's results.

``export_kit(design, out)`` writes, for the FMUs of the chosen agents,

    out/fmus/2.0/cs/linux64/masfdi/<version>/<model>/
        <model>.fmu        the FMU, its parameters' defaults being the reference run's
        <model>_in.csv     its inputs, recorded in a co-simulation of the whole network
        <model>_ref.csv    its outputs, from the numpy reference (masfdi.engines.reference)
        <model>_ref.opt    StartTime, StopTime, StepSize, RelTol, AbsTol, OutputIntervalLength
        ReadMe.txt, LICENSE.txt

and the whole network as ``out/ssp/masfdi/<version>/network/`` (``network.ssp`` with every
parameter bound, ``results.csv`` of every connected output, ``network_ref.opt``, ``ReadMe.txt``
with the coupling semantics). The network entry is outside ``fmus/`` because the Cross-Check
layout (and fmpy's ``validate_vendor_repo``) expects one FMU per model folder there.

Why the references come from the numpy reference and not from the co-simulation: it is an
independent implementation of the same sampled-data system (exact zero-order-hold discretisation,
no FMI involved), so a kit built from it does not certify the FMUs with their own output. Before
anything is written, the co-simulation of the same run (fmpy master, Jacobi) is required to equal it
to ``PROOF_ATOL`` in every signal; the inputs (``_in.csv``) are the co-simulation's, as an importer
would see them on the connections.

The checker of an importer's results against a kit is :mod:`masfdi.conformance.check`.
"""
from __future__ import annotations

import io
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from masfdi import __version__
from masfdi.build_fmus.builder import build_network
from masfdi.build_fmus.ssp import export_ssp
from masfdi.design.synthesis import Design
from masfdi.errors import ConformanceError, InputError, MasfdiError, shown
from masfdi.files import atomic_write, check_output_folder, nearest_existing, scratch_folder, signals_held
from masfdi.evaluation.calibration import Calibration, calibrate
from masfdi.conformance.check import DEFAULT_ATOL, DEFAULT_RTOL
from masfdi.network import component_name, read_network, record_size_problem, recorded_outputs, run_parameters, run_steps
from masfdi.orchestrator.master import run_network
from masfdi.engines.reference import plant_signals, simulate
from masfdi.model.spec import MAX_SEEDS, Spec

TOOL = "masfdi"
FMI_DIR = ("fmus", "2.0", "cs", "linux64")
NETWORK_MODEL = "network"
# Tolerances an importer is held to. The FMUs are deterministic and need no solver: an importer that
# honours FMI 2.0 co-simulation with a fixed step reproduces the reference to rounding (the fmpy master,
# libcosim and fmpy's simulate_fmu reproduce it bit for bit on the paper network). 1e-6 relative leaves
# room for another BLAS or numpy; a one-step shift of any input moves the outputs by far more.
PROOF_ATOL = 1e-10  # co-simulation vs numpy reference, required before export
MAX_FMU_BYTES = 10e6  # the Cross-Check rules' limits (fmpy's validate_test_fmu checks the same)
MAX_FILE_BYTES = 1e6
MAX_REF_VARIABLES = 10  # the rules recommend at most 10 important variables per _ref.csv
FIRST_FAULT_MARGIN = 2.0  # s after the first fault's start: the default stop time

MIT_LICENSE = """MIT License

Copyright (c) the masfdi authors

Permission is hereby granted, free of charge, to any person obtaining a copy
of this software and associated documentation files (the "Software"), to deal
in the Software without restriction, including without limitation the rights
to use, copy, modify, merge, publish, distribute, sublicense, and/or sell
copies of the Software, and to permit persons to whom the Software is
furnished to do so, subject to the following conditions:

The above copyright notice and this permission notice shall be included in all
copies or substantial portions of the Software.

THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR
IMPLIED, INCLUDING BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY,
FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO EVENT SHALL THE
AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER
LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM,
OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE
SOFTWARE.
"""

HOST_NOTE = """The FMU contains Python code (pythonfmu 0.7): the importing process must provide
CPython 3.11 with numpy importable, on Linux x86_64 (the linux64 binary; a win64
binary is inside too). A Python host (fmpy, libcosimpy) needs nothing else; a
non-Python host must load libpython first, e.g.
LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libpython3.11.so.1.0 (PythonFMU#202)."""


# --------------------------------------------------------------------------- results of an export

@dataclass
class ModelEntry:
    """One exported model folder."""

    name: str
    role: str
    agent: int
    directory: Path
    inputs: list[str]
    outputs: list[str]  # the variables of <model>_ref.csv
    first_alarm: float | None = None  # observers: first t with a flag in the reference
    decisions: list[int] = field(default_factory=list)  # observers: agents named in the reference


@dataclass
class ExportSummary:
    root: Path
    scenario: str
    version: str
    step: float
    stop_time: float
    thresholds: dict[int, float]
    threshold_source: str
    models: list[ModelEntry]
    network_dir: Path
    proof_deviation: float  # max |co-simulation - numpy reference| over every signal


# --------------------------------------------------------------------------- CSV writing

def _csv_text(header: list[str], columns: list[np.ndarray], integer: set[str] = frozenset()) -> str:
    """The Cross-Check CSV dialect: quoted names in line 1, unquoted C float literals, no trailing comma."""
    out = io.StringIO()
    out.write(",".join(f'"{h}"' for h in header) + "\n")
    cells = []
    for name, col in zip(header, columns):
        if name in integer:
            cells.append([str(int(v)) for v in col])
        else:
            cells.append([repr(float(v)) for v in col])
    for row in zip(*cells):
        out.write(",".join(row) + "\n")
    return out.getvalue()


def _opt_text(start: float, stop: float, step: float, rtol: float, atol: float) -> str:
    # Only "Key, number" lines: fmpy's read_ref_opt_file reads every two-field line as a float.
    return (f"StartTime, {start!r}\nStopTime, {stop!r}\nStepSize, {step!r}\nRelTol, {rtol!r}\n"
            f"AbsTol, {atol!r}\nOutputIntervalLength, {step!r}\n")


# --------------------------------------------------------------------------- choosing what to export

def _parse_agents(agents, ids: list[int]) -> list[int]:
    if agents is None:
        return list(ids)
    chosen = []
    for a in agents:
        if isinstance(a, bool) or not isinstance(a, (int, np.integer)) or int(a) not in ids:
            raise ConformanceError("--agents", str(a), f"is not an agent of the network (agents {', '.join(map(str, ids))})")
        if int(a) not in chosen:
            chosen.append(int(a))
    if not chosen:
        raise ConformanceError("--agents", "(list)", "is empty")
    return chosen


def _stop_time(spec: Spec, stop_time: float | None) -> float:
    h = spec.simulation.step
    if stop_time is None:
        if not spec.faults:
            raise ConformanceError(spec.source, "faults", f"scenario {spec.scenario!r} has no fault, so no observer "
                                   "can alarm; give a scenario with faults")
        stop_time = min(f.start for f in spec.faults) + FIRST_FAULT_MARGIN
    stop_time = float(stop_time)
    n = stop_time / h
    if not (math.isfinite(stop_time) and stop_time > spec.evaluation.t_skip) or abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ConformanceError("--stop-time", str(stop_time), f"must be a whole number of steps of {h:g} s and "
                               f"later than t_skip = {spec.evaluation.t_skip:g} s")
    return round(n) * h


def calibrated_thresholds(design: Design, seeds: int) -> Calibration:
    """The thresholds ``masfdi run`` would calibrate on ``seeds`` runs (masfdi.evaluation.calibration, the spec's
    rule), made with the numpy reference, which equals the FMU co-simulation to 1e-10
    (tests/test_orchestrator.py) and needs no FMU processes."""
    _check_seeds(seeds)
    return calibrate(design, seeds, engine="numpy", workers=1)


def _check_seeds(seeds: int) -> None:
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
        raise ConformanceError("--seeds", shown(seeds), f"need between 1 and {MAX_SEEDS} calibration seeds")


def _reference_outputs(role: str, names: list[str]) -> list[str]:
    """The compared variables: all outputs of stimulus and plant; J, flag (when they fit) and decision of an observer."""
    if role != "observer":
        return names
    J = [n for n in names if n.startswith("J[")]
    flags = [n for n in names if n.startswith("flag[")]
    keep = J + (flags if len(J) + len(flags) + 1 <= MAX_REF_VARIABLES else []) + ["decision"]
    return [n for n in names if n in keep]


# --------------------------------------------------------------------------- the kit

def check_export(spec: Spec, out_dir, *, agents=None, stop_time: float | None = None,
                 seeds: int = 5) -> tuple[list[int], float]:
    """Everything about an export of ``spec`` (its scenario applied) that can be checked before designing:
    its plants, the output folder, the agents, the stop time and the seeds. Returns (agents, stop time)."""
    if spec.external:
        first = next(a for a in spec.agents if a.plant is not None)
        raise ConformanceError(spec.source, first.plant.where, f"agents {list(spec.external)} run on plant FMUs of "
                               "the user's; the kit's references come from the numpy reference of masfdi's own plants")
    if spec.controlled:
        first = next(a for a in spec.agents if a.controller is not None)
        raise ConformanceError(spec.source, first.controller.where, f"agents {list(spec.controlled)} have a controller "
                               "FMU of the user's in the loop; the kit's references come from the numpy reference, "
                               "which runs the spec's step inputs")
    try:
        check_output_folder(out_dir, "--out")
    except InputError as exc:
        raise ConformanceError.collected(exc.problems) from None
    chosen = _parse_agents(agents, list(spec.ids))
    stop = _stop_time(spec, stop_time)
    _check_size(spec, chosen, stop)
    _check_seeds(seeds)
    _check_results_size(spec, stop, Path(out_dir))
    too_big = [_oversized(Path(out_dir) / rel, size) for rel, size in design_free_sizes(spec, chosen, stop).items()]
    if any(too_big):
        raise ConformanceError.collected([line for line in too_big if line][:1])   # the largest first: one line
    return chosen, stop


_RESULTS = Path("ssp", TOOL, __version__, NETWORK_MODEL, "results.csv")


def _read_flags(spec: Spec) -> list[str]:
    """The observers' flags that other observers read: columns of the network's results.csv."""
    from masfdi.model.relative import relative_model
    read = dict.fromkeys(j for i in spec.ids for j in relative_model(spec, i).neighbors)
    return [f"{component_name(j, 'observer')}.flag[{k}]" for j in read for k in range(1, relative_model(spec, j).nz + 1)]


def _check_results_size(spec: Spec, stop: float, out: Path) -> None:
    """Refuse a stop time whose results.csv is too large even at the fewest bytes per value: sure at once,
    where measuring it (:func:`design_free_sizes`) would take seconds."""
    width = 1 + len(_read_flags(spec)) + sum(a.nu + a.nf + a.ny for a in spec.agents)
    rows = run_steps(stop, spec.simulation.step) + 1
    least = rows * _LEAST_CELL * width
    if least > MAX_FILE_BYTES:
        longest = (MAX_FILE_BYTES // (_LEAST_CELL * width) - 1) * spec.simulation.step
        raise ConformanceError("--stop-time", f"{stop:g}", f"{out / _RESULTS} would hold {rows} rows of {width} "
                               f"values, at least {least / 1e6:.3g} MB, over the Cross-Check limit of "
                               f"{MAX_FILE_BYTES / 1e6:g} MB; give at most {longest:g} s")


def design_free_sizes(spec: Spec, chosen: list[int], stop: float) -> dict[Path, int]:
    """The exact sizes of the kit's CSVs that no design changes, by path in the kit: the network's
    results.csv (every stimulus's u and f, every plant's y, the flags of every observer another one
    reads, each 0.0 or 1.0) and the chosen agents' stimulus and plant _ref.csv, from the plants alone
    (masfdi.engines.reference.plant_signals, a second where a kit takes a minute)."""
    plants = plant_signals(spec, stop_time=stop)
    flag = np.zeros(len(plants.time))   # 0.0 and 1.0 print alike: 3 characters
    columns = {**plants.signals, **{name: flag for name in _read_flags(spec)}}
    connected = [n for n in columns if ".x[" not in n]
    sizes = {_RESULTS: _csv_size(["time"] + connected, [plants.time] + [columns[k] for k in connected])}
    for i in chosen:
        for role in ("stimulus", "plant"):
            name = component_name(i, role)
            keys = [n for n in plants.signals if n.startswith(f"{name}.")]
            sizes[Path(*FMI_DIR, TOOL, __version__, name, f"{name}_ref.csv")] = _csv_size(   # headed by y[1], not agent1_plant.y[1]
                ["time"] + [k.split(".", 1)[1] for k in keys], [plants.time] + [columns[k] for k in keys])
    return sizes


# The fewest bytes a value takes in a reference CSV: "0.0" (repr of a float) and its separator.
_LEAST_CELL = 4


def _check_size(spec: Spec, chosen: list[int], stop: float) -> None:
    """Refuse, before any work, a stop time whose runs cannot be recorded (the rule of ``masfdi run``,
    masfdi.network.record_size_problem: a run to 1e7 s grew by 250 MB/s until it was killed) or whose
    references cannot fit the Cross-Check limit (found after minutes of work before): every chosen
    agent's plant _ref.csv holds a row per step of time, y and x, each value at least ``_LEAST_CELL``
    bytes, so this bound never refuses a kit that would fit."""
    h = spec.simulation.step
    steps = run_steps(stop, h)
    problem = record_size_problem(steps, recorded_outputs(spec))
    if problem:
        raise ConformanceError("--stop-time", f"{stop:g}", f"{problem}; shorten --stop-time")
    agent = max((spec.agent(i) for i in chosen), key=lambda a: a.ny + a.n)
    row = _LEAST_CELL * (1 + agent.ny + agent.n)
    least = (steps + 1) * row
    if least > MAX_FILE_BYTES:
        longest = (MAX_FILE_BYTES // row - 1) * h
        raise ConformanceError("--stop-time", f"{stop:g}", f"{component_name(agent.id, 'plant')}_ref.csv would hold "
                               f"{steps + 1} rows of {agent.ny + agent.n} outputs, at least {least / 1e6:.3g} MB, over "
                               f"the Cross-Check limit of {MAX_FILE_BYTES / 1e6:g} MB; give at most {longest:g} s")


def export_kit(design: Design, out_dir, *, agents=None, stop_time: float | None = None, seeds: int = 5,
               thresholds: dict[int, float] | None = None) -> ExportSummary:
    """Write the conformance kit of ``design`` (one scenario) into ``out_dir``; see the module docstring.

    ``thresholds`` (agent -> J_th) default to a calibration on ``seeds`` fault-free runs. The kit is
    assembled in a temporary folder and moved into ``out_dir`` only once every file is written and
    within the Cross-Check size limits.
    """
    from fmpy import read_model_description

    spec = design.spec
    chosen, stop = check_export(spec, out_dir, agents=agents, stop_time=stop_time, seeds=seeds)
    h = float(spec.simulation.step)
    if thresholds is None:
        calibration = calibrated_thresholds(design, seeds)
        thresholds, source = calibration.thresholds, calibration.describe(spec)
    else:
        thresholds = {int(k): float(v) for k, v in thresholds.items()}
        missing = [i for i in spec.ids if i not in thresholds]
        if missing:
            raise ConformanceError("thresholds", "(agents)", f"no threshold for agent(s) {', '.join(map(str, missing))}")
        source = "given"
    seed = spec.simulation.seed
    out = Path(out_dir)
    try:
        # Assembled beside where the kit goes (the same file system, for os.replace), and ``out`` made only
        # when the kit is complete: a refused export leaves no folder behind.
        staging = scratch_folder("conformance", nearest_existing(out.absolute()), hidden=True)
    except OSError as exc:
        raise ConformanceError(out, "--out", f"cannot be used as the kit's folder: {exc.strerror or exc}") from None
    try:
        # The reference first: an observer without a flag is refused before the FMUs are built and run.
        ref = simulate(design, thresholds=thresholds, seed=seed, stop_time=stop)
        for i in chosen:
            name = component_name(i, "observer")
            if not ref.block(name, "flag", design.agent(i).model.nz).any():
                raise ConformanceError("--stop-time", f"{stop:g}", f"{name} raises no flag by {stop:g} s with "
                                       f"J_th = {thresholds[i]:.6g}: a conformance reference must show it "
                                       "alarm; stop later (after a fault it sees) or lower its threshold")
        # The reference's CSVs measured before the FMUs are built and run (minutes, for a long kit).
        too_big = _oversized_references(design, ref, chosen, thresholds, out)
        if too_big:
            raise ConformanceError.collected(too_big)
        # The FMUs carry the reference's parameters as defaults: J_th, noise seed, faults.
        net_dir = build_network(design, staging / "build", thresholds=thresholds)
        net = read_network(net_dir)
        cosim = run_network(net_dir, stop_time=stop)
        deviation = _prove_equal(cosim, ref)

        version_dir = Path(*FMI_DIR, TOOL, __version__)
        sources = {(c["to"][0], c["to"][1]): f"{c['from'][0]}.{c['from'][1]}" for c in net["connections"]}
        models = []
        for i in chosen:
            for role in ("stimulus", "plant", "observer"):
                name = component_name(i, role)
                md = read_model_description(str(net_dir / f"{name}.fmu"))
                d = staging / version_dir / name
                d.mkdir(parents=True)
                shutil.copyfile(net_dir / f"{name}.fmu", d / f"{name}.fmu")
                inputs = [v for v in md.modelVariables if v.causality == "input"]
                if inputs:
                    cols = [_source_values(cosim, sources, name, v) for v in inputs]
                    atomic_write(d / f"{name}_in.csv", _csv_text(["time"] + [v.name for v in inputs],
                                                                 [cosim.time] + cols))
                outputs = _reference_outputs(role, [v.name for v in md.modelVariables if v.causality == "output"])
                integer = {v.name for v in md.modelVariables if v.type in ("Integer", "Boolean")}
                atomic_write(d / f"{name}_ref.csv", _csv_text(["time"] + outputs,
                                                              [ref.time] + [ref.signals[f"{name}.{o}"] for o in outputs],
                                                              integer))
                atomic_write(d / f"{name}_ref.opt", _opt_text(0.0, stop, h, DEFAULT_RTOL, DEFAULT_ATOL))
                entry = ModelEntry(name, role, i, out / version_dir / name, [v.name for v in inputs], outputs)
                if role == "observer":
                    flags = ref.block(name, "flag", design.agent(i).model.nz).any(axis=1)
                    entry.first_alarm = float(ref.time[np.argmax(flags)]) if flags.any() else None
                    entry.decisions = sorted(set(int(x) for x in ref.signals[f"{name}.decision"]) - {0})
                atomic_write(d / "ReadMe.txt", _model_readme(design, entry, md, stop, thresholds, source, deviation))
                atomic_write(d / "LICENSE.txt", MIT_LICENSE)
                models.append(entry)

        net_rel = Path("ssp", TOOL, __version__, NETWORK_MODEL)
        nd = staging / net_rel
        nd.mkdir(parents=True)
        params = run_parameters(design, seed=seed, thresholds=thresholds)
        export_ssp(net_dir, nd / "network.ssp", parameters=params, stop=stop, step=h)
        connected = list(dict.fromkeys(f"{c['from'][0]}.{c['from'][1]}" for c in net["connections"]))
        integer = _integer_outputs(net_dir, net)
        atomic_write(nd / "results.csv", _csv_text(["time"] + connected, [ref.time] + [ref.signals[n] for n in connected],
                                                   integer))
        atomic_write(nd / f"{NETWORK_MODEL}_ref.opt", _opt_text(0.0, stop, h, DEFAULT_RTOL, DEFAULT_ATOL))
        atomic_write(nd / "ReadMe.txt", _network_readme(design, net, stop, thresholds, source, deviation, len(connected)))
        atomic_write(nd / "LICENSE.txt", MIT_LICENSE)
        shutil.rmtree(staging / "build")

        too_big = [_oversized(out / p.relative_to(staging), p.stat().st_size) for p in sorted(staging.rglob("*"))
                   if p.is_file()]
        if any(too_big):
            raise ConformanceError.collected([line for line in too_big if line])
        replace_kit(staging, out, (version_dir, net_rel))
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return ExportSummary(out, spec.scenario, __version__, h, stop, thresholds, source, models, out / net_rel, deviation)


def replace_kit(staging: Path, out: Path, folders: tuple[Path, ...]) -> None:
    """The kit's ``folders`` (relative paths) moved from ``staging`` into ``out``, each replacing a previous
    export of this version: all of them or none (an error or a signal leaves the previous kit as it was)."""
    out.mkdir(parents=True, exist_ok=True)
    for rel in folders:
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
    with signals_held():
        replaced = []
        try:
            for rel in folders:
                replaced.append((rel, _swap_in(staging / rel, out / rel, staging / f"previous-{len(replaced)}")))
        except BaseException:
            for rel, old in reversed(replaced):
                os.rename(out / rel, staging / rel)
                if old is not None:
                    os.rename(old, out / rel)
            raise


def _swap_in(new: Path, target: Path, aside: Path) -> Path | None:
    """``new`` moved to ``target``; the folder that stood there moved to ``aside`` (returned), or None."""
    old = None
    if target.exists():
        os.rename(target, aside)
        old = aside
    try:
        os.rename(new, target)
    except BaseException:
        if old is not None:
            os.rename(old, target)
        raise
    return old


def _oversized(path: Path, size: int) -> str | None:
    """The line that says the file ``path`` of ``size`` bytes breaks the Cross-Check limit, or None."""
    limit = MAX_FMU_BYTES if path.suffix in (".fmu", ".ssp") else MAX_FILE_BYTES
    if size <= limit:
        return None
    return (f"{path}: size: {size / 1e6:.2f} MB, over the Cross-Check limit of {limit / 1e6:g} MB "
            "(shorten --stop-time)")


def _csv_size(header: list[str], columns: list[np.ndarray], integer: set[str] = frozenset()) -> int:
    """The length of :func:`_csv_text` of the same arguments, without the text."""
    size = len(",".join(f'"{h}"' for h in header)) + 1 + len(columns[0]) * len(columns)  # separators, newlines
    for name, col in zip(header, columns):
        size += sum(len(str(int(v))) for v in col) if name in integer else sum(len(repr(float(v))) for v in col)
    return size


def _oversized_references(design: Design, ref, chosen: list[int], thresholds: dict[int, float], out: Path) -> list[str]:
    """What the kit's CSVs made from the reference ``ref`` would break of the size limits: every chosen
    model's _ref.csv and the network's results.csv, whose columns hold every connected output, so it is
    larger than any model's _in.csv (those are the same signals, as co-simulated)."""
    from masfdi.build_fmus.builder import component_data, network_description

    net = network_description(design, component_data(design, thresholds), thresholds)
    connected = list(dict.fromkeys(f"{c['from'][0]}.{c['from'][1]}" for c in net["connections"]))
    integer = {key for key in ref.signals if key.endswith(".decision")}
    files = {Path("ssp", TOOL, __version__, NETWORK_MODEL, "results.csv"): connected}
    for i in chosen:
        for role in ("stimulus", "plant", "observer"):
            name = component_name(i, role)
            outputs = _reference_outputs(role, [k.split(".", 1)[1] for k in ref.signals if k.startswith(f"{name}.")])
            files[Path(*FMI_DIR, TOOL, __version__, name, f"{name}_ref.csv")] = [f"{name}.{o}" for o in outputs]
    lines = [_oversized(out / rel, _csv_size(["time"] + keys, [ref.time] + [ref.signals[k] for k in keys], integer))
             for rel, keys in files.items()]
    return [line for line in lines if line]


def _source_values(cosim, sources: dict, name: str, var) -> np.ndarray:
    """What the co-simulation put on input ``var`` of ``name`` at every communication point
    (an unconnected input keeps its start value)."""
    src = sources.get((name, var.name))
    if src is not None:
        return cosim.signals[src]
    return np.full(len(cosim.time), float(var.start or 0.0))


def _integer_outputs(net_dir: Path, net: dict) -> set[str]:
    from fmpy import read_model_description
    names = set()
    for c in net["components"]:
        md = read_model_description(str(net_dir / c["fmu"]))
        names |= {f"{c['name']}.{v.name}" for v in md.modelVariables if v.type in ("Integer", "Boolean")}
    return names


def _prove_equal(cosim, ref) -> float:
    if not np.array_equal(cosim.time, ref.time):
        raise MasfdiError("conformance: the co-simulation and the numpy reference have different time grids")
    uncovered = sorted(set(cosim.signals) - set(ref.signals))
    if uncovered:  # every compared output must come from the independent reference
        raise MasfdiError(f"conformance: the numpy reference does not compute {', '.join(uncovered[:5])}; "
                          "no kit is written with references taken from the FMUs themselves")
    worst, where = 0.0, None
    for name, values in ref.signals.items():
        if name not in cosim.signals:
            raise MasfdiError(f"conformance: the co-simulation did not record {name}")
        dev = float(np.max(np.abs(cosim.signals[name] - values)))
        if not dev <= worst:
            worst, where = dev, name
    if not worst <= PROOF_ATOL:
        raise MasfdiError(f"conformance: the co-simulation differs from the numpy reference by {worst:.3g} in {where} "
                          f"(more than {PROOF_ATOL:g}); no reference is written from an inconsistent pair")
    return worst


# --------------------------------------------------------------------------- ReadMe texts

_ROLE_TEXT = {
    "stimulus": "the stimulus of agent {i}: its control input u (steps from t = 0) and its fault "
                "signal f (the scenario's rectangular fault pulses). No inputs.",
    "plant": "the plant of agent {i}: x' = A x + B u + B_f f + B_d d, y = C x + D_f f + D_d d, "
             "integrated exactly under zero-order hold over each communication step, with its "
             "band-limited disturbance d generated inside (internal_noise = true, noise_seed = {seed}).",
    "observer": "the observer of agent {i} over its neighbourhood {members}: the Luenberger observer "
                "of the relative outputs z_ij = y_i - y_j with the H2/H- gain, the residual r, its "
                "windowed RMS evaluation J (window {window:g} s), the flags J > J_th (J_th = {th!r}, "
                "none before t_skip = {t_skip:g} s) and the isolation decision of Algorithm 1 from its own "
                "and its neighbours' flags (0: nobody named).",
}


def _model_readme(design: Design, e: ModelEntry, md, stop: float, thresholds, source: str, deviation: float) -> str:
    spec = design.spec
    m = design.agent(e.agent).model
    what = _ROLE_TEXT[e.role].format(i=e.agent, seed=spec.simulation.seed, members=list(m.members),
                                     window=spec.evaluation.window, th=thresholds[e.agent],
                                     t_skip=spec.evaluation.t_skip)
    lines = [
        f"{e.name}: a masfdi {__version__} FMI 2.0 co-simulation FMU",
        "",
        f"What it is: {what}",
        f"It belongs to the network '{spec.name}' (agents {', '.join(map(str, spec.ids))}), scenario "
        f"'{spec.scenario}' (faults: " + "; ".join(f"agent {f.agent} on [{f.start:g}, {f.stop:g}) s"
                                                    for f in spec.faults) + ").",
        "masfdi implements Pham & Nguyen, 'H2/H- Distributed Fault Detection and Isolation for",
        "Heterogeneous Multi-Agent Systems'.",
        "",
        "How to run it: fixed communication step StepSize from StartTime to StopTime (see",
        f"{e.name}_ref.opt), every parameter at its default (the defaults are the reference's).",
    ]
    if e.inputs:
        lines += [
            f"Inputs: {e.name}_in.csv has a row at every communication point t_k. Set the inputs",
            "to that row's values before doStep(t_k, StepSize); the FMU holds them over the step",
            "(zero-order hold), so no interpolation between rows is needed or meant. The values",
            "were recorded on the connections of a co-simulation of the whole network (Jacobi",
            "coupling: what each source output at t_k).",
        ]
        if e.role == "plant":
            lines += ["The disturbance inputs d[k] are listed at their start value 0: they are ignored",
                      "while internal_noise = true (the default)."]
    lines += [
        "",
        f"Compare: the variables of {e.name}_ref.csv ({', '.join(e.outputs)}) at every",
        "communication point t_k. The FMU's outputs at t_k are read after doStep(t_{k-1}, h)",
        "(and after initialisation for t = 0).",
    ]
    if e.role == "observer" and not any(o.startswith("flag[") for o in e.outputs):
        lines += [f"The flags are left out to keep the file at most {MAX_REF_VARIABLES} variables (as the rules",
                  "recommend): flag[m] is exactly J[m] > J_th for t >= t_skip, 0 before."]
    lines += [
        "Tolerance: pass where |result - reference| <= AbsTol + RelTol * |reference| at every",
        f"reference time (AbsTol = {DEFAULT_ATOL:g}, RelTol = {DEFAULT_RTOL:g}, as in {e.name}_ref.opt)"
        + ("; decision (an integer) and the flags (0/1) must be equal." if e.role == "observer" else "."),
        "The FMU is deterministic and needs no solver, so a conforming importer reproduces the",
        "reference to rounding. Check with",
        f"    masfdi conformance check YOUR_RESULT.csv --reference {e.name}/",
        "which also applies the Cross-Check rules' much looser epsilon band (fmpy's validate_result).",
        "",
        "Where the reference comes from: masfdi.engines.reference, masfdi's numpy implementation of the same",
        "sampled-data network (exact discretisation, no FMI involved), with the same parameters and",
        f"noise seed. The co-simulation of the whole network (fmpy master) equalled it to {deviation:.2g}",
        f"(required: <= {PROOF_ATOL:g}) in every signal before this kit was written.",
    ]
    if e.role == "observer":
        alarm = f"first flag at t = {e.first_alarm:g} s"
        named = f"names agent(s) {', '.join(map(str, e.decisions))}" if e.decisions else "names nobody before StopTime"
        lines += ["", f"In the reference this observer alarms ({alarm}) and {named}.",
                  "Thresholds of the network: " + ", ".join(f"J_th,{k} = {v:.6g}" for k, v in thresholds.items())
                  + f" ({source})."]
    lines += ["", HOST_NOTE, "", "Licence: MIT (LICENSE.txt).", ""]
    return "\n".join(lines)


def _gauss_seidel_text(net: dict, design: Design) -> list[str]:
    h = design.spec.simulation.step
    t_f = min((f.start for f in design.spec.faults), default=0.0)
    order = [c["name"] for c in net["components"]]
    pos = {n: k for k, n in enumerate(order)}
    lose, keep = [], []
    for c in net["connections"]:
        src, dst = c["from"][0], c["to"][0]
        pair = f"{src} -> {dst}"
        (lose if pos[src] < pos[dst] else keep).append(pair)
    lose, keep = list(dict.fromkeys(lose)), list(dict.fromkeys(keep))
    flag_lose = [p for p in lose if p.split(" -> ")[0].endswith("_observer")]
    flag_keep = [p for p in keep if p.split(" -> ")[0].endswith("_observer")]
    return [
        "What a Gauss-Seidel master would give instead: a Gauss-Seidel (sequential) master steps the",
        "components one after another and passes each one's new outputs on before the next one steps.",
        "Then every connection whose source is stepped before its destination loses its one-step delay,",
        "and the result is a different discrete-time system. In the component order of the archive",
        f"({', '.join(order)}):",
        "  * stimulus -> plant (u, f): the plant integrates [t_k, t_k+1) with u(t_k+1), f(t_k+1), so a",
        f"    fault pulse acts one step early (the pulse starting at {t_f:g} s already drives",
        f"    [{t_f - h:g}, {t_f:g}) s);",
        "  * plant -> observer (y) and stimulus -> observer (u): every observer updates with y(t_k+1)",
        "    instead of y(t_k), which changes r and J from the first step on;",
        "  * observer -> observer (flags): the delay is lost on " + (", ".join(flag_lose) or "none") + ";",
        "    it is kept on " + (", ".join(flag_keep) or "none") + " (their source steps later).",
        "No masfdi FMU has direct feedthrough (its outputs at t_k depend on its state and on the",
        "inputs it held over the previous step), so a Gauss-Seidel master needs no iteration and",
        "runs; but its results are not this reference's: the kit tests Jacobi coupling only.",
    ]


def _network_readme(design: Design, net: dict, stop: float, thresholds, source: str, deviation: float,
                    n_outputs: int) -> str:
    spec = design.spec
    lines = [
        f"network: the whole masfdi {__version__} network '{spec.name}' as an SSP 1.0 archive",
        "",
        f"network.ssp holds {len(net['components'])} FMI 2.0 co-simulation FMUs (stimulus, plant and observer of",
        f"agents {', '.join(map(str, spec.ids))}), their {len(net['connections'])} connections and every parameter bound",
        f"(thresholds, noise seeds, window, t_skip), scenario '{spec.scenario}'. results.csv is the",
        f"reference: every connected output ({n_outputs} variables) at every communication point, from",
        f"masfdi.engines.reference (numpy, no FMI); the fmpy co-simulation equalled it to {deviation:.2g}.",
        "Thresholds: " + ", ".join(f"J_th,{k} = {v:.6g}" for k, v in thresholds.items()) + f" ({source}).",
        "",
        "How to run it: fixed communication step StepSize from 0 to StopTime (network_ref.opt), the",
        "archive's parameter bindings applied, every output recorded at every communication point.",
        "",
        "Coupling semantics the reference assumes: Jacobi. In step k every FMU advances [t_k, t_k+1)",
        "with the inputs that were on its connections at t_k; then all outputs are read and all",
        "connections transferred. Every connection therefore carries exactly one step of delay, and",
        "the result depends neither on the order of the components nor of the connections.",
        "libcosim's fixed-step algorithm (OSP) is Jacobi and reproduces results.csv.",
        "",
        *_gauss_seidel_text(net, design),
        "",
        "Tolerance: as for the single FMUs, |result - reference| <= AbsTol + RelTol * |reference| with",
        f"AbsTol = {DEFAULT_ATOL:g}, RelTol = {DEFAULT_RTOL:g}; check with",
        "    masfdi conformance check YOUR_RESULT.csv --reference network/",
        "",
        HOST_NOTE.replace("The FMU contains", "The FMUs contain"),
        "",
        "Licence: MIT (LICENSE.txt).",
        "",
    ]
    return "\n".join(lines)
