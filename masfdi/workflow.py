"""The main job, as function calls: spec → design → FMUs → co-simulation → evaluation → report.

``run_scenario`` is what ``masfdi run`` does for one scenario::

    from masfdi import workflow
    report = workflow.run_scenario(workflow.load_spec(None), "actuator", "out", seeds=5)
    report["episodes"][0]["isolated"]

Threshold calibration and the false-alarm rate use fault-free co-simulations
that differ only in the noise seed: seeds ``1000*seed + 1 .. 1000*seed + K``
calibrate (the per-run maxima of max_m J_r_i[m](t), t >= t_skip, go to
masfdi.thresholds: by default J_th,i = margin * their largest, margin =
``evaluation.threshold_margin``, 1.2 because a handful of runs under-estimates
a sup: over 30 fault-free runs of the paper network the largest per-run sup was
up to 1.15 times the largest of the first five; with a false-alarm target, a
rule that meets it) and seeds
``1000*seed + K + 1 .. 1000*seed + 2K`` measure the false-alarm rate. Those
runs are made with the flags disabled (J_th = inf); a flag is exactly
``J > J_th`` once t >= t_skip, so the validation flags are recomputed from the
recorded J with the calibrated thresholds. The fault run (noise seed =
``simulation.seed``) then has the thresholds set as FMU parameters and every
flag and decision comes from the observers themselves.
"""
from __future__ import annotations

import json
import os
import signal
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from .design import Design, design_network, load_design, save_design
from . import thresholds as th
from .isolation import ISOLATION_RULE, Evaluation, evaluate, run_maxima
from .results import Results
from .spec import SCENARIOS, Spec, SpecError, load_spec

ENGINES = ("fmpy", "libcosim")


def calibration_seeds(spec: Spec, k: int) -> tuple[list[int], list[int]]:
    base = 1000 * spec.simulation.seed
    return [base + n for n in range(1, k + 1)], [base + n for n in range(k + 1, 2 * k + 1)]


def run_parameters(design: Design, *, seed: int, thresholds: dict[int, float] | None,
                   faults: bool = True) -> dict[str, dict[str, float]]:
    """FMU parameters of one run: noise seeds, thresholds and, if ``faults`` is False, zero fault pulses."""
    from build_fmus.builder import DEFAULT_J_TH  # the FMUs' own "no threshold yet": flags off
    params: dict[str, dict[str, float]] = {}
    for a in design.spec.agents:
        params[f"agent{a.id}_plant"] = {"noise_seed": seed}
        params[f"agent{a.id}_observer"] = {"J_th": DEFAULT_J_TH if thresholds is None else thresholds[a.id]}
        if not faults:
            episodes = [f for f in design.spec.faults if f.agent == a.id]
            params[f"agent{a.id}_stimulus"] = {f"fault_amplitude[{e + 1},{k + 1}]": 0.0
                                                for e in range(len(episodes)) for k in range(a.nf)}
    return params


def _cosimulate(engine: str, network_dir: Path, parameters: dict, csv_path: Path | None = None,
                progress: Callable | None = None):
    if engine == "fmpy":
        from orchestrator.master import run_network
        return run_network(network_dir, parameters=parameters, csv_path=csv_path, progress=progress)
    from orchestrator.libcosim_engine import run_network_libcosim
    return run_network_libcosim(network_dir, parameters=parameters, csv_path=csv_path)


def _fault_free_job(args):
    engine, network_dir, params = args
    res = _cosimulate(engine, Path(network_dir), params)
    # Only the evaluations are needed; keep the transfer between processes small.
    return res.time, {k: v for k, v in res.signals.items() if ".J[" in k}


def fault_free_runs(design: Design, network_dir: Path, seeds: list[int], *, engine: str = "fmpy",
                    workers: int | None = None, progress: Callable[[int, int], None] | None = None) -> list:
    """Fault-free co-simulations, one per seed, in parallel processes (results in seed order)."""
    jobs = [(engine, str(network_dir), run_parameters(design, seed=s, thresholds=None, faults=False)) for s in seeds]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    out = []
    if workers <= 1:
        for n, job in enumerate(jobs):
            out.append(Results(*_fault_free_job(job)))
            if progress:
                progress(n + 1, len(jobs))
        return out
    # Workers ignore Ctrl-C (it would land inside an FMU's Python code, see orchestrator.master);
    # the main process takes it, drops the queued runs and lets the running ones finish.
    pool = ProcessPoolExecutor(max_workers=workers, initializer=signal.signal,
                               initargs=(signal.SIGINT, signal.SIG_IGN))
    try:
        for n, result in enumerate(pool.map(_fault_free_job, jobs)):
            out.append(Results(*result))
            if progress:
                progress(n + 1, len(jobs))
    finally:
        pool.shutdown(cancel_futures=True)
    return out


