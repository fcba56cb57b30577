"""Run what was built, as it is: a network folder (``masfdi build``, or a run's ``<scenario>/fmus``)
or an SSP archive, with its own connections and parameter bindings; no design, no calibration.

This is what a user with recorded thresholds, or with their own plant FMUs wired to masfdi
observers in an SSP, runs: ``masfdi cosim NETWORK_DIR|ARCHIVE.ssp --out DIR``.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .build_fmus.interface import read_interface
from .build_fmus.ssp import network_from_ssp
from .errors import InputError
from .files import check_output_folder, scratch, write_json
from .network import NETWORK_FILE
from .engines import check_engine, cosimulate as run_engine
from .results import Results
from .workflow import run_folder

ENGINES = ("fmpy", "libcosim")  # the engines that run FMUs (masfdi.engines)


@dataclass
class CosimRun:
    results: Results
    decisions: dict[str, list[dict]]  # observer -> intervals in which it named an agent
    source: str
    engine: str


def parse_assignment(text: str) -> tuple[str, str, float | int | bool]:
    """``instance.variable=value`` (value: a number, or true/false) as (instance, variable, value)."""
    target, sep, raw = text.partition("=")
    instance, dot, variable = target.strip().partition(".")
    if not (sep and dot and instance and variable and raw.strip()):
        raise InputError("--set", text, "expected instance.variable=value, e.g. agent1_observer.J_th=0.05")
    raw = raw.strip()
    if raw.lower() in ("true", "false"):
        return instance, variable, raw.lower() == "true"
    try:
        return instance, variable, int(raw)
    except ValueError:
        pass
    try:
        return instance, variable, float(raw)
    except ValueError:
        raise InputError("--set", text, f"the value {raw!r} is not a number, true or false") from None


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
    raise InputError(source, "(source)", "is neither a network folder (with network.json) nor an SSP archive")


def cosimulate(source: str | Path, out_dir: str | Path, *, stop_time: float | None = None, step: float | None = None,
               parameters: dict[str, dict] | None = None, record: list[str] | None = None, engine: str = "fmpy",
               progress: Callable[[float, float], None] | None = None, out_option: str = "out_dir") -> CosimRun:
    """Co-simulate ``source`` and write ``out_dir/results.csv``, ``decisions.json`` and ``status.json``."""
    source = Path(source)
    check_engine(engine, allowed=ENGINES)
    kind = _kind(source)
    out_dir = check_output_folder(out_dir, out_option)
    with scratch("cosim") as tmp:
        network_dir = source
        if kind == "ssp":
            # One way to run an archive in both engines: unpacked into a network folder with its bindings.
            network_dir = network_from_ssp(source, Path(tmp) / "network", step=step, stop_time=stop_time)
        inputs = [p.name for p in read_interface(network_dir) if p.kind == "input"]
        if inputs:
            # Run alone, the observers would read 0 for every plant signal and report nothing, silently.
            raise InputError(source, "components", f"an observers-only network: its inputs {', '.join(inputs[:3])}"
                             f"{', ...' if len(inputs) > 3 else ''} come from the plant side, which it does not "
                             "carry; wire it into a system that has the plants (docs/embedding.md)")
        with run_folder(out_dir, ("results.csv", "decisions.json")):
            results, decisions = _cosimulate(network_dir, out_dir, stop_time, step, parameters, record, engine,
                                             progress)
    return CosimRun(results, decisions, str(source), engine)


def _cosimulate(network_dir, out_dir, stop_time, step, parameters, record, engine, progress):
    results = run_engine(engine, network_dir=network_dir, stop_time=stop_time, step=step, parameters=parameters,
                         record=record, csv_path=out_dir / "results.csv", progress=progress)
    results.raise_if_interrupted(f"the results so far are in {out_dir / 'results.csv'}")
    decisions = decision_intervals(results)
    write_json(out_dir / "decisions.json", decisions)
    return results, decisions
