"""The main job, as function calls: spec → design → FMUs → co-simulation → evaluation → report.

``run_scenario`` is what ``masfdi run`` does for one scenario::

    from masfdi import workflow
    report = workflow.run_scenario(workflow.load_spec(None), "actuator", "out", seeds=5)
    report["episodes"][0]["verdict"]

The thresholds come from masfdi.evaluation.calibration (K fault-free runs calibrate, K more validate; by
default J_th,i = margin * the largest maximum, margin = ``evaluation.threshold_margin``, 1.2 because
a handful of runs under-estimates a sup: over 30 fault-free runs of the paper network the largest
per-run sup was up to 1.15 times the largest of the first five; with a false-alarm target, a rule
that meets it). The fault run (noise seed = ``simulation.seed``) then has the thresholds set as FMU
parameters and every flag and decision comes from the observers themselves.

Agents whose plant is an FMU of the user's (``[agents.plant]``) run on that FMU: its mapping is
checked against the FMU and the plant check (:mod:`masfdi.plants.check`) compares it with the
agent's design model before anything else, so a plant the model does not describe is refused
before any design, build or calibration. Calibration then runs on the FMUs, so the thresholds
cover what the observers really see, model error included; the report says which agents ran on
external plants, the plant check's figures, and how far the fault-free maxima of J sit from the
design model's prediction (the isolation range is certified for the design model only).
"""
from __future__ import annotations

import csv
import io
import json
import math
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from masfdi.build_fmus.builder import build_network
from masfdi.build_fmus.ssp import export_ssp
from masfdi.design.synthesis import Design, design_network, save_design
from masfdi.evaluation import thresholds as th
from masfdi.evaluation.absorb import absorbed_report, absorbing, offset_note, offset_resolution, operating_thresholds
from masfdi.evaluation.calibration import Calibration, calibrate, check_seeds, per_run_target, run_length
from masfdi.design.decision_range import decision_report
from masfdi.engines.registry import ENGINES, check_engine, cosimulate, fmu_engines
from masfdi.errors import InputError, ReportError, SpecError, shown, signal_name, signal_of
from masfdi.files import OutputFolders, atomic_write, check_not_input, check_output_folder, read_json, write_json
from masfdi.evaluation.isolation import ISOLATION_RULE, Evaluation, evaluate
from masfdi.design.isolation_range import range_report
from masfdi.design.robust import robust_report
from masfdi.design.uncertainty import (MeasuredPlant, measured_report, measured_source, model_set_report, model_set_source,
                                      planned, uncertainty_report)
from masfdi.network import check_run_size, run_parameters
from masfdi.plants.check import plant_check
from masfdi.plants.mapping import resolve_controllers, resolve_plants, unmapped_disturbance
from masfdi.report.plots import FIGURES, FORMATS, plot_all
from masfdi.report.html import PAGE, write_run_page
from masfdi.model.spec import MAX_SEEDS, SCENARIOS, Spec, load_spec, plant_files, purpose_warnings



def _rate_entry(spec: Spec, choice: th.Choice, fa_runs: int, n_val: int) -> dict:
    ev = spec.evaluation
    T, period = run_length(spec), ev.period(spec.simulation.stop_time)
    lo, hi = th.clopper_pearson(fa_runs, n_val, ev.false_alarm_confidence) if n_val else (None, None)
    # The predicted interval is the (1 - c, c) quantile interval of p; the count interval has the same level
    # and adds the binomial noise of n_val runs, so it is what the measured count is to fall in.
    level = 2.0 * ev.false_alarm_confidence - 1.0
    counts = th.predicted_count_interval(choice, n_val, level) if n_val and level > 0 else None
    out = {"threshold": choice.threshold, "rule": choice.rule, "model": choice.model,
           "predicted_per_run": choice.predicted,
           "predicted_interval_per_run": list(choice.interval) if choice.interval else None,
           "validation_runs": n_val, "validation_runs_with_alarm": fa_runs,
           "measured_per_run": fa_runs / n_val if n_val else None,
           "measured_interval_per_run": [lo, hi] if n_val else None,
           "predicted_validation_count_interval": list(counts) if counts else None,
           "predicted_validation_count_level": level if counts else None,
           "measured_inside_predicted_count_interval": counts[0] <= fa_runs <= counts[1] if counts else None}
    if period != T and choice.interval:
        out["predicted_per_period"] = th.per_period_rate(choice.predicted, T, period)
        out["predicted_interval_per_period"] = [th.per_period_rate(x, T, period) for x in choice.interval]
    return out


