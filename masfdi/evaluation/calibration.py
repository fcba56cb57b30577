"""Threshold calibration: the one function ``run``, ``campaign``, the conformance kit and the benchmarks
calibrate with, so that the same spec and seeds give the same thresholds whichever of them asks.

Fault-free runs that differ only in the noise seed: seeds ``1000*seed + 1 .. 1000*seed + K`` calibrate
and, when asked, seeds ``1000*seed + K + 1 .. 1000*seed + 2K`` validate. Each run is made with the flags
off (J_th = NO_THRESHOLD) and gives, per agent, the largest J in the steps in which a flag can be raised
(masfdi.evaluation.isolation.armed_maxima): a flag is exactly J > J_th there, so a validation run has a false alarm
at J_th iff its maximum exceeds J_th, and the thresholds themselves come from the calibration maxima by
the spec's rule (masfdi.evaluation.thresholds: margin x the largest by default; with a false-alarm target, a rule
that meets it). Only these maxima cross between processes.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from masfdi.evaluation import absorb, thresholds as th
from masfdi.engines.registry import ENGINES, check_engine, cosimulate
from masfdi.errors import SpecError
from masfdi.executor import Executor, local_folder, run_jobs
from masfdi.evaluation.isolation import armed_maxima
from masfdi.network import component_name, element, run_parameters
from masfdi.model.spec import Spec


def calibration_seeds(spec: Spec, k: int) -> tuple[list[int], list[int]]:
    base = 1000 * spec.simulation.seed
    return [base + n for n in range(1, k + 1)], [base + n for n in range(k + 1, 2 * k + 1)]


def run_length(spec: Spec) -> float:
    """Seconds of a run in which false alarms count: stop_time - t_skip."""
    return spec.simulation.stop_time - spec.evaluation.t_skip


def per_run_target(spec: Spec) -> float | None:
    ev = spec.evaluation
    if ev.false_alarm_rate is None:
        return None
    return th.per_run_rate(ev.false_alarm_rate, run_length(spec), ev.period(spec.simulation.stop_time))


def runs_required(spec: Spec) -> int:
    """Calibration runs the spec's threshold rule needs (1 for the margin rule)."""
    p_run = per_run_target(spec)
    if p_run is None:
        return 1
    return th.runs_required(spec.evaluation.threshold_rule, p_run, spec.evaluation.false_alarm_confidence)


def check_seeds(spec: Spec, seeds: int, option: str = "seeds") -> None:
    """A calibration on ``seeds`` runs can give the spec's thresholds: otherwise one line that says how many."""
    required = runs_required(spec)
    if seeds < required:
        ev = spec.evaluation
        raise SpecError(spec.source, "evaluation.false_alarm_rate",
                        f"threshold_rule {ev.threshold_rule!r} needs at least {required} calibration runs for "
                        f"{ev.false_alarm_rate:g} per {ev.period(spec.simulation.stop_time):g} s at confidence "
                        f"{ev.false_alarm_confidence:g}; got {seeds} (use --{option} {required})")


def choose_thresholds(spec: Spec, maxima: dict[int, np.ndarray]) -> dict[int, th.Choice]:
    """Each agent's J_th from its per-run maxima, by the spec's rule (masfdi.evaluation.thresholds)."""
    ev = spec.evaluation
    return {i: th.choose(m, ev.threshold_rule, margin=ev.threshold_margin, p_run=per_run_target(spec),
                         confidence=ev.false_alarm_confidence) for i, m in maxima.items()}


