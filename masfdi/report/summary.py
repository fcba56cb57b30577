"""The console forms of a run's report: the brief summary ``masfdi run`` prints (the verdict first,
then the thresholds and one table per episode) and the full one of ``--verbose`` (the threshold
calibration, the isolation and decision ranges, the plant FMUs). report.html has all of it."""
from __future__ import annotations

from pathlib import Path

from masfdi.model.decision_rules import rule_label
from masfdi.report.html import agent_verdict, model_text


def fmt(x) -> str:
    if x is None:
        return "inf"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:.4g}"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _rate(x) -> str:
    return "-" if x is None else f"{x:.2g}"


def print_thresholds(report: dict) -> None:
    cal = report["calibration"]
    rule, target = cal["threshold_rule"], report.get("false_alarm_target")
    K, n_val = len(cal["seeds"]), len(cal["validation_seeds"])
    if rule == "margin":
        print(f"thresholds J_th = {cal['threshold_margin']:g} x sup of J over {K} fault-free runs "
              f"(t >= {cal['t_skip']:g} s), rule 'margin' (no false-alarm target set)")
    else:
        print(f"false-alarm target: {target['rate']:g} per agent per {target['period']:g} s at confidence "
              f"{target['confidence']:g} (= {target['per_run']:.3g} per {target['run_length']:g} s run); "
              f"thresholds by rule {rule!r} from {K} fault-free runs (t >= {cal['t_skip']:g} s); the "
              f"distribution-free order-statistic bound needs {target['runs_needed_order_statistic']} runs")
    if cal.get("engine") == "batch":
        print(f"  (the {K} calibration and {n_val} validation runs on the batched engine, not the FMUs)")
    print(f"  {'agent':>5} {'J_th':>9} {'model':<28} {'predicted per run [interval]':<30} "
          f"measured on {n_val} validation runs [Clopper-Pearson]")
    for i, c in report["threshold_calibration"].items():
        desc = model_text(c["model"], "-")
        pred = (f"{_rate(c['predicted_per_run'])} [{_rate(c['predicted_interval_per_run'][0])}, "
                f"{_rate(c['predicted_interval_per_run'][1])}]") if c["predicted_interval_per_run"] else "-"
        meas = (f"{c['validation_runs_with_alarm']} of {c['validation_runs']} "
                f"[{_rate(c['measured_interval_per_run'][0])}, {_rate(c['measured_interval_per_run'][1])}]")
        counts = c.get("predicted_validation_count_interval")
        if counts:
            meas += (f", predicted {counts[0]} to {counts[1]} ({100 * c['predicted_validation_count_level']:.0f} %"
                     f"{'' if c['measured_inside_predicted_count_interval'] else ', NOT inside'})")
        print(f"  {i:>5} {c['threshold']:>9.4g} {desc:<28} {pred:<30} {meas}")
    print(f"false alarms on {n_val} fault-free validation runs: "
          f"{100 * report['false_alarm_rate']:.1f}% of (run, agent) pairs")


def _seconds(per_agent: dict) -> str:
    return ", ".join(f"agent {i} {v:g} s" for i, v in per_agent.items()) or "none"


def _episode_name(ep: dict) -> str:
    return f"f{ep['fault_agent']} on [{ep['start']:g}, {ep['stop']:g}) s"


def _bound(x) -> str:
    return "inf" if x is None else f"{x:.3g}"


def _upper(r: dict) -> float | None:
    """min(a_leak, a_leak_pulse) of a report.json range entry (None = inf); older reports lack the pulse."""
    ends = [x for x in (r["a_leak"], r.get("a_leak_pulse")) if x is not None]
    return min(ends) if ends else None


def _intervals(intervals: list) -> str:
    return " u ".join(f"[{_bound(lo)}, {_bound(hi)})" for lo, hi in intervals) or "empty"


