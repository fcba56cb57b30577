"""Campaigns: the detector's statistics over many co-simulations.

Cases are every fault of the scenario x every amplitude factor (relative to the
spec's amplitude) x K noise seeds, plus K fault-free runs. In a fault case only
that fault is on (the other pulses have amplitude 0) and the run stops at the
fault's end plus the tail; a fault-free case runs the spec's whole stop time.
Thresholds are calibrated once on the seeds ``masfdi run`` uses, or read from
a report. Each case's noise seed derives from the case itself (the spec's seed,
the fault and the seed index; the same for every amplitude of a fault, so the
amplitude curves compare like with like), never from the scheduling order.

Every finished case is written at once to ``DIR/cases/<case>.json``; a campaign
restarted with the same arguments reads those back and runs only the others,
so an interrupted campaign finishes with the same ``campaign.json`` as an
uninterrupted one. The cases run through :class:`masfdi.executor.Executor`.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .design import Design, design_network
from .errors import CampaignError, CosimError
from .executor import Executor, local_folder
from .isolation import isolated as shared_isolated
from .thresholds import clopper_pearson as exact_interval
from .files import write_json
from .report_html import PAGE, write_campaign_page
from .network import NO_THRESHOLD, component_name
from .spec import SCENARIOS, Fault, Spec, spec_to_dict

ENGINES = ("fmpy", "numpy", "libcosim")
CAMPAIGN_FORMAT = "masfdi-campaign/1"
ISOLATED_SHARE = 0.9   # the faulty agent named this share of the fault interval after the isolation delay
CONFIDENCE = 0.95


# ---------------------------------------------------------------------------- cases

@dataclass(frozen=True)
class Case:
    id: str
    fault_index: int | None    # index into the scenario's faults; None: fault-free
    factor: float | None       # amplitude factor relative to the spec's amplitude
    seed_index: int
    noise_seed: int


def case_seed(spec: Spec, fault_index: int | None, seed_index: int) -> int:
    """Noise seed of a case: a hash of the spec's seed, the fault and the seed index (a valid fmi2Integer)."""
    key = f"masfdi-campaign|{spec.simulation.seed}|{'none' if fault_index is None else fault_index}|{seed_index}"
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:4], "big") % (2 ** 31 - 1) + 1


def make_cases(spec: Spec, seeds: int, amplitudes: tuple[float, ...]) -> list[Case]:
    cases = [Case(f"nofault_s{k}", None, None, k, case_seed(spec, None, k)) for k in range(1, seeds + 1)]
    for n, f in enumerate(spec.faults):
        for a in amplitudes:
            for k in range(1, seeds + 1):
                cases.append(Case(f"f{n + 1}-agent{f.agent}_x{a!r}_s{k}", n, a, k, case_seed(spec, n, k)))
    return cases


def scaled_fault(fault: Fault, factor: float, nf: int) -> Fault:
    return replace(fault, amplitude=tuple(float(v) * factor for v in fault.vector(nf)))


def case_parameters(design: Design, case: Case, thresholds: dict[int, float] | None) -> dict:
    """FMU parameters of a case: its noise seed, the thresholds, only its own fault pulse switched on."""
    spec = design.spec
    params: dict[str, dict] = {}
    for a in spec.agents:
        params[component_name(a.id, "plant")] = {"noise_seed": case.noise_seed}
        params[component_name(a.id, "observer")] = {"J_th": NO_THRESHOLD if thresholds is None else thresholds[a.id]}
        stim = {}
        for e, (n, f) in enumerate((n, f) for n, f in enumerate(spec.faults) if f.agent == a.id):
            vec = scaled_fault(f, case.factor, a.nf).vector(a.nf) if n == case.fault_index else np.zeros(a.nf)
            stim.update({f"fault_amplitude[{e + 1},{k + 1}]": float(vec[k]) for k in range(a.nf)})
        if stim:
            params[component_name(a.id, "stimulus")] = stim
    return params