def false_alarms(runs, design: Design, thresholds: dict[int, float]) -> tuple[float, dict[int, int]]:
    """Share of (run, agent) pairs with any J > J_th after t_skip, and the count of such runs per agent."""
    t_skip = design.spec.evaluation.t_skip
    per_agent = {}
    for ad in design.agents:
        m = ad.model
        per_agent[m.agent] = sum(
            bool((np.column_stack([r.signals[f"agent{m.agent}_observer.J[{c + 1}]"] for c in range(m.nz)])
                  [r.time >= t_skip] > thresholds[m.agent]).any()) for r in runs)
    return sum(per_agent.values()) / (len(runs) * len(design.agents)), per_agent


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


def choose_thresholds(spec: Spec, maxima: dict[int, np.ndarray]) -> dict[int, th.Choice]:
    """Each agent's J_th from its per-run maxima, by the spec's rule (masfdi.thresholds)."""
    ev = spec.evaluation
    return {i: th.choose(m, ev.threshold_rule, margin=ev.threshold_margin, p_run=per_run_target(spec),
                         confidence=ev.false_alarm_confidence) for i, m in maxima.items()}


def _rate_entry(spec: Spec, choice: th.Choice, fa_runs: int, n_val: int) -> dict:
    ev = spec.evaluation
    T, period = run_length(spec), ev.period(spec.simulation.stop_time)
    lo, hi = th.clopper_pearson(fa_runs, n_val, ev.false_alarm_confidence) if n_val else (None, None)
    out = {"threshold": choice.threshold, "rule": choice.rule, "model": choice.model,
           "predicted_per_run": choice.predicted,
           "predicted_interval_per_run": list(choice.interval) if choice.interval else None,
           "validation_runs": n_val, "validation_runs_with_alarm": fa_runs,
           "measured_per_run": fa_runs / n_val if n_val else None,
           "measured_interval_per_run": [lo, hi] if n_val else None}
    if period != T and choice.interval:
        out["predicted_per_period"] = th.per_period_rate(choice.predicted, T, period)
        out["predicted_interval_per_period"] = [th.per_period_rate(x, T, period) for x in choice.interval]
    return out


def report_dict(design: Design, choices: dict[int, th.Choice], maxima: dict[int, np.ndarray], fa_rate: float,
                fa_per_agent: dict[int, int],
                evaluation: Evaluation, seeds: tuple[list[int], list[int]], engine: str) -> dict:
    spec = design.spec
    ev = spec.evaluation
    episodes = []
    for ep in evaluation.episodes:
        def per_agent(key):
            return {str(i): getattr(a, key) for i, a in ep.agents.items()}
        episodes.append({
            "fault_agent": ep.fault.agent, "kind": ep.fault.kind, "start": ep.fault.start, "stop": ep.fault.stop,
            "patterns": {str(i): p for i, p in ep.patterns.items()},
            "paper_patterns": {str(i): p for i, p in ep.expected.items()},
            "differences_from_paper": ep.differences,
            "isolated": per_agent("isolated"),
            "named_faulty_share": per_agent("named_faulty"),
            "named_nobody_share": per_agent("named_nobody"),
            "named_other_share": per_agent("named_other"),
            "share_after_isolation": per_agent("share_after_isolation"),
            "detection_delay": per_agent("detection_delay"),
            "isolation_delay": per_agent("isolation_delay"),
            "most_named": per_agent("most_named"),
        })
    missed = evaluation.not_isolated()
    n_val = len(seeds[1])
    target = None
    if ev.false_alarm_rate is not None:
        target = {"rate": ev.false_alarm_rate, "period": ev.period(spec.simulation.stop_time),
                  "confidence": ev.false_alarm_confidence, "per_run": per_run_target(spec),
                  "run_length": run_length(spec),
                  "runs_needed_order_statistic": th.runs_needed(per_run_target(spec), ev.false_alarm_confidence)}
    return {
        "scenario": spec.scenario,
        "engine": engine,
        "thresholds": {str(i): choices[i].threshold for i in spec.ids},
        "false_alarm_rate": fa_rate,
        "false_alarm_runs": {str(i): n for i, n in fa_per_agent.items()},
        "false_alarm_target": target,
        "threshold_calibration": {str(i): _rate_entry(spec, choices[i], fa_per_agent[i], n_val) for i in spec.ids},
        "calibration": {"seeds": seeds[0], "validation_seeds": seeds[1], "t_skip": ev.t_skip,
                        "sup_J": {str(i): float(maxima[i].max()) for i in spec.ids},
                        "run_maxima": {str(i): maxima[i].tolist() for i in spec.ids},
                        "threshold_rule": ev.threshold_rule,
                        "threshold_margin": ev.threshold_margin if ev.threshold_rule == "margin" else None,
                        "window": ev.window, "fault_run_seed": spec.simulation.seed},
        "isolation_rule": ISOLATION_RULE,
        "all_isolated": not missed,
        "not_isolated": [{"fault_agent": ep.fault.agent, "start": ep.fault.start, "agent": i,
                          "named_nobody_share": ep.agents[i].named_nobody,
                          "named_other_share": ep.agents[i].named_other,
                          "named_faulty_share": ep.agents[i].named_faulty} for ep, i in missed],
        "episodes": episodes,
        "outside_episodes": {"tail": ev.tail,
                             "false_alarm_time": {str(i): v for i, v in evaluation.false_alarm_time.items()},
                             "wrong_naming_time": {str(i): v for i, v in evaluation.wrong_naming_time.items()}},
    }


