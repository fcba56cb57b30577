"""The engines one run of a network can go through, in one registry: ``run``, ``campaign``, ``cosim``,
the calibration and the conformance kit all dispatch here.

A run is described the same way for every engine: the FMU parameters of masfdi.network.run_parameters
(noise seeds, thresholds, fault amplitudes), a stop time and the outputs to record. The FMU engines set
those parameters in the FMUs; the numpy reference, which runs the spec's network without FMUs, reads
them back into its own arguments and refuses any it does not know.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from masfdi.contract import renamed, unknown_variable
from masfdi.errors import InputError, shown
from masfdi.network import NO_THRESHOLD, component_name
from masfdi.results import Results


@dataclass(frozen=True)
class Engine:
    name: str
    needs_fmus: bool            # runs a built network (else: the design's spec network, in process)
    description: str
    module: str | None = None   # a Python package it needs that masfdi does not install by default
    install: str | None = None  # how to get it


ENGINES = {
    "fmpy": Engine("fmpy", True, "masfdi's co-simulation master on fmpy (orchestrator/master.py)"),
    "libcosim": Engine("libcosim", True, "libcosim of the Open Simulation Platform, through libcosimpy",
                       "libcosimpy", "pip install 'masfdi[libcosim]'"),
    "numpy": Engine("numpy", False, "the in-process numpy reference of the spec's network (masfdi/engines/reference.py)"),
    "batch": Engine("batch", False, "the batched engine: many runs of the spec's network at once, in process "
                                    "(masfdi/engines/batch.py); campaigns and calibrations, not one run"),
}


def check_engine(name: str, *, allowed: tuple[str, ...] | None = None, option: str = "--engine") -> Engine:
    """The engine called ``name``, if it is one of ``allowed`` (default: all) and can run here."""
    allowed = tuple(ENGINES) if allowed is None else allowed
    if name not in allowed:
        raise InputError(option, str(name), f"unknown engine; expected one of {', '.join(allowed)}")
    engine = ENGINES[name]
    if engine.module is not None and importlib.util.find_spec(engine.module) is None:
        raise InputError(option, name, f"{engine.module} is not installed: {engine.install}")
    return engine


def cosimulate(engine: str, *, network_dir: str | Path | None = None, design=None,
               parameters: dict[str, dict] | None = None, stop_time: float | None = None, step: float | None = None,
               record: list[tuple[str, str]] | None = None, csv_path: str | Path | None = None,
               progress: Callable[[float, float], None] | None = None) -> Results:
    """One run through ``engine``: of the FMUs in ``network_dir`` (fmpy, libcosim) or of ``design``'s
    network in process (numpy). ``progress(t, stop)`` is called as the run goes, by every engine."""
    if record is not None:
        record = [tuple(r.split(".", 1)) if isinstance(r, str) else tuple(r) for r in record]
    if ENGINES[engine].needs_fmus:
        if network_dir is None:
            raise ValueError(f"the {engine} engine runs a built network: give network_dir")
        if engine == "fmpy":
            from masfdi.orchestrator.master import run_network
            return run_network(network_dir, stop_time=stop_time, step=step, parameters=parameters, record=record,
                               csv_path=csv_path, progress=progress)
        from masfdi.orchestrator.libcosim_engine import run_network_libcosim
        return run_network_libcosim(network_dir, stop_time=stop_time, step=step, parameters=parameters,
                                    record=record, csv_path=csv_path, progress=progress)
    if engine == "batch":
        raise InputError("--engine", engine, "the batched engine runs many runs at once (campaigns, calibrations); "
                         "for one run use numpy, fmpy or libcosim")
    if design is None:
        raise ValueError("the numpy engine runs the design's network: give design")
    if csv_path is not None:
        raise InputError("--engine", engine, "the numpy reference records no results.csv; use fmpy or libcosim")
    if step is not None and step != design.spec.simulation.step:
        raise InputError("--step", repr(step), "the numpy reference runs at the spec's step only")
    from masfdi.engines.reference import simulate
    res = simulate(design, stop_time=stop_time, **numpy_arguments(design, parameters or {}))
    if progress is not None:
        progress(res.time[-1], res.time[-1])
    if record is not None:
        keep = {f"{i}.{v}" for i, v in record}
        res = dataclasses.replace(res, signals={k: v for k, v in res.signals.items() if k in keep})
    return res


_AMPLITUDE = re.compile(r"^fault_amplitude_(\d+)\[(\d+)\]$")  # contract.episode, contract.element


def numpy_arguments(design, parameters: dict[str, dict]) -> dict:
    """masfdi.network.run_parameters read back as the numpy reference's arguments (seed, thresholds,
    fault_amplitudes, the observers' max_mismatched_blocks); a parameter it cannot honour is an
    InputError, never silently dropped."""
    spec = design.spec
    seeds, thresholds, amplitudes, budgets = set(), {}, None, {}
    own = {a.id: [n for n, f in enumerate(spec.faults) if f.agent == a.id] for a in spec.agents}
    known = {component_name(a.id, role): (a, role) for a in spec.agents for role in ("plant", "observer", "stimulus")}
    for instance, values in parameters.items():
        if instance not in known:
            raise InputError("parameters", instance, "no component of that name in the network")
        agent, role = known[instance]
        for variable, value in values.items():
            match = _AMPLITUDE.match(variable)
            if role == "plant" and variable == "noise_seed":
                seeds.add(int(value))
            elif role == "observer" and variable == "J_th":
                if value < NO_THRESHOLD:
                    thresholds[agent.id] = float(value)
            elif role == "observer" and variable == "max_mismatched_blocks":
                if isinstance(value, bool) or int(value) != value or value < 0:
                    raise InputError("parameters", f"{instance}.{variable}", f"must be an integer >= 0, got {shown(value)}")
                budgets[agent.id] = int(value)
            elif role == "stimulus" and match and int(match[1]) <= len(own[agent.id]) \
                    and int(match[2]) <= agent.nf:
                if amplitudes is None:
                    amplitudes = {n: fault.vector(spec.agent(fault.agent).nf).copy()
                                  for n, fault in enumerate(spec.faults)}
                amplitudes[own[agent.id][int(match[1]) - 1]][int(match[2]) - 1] = float(value)
            elif renamed(variable):
                raise InputError("parameters", f"{instance}.{variable}", unknown_variable(variable))
            else:
                raise InputError("parameters", f"{instance}.{variable}",
                                 "the numpy reference cannot set this; run the FMUs (engine fmpy or libcosim)")
    if len(seeds) > 1:
        raise InputError("parameters", "noise_seed", f"the numpy reference draws every agent's noise from one seed, "
                                                     f"got {sorted(seeds)}")
    out: dict = {"thresholds": thresholds}
    if budgets:
        out["max_mismatched_blocks"] = budgets
    if seeds:
        out["seed"] = seeds.pop()
    if amplitudes is not None:
        out["fault_amplitudes"] = {n: np.asarray(v) for n, v in amplitudes.items()}
    return out


__all__ = ["ENGINES", "Engine", "check_engine", "cosimulate", "numpy_arguments"]