def case_stop_time(spec: Spec, case: Case) -> float:
    if case.fault_index is None:
        return spec.simulation.stop_time
    f = spec.faults[case.fault_index]
    return min(spec.simulation.stop_time, f.stop + spec.evaluation.tail)


# ---------------------------------------------------------------------------- per-case metrics

def isolated(named: np.ndarray, t: np.ndarray, fault_agent: int, start: float, stop: float) -> bool:
    """The episode verdict of the report (:func:`masfdi.isolation.isolated`) on the samples of [start, stop)."""
    on = (t >= start - 1e-9) & (t < stop)
    return shared_isolated(named[on], fault_agent)


def _held_longest(named: np.ndarray) -> int | None:
    values, counts = np.unique(named[named > 0], return_counts=True)
    return int(values[np.argmax(counts)]) if values.size else None


def case_metrics(t: np.ndarray, alarms: dict[int, np.ndarray], named: dict[int, np.ndarray],
                 fault: Fault | None, t_skip: float, tail: float) -> dict:
    """What a case contributes to the statistics, per agent, from its flags and decisions.

    ``alarms[i][k]``: any flag of agent i at t[k]; ``named[i][k]``: the agent i names (0: nobody).
    Fault-free: any alarm / any naming after t_skip. With a fault: alarms, decision and
    delays over [start, stop + tail); the shares of naming the faulty agent, nobody or
    another agent over [start, stop); the isolated verdict.
    """
    out = {}
    for i in alarms:
        a, d = alarms[i], named[i].astype(int)
        if fault is None:
            keep = t >= t_skip
            out[str(i)] = {"alarm": bool(a[keep].any()), "decision": _held_longest(d[keep])}
            continue
        span = (t >= fault.start) & (t < fault.stop + tail)
        first = np.flatnonzero(a[span])
        right = np.flatnonzero(d[span] == fault.agent)
        delay = round(float(t[span][right[0]] - fault.start), 10) if right.size else None
        on = (t >= fault.start) & (t < fault.stop)
        n_on = max(int(np.count_nonzero(on)), 1)
        out[str(i)] = {
            "alarm": bool(first.size),
            "detection_delay": round(float(t[span][first[0]] - fault.start), 10) if first.size else None,
            "decision": _held_longest(d[span]),
            "isolation_delay": delay,
            "named_right": round(np.count_nonzero(d[on] == fault.agent) / n_on, 10),
            "named_nobody": round(np.count_nonzero(d[on] == 0) / n_on, 10),
            "named_other": round(np.count_nonzero((d[on] > 0) & (d[on] != fault.agent)) / n_on, 10),
            "isolated": isolated(d, t, fault.agent, fault.start, fault.stop),
        }
    return out


# ---------------------------------------------------------------------------- the job a worker runs

def _simulate(job: dict, thresholds: dict[int, float] | None):
    engine = job["engine"]
    if engine == "numpy":
        from .simulate import simulate
        return simulate(job["design_case"], thresholds=thresholds, seed=job["noise_seed"],
                        stop_time=job["stop_time"])
    network_dir = local_folder(job["network_dir"])
    if engine == "fmpy":
        from .orchestrator.master import run_network
        return run_network(network_dir, stop_time=job["stop_time"], parameters=job["parameters"],
                           record=job["record"])
    from .orchestrator.libcosim_engine import run_network_libcosim
    return run_network_libcosim(network_dir, stop_time=job["stop_time"], parameters=job["parameters"],
                                record=job["record"])


