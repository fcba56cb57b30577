"""Campaigns: the detector's statistics over many co-simulations.

Cases are every fault of the scenario x every amplitude factor (relative to the
spec's amplitude) x K noise seeds, plus K fault-free runs. In a fault case only
that fault is on (the other pulses have amplitude 0) and the run stops at the
fault's end plus the tail; a fault-free case runs the spec's whole stop time.
Thresholds are calibrated once by masfdi.calibration, on the seeds and by the
rule ``masfdi run`` uses (so a campaign measures the thresholds ``run`` would
set), or read from a report. Each case is scored by masfdi.isolation's
episode metrics, the report's own. Each case's noise seed derives from the case itself (the spec's seed,
the fault and the seed index; the same for every amplitude of a fault, so the
amplitude curves compare like with like), never from the scheduling order.

Every finished case is written at once to ``DIR/cases/<case>.json``; a campaign
restarted with the same arguments reads those back and runs only the others,
so an interrupted campaign finishes with the same ``campaign.json`` as an
uninterrupted one. The cases run through :class:`masfdi.executor.Executor`, one job per case, or, on the
batched engine (the default), one job per chunk of cases (masfdi.campaign_batch).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .calibration import calibrate
from .design import Design, design_network, require_scenario
from .engines import check_engine, cosimulate
from .errors import CampaignError, CosimError, NetworkError, interruption, shown, signal_of
from .executor import Executor, check_scheduler, local_folder
from .isolation import ISOLATION_RULE, agent_episode, in_reach, output_rows
from .thresholds import clopper_pearson as exact_interval
from .files import OutputFolders, check_output_folder, write_json
from .report_html import PAGE, write_campaign_page
from .network import component_name, element, grid_problem, run_parameters, signal_key
from .runtime import first_step
from .spec import MAX_MAGNITUDE, SCENARIOS, Fault, Spec, purpose_warnings, spec_to_dict

ENGINES = ("batch", "fmpy", "numpy", "libcosim")
CAMPAIGN_FORMAT = "masfdi-campaign/2"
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
    amplitudes = {}
    if case.fault_index is not None:
        f = spec.faults[case.fault_index]
        amplitudes[case.fault_index] = scaled_fault(f, case.factor, spec.agent(f.agent).nf).vector(spec.agent(f.agent).nf)
    return run_parameters(design, seed=case.noise_seed, thresholds=thresholds, fault_amplitudes=amplitudes)


def case_stop_time(spec: Spec, case: Case) -> float:
    if case.fault_index is None:
        return spec.simulation.stop_time
    f = spec.faults[case.fault_index]
    end, h = f.stop + spec.evaluation.tail, spec.simulation.step
    if grid_problem(end, h):  # every engine runs whole steps: the first one at or after the fault's end + tail
        end = first_step(end, h) * h
    return min(spec.simulation.stop_time, end)


# ---------------------------------------------------------------------------- per-case metrics

def _held_longest(named: np.ndarray) -> int | None:
    values, counts = np.unique(named[named > 0], return_counts=True)
    return int(values[np.argmax(counts)]) if values.size else None


def case_metrics(t: np.ndarray, h: float, alarms: dict[int, np.ndarray], named: dict[int, np.ndarray],
                 fault: Fault | None, t_skip: float, tail: float, reach: dict[int, bool] | None = None) -> dict:
    """What a case contributes to the statistics, per agent, from its flags and decisions.

    ``alarms[i][k]``: any flag of agent i in row k; ``named[i][k]``: the agent i names (0: nobody).
    Fault-free: any alarm / the agent named longest in the rows after t_skip. With a fault: the
    report's episode metrics (masfdi.isolation.agent_episode); ``reach[i]``: whether agent i can
    name the faulty agent at all (masfdi.isolation.in_reach).
    """
    out = {}
    for i in alarms:
        a, d = alarms[i], named[i].astype(int)
        if fault is None:
            keep = output_rows(t, h, t_skip)
            out[str(i)] = {"alarm": bool(a[keep].any()), "decision": _held_longest(d[keep])}
            continue
        m = agent_episode(t, h, d, a, fault, tail, reachable=True if reach is None else reach[i])
        out[str(i)] = {
            "alarm": m.alarm,
            "detection_delay": m.detection_delay,
            "decision": m.most_named,
            "isolation_delay": m.isolation_delay,
            "named_right": round(m.named_faulty, 10),
            "named_nobody": round(m.named_nobody, 10),
            "named_other": round(m.named_other, 10),
            "verdict": m.verdict,
            "isolated": m.isolated,
        }
    return out


# ---------------------------------------------------------------------------- the job a worker runs

def run_case(job: dict) -> dict:
    """One case, in a worker: co-simulate and return its small summary (never the signals).

    A failed co-simulation is a result too: ``{"status": "failed", "reason": ...}``.
    """
    models = job["models"]   # agent -> (nz,)
    where = {"design": job["design"]} if job["engine"] == "numpy" else {"network_dir": local_folder(job["network_dir"])}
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
    models = {a.model.agent: a.model for a in design.agents}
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
        reach = [i for i in ids if in_reach(models, i, f.agent)]   # agents that can name it (Algorithm 1)
        unreachable = [i for i in ids if i not in reach]
        per_factor = {}
        for a in factors:
            at = [c for c in mine if c.factor == a]
            ag = {c.id: ok[c.id]["agents"] for c in at}
            per_factor[repr(a)] = {
                "network": _rate(sum(not any(ag[c.id][str(i)]["alarm"] for i in ids) for c in at), len(at)),
                "per_agent": {str(i): _rate(sum(not ag[c.id][str(i)]["alarm"] for c in at), len(at)) for i in seers},
                "isolated_all_agents": _rate(sum(all(ag[c.id][str(i)]["isolated"] for i in reach) for c in at), len(at)),
            }
        missed[label] = {"agent": f.agent, "start": f.start, "stop": f.stop, "amplitude": list(f.amplitude),
                         "seen_by": seers, "in_reach": reach, "by_factor": per_factor}
        first = [min(d for d in (ok[c.id]["agents"][str(i)]["detection_delay"] for i in ids) if d is not None)
                 for c in mine if any(ok[c.id]["agents"][str(i)]["alarm"] for i in ids)]
        det_delay[label] = {"network": _quantiles(first, len(mine)),
                            "per_agent": {str(i): _quantiles([ok[c.id]["agents"][str(i)]["detection_delay"] for c in mine
                                                              if ok[c.id]["agents"][str(i)]["alarm"]], len(mine))
                                          for i in seers}}
        all_iso = [max(ok[c.id]["agents"][str(i)]["isolation_delay"] for i in reach) for c in mine
                   if reach and all(ok[c.id]["agents"][str(i)]["isolation_delay"] is not None for i in reach)]
        iso_delay[label] = {"all_agents": _quantiles(all_iso, len(mine)),
                            "per_agent": {str(i): _quantiles([ok[c.id]["agents"][str(i)]["isolation_delay"] for c in mine
                                                              if ok[c.id]["agents"][str(i)]["isolation_delay"] is not None],
                                                             len(mine)) for i in ids}}
        iso_share[label] = {str(i): _rate(sum(ok[c.id]["agents"][str(i)]["isolated"] for c in mine), len(mine))
                            for i in reach}
        # Out of reach, naming nobody for the whole fault is the right answer; count who did.
        iso_share[label]["out_of_reach_named_nobody"] = {
            str(i): _rate(sum(ok[c.id]["agents"][str(i)]["named_nobody"] == 1.0 for c in mine), len(mine))
            for i in unreachable}
        for key in ("named_right", "named_nobody", "named_other"):
            vals = [ok[c.id]["agents"][str(i)][key] for c in mine for i in reach]
            iso_share[label][f"mean_{key}"] = round(float(np.mean(vals)), 10) if vals else None

    columns = [str(i) for i in ids] + ["nobody"]
    rows = ["no fault"] + [str(a) for a in sorted({f.agent for f in spec.faults})]
    counts = {r: {col: 0 for col in columns} for r in rows}
    for c in free + faulty:
        row = "no fault" if c.fault_index is None else str(spec.faults[c.fault_index].agent)
        for i in ids:
            d = ok[c.id]["agents"][str(i)]["decision"]
            counts[row]["nobody" if d is None else str(d)] += 1
    reachable = {n: [i for i in ids if in_reach(models, i, f.agent)] for n, f in enumerate(spec.faults)}
    overall_iso = _rate(sum(ok[c.id]["agents"][str(i)]["isolated"] for c in faulty for i in reachable[c.fault_index]),
                        sum(len(reachable[c.fault_index]) for c in faulty))
    return {
        "cases": {"total": len(cases), "fault_free": sum(c.fault_index is None for c in cases),
                  "with_fault": sum(c.fault_index is not None for c in cases), "ok": len(ok), "failed": len(failed)},
        "failed_cases": failed,
        "false_alarm": fa,
        "missed_detection": missed,
        "detection_delay": det_delay,
        "isolation_delay": iso_delay,
        "isolated": {"overall": overall_iso, "per_fault": iso_share,
                     "counts": "(case, agent) pairs of the agents in reach of the fault", "rule": ISOLATION_RULE},
        "confusion": {"rows": "true faulty agent ('no fault': fault-free cases, after t_skip)",
                      "columns": "agent named (the decision held longest in the fault interval)",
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


def _plant_fmus(design: Design) -> dict[str, str]:
    """The content of every plant FMU of the user's (a rebuilt FMU at the same path is another campaign)."""
    return {str(a.id): hashlib.sha256(Path(a.plant.fmu).read_bytes()).hexdigest() for a in design.spec.agents
            if a.plant is not None}