def _verdicts(evaluation: Evaluation) -> dict:
    """The verdict fields of report.json: who could isolate and did not, who was out of reach."""
    missed = evaluation.not_isolated()
    unreachable = evaluation.out_of_reach()
    return {
        "all_isolated": not missed,
        "not_isolated": [{"fault_agent": ep.fault.agent, "start": ep.fault.start, "agent": i,
                          "named_nobody_share": ep.agents[i].named_nobody,
                          "named_other_share": ep.agents[i].named_other,
                          "named_faulty_share": ep.agents[i].named_faulty} for ep, i in missed],
        "out_of_reach": [{"fault_agent": ep.fault.agent, "start": ep.fault.start, "agent": i,
                          "named_nobody": ep.agents[i].named_nobody == 1.0,
                          "named_other_share": ep.agents[i].named_other} for ep, i in unreachable],
        "pairs": {"total": sum(len(ep.agents) for ep in evaluation.episodes),
                  "in_reach": sum(a.reachable for ep in evaluation.episodes for a in ep.agents.values()),
                  "isolated": sum(a.isolated for ep in evaluation.episodes for a in ep.agents.values()),
                  "out_of_reach": len(unreachable),
                  "out_of_reach_named_someone": sum(ep.agents[i].named_nobody < 1.0 for ep, i in unreachable)},
    }


def report_dict(design: Design, calibration: Calibration, evaluation: Evaluation) -> dict:
    spec = design.spec
    ev = spec.evaluation
    choices, maxima = calibration.choices, calibration.maxima
    fa_per_agent = calibration.false_alarm_runs
    episodes = []
    for ep in evaluation.episodes:
        def per_agent(key):
            return {str(i): getattr(a, key) for i, a in ep.agents.items()}
        episodes.append({
            "fault_agent": ep.fault.agent, "kind": ep.fault.kind, "start": ep.fault.start, "stop": ep.fault.stop,
            "patterns": {str(i): p for i, p in ep.patterns.items()},
            "paper_patterns": {str(i): p for i, p in ep.expected.items()},
            "differences_from_paper": ep.differences,
            "verdict": per_agent("verdict"),
            "isolated": per_agent("isolated"),
            "in_reach": per_agent("reachable"),
            "named_faulty_share": per_agent("named_faulty"),
            "named_nobody_share": per_agent("named_nobody"),
            "named_other_share": per_agent("named_other"),
            "share_after_isolation": per_agent("share_after_isolation"),
            "detection_delay": per_agent("detection_delay"),
            "isolation_delay": per_agent("isolation_delay"),
            "most_named": per_agent("most_named"),
        })
    n_val = len(calibration.validation_seeds)
    target = None
    if ev.false_alarm_rate is not None:
        target = {"rate": ev.false_alarm_rate, "period": ev.period(spec.simulation.stop_time),
                  "confidence": ev.false_alarm_confidence, "per_run": per_run_target(spec),
                  "run_length": run_length(spec),
                  "runs_needed_order_statistic": th.runs_needed(per_run_target(spec), ev.false_alarm_confidence)}
    return {
        "scenario": spec.scenario,
        "engine": calibration.engine,
        "thresholds": {str(i): calibration.thresholds[i] for i in spec.ids},
        "false_alarm_rate": calibration.false_alarm_rate,
        "false_alarm_runs": {str(i): n for i, n in fa_per_agent.items()},
        "false_alarm_target": target,
        "threshold_calibration": {str(i): _rate_entry(spec, choices[i], fa_per_agent[i], n_val) for i in spec.ids},
        "calibration": {"seeds": calibration.seeds, "validation_seeds": calibration.validation_seeds,
                        "t_skip": ev.t_skip,
                        "sup_J": {str(i): float(maxima[i].max()) for i in spec.ids},
                        "run_maxima": {str(i): maxima[i].tolist() for i in spec.ids},
                        "threshold_rule": ev.threshold_rule,
                        "threshold_margin": ev.threshold_margin if ev.threshold_rule == "margin" else None,
                        "window": ev.window, "fault_run_seed": spec.simulation.seed},
        "isolation_rule": ISOLATION_RULE,
        **_verdicts(evaluation),
        "episodes": episodes,
        "outside_episodes": {"tail": ev.tail,
                             "false_alarm_time": {str(i): v for i, v in evaluation.false_alarm_time.items()},
                             "wrong_naming_time": {str(i): v for i, v in evaluation.wrong_naming_time.items()}},
    }


def ssp_problem(plants: dict, what: str = "the SSP export", controllers: dict | None = None) -> tuple[str, str] | None:
    """(field, problem) where an SSP archive (and libcosim, which runs one) cannot hold the plant (or
    controller) FMUs of the user's: FMI 3.0 FMUs, or start values of variables SSP parameter bindings
    cannot set. None: it can."""
    theirs = [(i, "plant", p) for i, p in sorted(plants.items())]
    theirs += [(i, "controller", c) for i, c in sorted((controllers or {}).items())]
    for i, kind, p in theirs:
        if p.fmi != 2:
            return (f"{p.where}.fmu", f"agent {i}'s {kind} is an FMI {p.fmi}.0 FMU; {what} takes FMI 2.0 FMUs only")
        for name in p.start:
            var = p.description.variables[name]
            if var.causality not in ("parameter", "input"):
                return (f"{p.where}.start.{name}", f"is a {var.causality} of the FMU; {what} binds parameters and "
                                                   "inputs only (SSP parameter bindings)")
    return None


