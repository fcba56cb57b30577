"""The engines one run of a network can go through, in one registry: ``run``, ``campaign``, ``cosim``,
the calibration, the conformance kit and the command line's choices all read it.

A run is described the same way for every engine: the FMU parameters of masfdi.network.run_parameters
(noise seeds, thresholds, fault amplitudes), a stop time and the outputs to record. The FMU engines set
those parameters in the FMUs; the numpy reference, which runs the spec's network without FMUs, reads
them back into its own arguments and refuses any it does not know.

A new engine is one module with a runner and one entry in :data:`ENGINES` (or :func:`register`); the
runner is named by ``"module:function"`` and imported only when a run needs it, so listing the engines
(``masfdi --help``) loads none of them.
"""
from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from masfdi.errors import InputError
from masfdi.results import Results


@dataclass(frozen=True)
class Engine:
    """An engine and what it can run.

    ``runner``: ``"module:function"`` (or the function itself) of one run, called with the keywords of
    :func:`cosimulate` and returning :class:`~masfdi.results.Results`; None for an engine that runs
    only many runs at once (``batches``). ``needs_fmus``: it runs a built network's FMUs (else the
    design's spec network, in process), and so writes results.csv. ``via_ssp``: it reads the network
    as an SSP archive, so a network the SSP export refuses it refuses too. ``module``/``install``: a
    Python package it needs that masfdi does not install by default, and how to get it."""

    name: str
    description: str
    needs_fmus: bool
    runner: str | Callable[..., Results] | None
    batches: bool = False
    via_ssp: bool = False
    module: str | None = None
    install: str | None = None

    @property
    def one_run(self) -> bool:
        return self.runner is not None

    def run(self, **keywords) -> Results:
        runner = self.runner
        if isinstance(runner, str):
            module, _, function = runner.partition(":")
            runner = getattr(importlib.import_module(module), function)
        return runner(**keywords)


ENGINES: dict[str, Engine] = {}


def register(engine: Engine) -> Engine:
    """Add ``engine`` to the registry (replacing one of the same name); returns it."""
    ENGINES[engine.name] = engine
    return engine


for _engine in (
    Engine("fmpy", "masfdi's co-simulation master on fmpy (masfdi.orchestrator.master)", needs_fmus=True,
           runner="masfdi.engines.fmpy_master:run"),
    Engine("libcosim", "libcosim of the Open Simulation Platform, through libcosimpy", needs_fmus=True,
           runner="masfdi.engines.libcosim:run", via_ssp=True, module="libcosimpy",
           install="pip install 'masfdi[libcosim]'"),
    Engine("numpy", "the in-process numpy reference of the spec's network (masfdi.engines.reference)",
           needs_fmus=False, runner="masfdi.engines.reference:run"),
    Engine("batch", "the batched engine: many runs of the spec's network at once, in process "
                    "(masfdi.engines.batch); campaigns and calibrations, not one run", needs_fmus=False,
           runner=None, batches=True),
):
    register(_engine)


def names(*, needs_fmus: bool | None = None, one_run: bool | None = None) -> tuple[str, ...]:
    """The registered engines with the given capabilities, in registration order."""
    return tuple(name for name, e in ENGINES.items()
                 if (needs_fmus is None or e.needs_fmus == needs_fmus) and (one_run is None or e.one_run == one_run))


def fmu_engines() -> tuple[str, ...]:
    """The engines that run a built network's FMUs one run at a time: ``run``'s and ``cosim``'s."""
    return names(needs_fmus=True, one_run=True)


def check_engine(name: str, *, allowed: tuple[str, ...] | None = None, option: str = "--engine") -> Engine:
    """The engine called ``name``, if it is one of ``allowed`` (default: all) and can run here."""
    allowed = tuple(ENGINES) if allowed is None else allowed
    if name not in allowed or name not in ENGINES:
        raise InputError(option, str(name), f"unknown engine; expected one of {', '.join(allowed)}")
    engine = ENGINES[name]
    if engine.module is not None and importlib.util.find_spec(engine.module) is None:
        raise InputError(option, name, f"{engine.module} is not installed: {engine.install}")
    return engine