def run_case(job: dict) -> dict:
    """One case, in a worker: co-simulate and return its small summary (never the signals).

    A failed co-simulation is a result too: ``{"status": "failed", "reason": ...}``.
    """
    models = job["models"]   # agent -> (nz,)
    try:
        res = _simulate(job, job["thresholds"])
    except CosimError as exc:
        return {"status": "failed", "reason": str(exc)}
    if not res.complete:  # Ctrl-C in the in-process loop: not a result
        raise KeyboardInterrupt(res.error or "interrupted")
    alarms, named = {}, {}
    for i, nz in models.items():
        J = res.block(f"agent{i}_observer", "J", nz)
        bad = ~np.isfinite(J).all(axis=1)
        if bad.any():
            return {"status": "failed",
                    "reason": f"agent{i}_observer: J is not finite from t = {float(res.time[bad][0]):.6g} s"}
        alarms[i] = (res.block(f"agent{i}_observer", "flag", nz) > 0.5).any(axis=1)
        named[i] = res.signals[f"agent{i}_observer.decision"]
    return {"status": "ok", "agents": case_metrics(res.time, alarms, named, job["fault"], job["t_skip"], job["tail"])}


def _calibration_job(job: dict):
    """A fault-free run with the flags off, for the numpy engine; returns sup of J after t_skip per agent."""
    res = _simulate(job, None)
    keep = res.time >= job["t_skip"]
    return {i: float(res.block(f"agent{i}_observer", "J", nz)[keep].max()) for i, nz in job["models"].items()}


# ---------------------------------------------------------------------------- statistics

def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> list[float] | None:
    """The exact binomial interval of :func:`masfdi.thresholds.clopper_pearson`, as JSON (None for no trials)."""
    return None if n == 0 else [round(x, 10) for x in exact_interval(k, n, confidence)]


def _rate(k: int, n: int) -> dict:
    return {"count": k, "of": n, "rate": round(k / n, 10) if n else None, "ci95": clopper_pearson(k, n)}


def _quantiles(values: list[float], total: int) -> dict:
    """Quantiles of the finite delays; ``never`` counts the cases without one."""
    v = np.sort(np.asarray(values, dtype=float))
    q = {"n": int(v.size), "never": total - int(v.size)}
    for name, p in (("p10", 0.1), ("p50", 0.5), ("p90", 0.9)):
        q[name] = round(float(np.quantile(v, p)), 10) if v.size else None
    q["max"] = round(float(v.max()), 10) if v.size else None
    return q