def check_engines(spec: Spec, plants: dict, *, engine: str, ssp: bool = False) -> None:
    """One line before any work where an engine or an export cannot take a plant (or controller) FMU of
    the user's."""
    looped = list(spec.controlled)
    if looped:
        where = f"{spec.agent(looped[0]).controller.where}.fmu"
        if not ENGINES[engine].needs_fmus:
            raise SpecError(spec.source, where, f"agents {looped} have a controller FMU in the loop, which the "
                            f"{engine} engine cannot run (it simulates the spec's matrices): use --engine "
                            + " or ".join(fmu_engines()))
        if absorbing(spec):   # the absorbing calibration steps the stimuli's u, which a controlled plant never reads
            raise SpecError(spec.source, "evaluation.residual_offset" if spec.offset_model != "none"
                            else "evaluation.adaptive_threshold", f"agents {looped} have a controller FMU in the loop, "
                            "whose u the absorbing calibration cannot step; not supported yet with controllers")
        controllers = resolve_controllers(spec)
        if ENGINES[engine].via_ssp or ssp:
            problem = ssp_problem({}, f"the {engine} engine" if ENGINES[engine].via_ssp else "the SSP export",
                                  controllers)
            if problem:
                raise SpecError(spec.source, problem[0], problem[1] + ": use --engine fmpy"
                                + (" (masfdi run then writes no network.ssp)" if ssp else ""))
    if not plants:
        return
    where = f"{plants[min(plants)].where}.fmu"
    if not ENGINES[engine].needs_fmus:
        raise SpecError(spec.source, where, f"agents {sorted(plants)} run on plant FMUs, which the {engine} engine "
                        "cannot run (it simulates the spec's matrices): use --engine "
                        + " or ".join(fmu_engines()))
    if ENGINES[engine].via_ssp or ssp:
        problem = ssp_problem(plants, f"the {engine} engine" if ENGINES[engine].via_ssp else "the SSP export")
        if problem:
            raise SpecError(spec.source, problem[0], problem[1] + ": use --engine fmpy"
                            + (" (masfdi run then writes no network.ssp)" if ssp else ""))