@dataclass(frozen=True)
class Calibration:
    """The thresholds of one design and the fault-free runs they come from."""

    engine: str
    seeds: list[int]
    validation_seeds: list[int]
    maxima: dict[int, np.ndarray]             # agent -> armed maximum of J per calibration run
    validation_maxima: dict[int, np.ndarray]  # agent -> the same per validation run (empty arrays: none)
    choices: dict[int, th.Choice]             # agent -> threshold and what it promises
    # residual_offset / adaptive_threshold (masfdi.evaluation.absorb): the maxima and choices are then of
    # J with the offset removed, over its envelope where the threshold adapts (the choice is its factor)
    offsets: dict = field(default_factory=dict)   # agent -> K of r_off = K [x_m; u; 1]
    base_thresholds: dict = field(default_factory=dict)   # agent -> J_th where it adapts (J_th + slope q)
    slopes: dict = field(default_factory=dict)    # agent -> slope of the adaptive threshold

    @property
    def thresholds(self) -> dict[int, float]:
        return {i: self.base_thresholds.get(i, c.threshold) for i, c in self.choices.items()}

    @property
    def false_alarm_runs(self) -> dict[int, int]:
        """Per agent: validation runs with a false alarm at the chosen threshold."""
        return {i: int(np.count_nonzero(self.validation_maxima[i] > c.threshold)) for i, c in self.choices.items()}

    @property
    def false_alarm_rate(self) -> float:
        """Share of (validation run, agent) pairs with a false alarm."""
        n = len(self.validation_seeds) * len(self.choices)
        return sum(self.false_alarm_runs.values()) / n if n else 0.0

    def describe(self, spec: Spec) -> str:
        ev = spec.evaluation
        rule = (f"rule 'margin', {ev.threshold_margin:g} x sup of J" if ev.threshold_rule == "margin"
                else f"rule {ev.threshold_rule!r} for {ev.false_alarm_rate:g} false alarms per "
                     f"{ev.period(spec.simulation.stop_time):g} s")
        return (f"calibrated ({self.engine}): {rule} over the fault-free seeds {self.seeds[0]}..{self.seeds[-1]} "
                f"after t_skip")


def _run(job: dict):
    engine = job["engine"]
    if not ENGINES[engine].needs_fmus:
        res = cosimulate(engine, design=job["design"], parameters=job["parameters"], record=job["record"])
    else:
        res = cosimulate(engine, network_dir=local_folder(job["network"]), parameters=job["parameters"],
                         record=job["record"])
    res.raise_if_interrupted()   # a signal in the in-process loop: half a run has no maximum
    return res


def _maxima_job(job: dict) -> dict[int, float]:
    """One fault-free run in a worker; returns only its armed maxima per agent."""
    return armed_maxima(_run(job), job["models"], job["t_skip"], job["step"])


def _residuals_job(job: dict) -> dict[int, np.ndarray]:
    """One fault-free run in a worker; returns its residuals per agent (masfdi.evaluation.absorb)."""
    return absorb.residuals(_run(job), job["models"], job["step"])


def fault_free_maxima(design, seeds: list[int], *, engine: str = "fmpy", network_dir: str | Path | None = None,
                      executor: Executor | None = None, workers: int | None = None,
                      progress: Callable[[int, int], None] | None = None, residuals: bool = False):
    """Per agent, the armed maximum of J of each fault-free run (flags off), one run per seed, in seed order;
    with ``residuals``, per run the residuals per agent instead (a list of dicts)."""
    spec = design.spec
    if residuals and check_engine(engine).batches:
        raise SpecError(spec.source, "evaluation.residual_offset", f"the {engine} engine records no residuals to "
                        "calibrate an offset model or adaptive threshold on; calibrate with fmpy, libcosim or numpy")
    if check_engine(engine).batches:  # many runs at once, in chunks: masfdi.engines.batch
        from masfdi.engines.batch import fault_free_maxima as batch_maxima
        return batch_maxima(design, seeds, executor=executor, workers=workers, progress=progress)
    models = [a.model for a in design.agents]
    record = [(component_name(m.agent, "observer"), element("r" if residuals else "J", c + 1))
              for m in models for c in range(m.nz)]
    base = {"engine": engine, "t_skip": spec.evaluation.t_skip, "step": spec.simulation.step, "models": models,
            "record": record}
    if not ENGINES[engine].needs_fmus:
        base["design"] = design
    else:
        # A remote scheduler's workers get the FMUs sent; local ones read the folder.
        base["network"] = executor.folder(network_dir) if executor is not None else str(network_dir)
    jobs = [{**base, "parameters": run_parameters(design, seed=s, thresholds=None, faults=False)} for s in seeds]
    if residuals:
        return run_jobs(_residuals_job, jobs, executor=executor, workers=workers or min(len(jobs), os.cpu_count() or 1),
                        progress=progress, name="calibration") if jobs else []
    if not jobs:
        return {m.agent: np.zeros(0) for m in models}
    done = run_jobs(_maxima_job, jobs, executor=executor, workers=workers or min(len(jobs), os.cpu_count() or 1),
                    progress=progress, name="calibration")
    return {m.agent: np.array([r[m.agent] for r in done]) for m in models}


