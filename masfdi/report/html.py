"""report.html: one self-contained page per run (from report.json's content) and per campaign (from
campaign.json's), with the figures embedded as base64 PNG, the verdict first.

Standard library only (html.escape, base64): the page is a function of the dicts and the figure
files, so it can be redrawn from a finished run's folder (:func:`write_run_page` with the
report.json and the PNG files next to it). The console summary of ``masfdi run`` reads the same
:func:`verdict`, so the page and the terminal say the same thing.
"""
from __future__ import annotations

import base64
import html
import math
from pathlib import Path

from masfdi.files import atomic_write
from masfdi.model.decision_rules import rule_label

PAGE = "report.html"

# Figure files of a run and of a campaign, in page order, with what each shows.
RUN_FIGURES = {
    "residual_evaluation": "J_r,i(t) of every agent against its threshold J_th,i; the faults shaded and labelled "
                           "(the paper's Figs. 3 and 4).",
    "decisions": "Whom every agent names faulty over time (Algorithm 1, after the confirmation time).",
    "estimation_errors": "Estimation errors x_Ni − x̂_Ni (the paper's Fig. 2).",
    "topology": "The communication graph, with each neighbour's block order in the residual (Fig. 1, which the "
                "paper lacks).",
}
CAMPAIGN_FIGURES = {
    "missed_detection": "Missed-detection rate against the amplitude factor, one line per fault, with 95 % "
                        "Clopper–Pearson intervals.",
    "delays": "Detection (first agent) and isolation (every agent) delays per fault: p10–p90, median, max.",
    "confusion": "Isolation confusion matrix: the true faulty agent against the agent named, (case, agent) pairs.",
}

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; margin: 0;
       color: #1d2430; background: #f6f7f9; line-height: 1.45; }