def check_scenario(spec: Spec, scenario: str, error: type[InputError] = SpecError) -> None:
    """``scenario`` is one of the presets; ``error``: the refusal's class (a campaign's is CampaignError)."""
    if scenario not in SCENARIOS:
        raise error(spec.source, "scenario", f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")


def check_run(spec: Spec, scenario: str, out_dir: str | Path, *, seeds: int, engine: str,
              out_option: str = "out_dir") -> Spec:
    """Everything about a run that can be checked before any work: the scenario applied to the spec,
    the plant FMUs' mappings and the engine against them, the number of seeds, the memory
    the records need and the output folder."""
    check_scenario(spec, scenario)
    check_engine(engine, allowed=fmu_engines())
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
        raise SpecError(spec.source, "seeds", f"need between 1 and {MAX_SEEDS} calibration seeds, got {shown(seeds)}")
    check_seeds(spec, seeds)
    scenario_spec = spec.for_scenario(scenario)
    check_engines(scenario_spec, resolve_plants(scenario_spec), engine=engine)
    check_run_size(scenario_spec)
    check_output_folder(out_dir, out_option)
    return scenario_spec


STATUS_FILE = "status.json"
# What a run leaves in its folder: a rerun replaces all of it (OutputFolders keeps it aside until then).
RUN_OUTPUTS = ("report.json", PAGE, "results.csv", "design.json", "network.ssp", "fmus",
               *(f"{figure}.{fmt}" for figure in FIGURES for fmt in FORMATS))
TOP_OUTPUTS = ("report.json", "results.csv", PAGE)   # what `masfdi run` writes beside its scenario folders


@contextmanager
def run_folder(out_dir: Path, outputs: tuple[str, ...] = RUN_OUTPUTS, *, transaction: bool = True):
    """A folder whose ``status.json`` says what is in it: "running" while the work goes on, then
    "complete", "interrupted" or "failed" (with the reason). A folder without "complete" never passes
    for a finished run.

    ``transaction``: the folder's previous outputs are kept aside (:class:`masfdi.files.OutputFolders`):
    a refusal, however late, leaves the folder exactly as it was; any other end drops them. False when
    the caller holds one transaction over several folders already (``masfdi run`` over its scenarios).
    """
    out_dir = Path(out_dir)
    with OutputFolders([(out_dir, (*outputs, STATUS_FILE))]) if transaction else nullcontext():
        out_dir.mkdir(parents=True, exist_ok=True)
        write_json(out_dir / STATUS_FILE, {"state": "running"})
        try:
            yield
        except InputError:
            raise   # a refusal: the transaction puts the previous outputs back
        except KeyboardInterrupt as exc:
            write_json(out_dir / STATUS_FILE, {"state": "interrupted", "signal": signal_name(signal_of(exc)),
                                               "detail": str(exc)})
            raise
        except BaseException as exc:
            write_json(out_dir / STATUS_FILE, {"state": "failed", "detail": f"{type(exc).__name__}: {exc}"})
            raise
        write_json(out_dir / STATUS_FILE, {"state": "complete"})


CALIBRATION_ENGINES = ("fmus", "batch")


def run_scenario(spec: Spec, scenario: str, out_dir: str | Path, *, seeds: int = 5, engine: str = "fmpy",
                 backend: str = "pythonfmu", calibration_engine: str = "fmus", plots: bool | tuple[str, ...] = True,
                 log: Callable[[str], None] | None = None,
                 progress: Callable[[str, float], None] | None = None) -> dict:
    """Design, build, calibrate, run the fault scenario and write report.json, report.html, results.csv and plots.

    This is what ``masfdi run`` does for one scenario: ``run_scenarios`` for one scenario, whose report
    goes in ``out_dir`` itself. The design goes to design.json, the FMUs to ``out_dir/fmus``; K
    fault-free runs calibrate the thresholds and K more validate them; the FMUs are built again with
    those thresholds and the fault run (noise seed ``simulation.seed``) is evaluated from the
    observers' own flags and decisions. network.ssp holds the same run for other FMI tools (unless
    plant FMUs of the user's cannot go into an SSP archive). Everything that can be checked is checked
    before the folder is touched, and ``status.json`` says whether the run completed.

    Parameters
    ----------
    spec : Spec
        The network (``load_spec``); the scenario is applied here.
    scenario : str
        ``"actuator"``, ``"sensor"`` or ``"as-given"``.
    out_dir : str or Path
        The folder of the scenario's outputs; created if missing.
    seeds : int, optional
        Calibration runs K (default 5); as many validation runs follow.
    engine : str, optional
        The FMU engine of the runs: ``"fmpy"`` (default) or ``"libcosim"``.
    backend : str, optional
        The FMUs' backend: ``"pythonfmu"`` (default) or ``"native"``.
    calibration_engine : str, optional
        ``"fmus"`` (default): the fault-free calibration and validation runs through the FMUs
        (``engine``); ``"batch"``: through the batched engine (masfdi.engines.batch: the same maxima to
        rounding, thousands of runs in seconds, which the false-alarm targets' rules need).
    plots : bool or tuple of str, optional
        True (default): the figures as PNG; a tuple of formats (``"png"``, ``"pdf"``, ``"svg"``); False:
        none.
    log : callable, optional
        ``log(line)`` for what the run says as it goes (and the plant check's warnings).
    progress : callable, optional
        ``progress(stage, fraction)`` as the calibration and the fault run go.

    Returns
    -------
    dict
        The report, as written to report.json: ``thresholds``, the calibration, per fault
        ``episodes`` (patterns, verdicts, delays), ``all_isolated``, ``not_isolated``, the certified
        isolation and decision ranges.

    Raises
    ------
    SpecError
        An unknown scenario or calibration engine, a number of seeds out of range or too few for the
        threshold rule, a run too long to record, a design that cannot be computed, or an engine that
        cannot run the plant FMUs of the user's.
    PlantCheckError
        A plant FMU of the user's that its agent's linear model does not describe.
    BuildError
        The FMUs cannot be built (an unknown backend, no C compiler for native).
    InputError
        An unknown engine, or an output folder that cannot be used.
    CosimError
        A run failed; ``status.json`` says "failed".
    KeyboardInterrupt
        The run was interrupted; the results so far are in results.csv and ``status.json`` says
        "interrupted".

    Examples
    --------
    >>> spec = masfdi.load_spec(None)
    >>> report = masfdi.run_scenario(spec, "actuator", "out/actuator", seeds=5)
    >>> report["all_isolated"]                 # every agent in reach isolated every fault
    True
    >>> report["episodes"][0]["verdict"]["1"]  # f1, agent 1: isolated, not isolated or out of reach
    'isolated'
    >>> fast = masfdi.run_scenario(spec, "sensor", "out/sensor", calibration_engine="batch", plots=False)
    """
    return run_scenarios(spec, (scenario,), out_dir, seeds=seeds, engine=engine, backend=backend,
                         calibration_engine=calibration_engine, plots=plots, log=log, progress=progress,
                         folders={scenario: Path(out_dir)})[0]


def run_scenarios(spec: Spec, scenarios: tuple[str, ...], out_dir: str | Path, *, seeds: int = 5,
                  engine: str = "fmpy", backend: str = "pythonfmu", calibration_engine: str = "fmus",
                  plots: bool | tuple[str, ...] = True, log: Callable[[str], None] | None = None,
                  progress: Callable[[str, float], None] | None = None,
                  on_report: Callable[[dict, Path], None] | None = None,
                  folders: dict[str, Path] | None = None) -> list[dict]:
    """``masfdi run``: every scenario in a folder of its own, and their combined report.

    Each scenario goes in ``out_dir/<scenario>`` (or ``folders``), and, for more than one folder,
    report.json, report.html and results.csv of all of them in ``out_dir``. Each scenario runs as
    ``run_scenario`` describes.

    Everything that can be checked is checked before any folder is touched: the run's settings
    (``check_run``), the plant FMUs of the user's against their design models (``check_plants``),
    the designs themselves. The folders are then one transaction (``masfdi.files.OutputFolders``): a
    refusal found later still leaves every folder exactly as it was; ``status.json`` says whether each
    run completed (``run_folder``).

    Parameters
    ----------
    spec : Spec
        The network (``load_spec``); each scenario is applied here.
    scenarios : tuple of str
        The scenarios to run, in order: ``"actuator"``, ``"sensor"``, ``"as-given"``.
    out_dir : str or Path
        The top folder; created if missing.
    seeds : int, optional
        Calibration runs K per scenario (default 5); as many validation runs follow.
    engine : str, optional
        The FMU engine of the runs: ``"fmpy"`` (default) or ``"libcosim"``.
    backend : str, optional
        The FMUs' backend: ``"pythonfmu"`` (default) or ``"native"``.
    calibration_engine : str, optional
        ``"fmus"`` (default) or ``"batch"``, as for ``run_scenario``.
    plots : bool or tuple of str, optional
        True (default): the figures as PNG; a tuple of formats; False: none.
    log : callable, optional
        ``log(line)`` for what the run says as it goes.
    progress : callable, optional
        ``progress(stage, fraction)`` as each scenario's calibration and fault run go.
    on_report : callable, optional
        ``on_report(report, folder)`` after each scenario.
    folders : dict of str to Path, optional
        Scenario -> its folder (default ``out_dir/<scenario>``).

    Returns
    -------
    list of dict
        The scenarios' reports, in the order of ``scenarios``; the combined report.json of
        ``out_dir`` is this list.

    Raises
    ------
    SpecError
        As for ``run_scenario``, for any of the scenarios: the checks of every scenario come before
        any of them runs.
    PlantCheckError
        A plant FMU of the user's that its agent's linear model does not describe, in any scenario.
    BuildError
        The FMUs of a scenario cannot be built (an unknown backend, no C compiler for native).
    InputError
        An unknown engine, or an output folder that cannot be used (or is one of the run's inputs).
    CosimError
        A run failed; its folder's ``status.json`` says "failed".
    KeyboardInterrupt
        The run was interrupted; ``status.json`` says "interrupted".
    """
    out = check_output_folder(out_dir, "--out")
    folders = folders or {sc: out / sc for sc in scenarios}
    if calibration_engine not in CALIBRATION_ENGINES:
        raise SpecError(spec.source, "calibration_engine", f"unknown calibration engine {calibration_engine!r}; "
                        f"expected one of {', '.join(CALIBRATION_ENGINES)}")
    for sc in scenarios:  # every scenario that will run is checked before any of them starts
        check_run(spec, sc, folders[sc], seeds=seeds, engine=engine, out_option="--out")
    for line in unmapped_disturbance(spec):   # once, not per scenario: d is mapped in the general table only
        (log or (lambda _msg: None))(line)
    if offset_note(spec):   # once: the scenarios change the faults, not what refuses the offset model
        (log or (lambda _msg: None))(offset_note(spec))
    checked = {sc: check_plants(spec.for_scenario(sc), log) for sc in scenarios}
    inputs = {"the spec": spec.source if Path(str(spec.source)).is_file() else None}
    for sc in scenarios:
        inputs.update(plant_files(spec.for_scenario(sc)))
    for sc in scenarios:
        check_not_input(folders[sc], "--out", inputs, RUN_OUTPUTS)
    top = len(folders) > 1 or out not in folders.values()
    if top:
        check_not_input(out, "--out", inputs, TOP_OUTPUTS)
    designs = {}
    for sc in scenarios:
        plants = checked[sc][0]
        looped = list(spec.controlled)
        if looped and calibration_engine != "fmus":
            raise SpecError(spec.source, f"{spec.agent(looped[0]).controller.where}.fmu",
                            f"agents {looped} have a controller FMU in the loop, which the batched engine cannot "
                            "run (it simulates the spec's matrices): calibrate on the FMUs")
        if plants and calibration_engine != "fmus":
            raise SpecError(spec.source, "calibration_engine", f"agents {sorted(plants)} run on plant FMUs, which "
                            "the batched engine cannot run (it simulates the spec's matrices): calibrate on the FMUs")
        designs[sc] = design_network(spec.for_scenario(sc))
        if calibration_engine == "batch":
            from masfdi.engines.batch import unsupported
            why = unsupported(designs[sc])
            if why:
                raise SpecError(spec.source, "calibration_engine", f"batch: {why}; calibrate on the FMUs")
    entries = [(folders[sc], (*RUN_OUTPUTS, STATUS_FILE)) for sc in scenarios]
    if top:
        entries.append((out, (*TOP_OUTPUTS, STATUS_FILE)))
    reports = []
    with OutputFolders(entries), (run_folder(out, TOP_OUTPUTS, transaction=False) if top else nullcontext()):
        for sc in scenarios:
            with run_folder(folders[sc], transaction=False):
                plants, checks = checked[sc]
                report = _run_scenario(designs[sc], folders[sc], seeds=seeds, engine=engine, backend=backend,
                                       plots=plots, log=log, progress=progress, plants=plants, checks=checks,
                                       calibration_engine=calibration_engine)
            reports.append(report)
            if on_report:
                on_report(report, folders[sc])
        if top:
            write_json(out / "report.json", reports)
            write_run_page(out / PAGE, reports, [folders[sc] for sc in scenarios], spec_name=spec.name)
            combine_results([folders[sc] / "results.csv" for sc in scenarios], scenarios, out / "results.csv")
    return reports


def check_plants(scenario_spec: Spec, log: Callable[[str], None] | None = None) -> tuple[dict, dict]:
    """The resolved plant FMUs of the user's and their plant checks (:mod:`masfdi.plants.check`): raises
    :class:`masfdi.errors.PlantCheckError` for a plant its design model does not describe; says the
    warnings through ``log``."""
    plants = resolve_plants(scenario_spec)
    checks = plant_check(scenario_spec, plants)
    for i, c in checks.items():
        for line in c.warnings:
            (log or (lambda _msg: None))(f"masfdi: warning: {scenario_spec.source}: {c.where}: plant check "
                                         f"(scenario {scenario_spec.scenario}): agent {i}: {line}")
    return plants, checks


def _run_scenario(design: Design, out_dir: Path, *, seeds: int, engine: str, backend: str,
                  plots: bool | tuple[str, ...],
                  log: Callable[[str], None] | None, progress: Callable[[str, float], None] | None,
                  plants: dict, checks: dict, calibration_engine: str = "fmus") -> dict:
    say = log or (lambda _msg: None)
    scenario = design.spec.scenario
    save_design(design, out_dir / "design.json")
    network_dir = Path(build_network(design, out_dir / "fmus", backend=backend, plants=plants))
    say(f"[{scenario}] designed and built {len(design.agents)} observers in {network_dir}"
        + (f"; agents {sorted(plants)} on plant FMUs of the user's" if plants else "")
        + (f"; agents {list(design.spec.controlled)} with controller FMUs of the user's in the loop"
           if design.spec.controlled else ""))

    if progress:
        progress(f"{scenario}: calibration", 0.0)
    calibration = calibrate(design, seeds, engine=engine if calibration_engine == "fmus" else "batch",
                            network_dir=network_dir, validate=True,
                            progress=(lambda n, total: progress(f"{scenario}: calibration", n / total))
                            if progress else None)
    models = [a.model for a in design.agents]
    thresholds = calibration.thresholds
    # what an absorbing calibration fitted on the plants goes into the observers with the thresholds
    design = replace(design, offsets=calibration.offsets, slopes=calibration.slopes)
    at_operation = operating_thresholds(design, thresholds)

    # The folder's FMUs carry the calibrated thresholds, so they detect faults as they are.
    build_network(design, network_dir, thresholds=thresholds, backend=backend, plants=plants)
    params = run_parameters(design, seed=design.spec.simulation.seed, thresholds=thresholds)
    if progress:
        progress(f"{scenario}: fault run", 0.0)
    results = cosimulate(engine, network_dir=network_dir, parameters=params, csv_path=out_dir / "results.csv",
                         progress=(lambda t, stop: progress(f"{scenario}: fault run", t / stop)) if progress else None)
    # interrupted: what was recorded is in results.csv; no report from half a run
    results.raise_if_interrupted(f"the results so far are in {out_dir / 'results.csv'}")
    evaluation = evaluate(results, design.spec, models, {a.model.agent: a.L for a in design.agents}, at_operation)
    controllers = resolve_controllers(design.spec)
    no_ssp = ssp_problem(plants, controllers=controllers)
    if no_ssp is None:
        export_ssp(network_dir, out_dir / "network.ssp", parameters=params)  # the same run, for other FMI tools
    report = report_dict(design, calibration, evaluation)
    report["spec_warnings"] = purpose_warnings(design.spec)
    report["engine"] = engine  # of the fault run; the calibration's may be the batched engine
    report["calibration"]["engine"] = calibration.engine
    # What the design certifies at these thresholds: the amplitudes each fault is isolated for.
    report["isolation_ranges"] = range_report(design, at_operation)
    report.update(absorbed_report(design, calibration))
    report.update(offset_resolution(design.spec))
    # ... and the amplitudes for which each agent's decision, reading its neighbours' patterns too, names it.
    report["decision_ranges"] = decision_report(design, thresholds)
    if planned(design.spec):   # [agents.uncertainty]: what the model error planned for costs, beside what was measured
        runs = len(calibration.seeds)
        report["model_error"] = (
            measured_report(design, measured_plants({str(i): c.to_json() for i, c in checks.items()}), runs=runs)
            if measured_source(design.spec) else model_set_report(design, runs=runs) if model_set_source(design.spec)
            else uncertainty_report(design))
        for i, a in report["model_error"]["agents"].items():
            a["calibrated_threshold"] = thresholds[int(i)]
        if absorbing(design.spec):   # the prediction is of thresholds that cover the offset, not of an absorbed one
            report["model_error"]["predicts"] = ("the plain calibration (thresholds that cover the model error's "
                                                 "residual); this run absorbs it (evaluation.residual_offset / "
                                                 "adaptive_threshold), so its thresholds are not comparable")
        if design.spec.design.isolation == "robust":   # the design's own model set, judged again from its gains
            report["model_error"]["robust_design"] = robust_report(design)
    if plants:
        report.update(external_plant_report(design, plants, checks, calibration.maxima))
        report["network_ssp"] = "written" if no_ssp is None else f"not written: {no_ssp[0]}: {no_ssp[1]}"
        who = (f"agent {min(plants)} ran on a plant FMU" if len(plants) == 1 else
               "agents " + ", ".join(map(str, sorted(plants))) + " ran on plant FMUs")
        report["isolation_ranges"]["certified_for"] = (
            f"the design model ({design_models(design.spec, plants)}); {who}, which the plant check compared with it "
            "(plant_check), not on that model")
    if controllers:
        report["controllers"] = {str(i): {"fmu": str(c.path), "fmi": f"{c.fmi}.0", "inputs": {n: k + 1 for n, k in c.inputs},
                                          "u": c.outputs} for i, c in sorted(controllers.items())}
        report["network_ssp"] = "written" if no_ssp is None else f"not written: {no_ssp[0]}: {no_ssp[1]}"
    write_json(out_dir / "report.json", report)
    if plots:
        plot_all(design, results, thresholds, out_dir, formats=("png",) if plots is True else tuple(plots))
    write_run_page(out_dir / PAGE, [report], [out_dir], spec_name=design.spec.name)
    return report


def measured_plants(plant_check: dict[str, dict]) -> dict[int, MeasuredPlant]:
    """The plant check's steady-state measurements (report.json's or campaign.json's ``plant_check``, the
    agents checked with ``[agents.uncertainty] from = "plant check"``) as the design layer takes them."""
    out = {}
    for i, c in plant_check.items():
        st = c.get("steady_state")
        if st is not None:
            out[int(i)] = MeasuredPlant(np.array(st["output_offset"]),
                                        {f["fault"]: np.array(f["response"]) for f in st["faults"]})
    return out


def design_models(spec: Spec, plants: dict) -> str:
    """Where the design model of the agents on plant FMUs came from, in words: the spec's matrices, or the
    matrices masfdi linearized or identified from the FMUs."""
    ways = sorted({"identified from the FMU" if spec.agent(i).plant.identification else
                   "linearized from the FMU" if spec.agent(i).plant.linearized else "the spec's matrices"
                   for i in plants})
    return " / ".join(ways)


def external_plant_report(design: Design, plants: dict, checks: dict, maxima: dict[int, np.ndarray]) -> dict:
    """The report's account of plant FMUs of the user's: which agents, the plant check's figures, and per
    agent the fault-free sup of J measured (calibration runs, on the real plants) against the design
    model's prediction of it (:func:`masfdi.design.auto_choice.noise_sup`, the same number of runs and length)."""
    from masfdi.design.auto_choice import noise_sup
    spec = design.spec
    ev, sim, dist = spec.evaluation, spec.simulation, spec.disturbance
    compared = {}
    for ad in design.agents:
        i = ad.model.agent
        predicted = noise_sup(ad.model, ad.L, step=sim.step, window=ev.window, t_skip=ev.t_skip,
                              run_length=run_length(spec), power=dist.power, correlation_time=dist.correlation_time,
                              runs=len(maxima[i]))
        measured = float(maxima[i].max())
        compared[str(i)] = {"predicted_sup_J": predicted, "measured_sup_J": measured,
                            "ratio": measured / predicted if predicted > 0 else None,
                            "neighbourhood_on_plant_fmus": sorted(set(ad.model.members) & set(plants))}
    # an identified model's held-out error goes along: the measured model error a bound on it can start from
    return {"external_plants": {str(i): {"fmu": str(p.path), "fmi": f"{p.fmi}.0",
                                         "design_model": spec.agent(i).plant.linearized or "the spec's matrices",
                                         **({"identification": spec.agent(i).plant.identification}
                                            if spec.agent(i).plant.identification else {})}
                                for i, p in sorted(plants.items())},
            "plant_check": {str(i): c.to_json() for i, c in sorted(checks.items())},
            "fault_free_J_vs_design_model": {
                "what": "sup of J over the fault-free calibration runs (t >= t_skip): measured on the network as run, "
                        "and predicted from the design model alone (masfdi.design.auto_choice.noise_sup, the same runs and length, "
                        "its own noise draws); the ratio shows how much model error the thresholds absorb"
                        + ("; with evaluation.residual_offset / adaptive_threshold the measured J is that of the "
                           "residual with the offset model removed, over the envelope J0 + beta q where the "
                           "threshold adapts (see absorb)" if absorbing(spec) else ""),
                "agents": compared}}


def combine_results(paths: list[Path], scenarios: tuple[str, ...], target: Path) -> Path:
    """Stack per-scenario results.csv files under one header, with a leading ``scenario`` column."""
    tables = []
    for path in paths:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        tables.append((rows[0], rows[1:]))
    header = ["time"]
    for head, _ in tables:
        header += [h for h in head[1:] if h not in header]
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(["scenario", *header])
    for scenario, (head, rows) in zip(scenarios, tables):
        where = [head.index(h) if h in head else None for h in header]
        for row in rows:
            writer.writerow([scenario, *(row[k] if k is not None else "" for k in where)])
    return atomic_write(target, text.getvalue())


def thresholds_from_report(path: str | Path, scenario: str, ids) -> dict[int, float]:
    """The calibrated thresholds of ``scenario`` in a report.json of ``masfdi run``, checked: one
    finite number > 0 for every agent in ``ids`` and for no other agent (a missing one would leave
    an observer that never alarms)."""
    path = Path(path)
    data = read_json(path, ReportError, "report (JSON)")
    reports = data if isinstance(data, list) else [data]
    for k, report in enumerate(reports):
        where = f"[{k}]" if isinstance(data, list) else ""
        if not isinstance(report, dict):
            raise ReportError(path, where or "(top level)", "must be a report object (or a list of them)")
        if report.get("scenario") != scenario:
            continue
        field = f"{where}.thresholds" if where else "thresholds"
        if report.get("absorb"):   # J_th of the residual with K [x_m; u; 1] removed: without K, false alarms
            raise ReportError(path, f"{where}.absorb" if where else "absorb", "the run calibrated an offset model "
                              "or adaptive threshold on the plants, which --thresholds-from does not carry: use the "
                              "run's own FMUs and network.ssp, or run it with residual_offset = 'none'")
        table = report.get("thresholds")
        if not isinstance(table, dict):
            raise ReportError(path, field, "missing, or not an object {agent: J_th}")
        out = {}
        for key, value in table.items():
            try:
                agent = int(key)
            except ValueError:
                raise ReportError(path, f"{field}.{key}", "is not an agent id") from None
            if agent not in ids:
                raise ReportError(path, f"{field}.{key}", f"agent {agent} is not in the network (agents {sorted(ids)})")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ReportError(path, f"{field}.{key}", f"must be a finite number > 0, got {shown(value)}")
            out[agent] = float(value)
        missing = sorted(set(ids) - set(out))
        if missing:
            raise ReportError(path, field, f"no threshold for agents {missing}: their observers would never alarm")
        return out
    raise ReportError(path, "scenario", f"no report for scenario {scenario!r}")


def read_report(path: str | Path) -> dict | list:
    """A report.json written by ``run_scenario`` (or ``masfdi run``).

    The file is read as it is, without checks: ``masfdi.jobs.workflow.thresholds_from_report`` is the
    checked way to take thresholds from one.

    Parameters
    ----------
    path : str or Path
        The report.json of a scenario folder, or the combined one of ``masfdi run``.

    Returns
    -------
    dict or list of dict
        One scenario's report, or the list of them of a run of several scenarios.

    Raises
    ------
    OSError
        The file cannot be read.
    json.JSONDecodeError
        The file is not JSON.
    """
    return json.loads(Path(path).read_text(encoding="utf-8"))


__all__ = ["load_spec", "design_network", "run_scenario", "run_scenarios", "read_report", "check_run", "report_dict",
           "thresholds_from_report"]
