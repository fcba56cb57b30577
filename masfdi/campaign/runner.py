"""Campaigns: the detector's statistics over many co-simulations.

Cases are every fault of the scenario x every amplitude factor (relative to the
spec's amplitude) x K noise seeds, plus K fault-free runs. In a fault case only
that fault is on (the other pulses have amplitude 0) and the run stops at the
fault's end plus the tail; a fault-free case runs the spec's whole stop time.
Thresholds are calibrated once by masfdi.evaluation.calibration, on the seeds and by the
rule ``masfdi run`` uses (so a campaign measures the thresholds ``run`` would
set), or read from a report. Each case is scored by masfdi.evaluation.isolation's
episode metrics, the report's own. Each case's noise seed derives from the case itself (the spec's seed,
the fault and the seed index; the same for every amplitude of a fault, so the
amplitude curves compare like with like), never from the scheduling order.

Every finished case is written at once to ``DIR/cases/<case>.json``; a campaign
restarted with the same arguments reads those back and runs only the others,
so an interrupted campaign finishes with the same ``campaign.json`` as an
uninterrupted one. The cases run through :class:`masfdi.executor.Executor`, one job per case, or, on the
batched engine (the default), one job per chunk of cases (masfdi.campaign.batched).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from masfdi.evaluation import absorb
from masfdi.evaluation.calibration import calibrate
from masfdi.design.synthesis import Design, design_network, require_scenario
from masfdi.engines.registry import ENGINES, check_engine, cosimulate
from masfdi.errors import CampaignError, CosimError, NetworkError, interruption, shown, signal_of
from masfdi.executor import Executor, check_scheduler, local_folder
from masfdi.evaluation.isolation import in_reach
from masfdi.files import OutputFolders, check_output_folder, write_json
from masfdi.report.html import PAGE, write_campaign_page
from masfdi.network import component_name, element, signal_key
from masfdi.campaign.cases import Case, case_metrics, case_parameters, case_stop_time, make_cases, scaled_fault
from masfdi.campaign.stats import aggregate
from masfdi.model.spec import MAX_MAGNITUDE, Spec, purpose_warnings, spec_to_dict

CAMPAIGN_FORMAT = "masfdi-campaign/2"


# ---------------------------------------------------------------------------- the job a worker runs

def run_case(job: dict) -> dict:
    """One case, in a worker: co-simulate and return its small summary (never the signals).

    A failed co-simulation is a result too: ``{"status": "failed", "reason": ...}``.
    """
    models = job["models"]   # agent -> (nz,)
    where = {"design": job["design"]} if not ENGINES[job["engine"]].needs_fmus else {"network_dir": local_folder(job["network_dir"])}
    try:
        res = cosimulate(job["engine"], parameters=job["parameters"], stop_time=job["stop_time"],
                         record=job["record"], **where)
    except CosimError as exc:
        return {"status": "failed", "reason": str(exc)}
    except NetworkError as exc:
        if exc.source != "parameters":
            raise
        # this case's own FMU parameters, refused before they reach an FMU (a NaN amplitude factor, which
        # the Python API lets through on purpose): a failure of this case, as the FMU's refusal would be
        return {"status": "failed", "reason": str(exc)}
    res.raise_if_interrupted()  # a signal in the in-process loop: not a result
    alarms, named = {}, {}
    for i, nz in models.items():
        observer = component_name(i, "observer")
        J = res.block(observer, "J", nz)
        bad = ~np.isfinite(J).all(axis=1)
        if bad.any():
            return {"status": "failed",
                    "reason": f"{observer}: J is not finite from t = {float(res.time[bad][0]):.6g} s"}
        alarms[i] = (res.block(observer, "flag", nz) > 0.5).any(axis=1)
        named[i] = res.signals[signal_key(observer, "decision")]
    return {"status": "ok", "agents": case_metrics(res.time, job["step"], alarms, named, job["fault"], job["t_skip"],
                                                   job["tail"], job["reach"])}


# ---------------------------------------------------------------------------- the campaign

@dataclass
class CampaignResult:
    summary: dict                   # what campaign.json holds
    cases: list[Case]
    results: dict[str, dict]        # case id -> its summary
    out_dir: Path
    files: list[Path] = field(default_factory=list)


def _plant_fmus(design: Design) -> dict[str, str]:
    """The content of every plant FMU of the user's (a rebuilt FMU at the same path is another campaign)."""
    return {str(a.id): hashlib.sha256(Path(a.plant.fmu).read_bytes()).hexdigest() for a in design.spec.agents
            if a.plant is not None}


