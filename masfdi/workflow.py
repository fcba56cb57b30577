"""The main job, as function calls: spec → design → FMUs → co-simulation → evaluation → report.

``run_scenario`` is what ``masfdi run`` does for one scenario::

    from masfdi import workflow
    report = workflow.run_scenario(workflow.load_spec(None), "actuator", "out", seeds=5)
    report["episodes"][0]["decisions"]

Threshold calibration and the false-alarm rate use fault-free co-simulations
that differ only in the noise seed: seeds ``1000*seed + 1 .. 1000*seed + K``
calibrate (J_th,i = margin * sup over them of max_m J_r_i[m](t), t >= t_skip,
margin = ``evaluation.threshold_margin``, 1.2 by default because a handful of
runs under-estimates a sup: over 30 fault-free runs of the paper network the
largest per-run sup was up to 1.15 times the largest of the first five) and seeds
``1000*seed + K + 1 .. 1000*seed + 2K`` measure the false-alarm rate. Those
runs are made with the flags disabled (J_th = inf); a flag is exactly
``J > J_th`` once t >= t_skip, so the validation flags are recomputed from the
recorded J with the calibrated thresholds. The fault run (noise seed =
``simulation.seed``) then has the thresholds set as FMU parameters and every
flag and decision comes from the observers themselves.
"""
from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from .build_fmus.builder import build_network
from .build_fmus.ssp import export_ssp
from .design import Design, design_network, load_design, save_design
from .errors import SpecError
from .executor import Executor, run_jobs
from .files import atomic_write, write_json
from .isolation import Evaluation, calibrate, evaluate
from .network import NO_THRESHOLD, component_name
from .orchestrator.libcosim_engine import run_network_libcosim
from .orchestrator.master import run_network
from .plots import plot_all
from .results import Results
from .spec import SCENARIOS, Spec, load_spec

ENGINES = ("fmpy", "libcosim")


def calibration_seeds(spec: Spec, k: int) -> tuple[list[int], list[int]]:
    base = 1000 * spec.simulation.seed
    return [base + n for n in range(1, k + 1)], [base + n for n in range(k + 1, 2 * k + 1)]


def run_parameters(design: Design, *, seed: int, thresholds: dict[int, float] | None,
                   faults: bool = True) -> dict[str, dict[str, float]]:
    """FMU parameters of one run: noise seeds, thresholds and, if ``faults`` is False, zero fault pulses."""
    params: dict[str, dict[str, float]] = {}
    for a in design.spec.agents:
        params[component_name(a.id, "plant")] = {"noise_seed": seed}
        params[component_name(a.id, "observer")] = {"J_th": NO_THRESHOLD if thresholds is None else thresholds[a.id]}
        if not faults:
            episodes = [f for f in design.spec.faults if f.agent == a.id]
            params[component_name(a.id, "stimulus")] = {f"fault_amplitude[{e + 1},{k + 1}]": 0.0
                                                for e in range(len(episodes)) for k in range(a.nf)}
    return params


def _cosimulate(engine: str, network_dir: Path, parameters: dict, csv_path: Path | None = None,
                progress: Callable | None = None):
    if engine == "fmpy":
        return run_network(network_dir, parameters=parameters, csv_path=csv_path, progress=progress)
    return run_network_libcosim(network_dir, parameters=parameters, csv_path=csv_path)


def _fault_free_job(args):
    engine, network_dir, params = args
    res = _cosimulate(engine, Path(network_dir), params)
    # Only the evaluations are needed; keep the transfer between processes small.
    return res.time, {k: v for k, v in res.signals.items() if ".J[" in k}


def fault_free_runs(design: Design, network_dir: Path, seeds: list[int], *, engine: str = "fmpy",
                    workers: int | None = None, progress: Callable[[int, int], None] | None = None,
                    executor: Executor | None = None) -> list:
    """Fault-free co-simulations, one per seed, through ``executor`` (default: a local cluster of
    ``workers`` processes, as many as cores and runs); results in seed order."""
    jobs = [(engine, str(network_dir), run_parameters(design, seed=s, thresholds=None, faults=False)) for s in seeds]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    done = run_jobs(_fault_free_job, jobs, executor=executor, workers=workers, progress=progress, name="calibration")
    return [Results(*r) for r in done]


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