main { max-width: 1100px; margin: 0 auto; padding: 1.2em 1.6em 3em; background: #fff; }
h1 { font-size: 1.55em; margin: 0.3em 0 0.2em; }
h2 { font-size: 1.3em; margin-top: 2em; border-bottom: 2px solid #d7dbe2; padding-bottom: 0.2em; }
h3 { font-size: 1.08em; margin: 1.5em 0 0.4em; }
p.sub { color: #5a6372; margin-top: 0; }
.verdict { border-radius: 6px; padding: 0.8em 1.1em; margin: 1em 0; border-left: 6px solid; }
.verdict.good { background: #eaf6ec; border-color: #2e8540; }
.verdict.bad { background: #fbeaea; border-color: #c0392b; }
.verdict p.head { font-size: 1.18em; font-weight: 600; margin: 0.1em 0 0.4em; }
.verdict ul { margin: 0.3em 0 0.2em 1.1em; padding: 0; }
table { border-collapse: collapse; margin: 0.5em 0 0.8em; font-size: 0.9em; }
th, td { border: 1px solid #d7dbe2; padding: 0.25em 0.6em; text-align: right; vertical-align: top; }
th { background: #eef1f5; font-weight: 600; }
td.l, th.l { text-align: left; }
td.mono, span.mono { font-family: "DejaVu Sans Mono", Menlo, Consolas, monospace; white-space: nowrap; }
td.no { color: #b3261e; font-weight: 600; }
td.yes { color: #1e6b30; }
td.far { color: #5a6372; }
mark { background: #ffd9a8; color: inherit; padding: 0 1px; }
.warn { color: #8a4b00; }
figure { margin: 1em 0 1.6em; }
figure img { max-width: 100%; border: 1px solid #e3e6eb; }
figcaption { color: #5a6372; font-size: 0.9em; margin-top: 0.2em; }
ul.why { font-size: 0.9em; margin-top: 0.2em; }
nav { font-size: 0.92em; }
nav a { margin-right: 1em; }
"""


# ---------------------------------------------------------------------------- formatting

def esc(x) -> str:
    return html.escape(str(x), quote=True)


def num(x, digits: int = 4) -> str:
    """A number as the page shows it: ``digits`` significant digits; None (JSON's infinity) as inf."""
    if x is None:
        return "inf"
    if isinstance(x, float) and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.{digits}g}"


def pct(x) -> str:
    return "–" if x is None else f"{100 * x:.0f} %"


def seconds(x) -> str:
    return "never" if x is None else f"{x:.2f} s"


def _cell(text, cls: str = "") -> str:
    return f'<td class="{cls}">{text}</td>' if cls else f"<td>{text}</td>"


def _table(table_id: str, head: list[str], rows: list[list[str]], left: int = 1) -> str:
    """A table whose cells are given as HTML (already escaped); the first ``left`` columns align left."""
    cols = "".join(f'<th class="l">{esc(h)}</th>' if k < left else f"<th>{esc(h)}</th>" for k, h in enumerate(head))
    body = "".join(f"<tr>{''.join(rows_k)}</tr>" for rows_k in rows)
    return f'<table id="{esc(table_id)}"><thead><tr>{cols}</tr></thead><tbody>{body}</tbody></table>'


def _blocks(pattern: list[list[int]], against: list[list[int]] | None = None) -> str:
    """Blocks of a pattern in neighbour order, one digit per channel; digits unlike ``against`` marked."""
    out = []
    for b, block in enumerate(pattern):
        digits = []
        for k, v in enumerate(block):
            differs = against is not None and against[b][k] != v
            digits.append(f"<mark>{v}</mark>" if differs else str(v))
        out.append("".join(digits))
    return " ".join(out)


def _episode_name(ep: dict) -> str:
    return f"f{ep['fault_agent']} on [{ep['start']:g}, {ep['stop']:g}) s"


# ---------------------------------------------------------------------------- the verdict

def pairs(report: dict) -> dict:
    """report.json's ``pairs``; a report written before the out-of-reach verdict has every pair in reach."""
    if "pairs" in report:
        return report["pairs"]
    total = sum(len(ep["isolated"]) for ep in report["episodes"])
    return {"total": total, "in_reach": total, "isolated": sum(v for ep in report["episodes"] for v in ep["isolated"].values()),
            "out_of_reach": 0, "out_of_reach_named_someone": 0}


def agent_verdict(ep: dict, agent: str) -> str:
    """One agent's verdict in one episode: "isolated", "not isolated" or "out of reach"."""
    if "verdict" in ep:
        return ep["verdict"][agent]
    return "isolated" if ep["isolated"][agent] else "not isolated"


def verdict(report: dict) -> dict:
    """What a scenario's report says first: the isolation count, the false alarms, the warnings.

    ``missed`` says which pairs in reach did not isolate; ``warnings`` are the other lines a reader must
    not miss: listed amplitudes outside a certified pattern or decision range, validation counts outside
    the predicted interval, pairs out of reach that named someone anyway, the plant check's warnings.
    """
    p = pairs(report)
    cal = report["threshold_calibration"]
    n_val = len(report["calibration"]["validation_seeds"])
    fa_runs = sum(c["validation_runs_with_alarm"] for c in cal.values())
    warnings = list(report.get("spec_warnings", []))
    warnings += (report.get("isolation_ranges") or {}).get("warnings", [])
    warnings += (report.get("decision_ranges") or {}).get("warnings", [])
    for i, c in (report.get("plant_check") or {}).items():
        warnings += [f"agent {i}'s plant FMU {Path(c['fmu']).name}: {w}" for w in c["warnings"]]
    for i, c in cal.items():
        if c.get("measured_inside_predicted_count_interval") is False:
            lo, hi = c["predicted_validation_count_interval"]
            warnings.append(f"agent {i}: false alarms in {c['validation_runs_with_alarm']} of {c['validation_runs']} "
                            f"validation runs, outside the predicted {lo} to {hi} "
                            f"({100 * c['predicted_validation_count_level']:.0f} %)")
    by_start = {(ep["fault_agent"], ep["start"]): ep for ep in report["episodes"]}
    for far in report.get("out_of_reach", []):
        if not far["named_nobody"]:
            warnings.append(f"agent {far['agent']} cannot tell who is faulty in episode "
                            f"{_episode_name(by_start[(far['fault_agent'], far['start'])])} but named another agent "
                            f"{pct(far['named_other_share'])} of the time")
    missed = [f"NOT isolated: agent {m['agent']} in episode {_episode_name(by_start[(m['fault_agent'], m['start'])])} "
              f"(named nobody {pct(m['named_nobody_share'])}, another agent {pct(m['named_other_share'])}, "
              f"agent {m['fault_agent']} {pct(m['named_faulty_share'])} of the time)" for m in report["not_isolated"]]
    outside = report["outside_episodes"]
    return {
        "scenario": report["scenario"],
        "missed": missed,
        "all_isolated": report["all_isolated"],
        "pairs": p,
        "not_isolated": report["not_isolated"],
        "false_alarm_pairs": fa_runs, "validation_pairs": n_val * len(cal),
        "false_alarm_time": {i: v for i, v in outside["false_alarm_time"].items() if v > 0},
        "wrong_naming_time": {i: v for i, v in outside["wrong_naming_time"].items() if v > 0},
        "warnings": warnings,
    }


def isolation_line(v: dict) -> str:
    """``isolated: 12 of 12 (agent, episode) pairs in reach`` / ``NOT isolated: ...``, and the out-of-reach pairs."""
    p = v["pairs"]
    if p["in_reach"] == 0 and p["out_of_reach"] == 0:   # "isolated: 0 of 0" would read like a verdict
        return "no fault to isolate: the scenario lists none (false alarms only)"
    if v["all_isolated"]:
        line = f"isolated: {p['isolated']} of {p['in_reach']} (agent, episode) pairs in reach"
    else:
        line = (f"NOT isolated: {len(v['not_isolated'])} of {p['in_reach']} (agent, episode) pairs in reach "
                f"({p['isolated']} isolated)")
    if p["out_of_reach"]:
        wrong = p["out_of_reach_named_someone"]
        line += (f"; {p['out_of_reach']} out of reach, all named nobody, as Algorithm 1 must there" if not wrong
                 else f"; {p['out_of_reach']} out of reach, {wrong} of them NAMED SOMEONE although they cannot "
                      f"tell who is faulty")
    return line


def false_alarm_line(v: dict) -> str:
    def per_agent(d):
        return ", ".join(f"agent {i} {t:g} s" for i, t in d.items()) or "none"
    return (f"false alarms in {v['false_alarm_pairs']} of {v['validation_pairs']} fault-free validation "
            f"(run, agent) pairs; outside the fault episodes of the fault run: false-alarm time "
            f"{per_agent(v['false_alarm_time'])}, wrong naming time {per_agent(v['wrong_naming_time'])}")


def _verdict_box(verdicts: list[dict]) -> str:
    good = all(v["all_isolated"] and not v["pairs"]["out_of_reach_named_someone"] for v in verdicts)
    isolated = sum(v["pairs"]["isolated"] for v in verdicts)
    in_reach = sum(v["pairs"]["in_reach"] for v in verdicts)
    far = sum(v["pairs"]["out_of_reach"] for v in verdicts)
    fa = sum(v["false_alarm_pairs"] for v in verdicts)
    val = sum(v["validation_pairs"] for v in verdicts)
    n_warn = sum(len(v["warnings"]) for v in verdicts)
    head = (f"{'Isolated' if good else 'NOT all isolated'}: {isolated} of {in_reach} (agent, episode) pairs in "
            f"reach{f', {far} out of reach' if far else ''}; false alarms in {fa} of {val} validation "
            f"(run, agent) pairs; {n_warn} warning{'' if n_warn == 1 else 's'}")
    items = []
    for v in verdicts:
        items.append(f"<li><b>{esc(v['scenario'])}</b>: {esc(isolation_line(v))}; {esc(false_alarm_line(v))}</li>")
        items += [f'<li class="warn">{esc(line)}</li>' for line in v["missed"]]
        for w in v["warnings"]:
            items.append(f'<li class="warn">WARNING ({esc(v["scenario"])}): {esc(w)}</li>')
    return (f'<section class="verdict {"good" if good else "bad"}" id="verdict"><p class="head">{esc(head)}</p>'
            f"<ul>{''.join(items)}</ul></section>")


# ---------------------------------------------------------------------------- one scenario

def model_text(model: dict | None, none: str) -> str:
    """A threshold rule's fitted model (report.json's ``threshold_calibration[i].model``) in a few words."""
    model = model or {}
    if model.get("distribution") == "gumbel_r":
        return f"Gumbel loc {model['loc']:.3g} scale {model['scale']:.2g}"
    if model.get("distribution") == "genextreme":
        return f"GEV shape {model['shape']:.2f} loc {model['loc']:.3g}"
    if model:
        return f"order statistic {model['order']} of {model['runs']}"
    return none


def _thresholds(report: dict) -> str:
    sc = report["scenario"]
    cal, target = report["calibration"], report.get("false_alarm_target")
    K, n_val = len(cal["seeds"]), len(cal["validation_seeds"])
    if cal["threshold_rule"] == "margin":
        rule = (f"J_th,i = {cal['threshold_margin']:g} × the largest sup of J_r,i over {K} fault-free runs "
                f"(t ≥ {cal['t_skip']:g} s): rule 'margin', no false-alarm target set.")
    else:
        rule = (f"False-alarm target {target['rate']:g} per agent per {target['period']:g} s at confidence "
                f"{target['confidence']:g} (= {target['per_run']:.3g} per {target['run_length']:g} s run); "
                f"J_th,i by rule '{cal['threshold_rule']}' from {K} fault-free runs (t ≥ {cal['t_skip']:g} s); the "
                f"distribution-free order-statistic bound would need {target['runs_needed_order_statistic']} runs.")
    rows = []
    for i, c in report["threshold_calibration"].items():
        desc = model_text(c["model"], "–")
        pred = (f"{num(c['predicted_per_run'], 2)} [{num(c['predicted_interval_per_run'][0], 2)}, "
                f"{num(c['predicted_interval_per_run'][1], 2)}]") if c["predicted_interval_per_run"] else "–"
        lo, hi = c["measured_interval_per_run"] or (None, None)
        counts = c.get("predicted_validation_count_interval")
        inside = c.get("measured_inside_predicted_count_interval")
        rows.append([_cell(esc(i), "l"), _cell(num(c["threshold"])),
                     _cell(num(report["calibration"]["sup_J"][i])), _cell(esc(desc), "l"), _cell(pred),
                     _cell(f"{c['validation_runs_with_alarm']} of {c['validation_runs']}"),
                     _cell(f"[{num(lo, 2)}, {num(hi, 2)}]" if lo is not None else "–"),
                     _cell(f"{counts[0]} to {counts[1]}" if counts else "–"),
                     _cell("–" if inside is None else "yes" if inside else "NO",
                           "" if inside is None else "yes" if inside else "no")])
    head = ["agent", "J_th", "largest sup of J", "model", "predicted per run [interval]",
            "validation runs with an alarm", "Clopper–Pearson interval", "predicted count", "inside"]
    # The margin rule fits no model and predicts no rate: leave out the columns no agent has.
    entries = report["threshold_calibration"].values()
    empty = {3: all(not c["model"] for c in entries), 4: all(not c["predicted_interval_per_run"] for c in entries),
             7: all(not c.get("predicted_validation_count_interval") for c in entries)}
    empty[8] = empty[7]
    keep = [k for k in range(len(head)) if not empty.get(k)]
    table = _table(f"thresholds-{sc}", [head[k] for k in keep], [[row[k] for k in keep] for row in rows])
    return (f'<h3 id="thresholds-{esc(sc)}-h">Thresholds</h3><p>{esc(rule)} The false-alarm count is measured on '
            f"{n_val} other fault-free runs (seeds {esc(_seed_span(cal['validation_seeds']))}); its interval is "
            f"Clopper–Pearson at the target's confidence (0.95 without a target).</p>{_offset_model(report)}{table}")


def _offset_model(report: dict) -> str:
    """What ``residual_offset = "auto"`` resolved to on plant FMUs of the user's (report.json ``offset_model``)."""
    entry = report.get("offset_model")
    if not entry:
        return ""
    if entry["resolved"] == "none":
        return (f'<p>Residual offset: "auto" resolved to the plain residual (no offset model): '
                f"{esc(entry.get('reason', ''))}.</p>")
    return ('<p>Residual offset: "auto" resolved to the offset model (residual_offset = "affine"): the model '
            "error's fault-free residual, learned on the plant FMUs, is removed in the observers before J.</p>")


def _seed_span(seeds: list[int]) -> str:
    return f"{seeds[0]}…{seeds[-1]}" if len(seeds) > 1 else (str(seeds[0]) if seeds else "none")


def _upper(r: dict):
    """min(a_leak, a_leak_pulse) of a range entry (None = inf); older reports lack the pulse."""
    ends = [x for x in (r["a_leak"], r.get("a_leak_pulse")) if x is not None]
    return min(ends) if ends else None


def _ranges(report: dict) -> str:
    ranges = report.get("isolation_ranges")
    sc = report["scenario"]
    if not ranges:
        return ""
    rows = [[_cell(f"f{esc(r['fault_agent'])}", "l"), _cell(num(r["amplitude"])), _cell(esc(r["agent"])),
             _cell(num(r["a_detect"], 3)), _cell(num(r["a_leak"], 3)), _cell(num(r.get("a_leak_pulse"), 3)),
             _cell(num(_upper(r), 3)), _cell("yes" if r["in_range"] else "NO", "yes" if r["in_range"] else "no")]
            for r in ranges["ranges"]]
    warn = "".join(f'<li class="warn">WARNING: {esc(w)}</li>' for w in ranges["warnings"])
    return (f'<h3 id="ranges-{esc(sc)}-h">Certified isolation ranges</h3>'
            f"<p>Per fault and agent, the amplitudes [a_detect, min(a_leak, a_leak_pulse)) for which the design "
            f"certifies the agent's own pattern at these thresholds (inf: no upper end), "
            f"{esc(ranges['certifies'].rstrip('.'))}.</p>"
            + _table(f"ranges-{sc}", ["fault", "listed amplitude", "agent", "a_detect", "a_leak", "a_leak_pulse",
                                      "upper end", "listed amplitude inside"], rows)
            + (f"<ul>{warn}</ul>" if warn else "<p>No listed amplitude lies outside its range.</p>"))


def _intervals(intervals: list) -> str:
    """Amplitude intervals [lo, hi) joined by ∪ (None = inf); "empty" for none."""
    return " ∪ ".join(f"[{num(lo, 3)}, {num(hi, 3)})" for lo, hi in intervals) or "empty"


def _decision_ranges(report: dict) -> str:
    """The decision-level ranges (masfdi.design.decision_range): per fault and agent whose decision reads a pattern
    that sees it. Reports from before them have none."""
    d = report.get("decision_ranges")
    if not d:
        return ""
    sc = report["scenario"]
    rule = rule_label(d["rule"], d["max_mismatched_blocks"])
    rows = [[_cell(f"f{esc(r['fault_agent'])}", "l"), _cell(num(r["amplitude"])), _cell(esc(r["agent"])),
             _cell(esc(_intervals(r["intervals"])), "l"),
             _cell(esc("nobody" if r["decision"] == 0 else f"agent {r['decision']}"), "l"),
             _cell("yes" if r["in_range"] else "NO", "yes" if r["in_range"] else "no"),
             _cell("–" if r["tolerance_blocks"] is None else esc(r["tolerance_blocks"]))]
            for r in d["ranges"]]
    warn = "".join(f'<li class="warn">WARNING: {esc(w)}</li>' for w in d["warnings"])
    return (f'<h3 id="decisions-{esc(sc)}-h">Certified decision ranges ({esc(rule)})</h3>'
            f"<p>Per fault and agent, the amplitudes for which the agent's decision, which reads its neighbours' "
            f"patterns too, names the faulty agent: {esc(d['certifies'].rstrip('.'))}. "
            f"Tolerance: how many more blocks may be wrong before the decision changes.</p>"
            + _table(f"decisions-{sc}", ["fault", "listed amplitude", "agent", "decision names the faulty agent for",
                                         "at the listed amplitude it names", "listed amplitude inside", "tolerance"],
                     rows)
            + (f"<ul>{warn}</ul>" if warn else
               "<p>No listed amplitude lies inside an agent's pattern range and outside its decision range.</p>"))


def _model_error(report: dict) -> str:
    """The prediction under [agents.uncertainty] (masfdi.design.uncertainty); absent without an uncertainty."""
    m = report.get("model_error")
    if not m:
        return ""
    sc = report["scenario"]
    note = f"<p>The prediction is of {esc(m['predicts'])}.</p>" if m.get("predicts") else ""
    return (_measured_error(m, sc) if m.get("source") in ("plant check", "model set") else _box_error(m, sc)) + note


def _box_error(m: dict, sc: str) -> str:
    """The relative box's prediction ([agents.uncertainty] relative): worst case and typical."""
    agents = [[_cell(esc(i), "l"), _cell(esc(", ".join(f"{j}: {e:g}" for j, e in a["relative"].items())), "l"),
               _cell(num(a["worst"]["largest_offset"], 3)), _cell(num(a["noise_sup"], 3)),
               _cell(num(a["worst"]["threshold_floor"], 3)), _cell(num(a["typical"]["threshold_floor"], 3)),
               _cell(num(a.get("calibrated_threshold"), 3))] for i, a in m["agents"].items()]
    pairs = [[_cell(f"f{esc(p['fault_agent'])}", "l"), _cell(num(p["amplitude"])), _cell(esc(p["agent"])),
              *(c for k in ("worst", "typical") for c in (
                  _cell(esc(_intervals(p[k]["intervals"])), "l"),
                  _cell("yes" if p[k]["in_range"] else "NO", "yes" if p[k]["in_range"] else "no")))]
             for p in m["pairs"]]
    warn = "".join(f'<li class="warn">WARNING: {esc(w)}</li>' for w in m["warnings"])
    return (f'<h3 id="model-error-{esc(sc)}-h">Model error planned for</h3>'
            f"<p>{esc(m['certifies'].rstrip('.'))}. Typical: {esc(m['typical'].rstrip('.'))}.</p>"
            + _table(f"model-error-{sc}", ["agent", "relative bound of (i, N_i)", "largest offset (worst case)",
                                           "noise sup", "threshold floor: worst case", "typical",
                                           "calibrated threshold"], agents, left=2)
            + _table(f"model-error-pairs-{sc}", ["fault", "listed amplitude", "agent",
                                                 "isolated for every plant for", "listed inside",
                                                 "isolated for a typical plant for", "listed inside"], pairs)
            + (f"<ul>{warn}</ul>" if warn else "<p>Every listed fault stays isolated for every plant of the set.</p>"))


def _measured_error(m: dict, sc: str) -> str:
    """The prediction from the plant check's measured model error ([agents.uncertainty] from = "plant check") or
    from a set of models ([agents.uncertainty] models)."""
    measured = m["source"] == "plant check"
    key = "measured" if measured else "model_set"
    members = [", ".join(map(str, a["measured_members"])) if measured else
               ", ".join(f"{j}: {k}" for j, k in a["models"].items()) for a in m["agents"].values()]
    agents = [[_cell(esc(i), "l"), _cell(esc(who or "none"), "l"),
               _cell(num(a[key]["largest_offset"], 3)), _cell(num(a["noise_sup"], 3)),
               _cell(num(a[key]["threshold_floor"], 3)), _cell(num(a.get("calibrated_threshold"), 3))]
              for (i, a), who in zip(m["agents"].items(), members)]
    pairs = [[_cell(f"f{esc(p['fault_agent'])}", "l"), _cell(num(p["amplitude"])), _cell(esc(p["agent"])),
              *([_cell("measured" if p["measured_response"] else "design model", "l")] if measured else []),
              _cell(esc(_intervals(p[key]["intervals"])), "l"),
              _cell("yes" if p[key]["in_range"] else "NO", "yes" if p[key]["in_range"] else "no")]
             for p in m["pairs"]]
    warn = "".join(f'<li class="warn">WARNING: {esc(w)}</li>' for w in m["warnings"])
    title = "Model error measured by the plant check" if measured else "Model error over the models given"
    where = "on the measured plants" if measured else "for every combination of the models"
    return (f'<h3 id="model-error-{esc(sc)}-h">{title}</h3>'
            f"<p>{esc(m['certifies'].rstrip('.'))}.</p>"
            + _table(f"model-error-{sc}", ["agent", "members measured" if measured else "models per member",
                                           "largest offset", "noise sup", "threshold floor", "calibrated threshold"],
                     agents, left=2)
            + _table(f"model-error-pairs-{sc}", ["fault", "listed amplitude", "agent",
                                                 *(["fault response"] if measured else []),
                                                 "isolated for", "listed inside"], pairs)
            + (f"<ul>{warn}</ul>" if warn else
               f"<p>Every listed fault is predicted isolated {where}.</p>"))


def _plants(report: dict) -> str:
    plants = report.get("external_plants")
    sc = report["scenario"]
    if not plants:
        return ""
    compared = report["fault_free_J_vs_design_model"]["agents"]
    rows = []
    for i, plant in plants.items():
        c = report["plant_check"][i]
        j = compared.get(i, {})
        rows.append([_cell(esc(i), "l"), _cell(esc(Path(plant["fmu"]).name), "l"), _cell(esc(plant["fmi"])),
                     _cell(esc(plant["design_model"]), "l"),
                     _cell(num(c["largest_mismatch"], 3)), _cell(esc(c["verdict"]), "l"),
                     *(_cell("–" if j.get(k) is None else num(j[k], 3)) for k in ("measured_sup_J", "predicted_sup_J"))])
    certified = report["isolation_ranges"].get("certified_for")
    return (f'<h3 id="plants-{esc(sc)}-h">Plant FMUs</h3><p>These agents ran on plant FMUs of the user\'s.'
            + (f" The isolation ranges are certified for {esc(certified)}." if certified else "") +
            " The plant check drove the FMU and the design model with the same inputs (largest relative mismatch of the "
            "responses); the fault-free sup of J is measured on the calibration runs and predicted from the design "
            "model alone.</p>"
            + _table(f"plants-{sc}", ["agent", "FMU", "FMI", "design model", "largest mismatch", "plant check",
                                      "fault-free sup of J measured", "predicted"], rows, left=2))


def _controllers(report: dict) -> str:
    controllers = report.get("controllers")
    if not controllers:
        return ""
    sc = report["scenario"]
    rows = [[_cell(esc(i), "l"), _cell(esc(Path(c["fmu"]).name), "l"),
             _cell(esc(", ".join(f"{name} ← y[{k}]" for name, k in c["inputs"].items())), "l"),
             _cell(esc(", ".join(c["u"])), "l"), _cell(esc(c["fmi"]))] for i, c in controllers.items()]
    return (f'<h3 id="controllers-{esc(sc)}-h">Controller FMUs</h3><p>These agents\' control inputs came from '
            "controller FMUs of the user's in the loop; the plants and the observers got the same u.</p>"
            + _table(f"controllers-{sc}", ["agent", "FMU", "inputs (agent's outputs)", "u", "FMI"], rows, left=4))


_VERDICT_CLASS = {"isolated": "yes", "not isolated": "no", "out of reach": "far"}


def _episodes(report: dict) -> str:
    sc = report["scenario"]
    out = [f'<h3 id="episodes-{esc(sc)}-h">Fault episodes</h3>'
           f"<p>Pattern Υ_i: one group per residual block in neighbour order, one digit per output channel "
           f"(1: that channel's flag was raised in [start, stop + tail)); digits unlike the expected signature are "
           f"<mark>marked</mark>. Shares and delays over the fault interval [start, stop). "
           f"Rule: {esc(report['isolation_rule'])}.</p>"]
    for n, ep in enumerate(report["episodes"]):
        rows = []
        for i, pattern in ep["patterns"].items():
            want = ep["paper_patterns"][i]
            v = agent_verdict(ep, i)
            rows.append([_cell(esc(i), "l"), _cell(_blocks(pattern, want), "l mono"), _cell(_blocks(want), "l mono"),
                         _cell(pct(ep["named_faulty_share"][i])), _cell(pct(ep["named_nobody_share"][i])),
                         _cell(pct(ep["named_other_share"][i])), _cell(seconds(ep["detection_delay"][i])),
                         _cell(seconds(ep["isolation_delay"][i])), _cell(esc(v), _VERDICT_CLASS[v])])
        out.append(f"<h4>Fault of agent {esc(ep['fault_agent'])} ({esc(ep['kind'])}) on [{ep['start']:g}, "
                   f"{ep['stop']:g}) s</h4>")
        out.append(_table(f"episode-{sc}-{n + 1}", ["agent", "observed pattern", "expected signature",
                                                    "named the faulty agent", "named nobody", "named another",
                                                    "detected after", "isolated after", "verdict"], rows, left=3))
        diffs = ep["differences_from_paper"]
        if diffs:
            items = "".join(f"<li>r_{esc(d['agent'])}{esc(d['neighbor'])} channel {esc(d['channel'])} "
                            f"{'fired' if d['observed'] else 'stayed silent'}: {esc(d['reason'])}</li>" for d in diffs)
            out.append(f"<p>{len(diffs)} channel{'' if len(diffs) == 1 else 's'} unlike the expected signature "
                       f"(the paper's pattern, on the paper's example), and why:</p><ul class=\"why\">{items}</ul>")
        else:
            out.append("<p>Every channel as the expected signature.</p>")
    outside = report["outside_episodes"]
    rows = [[_cell(esc(i), "l"), _cell(f"{outside['false_alarm_time'][i]:g} s"),
             _cell(f"{outside['wrong_naming_time'][i]:g} s")] for i in outside["false_alarm_time"]]
    out.append(f"<h4>Outside the fault episodes</h4><p>After t_skip and outside every [start, stop + "
               f"{outside['tail']:g} s): the time with any flag raised, and the time naming anyone (with no fault, "
               f"every naming is wrong).</p>"
               + _table(f"outside-{sc}", ["agent", "false-alarm time", "wrong naming time"], rows))
    return "".join(out)


def png_data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def _figures(figures: dict[str, Path], captions: dict[str, str], note: str, prefix: str) -> str:
    """The PNG files of ``figures`` (name -> path) that exist, embedded; ``note`` says why there are none;
    ``prefix`` keeps the figures' ids apart between scenarios."""
    shown = [(name, figures[name]) for name in captions if name in figures and Path(figures[name]).is_file()]
    if not shown:
        return f"<p>{esc(note)}</p>"
    return "".join(f'<figure id="fig-{esc(prefix)}-{esc(name)}"><img alt="{esc(name)}" src="{png_data_uri(path)}">'
                   f"<figcaption>{esc(path.name)}: {esc(captions[name])}</figcaption></figure>"
                   for name, path in shown)


def png_figures(folder: Path | None, names) -> dict[str, Path]:
    """The ``<name>.png`` files of ``folder`` (none for None)."""
    if folder is None:
        return {}
    return {n: Path(folder) / f"{n}.png" for n in names if (Path(folder) / f"{n}.png").is_file()}


def _scenario(report: dict, figures: dict[str, Path]) -> str:
    sc = report["scenario"]
    v = verdict(report)
    return (f'<h2 id="scenario-{esc(sc)}">Scenario {esc(sc)} <span class="sub">(engine {esc(report["engine"])}, '
            f"fault run seed {esc(report['calibration']['fault_run_seed'])})</span></h2>"
            f"<p><b>{esc(isolation_line(v))}</b>; {esc(false_alarm_line(v))}.</p>"
            + _thresholds(report) + _plants(report) + _controllers(report) + _ranges(report) + _decision_ranges(report)
            + _model_error(report) + _episodes(report)
            + f'<h3 id="figures-{esc(sc)}-h">Figures</h3>'
            + _figures(figures, RUN_FIGURES, "No PNG figures in this run's folder (run without --no-plots, "
                                             "with png among --format, to draw them).", sc))


def _page(title: str, subtitle: str, body: str) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{esc(title)}</title><style>{_CSS}</style></head><body><main>"
            f"<h1>{esc(title)}</h1><p class=\"sub\">{esc(subtitle)}</p>{body}</main></body></html>\n")


def run_page(reports: list[dict], figures: list[dict[str, Path]], *, spec_name: str = "") -> str:
    """The page of a run of one or more scenarios: ``reports`` as in report.json, ``figures[k]`` the
    figure files (name -> PNG path) of ``reports[k]``."""
    if len(figures) != len(reports):
        raise ValueError(f"one figure set per report: {len(reports)} reports, {len(figures)} figure sets")
    scenarios = [r["scenario"] for r in reports]
    nav = "".join(f'<a href="#scenario-{esc(s)}">{esc(s)}</a>' for s in scenarios) if len(reports) > 1 else ""
    body = (_verdict_box([verdict(r) for r in reports]) + (f"<nav>Scenarios: {nav}</nav>" if nav else "")
            + "".join(_scenario(r, f) for r, f in zip(reports, figures)))
    what = f"spec {spec_name}, " if spec_name else ""
    return _page("masfdi run: fault detection and isolation", f"{what}scenario{'s' if len(scenarios) > 1 else ''} "
                 f"{', '.join(scenarios)}; the same numbers as report.json in this folder", body)


def write_run_page(path: str | Path, reports: list[dict], figure_dirs: list[Path | None], *,
                   spec_name: str = "") -> Path:
    """Write ``run_page`` atomically, the figures read from ``figure_dirs`` (one per report; None: none).

    The page is one self-contained HTML file: the verdict first, then per scenario the numbers of its
    report and its figures, embedded as base64 PNG (the ``<figure>.png`` files found in its folder).
    The page is a function of the reports and the figure files alone, so it can be redrawn from a
    finished run's folder (its report.json and the PNG files next to it). It is written through a
    temporary file, so a reader never sees half a page.

    Parameters
    ----------
    path : str or Path
        The page to write (``report.html``).
    reports : list of dict
        The reports, as in report.json (``run_scenario``'s return values).
    figure_dirs : list of Path or None
        Per report, the folder of its PNG figures; None: no figures for that report.
    spec_name : str, optional
        The spec's name, shown in the page's subtitle.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ValueError
        ``figure_dirs`` does not have one entry per report.
    OSError
        The file cannot be written.
    """
    figures = [png_figures(d, RUN_FIGURES) for d in figure_dirs]
    return atomic_write(path, run_page(reports, figures, spec_name=spec_name))


# ---------------------------------------------------------------------------- a campaign

def _rate(r: dict) -> str:
    if r["rate"] is None:
        return f"– (0 of {r['of']})"
    lo, hi = r["ci95"]
    return f"{r['count']} of {r['of']} ({100 * r['rate']:.1f} %, [{100 * lo:.1f}, {100 * hi:.1f}] %)"


def _quantiles(q: dict) -> list[str]:
    # A quantile is None when no case has a delay (n = 0), not infinite.
    return [_cell(esc(q["n"])), _cell(esc(q["never"]))] + [_cell("–" if q[k] is None else num(q[k], 3))
                                                           for k in ("p10", "p50", "p90", "max")]


def campaign_page(summary: dict, figures: dict[str, Path]) -> str:
    """The page of a campaign: ``summary`` as in campaign.json, ``figures`` its PNG files (name -> path)."""
    c, fa, iso = summary["cases"], summary["false_alarm"], summary["isolated"]
    ov = iso["overall"]
    good = ov["rate"] == 1.0 and c["failed"] == 0
    head = (f"{'Isolated' if ov['rate'] == 1.0 else 'NOT all isolated'}: {ov['count']} of {ov['of']} (case, agent) pairs"
            f"{' in reach' if 'counts' in iso else ''}; false alarms in {fa['overall']['count']} of "
            f"{fa['overall']['of']} fault-free (run, agent) pairs; {c['failed']} of {c['total']} cases failed")
    items = [f"<li>{esc(c['total'])} cases: {esc(c['fault_free'])} fault-free, {esc(c['with_fault'])} with a fault "
             f"({len(summary['missed_detection'])} faults × {len(summary['amplitude_factors'])} amplitude factors × "
             f"{esc(summary['seeds'])} seeds); {esc(c['ok'])} ran.</li>",
             f"<li>Isolated {esc(_rate(ov))}; the rule: {esc(iso['rule'])}.</li>",
             f"<li>Thresholds {esc(', '.join(f'agent {i}: {num(v)}' for i, v in summary['thresholds'].items()))} "
             f"({esc(summary['thresholds_from'])}).</li>"]
    items += [f'<li class="warn">failed: {esc(f["case"])}: {esc(f["reason"])}</li>' for f in summary["failed_cases"]]
    body = [f'<section class="verdict {"good" if good else "bad"}" id="verdict"><p class="head">{esc(head)}</p>'
            f"<ul>{''.join(items)}</ul></section>"]

    rows = [[_cell("all agents", "l"), _cell(esc(_rate(fa["overall"])), "l")]]
    rows += [[_cell(f"agent {esc(i)}", "l"), _cell(esc(_rate(r)), "l")] for i, r in fa["per_agent"].items()]
    body.append("<h2>False alarms</h2><p>Fault-free (run, agent) pairs with any flag after t_skip "
                f"({summary['t_skip']:g} s), with the 95 % Clopper–Pearson interval.</p>"
                + _table("campaign-false-alarms", ["who", "runs with a false alarm"], rows, left=2))

    rows = []
    for label, m in summary["missed_detection"].items():
        for a, r in m["by_factor"].items():
            rows.append([_cell(esc(label), "l"), _cell(esc(m["agent"])), _cell(esc(a)),
                         _cell(esc(_rate(r["network"])), "l"), _cell(esc(_rate(r["isolated_all_agents"])), "l")])
    body.append(f"<h2>Missed detections</h2><p>No agent flags during [start, stop + tail) (tail "
                f"{summary['tail']:g} s), by fault and amplitude factor (relative to the spec's amplitude); and the "
                f"cases in which every agent{' in reach' if 'counts' in iso else ''} isolated the fault.</p>"
                + _table("campaign-missed", ["fault", "faulty agent", "amplitude factor", "missed (network)",
                                             "every agent isolated"], rows, left=1))

    rows = []
    for label in summary["detection_delay"]:
        rows.append([_cell(esc(label), "l"), _cell("detection, first agent", "l")]
                    + _quantiles(summary["detection_delay"][label]["network"]))
        rows.append([_cell(esc(label), "l"), _cell("isolation, every agent", "l")]
                    + _quantiles(summary["isolation_delay"][label]["all_agents"]))
    body.append("<h2>Delays</h2><p>Over the cases that have one, in seconds from the fault's start; "
                "<i>never</i> counts the others.</p>"
                + _table("campaign-delays", ["fault", "delay", "n", "never", "p10", "p50", "p90", "max"], rows, left=2))

    rows = []
    for label, shares in iso["per_fault"].items():
        for key, r in shares.items():
            if isinstance(r, dict) and "count" in r:
                rows.append([_cell(esc(label), "l"), _cell(f"agent {esc(key)}", "l"), _cell(esc(_rate(r)), "l")])
            elif isinstance(r, dict):   # the agents out of reach: how often they rightly named nobody
                rows += [[_cell(esc(label), "l"), _cell(f"agent {esc(i)} out of reach, named nobody", "l"),
                          _cell(esc(_rate(q)), "l")] for i, q in r.items()]
        means = [f"{k[len('mean_'):].replace('_', ' ')} {pct(v)}" for k, v in shares.items()
                 if k.startswith("mean_") and v is not None]
        if means:
            rows.append([_cell(esc(label), "l"), _cell("mean share of the fault interval", "l"),
                         _cell(esc(", ".join(means)), "l")])
    body.append("<h2>Isolation per fault and agent</h2>"
                + _table("campaign-isolated", ["fault", "agent", "cases isolated"], rows, left=3))

    conf = summary["confusion"]
    cols = list(next(iter(conf["counts"].values())).keys())
    rows = [[_cell(esc(row), "l")] + [_cell(esc(cells[col])) for col in cols] for row, cells in conf["counts"].items()]
    body.append(f"<h2>Confusion</h2><p>Rows: {esc(conf['rows'])}; columns: {esc(conf['columns'])}; "
                f"(case, agent) pairs.</p>"
                + _table("campaign-confusion", ["true faulty agent"] + [f"named {col}" for col in cols], rows))
    body.append("<h2>Figures</h2>" + _figures(figures, CAMPAIGN_FIGURES,
                                             "No figures in this campaign's folder (run without --no-plots).",
                                             "campaign"))
    return _page("masfdi campaign", f"spec {summary['spec']}, scenario {summary['scenario']}, engine "
                 f"{summary['engine']}; the same numbers as campaign.json in this folder", "".join(body))


def write_campaign_page(path: str | Path, summary: dict, folder: Path | None) -> Path:
    """Write :func:`campaign_page` atomically, the figures read from ``folder`` (None: none)."""
    return atomic_write(path, campaign_page(summary, png_figures(folder, CAMPAIGN_FIGURES)))


__all__ = ["PAGE", "run_page", "write_run_page", "campaign_page", "write_campaign_page", "verdict", "pairs",
           "agent_verdict", "isolation_line", "false_alarm_line"]