def _controller_fmus(design: Design) -> dict[str, str]:
    """The content of every controller FMU of the user's, likewise."""
    return {str(a.id): hashlib.sha256(Path(a.controller.fmu).read_bytes()).hexdigest() for a in design.spec.agents
            if a.controller is not None}


def _fingerprint(design: Design, engine: str, thresholds: dict[int, float], backend: str = "pythonfmu") -> str:
    key = {"format": CAMPAIGN_FORMAT, "spec": spec_to_dict(design.spec), "scenario": design.spec.scenario, "engine": engine,
           "backend": backend, "thresholds": {str(i): repr(v) for i, v in thresholds.items()}}
    if design.offsets or design.slopes:
        key["offsets"] = {str(i): np.ravel(K).tolist() for i, K in design.offsets.items()}
        key["slopes"] = {str(i): repr(v) for i, v in design.slopes.items()}
    if design.spec.external:
        key["plant_fmus"] = _plant_fmus(design)
    if design.spec.controlled:
        key["controller_fmus"] = _controller_fmus(design)
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def parse_amplitudes(items: list[str], source: str = "--amplitudes") -> tuple[float, ...]:
    """The amplitude factors of the items of a comma-separated option (split, empty items refused, by the
    command line), checked by :func:`check_amplitudes`."""
    try:
        values = tuple(float(v) for v in items)
    except ValueError:
        raise CampaignError(source, "amplitudes", f"expected comma-separated numbers, got {','.join(items)!r}") \
            from None
    return check_amplitudes(values, source)


def check_amplitudes(values, source: str = "run_campaign", *, finite: bool = True) -> tuple[float, ...]:
    """Amplitude factors: at least one, none twice, and (``finite``) each finite and > 0.

    The Python API passes ``finite=False``: a NaN factor is a way to make cases fail (tests use it).
    """
    values = tuple(float(v) for v in values)
    if not values:
        raise CampaignError(source, "amplitudes", "need at least one amplitude factor")
    bad = [v for v in values if not (math.isfinite(v) and v > 0)]
    if finite and bad:
        raise CampaignError(source, "amplitudes", f"factors must be finite and > 0, got {shown(bad[0])}")
    if len({repr(v) for v in values}) != len(values):
        raise CampaignError(source, "amplitudes", "a factor is listed twice")
    return values


def case_job(design: Design, network, engine: str, case: Case, thresholds) -> dict:
    """What a worker needs to run ``case`` (:func:`run_case`): small, picklable, no signals.
    ``network``: the FMU folder, or its :meth:`Executor.folder` handle (unused by the numpy engine)."""
    spec = design.spec
    fault = None if case.fault_index is None else spec.faults[case.fault_index]
    models = {a.model.agent: a.model for a in design.agents}
    job = {"engine": engine, "network_dir": network, "noise_seed": case.noise_seed,
           "stop_time": case_stop_time(spec, case), "step": spec.simulation.step,
           "t_skip": spec.evaluation.t_skip, "tail": spec.evaluation.tail,
           "models": {i: m.nz for i, m in models.items()},
           "fault": None if fault is None else scaled_fault(fault, case.factor, spec.agent(fault.agent).nf),
           "reach": None if fault is None else {i: in_reach(models, i, fault.agent) for i in models},
           "parameters": case_parameters(design, case, thresholds),
           # Only what the metrics read: J, flags and decisions (the master then skips the other outputs).
           "record": [(component_name(i, "observer"), element(v, c + 1))
                      for i, m in models.items() for v in ("J", "flag") for c in range(m.nz)] +
                     [(component_name(i, "observer"), "decision") for i in models],
           "design": None if ENGINES[engine].needs_fmus else design}
    return job