def print_ranges(ranges: dict | None, decisions: dict | None = None) -> None:
    """Per (fault, agent): the certified range of its own pattern and of its decision, then a warning for each
    amplitude outside a pattern range, and for each inside the agent's pattern range but outside its decision
    range. Reports from before the decision ranges print the pattern ranges alone."""
    if not ranges:
        return
    print(f"certified isolation ranges of the fault amplitude: pattern [a_detect, min(a_leak, a_leak_pulse)) "
          f"({ranges['certifies']})")
    if decisions:
        rule = rule_label(decisions["rule"], decisions["max_mismatched_blocks"])
        print(f"  and decision ({rule}: {decisions['certifies']}):")
    patterns: dict = {}
    for r in ranges["ranges"]:
        patterns.setdefault((r["fault_agent"], r["amplitude"]), {})[r["agent"]] = r
    rows: dict = {key: {} for key in patterns}
    for r in (decisions or {}).get("ranges", []):
        rows.setdefault((r["fault_agent"], r["amplitude"]), {})[r["agent"]] = r
    for (fault, amplitude), by_agent in rows.items():
        if not decisions:
            cells = ", ".join(f"agent {i} [{_bound(r['a_detect'])}, {_bound(_upper(r))})"
                              for i, r in patterns[(fault, amplitude)].items())
            print(f"  f{fault} (amplitude {amplitude:g}): {cells}")
            continue
        print(f"  f{fault} (amplitude {amplitude:g})\n    {'agent':>5}  {'pattern':<20} {'decision':<24} "
              f"at the listed amplitude")
        for i in sorted(by_agent):
            d = by_agent[i]
            p = patterns.get((fault, amplitude), {}).get(i)
            pat = f"[{_bound(p['a_detect'])}, {_bound(_upper(p))})" if p else "- (not in r_i)"
            named = "nobody" if d["decision"] == 0 else f"agent {d['decision']}"
            if d["decision"] == fault and d["tolerance_blocks"]:
                named += f" ({d['tolerance_blocks']} more wrong block(s) tolerated)"
            print(f"    {i:>5}  {pat:<20} {_intervals(d['intervals']):<24} {named}")
    for line in ranges["warnings"] + (decisions or {}).get("warnings", []):
        print(f"  WARNING: {line}")


def _identified(plant: dict) -> str:
    """How an identified design model fits its FMU on held-out data, for the summary line ('' otherwise)."""
    found = plant.get("identification")
    return (f"design model identified (order {found['order']}, held-out error up to {found['largest_error']:.2g}), "
            if found else "")


def print_plants(report: dict) -> None:
    """Agents on plant FMUs of the user's: the plant check's figures, and fault-free J against the design model."""
    plants = report.get("external_plants")
    if not plants:
        return
    print("plant FMUs of the user's (the plant check drove each FMU and its design model with the same inputs "
          "and compares the responses):")
    for i, p in plants.items():
        c = report["plant_check"][i]
        pairs = ", ".join(f"{q['input']}->{q['output']} {q['mismatch']:.2g}" for q in c["pairs"])
        op = ", ".join(f"{o} {m:.2g}" for o, m in c["operating_point"]["mismatch"].items())
        print(f"  agent {i}: {Path(p['fmu']).name} (FMI {p['fmi']}), design model: {p['design_model']}; relative mismatch over {c['horizon']:g} s: "
              f"largest {c['largest_mismatch']:.3g} ({c['verdict']}; warn above {c['warn']:g}, refused above "
              f"{c['tolerance']:g}); operating point {op}; {pairs}")
        for line in c["warnings"]:
            print(f"    WARNING: {line}")
        for line in c["unchecked"]:
            print(f"    not checked: {line}")
    compared = report["fault_free_J_vs_design_model"]["agents"]
    print("  fault-free sup of J, measured on the calibration runs / predicted from the design model: " + ", ".join(
        f"agent {i} {c['measured_sup_J']:.3g} / {c['predicted_sup_J']:.3g}"
        + (f" (x{c['ratio']:.2f})" if c["ratio"] is not None else "") for i, c in compared.items()))
    print(f"  the isolation ranges below are certified for {report['isolation_ranges']['certified_for']}")


def _episode_rows(ep: dict, *, full: bool) -> None:
    """An episode's table, one line per agent: its pattern beside the expected signature, the shares of
    the fault interval it named the faulty agent, nobody or another agent, the delays and the verdict
    (``full``: the wide headings of ``--verbose``)."""
    wp, wd = (36, 14) if full else (20, 9)
    pattern, expected, detected, isolated, verdict = (
        ("pattern (blocks in neighbour order)", "expected signature", "detected after", "isolated after", "isolated")
        if full else ("pattern", "expected", "detected", "isolated", "verdict"))
    print(f"  {'agent':>5}  {pattern:<{wp}} {expected:<20} {'named f':>7} {'nobody':>6} {'other':>6} "
          f"{detected:>{wd}} {isolated:>{wd}}  {verdict}")
    for i, blocks in ep["patterns"].items():
        got = " ".join("".join(map(str, b)) for b in blocks)
        want = " ".join("".join(map(str, b)) for b in ep["paper_patterns"][i])
        det, iso = ep["detection_delay"][i], ep["isolation_delay"][i]
        print(f"  {i:>5}  {got:<{wp}} {want:<20} {_pct(ep['named_faulty_share'][i]):>7} "
              f"{_pct(ep['named_nobody_share'][i]):>6} {_pct(ep['named_other_share'][i]):>6} "
              f"{(f'{det:.2f} s' if det is not None else 'never'):>{wd}} "
              f"{(f'{iso:.2f} s' if iso is not None else 'never'):>{wd}}  "
              f"{_VERDICT[ep['verdict'][i]] if full else agent_verdict(ep, i)}")


