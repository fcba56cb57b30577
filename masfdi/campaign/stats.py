"""A campaign's statistics from its per-case summaries (rates with exact intervals, delay quantiles,
the isolation confusion) and their plain-text tables."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from masfdi.campaign.cases import Case
from masfdi.design.synthesis import Design
from masfdi.evaluation.isolation import ISOLATION_RULE, in_reach
from masfdi.evaluation.thresholds import clopper_pearson as exact_interval


CONFIDENCE = 0.95


# ---------------------------------------------------------------------------- statistics

def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> list[float] | None:
    """The exact binomial interval of :func:`masfdi.evaluation.thresholds.clopper_pearson`, as JSON (None for no trials)."""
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