def _fingerprint(design: Design, engine: str, thresholds: dict[int, float], backend: str = "pythonfmu") -> str:
    key = {"format": CAMPAIGN_FORMAT, "spec": spec_to_dict(design.spec), "scenario": design.spec.scenario, "engine": engine,
           "backend": backend, "thresholds": {str(i): repr(v) for i, v in thresholds.items()}}
    if design.spec.external:
        key["plant_fmus"] = _plant_fmus(design)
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
           "design": design if engine == "numpy" else None}
    return job


def run_campaign(spec: Spec, out_dir: str | Path, *, scenario: str = "actuator", seeds: int = 5,
                 amplitudes=(0.5, 1.0, 2.0), engine: str | None = None, backend: str = "pythonfmu",
                 workers: int | None = None,
                 scheduler: str | None = None, thresholds: dict[int, float] | None = None,
                 thresholds_source: str | None = None, design: Design | None = None, plots: bool = True,
                 progress: Callable[[int, int, int], None] | None = None,
                 log: Callable[[str], None] | None = None, executor: Executor | None = None) -> CampaignResult:
    """Run (or resume) a campaign in ``out_dir`` and write campaign.json, its plots and report.html.

    ``engine``: batch (many runs at once in process, :mod:`masfdi.campaign_batch`; the default unless
    agents run on plant FMUs of the user's, then fmpy), numpy (the per-run
    reference), or an FMU engine (fmpy, libcosim) on FMUs of ``backend`` (pythonfmu or native).
    ``thresholds``: use these instead of calibrating (``thresholds_source`` says where from).
    ``design``: a design of ``spec`` for ``scenario`` already at hand (skips designing).
    ``progress(done, total, failed)`` after every case. Ctrl-C raises KeyboardInterrupt
    with the finished cases kept in ``out_dir/cases``.
    """
    if scenario not in SCENARIOS:
        raise CampaignError(spec.source, "scenario", f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    if engine is None:  # the batched engine where it can run the network: it simulates the spec's matrices
        engine = "fmpy" if (design.spec if design is not None else spec).external else "batch"
    fmus = check_engine(engine, allowed=ENGINES).needs_fmus
    from .build_fmus.builder import BACKENDS
    if backend not in BACKENDS:
        raise CampaignError("--backend", "backend", f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if backend != "pythonfmu" and not fmus:
        raise CampaignError("--backend", "backend", f"the {engine} engine builds no FMUs; --backend {backend} "
                            "needs an FMU engine (fmpy or libcosim)")
    if seeds < 1:
        raise CampaignError("--seeds", "seeds", f"need at least one seed, got {seeds}")
    if workers is not None and workers < 1:
        raise CampaignError("--workers", "workers", f"need at least one worker, got {workers}")
    check_scheduler(scheduler)
    amplitudes = check_amplitudes(amplitudes, finite=False)
    say = log or (lambda _m: None)
    out = check_output_folder(out_dir, "--out")
    from .workflow import check_engines, check_plants
    from .plants.mapping import resolve_plants
    scenario_spec = design.spec if design is not None else spec.for_scenario(scenario)
    check_engines(scenario_spec, resolve_plants(scenario_spec), engine=engine)
    largest = max((abs(a) for f in scenario_spec.faults for a in f.amplitude), default=0.0)
    too_big = [a for a in amplitudes if math.isfinite(a) and largest * a > MAX_MAGNITUDE]
    if too_big:
        raise CampaignError("--amplitudes", "amplitudes", f"factor {too_big[0]:g} makes a fault of amplitude "
                            f"{largest * too_big[0]:.3g} (the spec's largest is {largest:g}); fault amplitudes must be "
                            f"at most {MAX_MAGNITUDE:g} (larger values overflow the residual evaluation)")
    plants, checks = check_plants(scenario_spec, say)  # a plant its design model does not describe: refused here
    design = design_network(spec.for_scenario(scenario)) if design is None \
        else require_scenario(design, scenario, spec.source)
    if not design.spec.faults:
        raise CampaignError(design.spec.source, "faults", f"scenario {scenario!r} has no faults to run")
    if engine == "batch":
        from .batch import unsupported
        why = unsupported(design)
        if why:
            raise CampaignError("--engine", "engine", f"batch: {why}; use --engine numpy or fmpy")
    if thresholds is not None:
        missing = [i for i in design.spec.ids if i not in thresholds]
        if missing:
            raise CampaignError(thresholds_source or "thresholds", "thresholds", f"no threshold for agent {missing[0]}")
    from .build_fmus.builder import build_network
    cases = make_cases(design.spec, seeds, amplitudes)
    case_dir = out / "cases"
    cal_file = out / "calibration.json"
    cal = _previous_calibration(cal_file) if thresholds is None else None
    # Until the finished cases are known to belong to this campaign, a refusal leaves the folder as it was.
    folder = OutputFolders([(out, ("fmus",) + (("calibration.json",) if thresholds is None else ()))])
    results: dict[str, dict] = {}
    folder.__enter__()
    own_executor = executor is None
    try:
        # Absolute: workers (of a remote cluster too) need not share this process's working directory.
        network_dir = (Path(build_network(design, out / "fmus", backend=backend, plants=plants)) if fmus
                       else out / "fmus").resolve()
        ex = executor or Executor(workers=workers, scheduler=scheduler)
        if ex.scheduler is not None:
            ex.client   # a scheduler that does not answer refuses the campaign before any run, the folder as it was
    except BaseException as exc:
        folder.__exit__(type(exc), exc, exc.__traceback__)
        raise
    try:
        network = ex.folder(network_dir) if fmus else str(network_dir)
        if thresholds is None:
            if cal is not None:
                if cal.get("engine") != engine or cal.get("calibration_seeds") != seeds \
                        or cal.get("spec") != _spec_key(design) or "described" not in cal \
                        or cal.get("backend", "pythonfmu") != backend:
                    cal = None
            if cal is None:
                say(f"calibrating the thresholds on {seeds} fault-free runs")
                c = calibrate(design, seeds, engine=engine, network_dir=network_dir, executor=ex)
                cal = {"engine": engine, **({"backend": backend} if backend != "pythonfmu" else {}),
                       "calibration_seeds": seeds, "spec": _spec_key(design),
                       "seeds": c.seeds, "described": c.describe(design.spec),
                       "thresholds": {str(i): v for i, v in c.thresholds.items()}}
            write_json(cal_file, cal)   # the previous one, when it still holds, is aside until the cases check
            thresholds = {int(i): float(v) for i, v in cal["thresholds"].items()}
            thresholds_source = cal["described"]
        fp = _fingerprint(design, engine, thresholds, backend)
        for c in cases:
            path = case_dir / f"{c.id}.json"
            if path.exists():
                rec = json.loads(path.read_text())
                if rec.get("fingerprint") != fp:
                    raise CampaignError(out, "cases", f"{path.name} belongs to a campaign with other settings "
                                        "(spec, scenario, engine or thresholds); use another --out")
                results[c.id] = rec["result"]
        folder.commit()
        case_dir.mkdir(parents=True, exist_ok=True)
        todo = [c for c in cases if c.id not in results]
        say(f"{len(cases)} cases: {len(cases) - len(todo)} already in {case_dir}, {len(todo)} to run")
        failed = [sum(r["status"] != "ok" for r in results.values())]

        def keep(c: Case, result: dict) -> None:
            results[c.id] = result
            failed[0] += result["status"] != "ok"
            write_json(case_dir / f"{c.id}.json", {"case": c.id, "fingerprint": fp, "noise_seed": c.noise_seed,
                                                  "result": result})

        done0 = len(cases) - len(todo)
        if engine == "batch":
            from .campaign_batch import case_chunks, chunk_job, run_chunk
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
    except KeyboardInterrupt as exc:
        folder.__exit__(type(exc), exc, exc.__traceback__)
        raise interruption(signal_of(exc), f"{len(results)} of {len(cases)} cases are in {case_dir}; "
                           "run the same command again to finish") from None
    except BaseException as exc:
        folder.__exit__(type(exc), exc, exc.__traceback__)   # a refusal puts the previous FMUs back
        raise
    finally:
        if own_executor:
            ex.close()

    summary = {"format": CAMPAIGN_FORMAT, "spec": design.spec.name, "scenario": scenario, "engine": engine,
               "spec_warnings": purpose_warnings(design.spec, one_run=False),
               **({"backend": backend} if backend != "pythonfmu" else {}),
               "seeds": seeds, "amplitude_factors": [a if math.isfinite(a) else repr(a) for a in amplitudes],
               "thresholds": {str(i): thresholds[i] for i in design.spec.ids}, "thresholds_from": thresholds_source,
               "t_skip": design.spec.evaluation.t_skip, "tail": design.spec.evaluation.tail,
               **aggregate(design, cases, results)}
    if plants:
        summary["external_plants"] = {str(i): {"fmu": str(p.path), "fmi": f"{p.fmi}.0"} for i, p in sorted(plants.items())}
        summary["plant_check"] = {str(i): c.to_json() for i, c in sorted(checks.items())}
    files = [write_json(out / "campaign.json", summary)]
    if plots:
        from .campaign_plots import plot_campaign
        files += plot_campaign(summary, out)
    # Without plots, figures left in the folder by an earlier campaign are not this one's: none on the page.
    files.append(write_campaign_page(out / PAGE, summary, out if plots else None))
    return CampaignResult(summary, cases, results, out, files)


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
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=repr).encode()).hexdigest()[:16]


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
    engine = summary["engine"] + (f" ({summary['backend']} FMUs)" if "backend" in summary else "")
    lines.append(f"campaign: scenario {summary['scenario']}, engine {engine}, {c['total']} cases "
                 f"({c['fault_free']} fault-free, {c['with_fault']} with a fault), {c['ok']} ran, {c['failed']} failed")
    lines.append("thresholds " + ", ".join(f"agent {i}: {v:.4g}" for i, v in summary["thresholds"].items())
                 + f" ({summary['thresholds_from']})")
    for w in summary.get("spec_warnings", []):
        lines.append(f"  WARNING: {w}")
    for f in summary["failed_cases"]:
        lines.append(f"  failed: {f['case']}: {f['reason']}")
    for i, p in summary.get("external_plants", {}).items():
        c = summary["plant_check"][i]
        lines.append(f"agent {i} runs on the plant FMU {Path(p['fmu']).name} (FMI {p['fmi']}): plant check {c['verdict']}, "
                     f"largest relative mismatch {c['largest_mismatch']:.3g} against the design model")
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
           "aggregate", "clopper_pearson", "format_tables", "parse_amplitudes", "ENGINES"]