def aggregate(design: Design, cases: list[Case], results: dict[str, dict]) -> dict:
    """campaign.json's statistics from the per-case summaries (failed cases are counted, not used)."""
    spec = design.spec
    ids = list(spec.ids)
    members = {a.model.agent: set(a.model.members) for a in design.agents}
    ok = {c.id: results[c.id] for c in cases if results[c.id]["status"] == "ok"}
    failed = [{"case": c.id, "reason": results[c.id]["reason"]} for c in cases if results[c.id]["status"] != "ok"]
    free = [c for c in cases if c.fault_index is None and c.id in ok]
    faulty = [c for c in cases if c.fault_index is not None and c.id in ok]

    fa = {"overall": _rate(sum(ok[c.id]["agents"][str(i)]["alarm"] for c in free for i in ids), len(free) * len(ids)),
          "per_agent": {str(i): _rate(sum(ok[c.id]["agents"][str(i)]["alarm"] for c in free), len(free)) for i in ids}}

    factors = sorted({c.factor for c in cases if c.fault_index is not None})
    missed, det_delay, iso_delay, iso_share = {}, {}, {}, {}
    for n, f in enumerate(spec.faults):
        label = f"f{n + 1}"
        mine = [c for c in faulty if c.fault_index == n]
        seers = [i for i in ids if f.agent in members[i]]   # agents whose residuals the fault enters
        per_factor = {}
        for a in factors:
            at = [c for c in mine if c.factor == a]
            ag = {c.id: ok[c.id]["agents"] for c in at}
            per_factor[repr(a)] = {
                "network": _rate(sum(not any(ag[c.id][str(i)]["alarm"] for i in ids) for c in at), len(at)),
                "per_agent": {str(i): _rate(sum(not ag[c.id][str(i)]["alarm"] for c in at), len(at)) for i in seers},
                "isolated_all_agents": _rate(sum(all(ag[c.id][str(i)]["isolated"] for i in ids) for c in at), len(at)),
            }
        missed[label] = {"agent": f.agent, "start": f.start, "stop": f.stop, "amplitude": list(f.amplitude),
                         "seen_by": seers, "by_factor": per_factor}
        first = [min(d for d in (ok[c.id]["agents"][str(i)]["detection_delay"] for i in ids) if d is not None)
                 for c in mine if any(ok[c.id]["agents"][str(i)]["alarm"] for i in ids)]
        det_delay[label] = {"network": _quantiles(first, len(mine)),
                            "per_agent": {str(i): _quantiles([ok[c.id]["agents"][str(i)]["detection_delay"] for c in mine
                                                              if ok[c.id]["agents"][str(i)]["alarm"]], len(mine))
                                          for i in seers}}
        all_iso = [max(ok[c.id]["agents"][str(i)]["isolation_delay"] for i in ids) for c in mine
                   if all(ok[c.id]["agents"][str(i)]["isolation_delay"] is not None for i in ids)]
        iso_delay[label] = {"all_agents": _quantiles(all_iso, len(mine)),
                            "per_agent": {str(i): _quantiles([ok[c.id]["agents"][str(i)]["isolation_delay"] for c in mine
                                                              if ok[c.id]["agents"][str(i)]["isolation_delay"] is not None],
                                                             len(mine)) for i in ids}}
        iso_share[label] = {str(i): _rate(sum(ok[c.id]["agents"][str(i)]["isolated"] for c in mine), len(mine))
                            for i in ids}
        for key in ("named_right", "named_nobody", "named_other"):
            vals = [ok[c.id]["agents"][str(i)][key] for c in mine for i in ids]
            iso_share[label][f"mean_{key}"] = round(float(np.mean(vals)), 10) if vals else None

    columns = [str(i) for i in ids] + ["nobody"]
    rows = ["no fault"] + [str(a) for a in sorted({f.agent for f in spec.faults})]
    counts = {r: {col: 0 for col in columns} for r in rows}
    for c in free + faulty:
        row = "no fault" if c.fault_index is None else str(spec.faults[c.fault_index].agent)
        for i in ids:
            d = ok[c.id]["agents"][str(i)]["decision"]
            counts[row]["nobody" if d is None else str(d)] += 1
    overall_iso = _rate(sum(ok[c.id]["agents"][str(i)]["isolated"] for c in faulty for i in ids),
                        len(faulty) * len(ids))
    return {
        "cases": {"total": len(cases), "fault_free": sum(c.fault_index is None for c in cases),
                  "with_fault": sum(c.fault_index is not None for c in cases), "ok": len(ok), "failed": len(failed)},
        "failed_cases": failed,
        "false_alarm": fa,
        "missed_detection": missed,
        "detection_delay": det_delay,
        "isolation_delay": iso_delay,
        "isolated": {"overall": overall_iso, "per_fault": iso_share, "rule": (
            f"isolation delay finite and the faulty agent named >= {ISOLATED_SHARE:.0%} of "
            "[start + isolation delay, stop)")},
        "confusion": {"rows": "true faulty agent ('no fault': fault-free cases, after t_skip)",
                      "columns": "agent named (the decision held longest in the episode)",
                      "counts": counts},
    }


# ---------------------------------------------------------------------------- the campaign

@dataclass
class CampaignResult:
    summary: dict                   # what campaign.json holds
    cases: list[Case]
    results: dict[str, dict]        # case id -> its summary
    out_dir: Path
    files: list[Path] = field(default_factory=list)


def _fingerprint(design: Design, engine: str, thresholds: dict[int, float]) -> str:
    key = {"spec": spec_to_dict(design.spec), "scenario": design.spec.scenario, "engine": engine,
           "thresholds": {str(i): repr(v) for i, v in thresholds.items()}}
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def parse_amplitudes(text: str, source: str = "--amplitudes") -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise CampaignError(source, "amplitudes", f"expected comma-separated numbers, got {text!r}") from None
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
        raise CampaignError(source, "amplitudes", f"factors must be finite and > 0, got {bad[0]!r}")
    if len({repr(v) for v in values}) != len(values):
        raise CampaignError(source, "amplitudes", "a factor is listed twice")
    return values