def calibrate(design, seeds: int, *, engine: str = "fmpy", network_dir: str | Path | None = None,
              validate: bool = False, executor: Executor | None = None, workers: int | None = None,
              progress: Callable[[int, int], None] | None = None) -> Calibration:
    """The thresholds of ``design`` from ``seeds`` fault-free runs, by the spec's threshold rule.

    The runs differ only in the noise seed: ``1000*simulation.seed + 1 .. + seeds`` calibrate and, if
    ``validate``, the next ``seeds`` count the false alarms at the thresholds chosen. Each run has
    the flags off and gives, per agent, the largest J in the steps in which a flag can be raised
    (after ``t_skip``). By default J_th = ``evaluation.threshold_margin`` times the largest of those
    maxima; with a false-alarm target, a rule that meets it. ``run``, ``campaign``, the conformance
    kit and the benchmarks all calibrate here, so the same spec and seeds give the same thresholds
    whichever asks.

    Parameters
    ----------
    design : Design
        The design to calibrate.
    seeds : int
        Calibration runs K; the spec's threshold rule may need more (``runs_required``).
    engine : str, optional
        The engine of the runs: ``"fmpy"`` (default) or ``"libcosim"`` on the FMUs in
        ``network_dir``, ``"numpy"`` (no FMUs needed) or ``"batch"`` (many runs at once, in process).
    network_dir : str or Path, optional
        The built network, for an engine that runs FMUs.
    validate : bool, optional
        Also make ``seeds`` validation runs (default False).
    executor : masfdi.executor.Executor, optional
        Runs the runs (e.g. on a Dask cluster); None makes a local one for this call.
    workers : int, optional
        Local worker processes when no ``executor`` is given (default: one per run, at most one per
        core); 1 makes the runs in this process.
    progress : callable, optional
        ``progress(done, total)`` after each run (or chunk of runs).

    Returns
    -------
    Calibration
        The engine, the calibration and validation seeds, the per-run maxima of J of both, and per
        agent the chosen threshold and what it promises; ``thresholds`` is ``{agent: J_th}``,
        ``false_alarm_runs`` and ``false_alarm_rate`` count the validation runs above them.

    Raises
    ------
    SpecError
        ``seeds`` is fewer than the spec's threshold rule needs for its false-alarm target.
    InputError
        An unknown engine, or one whose Python package is not installed.
    ValueError
        No ``network_dir`` for an engine that runs FMUs.
    CosimError
        A run failed.
    """
    spec = design.spec
    check_seeds(spec, seeds)
    cal, val = calibration_seeds(spec, seeds)
    if not validate:
        val = []
    if absorb.absorbing(spec):
        return _calibrate_absorbing(design, cal, val, engine=engine, network_dir=network_dir, executor=executor,
                                    workers=workers, progress=progress)
    maxima = fault_free_maxima(design, cal + val, engine=engine, network_dir=network_dir, executor=executor,
                               workers=workers, progress=progress)
    first = {i: m[:seeds] for i, m in maxima.items()}
    return Calibration(engine, cal, val, first, {i: m[seeds:] for i, m in maxima.items()},
                       choose_thresholds(spec, first))


def _calibrate_absorbing(design, cal: list[int], val: list[int], **run) -> Calibration:
    """The calibration runs step the operating input (absorb.calibration_design) and give the offset model and
    the envelope; the thresholds come from them, and the validation runs are of the spec's own schedule."""
    spec = design.spec
    stepped = absorb.calibration_design(design)
    runs = fault_free_maxima(stepped, cal, residuals=True, **run)
    fitted = absorb.Fitted(stepped, runs)
    first = fitted.maxima(stepped, runs, held_out=True)
    validation = fitted.maxima(design, fault_free_maxima(design, val, residuals=True, **run)) if val else \
        {i: np.zeros(0) for i in first}
    choices = choose_thresholds(spec, first)
    J_th, slopes = fitted.thresholds({i: c.threshold for i, c in choices.items()})
    return Calibration(run["engine"], cal, val, first, validation, choices, offsets=fitted.offsets,
                       base_thresholds=J_th if spec.evaluation.adaptive_threshold else {}, slopes={i: s for i, s in slopes.items() if s > 0})


__all__ = ["Calibration", "calibrate", "calibration_seeds", "check_seeds", "choose_thresholds",
           "fault_free_maxima", "per_run_target", "run_length", "runs_required"]