def write_json(path: Path, data) -> Path:
    """Atomic write: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def prepare(spec: Spec, scenario: str, out_dir: Path, *, design_file: Path | None = None) -> tuple[Design, Path]:
    """Design (or read a saved design) and build the FMUs into ``out_dir/fmus``."""
    from build_fmus.builder import build_network
    if design_file is not None:
        design = load_design(design_file)
        if design.spec.scenario != scenario:
            raise SpecError(design_file, "scenario", f"the design is for {design.spec.scenario!r}, not {scenario!r}")
    else:
        design = design_network(spec.for_scenario(scenario))
    save_design(design, out_dir / "design.json")
    network_dir = build_network(design, out_dir / "fmus")
    return design, Path(network_dir)


def run_scenario(spec: Spec, scenario: str, out_dir: str | Path, *, seeds: int = 5, engine: str = "fmpy",
                 plots: bool = True, log: Callable[[str], None] | None = None,
                 progress: Callable[[str, float], None] | None = None) -> dict:
    """Design, build, calibrate, run the fault scenario and write report.json, results.csv and plots."""
    if scenario not in SCENARIOS:
        raise SpecError(spec.source, "scenario", f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    if engine not in ENGINES:
        raise SpecError(spec.source, "engine", f"unknown engine {engine!r}; expected one of {', '.join(ENGINES)}")
    if seeds < 1:
        raise SpecError(spec.source, "seeds", f"need at least one calibration seed, got {seeds}")
    required = runs_required(spec)
    if seeds < required:
        ev = spec.evaluation
        raise SpecError(spec.source, "evaluation.false_alarm_rate",
                        f"threshold_rule {ev.threshold_rule!r} needs at least {required} calibration runs for "
                        f"{ev.false_alarm_rate:g} per {ev.period(spec.simulation.stop_time):g} s at confidence "
                        f"{ev.false_alarm_confidence:g}; got {seeds} (use --seeds {required})")
    out_dir = Path(out_dir)
    say = log or (lambda _msg: None)
    design, network_dir = prepare(spec, scenario, out_dir)
    say(f"[{scenario}] designed and built {len(design.agents)} observers in {network_dir}")

    cal_seeds, val_seeds = calibration_seeds(design.spec, seeds)
    runs = fault_free_runs(design, network_dir, cal_seeds + val_seeds, engine=engine,
                           progress=(lambda n, total: progress(f"{scenario}: calibration", n / total))
                           if progress else None)
    models = [a.model for a in design.agents]
    maxima = run_maxima(runs[:seeds], models, design.spec.evaluation.t_skip)
    choices = choose_thresholds(design.spec, maxima)
    thresholds = {i: c.threshold for i, c in choices.items()}
    fa_rate, fa_per_agent = false_alarms(runs[seeds:], design, thresholds)

    params = run_parameters(design, seed=design.spec.simulation.seed, thresholds=thresholds)
    results = _cosimulate(engine, network_dir, params, csv_path=out_dir / "results.csv",
                          progress=(lambda t, stop: progress(f"{scenario}: fault run", t / stop)) if progress else None)
    if not results.complete:  # interrupted: what was recorded is in results.csv; no report from half a run
        raise KeyboardInterrupt(f"{results.error}; the results so far are in {out_dir / 'results.csv'}")
    evaluation = evaluate(results, design.spec, models, {a.model.agent: a.L for a in design.agents}, thresholds)
    from build_fmus.ssp import export_ssp
    export_ssp(network_dir, out_dir / "network.ssp", parameters=params)  # the same run, for other FMI tools
    report = report_dict(design, choices, maxima, fa_rate, fa_per_agent, evaluation, (cal_seeds, val_seeds), engine)
    write_json(out_dir / "report.json", report)
    if plots:
        from .plots import plot_all
        plot_all(design, results, thresholds, out_dir)
    return report


def combine_results(paths: list[Path], scenarios: tuple[str, ...], target: Path) -> Path:
    """Stack per-scenario results.csv files under one header, with a leading ``scenario`` column."""
    import csv
    tables = []
    for path in paths:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        tables.append((rows[0], rows[1:]))
    header = ["time"]
    for head, _ in tables:
        header += [h for h in head[1:] if h not in header]
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=target.name, suffix=".tmp")
    with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["scenario", *header])
        for scenario, (head, rows) in zip(scenarios, tables):
            where = [head.index(h) if h in head else None for h in header]
            for row in rows:
                writer.writerow([scenario, *(row[k] if k is not None else "" for k in where)])
    os.replace(tmp, target)
    return target


def read_report(path: str | Path) -> dict | list:
    """A report.json written by ``run_scenario`` (or ``masfdi run``)."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


__all__ = ["load_spec", "design_network", "prepare", "run_scenario", "read_report", "calibration_seeds",
           "run_parameters", "fault_free_runs", "false_alarms", "choose_thresholds", "runs_required"]