def _calibrate(design: Design, network_dir: Path, engine: str, seeds: int, executor: Executor) -> dict:
    from .isolation import calibrate
    from .workflow import calibration_seeds, fault_free_runs
    cal, _ = calibration_seeds(design.spec, seeds)
    models = [a.model for a in design.agents]
    if engine == "numpy":
        # The numpy reference reads no FMUs.
        jobs = [case_job(design, str(network_dir), engine, Case("calibration", None, None, 0, s), None) for s in cal]
        sups_runs = executor.map(_calibration_job, jobs, name="calibration")
        sups = {m.agent: max(r[m.agent] for r in sups_runs) for m in models}
    else:
        runs = fault_free_runs(design, network_dir, cal, engine=engine, executor=executor)
        sups = calibrate(runs, models, design.spec.evaluation.t_skip)
    margin = design.spec.evaluation.threshold_margin
    return {"thresholds": {i: margin * v for i, v in sups.items()}, "seeds": cal, "margin": margin}


def case_job(design: Design, network, engine: str, case: Case, thresholds) -> dict:
    """What a worker needs to run ``case`` (:func:`run_case`): small, picklable, no signals.
    ``network``: the FMU folder, or its :meth:`Executor.folder` handle."""
    spec = design.spec
    fault = None if case.fault_index is None else spec.faults[case.fault_index]
    job = {"engine": engine, "network_dir": network, "noise_seed": case.noise_seed,
           "stop_time": case_stop_time(spec, case), "thresholds": thresholds,
           "t_skip": spec.evaluation.t_skip, "tail": spec.evaluation.tail,
           "models": {a.model.agent: a.model.nz for a in design.agents},
           "fault": None if fault is None else scaled_fault(fault, case.factor, spec.agent(fault.agent).nf)}
    if engine == "numpy":
        # The reference simulates the spec's faults: give it only this case's, scaled.
        job["design_case"] = replace(design, spec=replace(spec, faults=() if fault is None else (job["fault"],)))
    else:
        job["parameters"] = case_parameters(design, case, thresholds)
        # Only what the metrics read: J, flags and decisions (the master then skips the other outputs).
        job["record"] = [(component_name(a.model.agent, "observer"), f"{v}[{m + 1}]")
                         for a in design.agents for v in ("J", "flag") for m in range(a.model.nz)] + \
                        [(component_name(a.model.agent, "observer"), "decision") for a in design.agents]
    return job