def run_campaign(spec: Spec, out_dir: str | Path, *, scenario: str = "actuator", seeds: int = 5,
                 amplitudes=(0.5, 1.0, 2.0), engine: str | None = None, backend: str = "pythonfmu",
                 workers: int | None = None,
                 scheduler: str | None = None, thresholds: dict[int, float] | None = None,
                 thresholds_source: str | None = None, design: Design | None = None, plots: bool = True,
                 progress: Callable[[int, int, int], None] | None = None,
                 log: Callable[[str], None] | None = None, executor: Executor | None = None) -> CampaignResult:
    """Run (or resume) a campaign in ``out_dir`` and write campaign.json, its plots and report.html.

    The cases are every fault of the scenario x every amplitude factor x ``seeds`` noise seeds, plus
    ``seeds`` fault-free runs; in a fault case only that fault is on. The thresholds are calibrated
    once, on the seeds and by the rule ``masfdi run`` uses, unless given. Every finished case is
    written at once to ``out_dir/cases/<case>.json``: a campaign restarted with the same arguments
    reads those back and runs only the others, so an interrupted campaign finishes with the same
    campaign.json as an uninterrupted one. A refusal found before the cases are known to belong to
    this campaign leaves the folder as it was.

    Parameters
    ----------
    spec : Spec
        The network (``load_spec``).
    out_dir : str or Path
        The campaign folder; created if missing, resumed if it holds this campaign's cases.
    scenario : str, optional
        ``"actuator"`` (default), ``"sensor"`` or ``"as-given"``.
    seeds : int, optional
        Noise seeds per fault and amplitude, and fault-free runs (default 5), >= 1; also the number
        of calibration runs.
    amplitudes : sequence of float, optional
        Amplitude factors relative to the spec's fault amplitudes (default 0.5, 1, 2): at least one,
        none twice.
    engine : str, optional
        ``"batch"`` (many runs at once in process, masfdi.campaign.batched; the default unless
        agents run on plant FMUs of the user's, then ``"fmpy"``), ``"numpy"`` (the per-run
        reference), or an FMU engine (``"fmpy"``, ``"libcosim"``) on FMUs of ``backend``.
    backend : str, optional
        ``"pythonfmu"`` (default) or ``"native"``; another than the default needs an FMU engine.
    workers : int, optional
        Local worker processes, >= 1 (default: one per core).
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``) whose workers run the cases.
    thresholds : dict of int to float, optional
        Use these instead of calibrating, one for every agent.
    thresholds_source : str, optional
        Says where ``thresholds`` come from, in campaign.json and in messages.
    design : Design, optional
        A design of ``spec`` for ``scenario`` already at hand (skips designing).
    plots : bool, optional
        Write the campaign's figures (default True).
    progress : callable, optional
        ``progress(done, total, failed)`` after every case.
    log : callable, optional
        ``log(line)`` for what the campaign says as it goes.
    executor : masfdi.executor.Executor, optional
        Runs the cases; None makes one from ``workers`` and ``scheduler`` and closes it afterwards.

    Returns
    -------
    CampaignResult
        ``summary`` (what campaign.json holds), ``cases``, ``results`` (case id -> its summary),
        ``out_dir`` and ``files`` (campaign.json, the figures and report.html).

    Raises
    ------
    CampaignError
        An unknown scenario or backend; a backend other than the default without an FMU engine;
        fewer than one seed or worker; bad amplitude factors, or ones that make a fault too large; a
        scenario without faults; a network the batch engine cannot run; a threshold missing for an
        agent; finished cases in ``out_dir`` of a campaign with other settings.
    InputError
        An unknown engine, or one whose Python package is not installed; a scheduler address that
        is not one, or does not answer; an output folder that cannot be used.
    SpecError
        An engine or backend that cannot run the plant FMUs of the user's, or a design that cannot
        be computed.
    PlantCheckError
        A plant FMU of the user's that its agent's linear model does not describe.
    DesignFileError
        ``design`` is not for ``scenario``.
    KeyboardInterrupt
        Ctrl-C (or SIGTERM, SIGHUP): the finished cases are kept in ``out_dir/cases``; the same call
        again finishes the campaign.
    """
    engine, chosen = _check_settings(spec, scenario, engine, backend, seeds, workers, scheduler, design)
    amplitudes = check_amplitudes(amplitudes, finite=False)
    say = log or (lambda _m: None)
    out = check_output_folder(out_dir, "--out")
    from masfdi.jobs.workflow import check_engines, check_plants
    from masfdi.plants.mapping import resolve_plants
    scenario_spec = design.spec if design is not None else spec.for_scenario(scenario)
    check_engines(scenario_spec, resolve_plants(scenario_spec), engine=engine)
    _check_fault_sizes(scenario_spec, amplitudes)
    from masfdi.plants.mapping import unmapped_disturbance
    for line in unmapped_disturbance(scenario_spec):
        say(line)
    if absorb.offset_note(scenario_spec):
        say(absorb.offset_note(scenario_spec))
    plants, checks = check_plants(scenario_spec, say)  # a plant its design model does not describe: refused here
    design = _campaign_design(spec, scenario, design, chosen, thresholds, thresholds_source)
    cases = make_cases(design.spec, seeds, amplitudes)
    case_dir = out / "cases"
    cal_file = out / "calibration.json"
    cal = _previous_calibration(cal_file) if thresholds is None else None
    # Until the finished cases are known to belong to this campaign, a refusal leaves the folder as it was.
    folder = OutputFolders([(out, ("fmus",) + (("calibration.json",) if thresholds is None else ()))])
    results: dict[str, dict] = {}
    ex = None
    try:
        with folder:   # a refusal puts the previous FMUs back
            network_dir, ex = _network_and_executor(design, out, chosen.needs_fmus, backend, plants, executor,
                                                    workers, scheduler)
            try:
                network = ex.folder(network_dir) if chosen.needs_fmus else str(network_dir)
                if thresholds is None:
                    thresholds, thresholds_source, absorbed = _calibrated_thresholds(
                        design, engine, backend, seeds, cal, cal_file, network_dir, ex, say)
                    design = replace(design, **absorbed)   # the offset models and slopes, where calibrated
                fp = _fingerprint(design, engine, thresholds, backend)
                _read_finished_cases(cases, case_dir, fp, out, results)
                folder.commit()
                case_dir.mkdir(parents=True, exist_ok=True)
                _run_cases(ex, design, network, engine, chosen.batches, cases, thresholds, fp, case_dir, results,
                           progress, say)
            except KeyboardInterrupt as exc:
                raise interruption(signal_of(exc), f"{len(results)} of {len(cases)} cases are in {case_dir}; "
                                   "run the same command again to finish") from None
    finally:
        if executor is None and ex is not None:
            ex.close()

    summary = _summary(design, scenario, engine, backend, seeds, amplitudes, thresholds, thresholds_source,
                       cases, results, plants, checks)
    files = [write_json(out / "campaign.json", summary)]
    if plots:
        from masfdi.campaign.plots import plot_campaign
        files += plot_campaign(summary, out)
    # Without plots, figures left in the folder by an earlier campaign are not this one's: none on the page.
    files.append(write_campaign_page(out / PAGE, summary, out if plots else None))
    return CampaignResult(summary, cases, results, out, files)