def cosimulate(engine: str, *, network_dir: str | Path | None = None, design=None,
               parameters: dict[str, dict] | None = None, stop_time: float | None = None, step: float | None = None,
               record: list[tuple[str, str]] | None = None, csv_path: str | Path | None = None,
               progress: Callable[[float, float], None] | None = None) -> Results:
    """One run through ``engine``: of the FMUs in ``network_dir`` or of ``design``'s network in process.

    An engine that needs FMUs (fmpy, libcosim) runs a built network folder; the numpy reference runs
    the design's spec network without FMUs, reading ``parameters`` back into its own arguments and
    refusing any it does not know. A run is described the same way for every engine: the FMU
    parameters of ``run_parameters``, a stop time and the outputs to record. A run stopped by a
    signal returns what was recorded until then, with ``complete`` False
    (``Results.raise_if_interrupted`` raises it).

    Parameters
    ----------
    engine : str
        A registered engine that makes one run: ``"fmpy"``, ``"libcosim"`` (needs libcosimpy) or
        ``"numpy"``.
    network_dir : str or Path, optional
        The network folder of ``build_network``; required by an engine that needs FMUs.
    design : Design, optional
        The design whose network runs; required by an engine that runs it in process (numpy).
    parameters : dict, optional
        ``{instance: {variable: value}}``, as ``run_parameters`` gives them (noise seeds,
        thresholds, fault amplitudes), over the network's own.
    stop_time : float, optional
        Stop time in s (default: the network's, i.e. the spec's ``simulation.stop_time``).
    step : float, optional
        Communication step in s (default: the network's); the numpy reference runs at the spec's
        step only.
    record : list, optional
        The outputs to record, as ``(instance, variable)`` pairs or ``"instance.variable"`` strings;
        None records every output.
    csv_path : str or Path, optional
        A results.csv to write as the run goes (engines that run FMUs only).
    progress : callable, optional
        ``progress(t, stop)``, called as the run goes, by every engine.

    Returns
    -------
    Results
        ``time`` and ``signals["instance.variable"]`` of the run.

    Raises
    ------
    InputError
        An unknown engine, one whose Python package is not installed, or one that runs only many
        runs at once (batch); for numpy, a ``csv_path``, another ``step``, or a parameter it cannot
        set (or several noise seeds).
    SpecError
        numpy, on a network with plant FMUs of the user's (it simulates the spec's matrices).
    ValueError
        No ``network_dir`` for an engine that needs FMUs, or no ``design`` for one that does not.
    NetworkError
        The network folder is missing, or inconsistent with its FMUs.
    CosimError
        An FMU returned an error status: names the instance, the time and the status, and carries
        the results recorded until then.
    """
    chosen = check_engine(engine)
    if record is not None:
        record = [tuple(r.split(".", 1)) if isinstance(r, str) else tuple(r) for r in record]
    if not chosen.one_run:
        one = ", ".join(fmu_engines() + names(needs_fmus=False, one_run=True))
        raise InputError("--engine", engine, f"the {engine} engine runs many runs at once (campaigns, calibrations); "
                         f"for one run use {one}")
    if chosen.needs_fmus and network_dir is None:
        raise ValueError(f"the {engine} engine runs a built network: give network_dir")
    if not chosen.needs_fmus and design is None:
        raise ValueError(f"the {engine} engine runs the design's network: give design")
    return chosen.run(network_dir=network_dir, design=design, parameters=parameters, stop_time=stop_time, step=step,
                      record=record, csv_path=csv_path, progress=progress)


__all__ = ["ENGINES", "Engine", "register", "names", "fmu_engines", "check_engine", "cosimulate"]
