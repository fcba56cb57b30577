"""A campaign's cases on the batched engine (:mod:`masfdi.engines.batch`): chunks of cases, one job per chunk.

The cases of one fault (and the fault-free ones) are cut into chunks of at most
:data:`masfdi.engines.batch.CHUNK` in case order, a fixed function of the case list: a campaign run
again, or resumed with some cases on disk, forms the same chunks (a chunk with a missing case
runs whole and only its missing cases are written), so its results are bit-identical whatever
the number of workers. A worker runs one chunk as one batch and returns each case's summary,
computed from the rebuilt flags and decisions by the same :func:`masfdi.campaign.cases.case_metrics`
as for the other engines.
"""
from __future__ import annotations

from masfdi.engines import batch
from masfdi.engines.batch import Run, chunks, simulate_batch
from masfdi.campaign.cases import Case, case_metrics, case_stop_time, scaled_fault
from masfdi.design.synthesis import Design
from masfdi.evaluation.isolation import in_reach


def case_chunks(cases: list[Case], size: int | None = None) -> list[list[Case]]:
    """The cases of each fault (and the fault-free ones), in case order, cut into chunks of at most ``size``
    (default :data:`masfdi.engines.batch.CHUNK`)."""
    size = size or batch.CHUNK
    groups: dict = {}
    for c in cases:
        groups.setdefault(c.fault_index, []).append(c)
    return [part for group in groups.values() for part in chunks(group, size)]


def chunk_job(design: Design, cases: list[Case], thresholds: dict[int, float] | None) -> dict:
    spec = design.spec
    runs = []
    for c in cases:
        fault = None if c.fault_index is None else spec.faults[c.fault_index]
        scaled = () if fault is None else (scaled_fault(fault, c.factor, spec.agent(fault.agent).nf),)
        runs.append(Run(c.noise_seed, scaled, case_stop_time(spec, c)))
    return {"design": design, "runs": runs, "thresholds": thresholds}


def run_chunk(job: dict) -> list[dict]:
    """A chunk's cases in a worker, as :func:`masfdi.campaign.runner.run_case` summarises one case."""
    design, runs = job["design"], job["runs"]
    spec = design.spec
    ev = spec.evaluation
    models = {a.model.agent: a.model for a in design.agents}
    res = simulate_batch(design, runs, thresholds=job["thresholds"])
    out = []
    for n, run in enumerate(runs):
        reason = res.failure(n)
        if reason is not None:
            out.append({"status": "failed", "reason": reason})
            continue
        alarms = {i: res.alarms(n, i) for i in models}
        named = {i: res.decisions(n, i) for i in models}
        fault = run.faults[0] if run.faults else None
        reach = None if fault is None else {i: in_reach(models, i, fault.agent) for i in models}
        out.append({"status": "ok", "agents": case_metrics(res.time(n), spec.simulation.step, alarms, named, fault,
                                                           ev.t_skip, ev.tail, reach)})
    return out


__all__ = ["case_chunks", "chunk_job", "run_chunk"]