def print_controllers(report: dict) -> None:
    if report.get("controllers"):
        print("controller FMUs of the user's in the loop (their u to the plants and the observers): " + "; ".join(
            f"agent {i} {Path(c['fmu']).name} (FMI {c['fmi']})" for i, c in report["controllers"].items()))


def print_summary(report: dict) -> None:
    print(f"\n== scenario {report['scenario']} (engine {report['engine']}) ==")
    print_thresholds(report)
    print_plants(report)
    print_controllers(report)
    print_ranges(report.get("isolation_ranges"), report.get("decision_ranges"))
    for ep in report["episodes"]:
        print(f"\nfault of agent {ep['fault_agent']} ({ep['kind']}) on [{ep['start']:g}, {ep['stop']:g}) s; "
              f"shares of the fault interval")
        _episode_rows(ep, full=True)
        for d in ep["differences_from_paper"]:
            print(f"  unlike the paper, r_{d['agent']}{d['neighbor']} channel {d['channel']} "
                  f"{'fired' if d['observed'] else 'stayed silent'}: {d['reason']}")
    outside = report["outside_episodes"]
    named = {i: v for i, v in outside["wrong_naming_time"].items() if v > 0}
    alarms = {i: v for i, v in outside["false_alarm_time"].items() if v > 0}
    print(f"\noutside the fault episodes (after t_skip, with a {outside['tail']:g} s tail): "
          f"false alarm time {_seconds(alarms)}, wrong naming time {_seconds(named)}")
    print(f"rule: {report['isolation_rule']}")
    from masfdi.report.html import isolation_line, verdict
    by_start = {(ep["fault_agent"], ep["start"]): ep for ep in report["episodes"]}
    print(isolation_line(verdict(report)))
    for miss in report["not_isolated"]:
        ep = by_start[(miss["fault_agent"], miss["start"])]
        i = str(miss["agent"])
        print(f"  NOT isolated: agent {i} in episode {_episode_name(ep)} (named nobody "
              f"{_pct(miss['named_nobody_share'])}, another agent {_pct(miss['named_other_share'])}, "
              f"agent {miss['fault_agent']} {_pct(miss['named_faulty_share'])} of the time)")
    for far in report["out_of_reach"]:
        if not far["named_nobody"]:
            ep = by_start[(far["fault_agent"], far["start"])]
            print(f"  NAMED SOMEONE out of reach: agent {far['agent']} in episode {_episode_name(ep)} named another "
                  f"agent {_pct(far['named_other_share'])} of the time")


_VERDICT = {"isolated": "yes", "not isolated": "NO", "out of reach": "out of reach"}


def print_model_error(m: dict) -> None:
    """The prediction under [agents.uncertainty]: per agent the threshold floor against the calibrated threshold,
    and how many (fault, agent) decisions stay certified (the box: worst case and typical)."""
    if m.get("source") in ("plant check", "model set"):
        print_measured_error(m)
    else:
        print_box_error(m)
    if m.get("predicts"):
        print(f"  the prediction is of {m['predicts']}")


def print_box_error(m: dict) -> None:
    """The relative box's prediction: worst case and typical."""
    agents = m["agents"]
    print("model error planned for ([agents.uncertainty]): threshold floor worst case / typical / calibrated: " + ", ".join(
        f"agent {i} {fmt(a['worst']['threshold_floor'])} / {fmt(a['typical']['threshold_floor'])}"
        + (f" / {fmt(a['calibrated_threshold'])}" if "calibrated_threshold" in a else "") for i, a in agents.items()))
    n = len(m["pairs"])
    worst = sum(p["worst"]["in_range"] for p in m["pairs"])
    typical = sum(p["typical"]["in_range"] for p in m["pairs"])
    print(f"  decisions certified under it: {worst} of {n} (fault, agent) pairs for every plant of the set, "
          f"{typical} of {n} for a typical plant; smallest amplitude isolated for every plant: " + ", ".join(
              f"f{p['fault_agent']}@{p['agent']} "
              + ("none" if p["worst"]["smallest_isolated"] is None else fmt(p["worst"]["smallest_isolated"]))
              + f" (listed {p['amplitude']:g})" for p in m["pairs"]))