def report_dict(design: Design, thresholds: dict[int, float], sups: dict[int, float], fa_rate: float,
                fa_per_agent: dict[int, int],
                evaluation: Evaluation, seeds: tuple[list[int], list[int]], engine: str) -> dict:
    spec = design.spec
    episodes = []
    for ep in evaluation.episodes:
        episodes.append({
            "fault_agent": ep.fault.agent, "kind": ep.fault.kind, "start": ep.fault.start, "stop": ep.fault.stop,
            "patterns": {str(i): p for i, p in ep.patterns.items()},
            "paper_patterns": {str(i): p for i, p in ep.expected.items()},
            "differences_from_paper": ep.differences,
            "decisions": {str(i): d for i, d in ep.decisions.items()},
            "detection_delay": {str(i): d for i, d in ep.detection_delay.items()},
            "isolation_delay": {str(i): d for i, d in ep.isolation_delay.items()},
            "wrong_decision_time": {str(i): d for i, d in ep.wrong_decision_time.items()},
        })
    return {
        "scenario": spec.scenario,
        "engine": engine,
        "thresholds": {str(i): thresholds[i] for i in spec.ids},
        "false_alarm_rate": fa_rate,
        "false_alarm_runs": {str(i): n for i, n in fa_per_agent.items()},
        "calibration": {"seeds": seeds[0], "validation_seeds": seeds[1], "t_skip": spec.evaluation.t_skip,
                        "sup_J": {str(i): sups[i] for i in spec.ids},
                        "threshold_margin": spec.evaluation.threshold_margin,
                        "window": spec.evaluation.window, "fault_run_seed": spec.simulation.seed},
        "episodes": episodes,
        "outside_episodes": {"tail": spec.evaluation.tail,
                             "alarm_time": {str(i): v for i, v in evaluation.outside_alarm_time.items()},
                             "decision_time": {str(i): v for i, v in evaluation.outside_decision_time.items()}},
    }


def prepare(spec: Spec, scenario: str, out_dir: Path, *, design_file: Path | None = None) -> tuple[Design, Path]:
    """Design (or read a saved design) and build the FMUs into ``out_dir/fmus``."""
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
    out_dir = Path(out_dir)
    say = log or (lambda _msg: None)
    design, network_dir = prepare(spec, scenario, out_dir)
    say(f"[{scenario}] designed and built {len(design.agents)} observers in {network_dir}")

    cal_seeds, val_seeds = calibration_seeds(design.spec, seeds)
    runs = fault_free_runs(design, network_dir, cal_seeds + val_seeds, engine=engine,
                           progress=(lambda n, total: progress(f"{scenario}: calibration", n / total))
                           if progress else None)
    models = [a.model for a in design.agents]
    sups = calibrate(runs[:seeds], models, design.spec.evaluation.t_skip)
    margin = design.spec.evaluation.threshold_margin
    thresholds = {i: margin * v for i, v in sups.items()}
    fa_rate, fa_per_agent = false_alarms(runs[seeds:], design, thresholds)

    params = run_parameters(design, seed=design.spec.simulation.seed, thresholds=thresholds)
    results = _cosimulate(engine, network_dir, params, csv_path=out_dir / "results.csv",
                          progress=(lambda t, stop: progress(f"{scenario}: fault run", t / stop)) if progress else None)
    if not results.complete:  # interrupted: what was recorded is in results.csv; no report from half a run
        raise KeyboardInterrupt(f"{results.error}; the results so far are in {out_dir / 'results.csv'}")
    evaluation = evaluate(results, design.spec, models, {a.model.agent: a.L for a in design.agents}, thresholds)
    export_ssp(network_dir, out_dir / "network.ssp", parameters=params)  # the same run, for other FMI tools
    report = report_dict(design, thresholds, sups, fa_rate, fa_per_agent, evaluation, (cal_seeds, val_seeds), engine)
    write_json(out_dir / "report.json", report)
    if plots:
        plot_all(design, results, thresholds, out_dir)
    return report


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


def read_report(path: str | Path) -> dict | list:
    """A report.json written by ``run_scenario`` (or ``masfdi run``)."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


__all__ = ["load_spec", "design_network", "prepare", "run_scenario", "read_report", "calibration_seeds",
           "run_parameters", "fault_free_runs", "false_alarms"]