def _check_settings(spec: Spec, scenario: str, engine: str | None, backend: str, seeds: int, workers: int | None,
                    scheduler: str | None, design: Design | None):
    """The campaign's own settings, before any file is read: (the engine, defaulted, and its registry entry)."""
    from masfdi.jobs.workflow import check_scenario
    check_scenario(spec, scenario, CampaignError)
    if engine is None:  # the batched engine where it can run the network: it simulates the spec's matrices
        own = design.spec if design is not None else spec
        # the batched engine simulates the spec's matrices with fixed thresholds: no plant or controller FMU,
        # nothing absorbed
        engine = "fmpy" if own.external or own.controlled or absorb.absorbing(own) else "batch"
    chosen = check_engine(engine)
    from masfdi.build_fmus.backends import BACKENDS, DEFAULT
    if backend not in BACKENDS:
        raise CampaignError("--backend", "backend", f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if backend != DEFAULT and not chosen.needs_fmus:
        raise CampaignError("--backend", "backend", f"the {engine} engine builds no FMUs; --backend {backend} "
                            "needs an FMU engine (fmpy or libcosim)")
    if seeds < 1:
        raise CampaignError("--seeds", "seeds", f"need at least one seed, got {seeds}")
    if workers is not None and workers < 1:
        raise CampaignError("--workers", "workers", f"need at least one worker, got {workers}")
    check_scheduler(scheduler)
    return engine, chosen


def _check_fault_sizes(scenario_spec: Spec, amplitudes: tuple[float, ...]) -> None:
    largest = max((abs(a) for f in scenario_spec.faults for a in f.amplitude), default=0.0)
    too_big = [a for a in amplitudes if math.isfinite(a) and largest * a > MAX_MAGNITUDE]
    if too_big:
        raise CampaignError("--amplitudes", "amplitudes", f"factor {too_big[0]:g} makes a fault of amplitude "
                            f"{largest * too_big[0]:.3g} (the spec's largest is {largest:g}); fault amplitudes must be "
                            f"at most {MAX_MAGNITUDE:g} (larger values overflow the residual evaluation)")


def _campaign_design(spec: Spec, scenario: str, design: Design | None, chosen, thresholds: dict[int, float] | None,
                     thresholds_source: str | None) -> Design:
    """The design the cases run (``design``, checked, or a new one), refused where the campaign cannot run it."""
    design = design_network(spec.for_scenario(scenario)) if design is None \
        else require_scenario(design, scenario, spec.source)
    if not design.spec.faults:
        raise CampaignError(design.spec.source, "faults", f"scenario {scenario!r} has no faults to run")
    if chosen.batches:
        from masfdi.engines.batch import unsupported
        why = unsupported(design)
        if why:
            raise CampaignError("--engine", "engine", f"batch: {why}; use --engine numpy or fmpy")
    if thresholds is not None and absorb.absorbing(design.spec):
        raise CampaignError(thresholds_source or "thresholds", "thresholds", "given thresholds have no offset model "
                            "or slope: evaluation.residual_offset / adaptive_threshold calibrate on the plants"
                            + ("; residual_offset = 'auto' is 'affine' on these plant FMUs: state 'none' to run "
                               "with given thresholds" if design.spec.evaluation.residual_offset == "auto" else ""))
    if thresholds is not None:
        missing = [i for i in design.spec.ids if i not in thresholds]
        if missing:
            raise CampaignError(thresholds_source or "thresholds", "thresholds", f"no threshold for agent {missing[0]}")
    return design


def _network_and_executor(design: Design, out: Path, fmus: bool, backend: str, plants: dict,
                          executor: Executor | None, workers: int | None, scheduler: str | None):
    """(the FMU folder, built if the engine runs FMUs, and the executor that runs the cases)."""
    from masfdi.build_fmus.builder import build_network
    ex = executor or Executor(workers=workers, scheduler=scheduler)
    try:
        if ex.scheduler is not None:
            ex.client   # a scheduler that does not answer refuses the campaign before the build, the folder as it was
        # Absolute: workers (of a remote cluster too) need not share this process's working directory.
        network_dir = (Path(build_network(design, out / "fmus", backend=backend, plants=plants)) if fmus
                       else out / "fmus").resolve()
    except BaseException:
        if executor is None:   # made here: the caller never gets it to close
            ex.close()
        raise
    return network_dir, ex


def _calibrated_thresholds(design: Design, engine: str, backend: str, seeds: int, cal: dict | None, cal_file: Path,
                           network_dir: Path, ex: Executor, say: Callable[[str], None]) -> tuple[dict[int, float], str, dict]:
    """(the thresholds, what calibrated them, the Design fields of an absorbing calibration: offsets and
    slopes): ``cal``, the previous calibration.json, where it was made with these settings, else a new
    calibration; written to ``cal_file`` either way."""
    from masfdi.build_fmus.backends import DEFAULT
    if cal is not None:
        if cal.get("engine") != engine or cal.get("calibration_seeds") != seeds \
                or cal.get("spec") != _spec_key(design) or "described" not in cal \
                or cal.get("backend", DEFAULT) != backend:
            cal = None
    if cal is None:
        say(f"calibrating the thresholds on {seeds} fault-free runs")
        c = calibrate(design, seeds, engine=engine, network_dir=network_dir, executor=ex)
        cal = {"engine": engine, **({"backend": backend} if backend != DEFAULT else {}),
               "calibration_seeds": seeds, "spec": _spec_key(design),
               "seeds": c.seeds, "described": c.describe(design.spec),
               "thresholds": {str(i): v for i, v in c.thresholds.items()},
               **({"offsets": {str(i): K.tolist() for i, K in c.offsets.items()}} if c.offsets else {}),
               **({"slopes": {str(i): v for i, v in c.slopes.items()}} if c.slopes else {})}
    write_json(cal_file, cal)   # the previous one, when it still holds, is aside until the cases check
    absorbed = {"offsets": {int(i): np.array(K) for i, K in cal.get("offsets", {}).items()},
                "slopes": {int(i): float(v) for i, v in cal.get("slopes", {}).items()}}
    return {int(i): float(v) for i, v in cal["thresholds"].items()}, cal["described"], absorbed


def _read_finished_cases(cases: list[Case], case_dir: Path, fp: str, out: Path, results: dict[str, dict]) -> None:
    """Into ``results``, the cases an earlier run of this campaign finished; those of another campaign are refused."""
    for c in cases:
        path = case_dir / f"{c.id}.json"
        if path.exists():
            rec = json.loads(path.read_text())
            if rec.get("fingerprint") != fp:
                raise CampaignError(out, "cases", f"{path.name} belongs to a campaign with other settings "
                                    "(spec, scenario, engine or thresholds); use another --out")
            results[c.id] = rec["result"]


def _run_cases(ex: Executor, design: Design, network, engine: str, batches: bool, cases: list[Case], thresholds,
               fp: str, case_dir: Path, results: dict[str, dict], progress, say: Callable[[str], None]) -> None:
    """Run the cases not in ``results`` yet, each written to ``case_dir`` (and put in ``results``) as it ends."""
    todo = [c for c in cases if c.id not in results]
    say(f"{len(cases)} cases: {len(cases) - len(todo)} already in {case_dir}, {len(todo)} to run")
    failed = [sum(r["status"] != "ok" for r in results.values())]

    def keep(c: Case, result: dict) -> None:
        results[c.id] = result
        failed[0] += result["status"] != "ok"
        write_json(case_dir / f"{c.id}.json", {"case": c.id, "fingerprint": fp, "noise_seed": c.noise_seed,
                                              "result": result})

    done0 = len(cases) - len(todo)
    if batches:
        from masfdi.campaign.batched import case_chunks, chunk_job, run_chunk
        missing = {c.id for c in todo}
        parts = [part for part in case_chunks(cases) if any(c.id in missing for c in part)]

        def keep_chunk(n: int, chunk_results: list) -> None:
            for c, result in zip(parts[n], chunk_results):
                if c.id in missing:   # the others are on disk already, with the same result
                    keep(c, result)
            if progress:
                progress(len(results), len(cases), failed[0])

        ex.map(run_chunk, [chunk_job(design, part, thresholds) for part in parts], name="chunk",
               on_result=keep_chunk)
    else:
        ex.map(run_case, [case_job(design, network, engine, c, thresholds) for c in todo], name="case",
               on_result=lambda n, result: keep(todo[n], result),
               progress=(lambda d, _t: progress(done0 + d, len(cases), failed[0])) if progress else None)


def _summary(design: Design, scenario: str, engine: str, backend: str, seeds: int, amplitudes, thresholds,
             thresholds_source, cases: list[Case], results: dict[str, dict], plants: dict, checks: dict) -> dict:
    """What campaign.json holds."""
    from masfdi.build_fmus.backends import DEFAULT
    summary = {"format": CAMPAIGN_FORMAT, "spec": design.spec.name, "scenario": scenario, "engine": engine,
               "spec_warnings": purpose_warnings(design.spec, one_run=False),
               **({"backend": backend} if backend != DEFAULT else {}),
               "seeds": seeds, "amplitude_factors": [a if math.isfinite(a) else repr(a) for a in amplitudes],
               "thresholds": {str(i): thresholds[i] for i in design.spec.ids}, "thresholds_from": thresholds_source,
               "t_skip": design.spec.evaluation.t_skip, "tail": design.spec.evaluation.tail,
               **aggregate(design, cases, results), **absorb.offset_resolution(design.spec)}
    if design.offsets:   # calibrated on the plants (masfdi.evaluation.absorb): what the observers remove
        summary["residual_offset"] = {str(i): np.ravel(K).tolist() for i, K in sorted(design.offsets.items())}
    if design.spec.evaluation.adaptive_threshold:   # a flag is J > J_th + slope x windowed RMS of |u|
        summary["threshold_slopes"] = {str(i): design.slopes.get(i, 0.0) for i in design.spec.ids}
    if plants:
        summary["external_plants"] = {str(i): {"fmu": str(p.path), "fmi": f"{p.fmi}.0"} for i, p in sorted(plants.items())}
        summary["plant_check"] = {str(i): c.to_json() for i, c in sorted(checks.items())}
    if design.spec.controlled:
        summary["controllers"] = {str(a.id): {"fmu": a.controller.fmu} for a in design.spec.agents
                                  if a.controller is not None}
    return summary


def _previous_calibration(path: Path) -> dict | None:
    """calibration.json of an earlier run of the campaign, or None (none, or unreadable: calibrate again)."""
    try:
        cal = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return cal if isinstance(cal, dict) and isinstance(cal.get("thresholds"), dict) else None


def _spec_key(design: Design) -> str:
    key = spec_to_dict(design.spec)
    if design.spec.external:
        key["plant_fmus"] = _plant_fmus(design)
        # "auto" resolved: a calibration.json from before the offset model was its default is not this one's
        key["offset_model"] = design.spec.offset_model
    if design.spec.controlled:
        key["controller_fmus"] = _controller_fmus(design)
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=repr).encode()).hexdigest()[:16]



__all__ = ["CampaignResult", "run_campaign", "case_job", "run_case", "parse_amplitudes", "check_amplitudes"]