def print_measured_error(m: dict) -> None:
    """The prediction from the plant check's measured model error or from a set of models: per agent the offset
    and the threshold floor against the calibrated threshold, and which (fault, agent) decisions isolate."""
    agents = m["agents"]
    measured = m["source"] == "plant check"
    key = "measured" if measured else "model_set"
    print(('model error measured by the plant check ([agents.uncertainty] from = "plant check")' if measured else
           "model error over the models given ([agents.uncertainty] models, the worst combination)")
          + ": offset / threshold floor predicted / calibrated: " + ", ".join(
              f"agent {i} {fmt(a[key]['largest_offset'])} / {fmt(a[key]['threshold_floor'])}"
              + (f" / {fmt(a['calibrated_threshold'])}" if "calibrated_threshold" in a else "")
              for i, a in agents.items()))
    n = len(m["pairs"])
    kept = sum(p[key]["in_range"] for p in m["pairs"])
    print(f"  predicted isolated {'on the measured plants' if measured else 'for every combination of the models'}: "
          f"{kept} of {n} (fault, agent) pairs; smallest amplitude isolated: " + ", ".join(
              f"f{p['fault_agent']}@{p['agent']} "
              + ("none" if p[key]["smallest_isolated"] is None else fmt(p[key]["smallest_isolated"]))
              + f" (listed {p['amplitude']:g})" for p in m["pairs"]))


MODEL_ERROR_RATIO = 2.0   # fault-free sup J over the design model's prediction from which the thresholds mostly cover model error


def model_error_hint(report: dict) -> str | None:
    """The remedy measured best on plant FMUs (docs/model-error.md "Which remedy"), where this run shows what it
    would remedy: pairs not isolated, thresholds raised by model error (fault-free J well above the design
    model's prediction) and the residual not yet absorbed: on plant FMUs "auto" absorbs it unless controllers are
    in the loop, where the offset model cannot run, so this is a spec that states residual_offset = "none".
    None otherwise."""
    if not report.get("external_plants") or not report.get("not_isolated") or report.get("absorb") \
            or report.get("controllers"):
        return None
    ratios = {i: c["ratio"] for i, c in report["fault_free_J_vs_design_model"]["agents"].items() if c["ratio"]}
    high = sorted((i for i, r in ratios.items() if r > MODEL_ERROR_RATIO), key=int)
    if not high:
        return None
    lo, hi = (f"{f(ratios[i] for i in high):.1f}" for f in (min, max))
    return (f"model error: agent{'s' if len(high) > 1 else ''} {', '.join(high)}'s fault-free J is "
            f"{lo if lo == hi else f'{lo}-{hi}'}x the design model's, so the "
            f"thresholds cover it and {len(report['not_isolated'])} (agent, episode) pair"
            f"{'s are' if len(report['not_isolated']) > 1 else ' is'} not isolated; [evaluation] residual_offset = "
            "\"affine\" (or \"auto\", the default) learns that residual on the plants and removes it (measured: every "
            "pair isolated again at 2, 10 and 30 % parameter error; docs/model-error.md)")


def print_brief(report: dict, page: Path) -> None:
    """The console form of a scenario's result: the verdict and where its page is first, then the
    thresholds in one line and one table per episode. The calibration details, the isolation ranges
    and the per-channel explanations are in report.html (and ``masfdi run --verbose`` prints them)."""
    from masfdi.report.html import false_alarm_line, isolation_line, verdict
    v = verdict(report)
    print(f"\n== scenario {report['scenario']} (engine {report['engine']}): {isolation_line(v)} ==")
    print(f"report: {page}")
    print(false_alarm_line(v))
    for line in v["missed"]:
        print(f"  {line}")
    for line in v["warnings"]:
        print(f"  WARNING: {line}")
    cal = report["calibration"]
    print("thresholds J_th = " + ", ".join(f"{fmt(x)}" for x in report["thresholds"].values())
          + f" (agents {', '.join(report['thresholds'])}; rule {cal['threshold_rule']!r} on "
          f"{len(cal['seeds'])} fault-free runs)")
    if report.get("external_plants"):   # the plant FMUs of the user's: the plant check and the model error absorbed
        checks = report["plant_check"]
        ratios = [c["ratio"] for c in report["fault_free_J_vs_design_model"]["agents"].values() if c["ratio"]]
        print("plant FMUs of the user's: " + "; ".join(
            f"agent {i} {Path(p['fmu']).name} (FMI {p['fmi']}), {_identified(p)}plant check {checks[i]['verdict']}, "
            f"largest mismatch {checks[i]['largest_mismatch']:.2g}" for i, p in report["external_plants"].items())
            + (f"; fault-free sup J up to {max(ratios):.2f}x the design model's prediction" if ratios else "")
            + "; the isolation ranges are certified for the design model")
        hint = model_error_hint(report)
        if hint:
            print(f"  {hint}")
    print_controllers(report)
    if report.get("model_error"):
        print_model_error(report["model_error"])
    for ep in report["episodes"]:
        print(f"fault of agent {ep['fault_agent']} ({ep['kind']}) on [{ep['start']:g}, {ep['stop']:g}) s")
        _episode_rows(ep, full=False)
        n = len(ep["differences_from_paper"])
        if n:
            print(f"  {n} channel{'' if n == 1 else 's'} unlike the expected signature: why, in the report")