def run_campaign(spec: Spec, out_dir: str | Path, *, scenario: str = "actuator", seeds: int = 5,
                 amplitudes=(0.5, 1.0, 2.0), engine: str = "fmpy", workers: int | None = None,
                 scheduler: str | None = None, thresholds: dict[int, float] | None = None,
                 thresholds_source: str | None = None, design: Design | None = None, plots: bool = True,
                 progress: Callable[[int, int, int], None] | None = None,
                 log: Callable[[str], None] | None = None, executor: Executor | None = None) -> CampaignResult:
    """Run (or resume) a campaign in ``out_dir`` and write campaign.json, its plots and report.html.

    ``thresholds``: use these instead of calibrating (``thresholds_source`` says where from).
    ``design``: a design of ``spec`` for ``scenario`` already at hand (skips designing).
    ``progress(done, total, failed)`` after every case. Ctrl-C raises KeyboardInterrupt
    with the finished cases kept in ``out_dir/cases``.
    """
    if scenario not in SCENARIOS:
        raise CampaignError(spec.source, "scenario", f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    if engine not in ENGINES:
        raise CampaignError("--engine", "engine", f"unknown engine {engine!r}; expected one of {', '.join(ENGINES)}")
    if seeds < 1:
        raise CampaignError("--seeds", "seeds", f"need at least one seed, got {seeds}")
    if workers is not None and workers < 1:
        raise CampaignError("--workers", "workers", f"need at least one worker, got {workers}")
    amplitudes = check_amplitudes(amplitudes, finite=False)
    say = log or (lambda _m: None)
    out = Path(out_dir)
    if design is None:
        design = design_network(spec.for_scenario(scenario))
    elif design.spec.scenario != scenario:
        raise CampaignError(spec.source, "scenario", f"the design is for {design.spec.scenario!r}, not {scenario!r}")
    if not design.spec.faults:
        raise CampaignError(design.spec.source, "faults", f"scenario {scenario!r} has no faults to run")
    if thresholds is not None:
        missing = [i for i in design.spec.ids if i not in thresholds]
        if missing:
            raise CampaignError(thresholds_source or "thresholds", "thresholds", f"no threshold for agent {missing[0]}")
    from .build_fmus.builder import build_network
    # Absolute: workers (of a remote cluster too) need not share this process's working directory.
    network_dir = (Path(build_network(design, out / "fmus")) if engine != "numpy" else out / "fmus").resolve()
    cases = make_cases(design.spec, seeds, amplitudes)
    case_dir = out / "cases"
    case_dir.mkdir(parents=True, exist_ok=True)

    own_executor = executor is None
    ex = executor or Executor(workers=workers, scheduler=scheduler)
    try:
        network = ex.folder(network_dir) if engine != "numpy" else str(network_dir)
        if thresholds is None:
            cal_file = out / "calibration.json"
            cal = None
            if cal_file.exists():
                cal = json.loads(cal_file.read_text())
                if cal.get("engine") != engine or cal.get("calibration_seeds") != seeds \
                        or cal.get("spec") != _spec_key(design):
                    cal = None
            if cal is None:
                say(f"calibrating the thresholds on {seeds} fault-free runs")
                c = _calibrate(design, network_dir, engine, seeds, ex)
                cal = {"engine": engine, "calibration_seeds": seeds, "spec": _spec_key(design),
                       "seeds": c["seeds"], "margin": c["margin"],
                       "thresholds": {str(i): v for i, v in c["thresholds"].items()}}
                write_json(cal_file, cal)
            thresholds = {int(i): float(v) for i, v in cal["thresholds"].items()}
            thresholds_source = (f"calibrated: {cal['margin']:g} x sup of J over the fault-free seeds "
                                 f"{cal['seeds'][0]}..{cal['seeds'][-1]} after t_skip")
        fp = _fingerprint(design, engine, thresholds)
        results: dict[str, dict] = {}
        for c in cases:
            path = case_dir / f"{c.id}.json"
            if path.exists():
                rec = json.loads(path.read_text())
                if rec.get("fingerprint") != fp:
                    raise CampaignError(out, "cases", f"{path.name} belongs to a campaign with other settings "
                                        "(spec, scenario, engine or thresholds); use another --out")
                results[c.id] = rec["result"]
        todo = [c for c in cases if c.id not in results]
        say(f"{len(cases)} cases: {len(cases) - len(todo)} already in {case_dir}, {len(todo)} to run")
        failed = [sum(r["status"] != "ok" for r in results.values())]

        def keep(n: int, result: dict) -> None:
            c = todo[n]
            results[c.id] = result
            failed[0] += result["status"] != "ok"
            write_json(case_dir / f"{c.id}.json", {"case": c.id, "fingerprint": fp, "noise_seed": c.noise_seed,
                                                  "result": result})

        done0 = len(cases) - len(todo)
        ex.map(run_case, [case_job(design, network, engine, c, thresholds) for c in todo], name="case",
               on_result=keep,
               progress=(lambda d, _t: progress(done0 + d, len(cases), failed[0])) if progress else None)
    except KeyboardInterrupt:
        raise KeyboardInterrupt(f"{len(results)} of {len(cases)} cases are in {case_dir}; "
                                "run the same command again to finish") from None
    finally:
        if own_executor:
            ex.close()

    summary = {"format": CAMPAIGN_FORMAT, "spec": design.spec.name, "scenario": scenario, "engine": engine,
               "seeds": seeds, "amplitude_factors": [a if math.isfinite(a) else repr(a) for a in amplitudes],
               "thresholds": {str(i): thresholds[i] for i in design.spec.ids}, "thresholds_from": thresholds_source,
               "t_skip": design.spec.evaluation.t_skip, "tail": design.spec.evaluation.tail,
               **aggregate(design, cases, results)}
    files = [write_json(out / "campaign.json", summary)]
    if plots:
        from .campaign_plots import plot_campaign
        files += plot_campaign(summary, out)
    # Without plots, figures left in the folder by an earlier campaign are not this one's: none on the page.
    files.append(write_campaign_page(out / PAGE, summary, out if plots else None))
    return CampaignResult(summary, cases, results, out, files)


def _spec_key(design: Design) -> str:
    return hashlib.sha256(json.dumps(spec_to_dict(design.spec), sort_keys=True, default=repr).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------- tables

def _pct(r: dict) -> str:
    if r["rate"] is None:
        return "-"
    lo, hi = r["ci95"]
    return f"{100 * r['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] ({r['count']}/{r['of']})"


def format_tables(summary: dict) -> str:
    """campaign.json as plain-text tables."""
    lines = []
    c = summary["cases"]
    lines.append(f"campaign: scenario {summary['scenario']}, engine {summary['engine']}, {c['total']} cases "
                 f"({c['fault_free']} fault-free, {c['with_fault']} with a fault), {c['ok']} ran, {c['failed']} failed")
    lines.append("thresholds " + ", ".join(f"agent {i}: {v:.4g}" for i, v in summary["thresholds"].items())
                 + f" ({summary['thresholds_from']})")
    for f in summary["failed_cases"]:
        lines.append(f"  failed: {f['case']}: {f['reason']}")
    fa = summary["false_alarm"]
    lines.append("\nfalse alarms (fault-free runs, after t_skip; 95% Clopper-Pearson interval)")
    lines.append(f"  overall: {_pct(fa['overall'])}")
    for i, r in fa["per_agent"].items():
        lines.append(f"  agent {i}: {_pct(r)}")
    lines.append("\nmissed detections (no agent flags during the fault or its tail) by amplitude factor")
    for label, m in summary["missed_detection"].items():
        for a, r in m["by_factor"].items():
            lines.append(f"  {label} (agent {m['agent']}) x{a}: missed {_pct(r['network'])}; "
                         f"all agents isolated {_pct(r['isolated_all_agents'])}")
    lines.append("\ndelays [s] (p10 / p50 / p90 / max; n with a delay, never)")

    def q(d):
        return "-" if d["n"] == 0 else f"{d['p10']:.2f} / {d['p50']:.2f} / {d['p90']:.2f} / {d['max']:.2f} (n={d['n']}, never {d['never']})"
    for label in summary["detection_delay"]:
        lines.append(f"  {label} detection (first agent): {q(summary['detection_delay'][label]['network'])}")
        lines.append(f"  {label} isolation (all agents):  {q(summary['isolation_delay'][label]['all_agents'])}")
    iso = summary["isolated"]
    lines.append(f"\nisolated ({iso['rule']}): {_pct(iso['overall'])} of (case, agent) pairs")
    conf = summary["confusion"]["counts"]
    cols = list(next(iter(conf.values())).keys())
    lines.append("\nconfusion: true faulty agent (rows) x agent named (columns), (case, agent) pairs")
    lines.append(f"  {'':>9} " + " ".join(f"{col:>7}" for col in cols))
    for row, cells in conf.items():
        lines.append(f"  {row:>9} " + " ".join(f"{cells[col]:>7}" for col in cols))
    return "\n".join(lines)


__all__ = ["Case", "CampaignResult", "CampaignError", "run_campaign", "make_cases", "case_seed", "case_job",
           "run_case", "case_metrics",
           "isolated", "aggregate", "clopper_pearson", "format_tables", "parse_amplitudes", "ENGINES"]
