"""report.html of a run and of a campaign: parsed with html.parser, every image decoded as a PNG and
equal to its figure file, every table holding the numbers of report.json (campaign.json); and the
console summary of ``masfdi run``: the verdict and the page first, the long explanations only with
--verbose. The run reports are made from hand-written decision traces (no co-simulation); the
campaign is a small real one through the numpy reference."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from html_check import close, decode_png, delay, embedded_pngs, read_page, share
from masfdi.evaluation import thresholds as th
from masfdi.evaluation.calibration import Calibration
from masfdi.cli import main
from masfdi.report.summary import print_brief, print_summary
from masfdi.evaluation.isolation import evaluate, observer, run_maxima
from masfdi.report.html import CAMPAIGN_FIGURES, RUN_FIGURES, agent_verdict, pairs, write_campaign_page, write_run_page
from masfdi.results import Results
from masfdi.design.decision_range import decision_report
from masfdi.design.isolation_range import range_report
from masfdi.jobs.workflow import report_dict
from paper_specs import short_toml

H = 0.01


def _hand_report(design, *, miss: bool = True) -> dict:
    """A report.json of the paper's actuator network from decision traces written by hand: every agent
    names each faulty agent from 0.5 s into its interval; with ``miss``, agent 3 names agent 4 for 1 s of
    f4 only (not isolated) and agent 2 names agent 1 for 0.5 s outside the episodes. The flags stay low,
    so every channel differs from the expected signature and each difference carries its reason."""
    t = np.arange(int(round(80.0 / H)) + 1) * H
    signals = {}
    for a in design.agents:
        m, d = a.model, np.zeros(t.size)
        for f in design.spec.faults:
            d[(t >= f.start + 0.5) & (t < f.stop)] = f.agent
        if miss and m.agent == 3:
            d[(t >= 30.0) & (t < 40.0)] = 0
            d[(t >= 31.0) & (t < 32.0)] = 4
        if miss and m.agent == 2:
            d[(t >= 50.0) & (t < 50.5)] = 1
        for c in range(m.nz):
            signals[f"{observer(m.agent)}.J[{c + 1}]"] = np.full(t.size, 0.001 * m.agent)
            signals[f"{observer(m.agent)}.flag[{c + 1}]"] = np.zeros(t.size)
        signals[f"{observer(m.agent)}.decision"] = d
    res = Results(t, signals)
    models = [a.model for a in design.agents]
    thresholds = {a.model.agent: 0.012 + 0.001 * a.model.agent for a in design.agents}
    ev = evaluate(res, design.spec, models, {a.model.agent: a.L for a in design.agents}, thresholds)
    maxima = run_maxima([res], models, design.spec.evaluation.t_skip, H)
    choices = {i: th.margin_threshold(m, 1.2) for i, m in maxima.items()}
    # one validation run, in which agent 1 alone has a false alarm
    validation = {i: np.array([c.threshold * (2.0 if i == 1 else 0.5)]) for i, c in choices.items()}
    report = report_dict(design, Calibration("hand", [1], [2], maxima, validation, choices), ev)
    report["isolation_ranges"] = range_report(design, thresholds)
    report["decision_ranges"] = decision_report(design, thresholds)
    return json.loads(json.dumps(report))   # exactly what report.json holds


@pytest.fixture(scope="module")
def hand(paper_design):
    return _hand_report(paper_design("actuator"))


def _figures(folder: Path, names) -> dict[str, bytes]:
    """One small PNG per figure name, each different, drawn with matplotlib."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for k, name in enumerate(names):
        fig, ax = plt.subplots(figsize=(2 + k, 1.5))
        ax.plot([0, 1], [0, k])
        fig.savefig(folder / f"{name}.png", dpi=50)
        plt.close(fig)
        out[name] = (folder / f"{name}.png").read_bytes()
    return out


def check_run_page(path: Path, reports: list[dict], figures: list[dict[str, bytes]]) -> None:
    """Everything a run's report.html must hold: well-formed, the verdict first, per scenario the
    thresholds, the ranges, each episode (observed beside expected), the outside times and the figures,
    each number equal to report.json's at the precision printed."""
    page = read_page(path)
    assert page.ids[0] == "verdict" and page.tags.index("section") < page.tags.index("table")
    for report in reports:
        sc = report["scenario"]
        p = pairs(report)
        assert f"{p['isolated']} isolated" in page.text or f"isolated: {p['isolated']} of {p['in_reach']}" in page.text
        rows = page.table(f"thresholds-{sc}")
        assert [r["agent"] for r in rows] == list(report["thresholds"])
        for r in rows:
            c = report["threshold_calibration"][r["agent"]]
            assert close(r["J_th"], report["thresholds"][r["agent"]])
            assert close(r["largest sup of J"], report["calibration"]["sup_J"][r["agent"]])
            assert r["validation runs with an alarm"] == f"{c['validation_runs_with_alarm']} of {c['validation_runs']}"
            lo, hi = r["Clopper–Pearson interval"].strip("[]").split(", ")
            assert close(lo, c["measured_interval_per_run"][0], 2) and close(hi, c["measured_interval_per_run"][1], 2)
        ranges = report["isolation_ranges"]["ranges"]
        rows = page.table(f"ranges-{sc}")
        assert len(rows) == len(ranges)
        for r, want in zip(rows, ranges):
            assert (r["fault"], r["agent"]) == (f"f{want['fault_agent']}", str(want["agent"]))
            assert close(r["listed amplitude"], want["amplitude"]) and close(r["a_detect"], want["a_detect"], 3)
            assert close(r["a_leak"], want["a_leak"], 3) and close(r["a_leak_pulse"], want["a_leak_pulse"], 3)
            assert r["listed amplitude inside"] == ("yes" if want["in_range"] else "NO")
        if "decision_ranges" in report:
            want_rows = report["decision_ranges"]["ranges"]
            rows = page.table(f"decisions-{sc}")
            assert len(rows) == len(want_rows) and want_rows
            for r, want in zip(rows, want_rows):
                assert (r["fault"], r["agent"]) == (f"f{want['fault_agent']}", str(want["agent"]))
                assert close(r["listed amplitude"], want["amplitude"])
                spans = [] if r["decision names the faulty agent for"] == "empty" else \
                    [x.strip("[)").split(", ") for x in r["decision names the faulty agent for"].split(" ∪ ")]
                assert len(spans) == len(want["intervals"])
                for (lo, hi), (wlo, whi) in zip(spans, want["intervals"]):
                    assert close(lo, wlo, 3) and close(hi, whi, 3)
                assert r["at the listed amplitude it names"] == ("nobody" if want["decision"] == 0
                                                                 else f"agent {want['decision']}")
                assert r["listed amplitude inside"] == ("yes" if want["in_range"] else "NO")
            for w in report["decision_ranges"]["warnings"]:
                assert w in page.text
        for i, plant in (report.get("external_plants") or {}).items():
            row = next(r for r in page.table(f"plants-{sc}") if r["agent"] == i)
            c, j = report["plant_check"][i], report["fault_free_J_vs_design_model"]["agents"][i]
            assert row["FMU"] == Path(plant["fmu"]).name and row["plant check"] == c["verdict"]
            assert close(row["largest mismatch"], c["largest_mismatch"], 3)
            assert close(row["fault-free sup of J measured"], j["measured_sup_J"], 3)
            assert close(row["predicted"], j["predicted_sup_J"], 3)
            for w in c["warnings"]:
                assert w in page.text
        for n, ep in enumerate(report["episodes"]):
            rows = page.table(f"episode-{sc}-{n + 1}")
            assert [r["agent"] for r in rows] == list(ep["patterns"])
            for r in rows:
                i = r["agent"]
                assert r["observed pattern"] == " ".join("".join(map(str, b)) for b in ep["patterns"][i])
                assert r["expected signature"] == " ".join("".join(map(str, b)) for b in ep["paper_patterns"][i])
                assert share(r["named the faulty agent"], ep["named_faulty_share"][i])
                assert share(r["named nobody"], ep["named_nobody_share"][i])
                assert share(r["named another"], ep["named_other_share"][i])
                assert delay(r["detected after"], ep["detection_delay"][i])
                assert delay(r["isolated after"], ep["isolation_delay"][i])
                assert r["verdict"] == agent_verdict(ep, i)
            for d in ep["differences_from_paper"]:
                assert d["reason"] in page.text
        outside = report["outside_episodes"]
        for r in page.table(f"outside-{sc}"):
            assert delay(r["false-alarm time"], outside["false_alarm_time"][r["agent"]])
            assert delay(r["wrong naming time"], outside["wrong_naming_time"][r["agent"]])
    images = embedded_pngs(page)
    want = [blob for f in figures for name in RUN_FIGURES if name in f for blob in [f[name]]]
    assert images == want
    for blob in images:
        w, h = decode_png(blob)
        assert w > 50 and h > 50


def test_a_run_page_holds_the_numbers_of_its_report(hand, tmp_path):
    figures = _figures(tmp_path / "figs", RUN_FIGURES)
    path = write_run_page(tmp_path / "report.html", [hand], [tmp_path / "figs"], spec_name="paper")
    check_run_page(path, [hand], [figures])
    page = read_page(path)
    # the verdict says who did not isolate, and the page tells the miss and the wrong naming apart
    assert "NOT all isolated: 11 of 12 (agent, episode) pairs in reach" in page.text
    assert ("NOT isolated: agent 3 in episode f4 on [30, 40) s (named nobody 90 %, another agent 0 %, "
            "agent 4 10 % of the time)") in page.text
    assert "wrong naming time agent 2 0.5 s" in page.text
    assert "false alarms in 1 of 4 fault-free validation (run, agent) pairs" in page.text
    assert hand["episodes"][0]["differences_from_paper"], "the hand report should differ from the signature"
    assert 'class="verdict bad"' in path.read_text()


def test_a_run_without_figures_says_so_and_an_isolated_run_says_isolated(paper_design, tmp_path):
    report = _hand_report(paper_design("actuator"), miss=False)
    path = write_run_page(tmp_path / "report.html", [report], [None])
    check_run_page(path, [report], [{}])
    page = read_page(path)
    assert page.images == [] and "No PNG figures in this run's folder" in page.text
    assert "Isolated: 12 of 12 (agent, episode) pairs in reach" in page.text and 'verdict good' in path.read_text()


def test_plant_fmus_and_their_warnings_are_on_the_page_and_in_the_verdict(hand, tmp_path, capsys):
    """A report whose agent 2 ran on a plant FMU (the plant fields as the run writes them, values by hand):
    the page has the plant check's figures, and its warning reaches the verdict and the console."""
    warning = "input u[1] -> y[2]: the FMU's response is 4.2 % off the design model's"
    report = dict(hand, external_plants={"2": {"fmu": "/x/Plant2.fmu", "fmi": "2.0", "design_model": "the spec's matrices"}},
                  plant_check={"2": {"fmu": "/x/Plant2.fmu", "fmi": "2.0", "horizon": 12.0, "step": 0.01,
                                     "tolerance": 0.1, "warn": 0.02, "operating_point": {"mismatch": {}},
                                     "pairs": [], "unchecked": [], "largest_mismatch": 0.0421, "verdict": "warn",
                                     "refused": False, "warnings": [warning]}},
                  fault_free_J_vs_design_model={"what": "...", "agents": {
                      "2": {"predicted_sup_J": 0.0171, "measured_sup_J": 0.0188, "ratio": 0.0188 / 0.0171,
                            "neighbourhood_on_plant_fmus": [2]}}})
    path = write_run_page(tmp_path / "report.html", [report], [None])
    check_run_page(path, [report], [{}])
    page = read_page(path)
    assert f"WARNING (actuator): agent 2's plant FMU Plant2.fmu: {warning}" in page.text
    print_brief(report, Path("o/report.html"))
    assert f"WARNING: agent 2's plant FMU Plant2.fmu: {warning}" in capsys.readouterr().out


def test_text_from_the_spec_is_escaped(hand, tmp_path):
    path = write_run_page(tmp_path / "report.html", [hand], [None], spec_name="<script>alert(1)</script>")
    page = read_page(path)
    assert "script" not in page.tags and "spec <script>alert(1)</script>" in page.text


def test_the_console_summary_starts_with_the_verdict_and_the_page(hand, capsys):
    print_brief(hand, Path("out/actuator/report.html"))
    lines = [x for x in capsys.readouterr().out.splitlines() if x.strip()]
    assert lines[0] == ("== scenario actuator (engine hand): NOT isolated: 1 of 12 (agent, episode) pairs in reach "
                        "(11 isolated) ==")
    assert lines[1] == "report: out/actuator/report.html"
    brief = "\n".join(lines)
    assert "NOT isolated: agent 3 in episode f4 on [30, 40) s" in brief
    assert "thresholds J_th = " in brief and "fault of agent 4 (actuator) on [30, 40) s" in brief
    assert "unlike the paper" not in brief and "certified isolation ranges" not in brief
    n = len(hand["episodes"][0]["differences_from_paper"])
    assert f"{n} channels unlike the expected signature: why, in the report" in brief
    print_summary(hand)   # the --verbose form keeps every explanation
    full = capsys.readouterr().out
    assert full.count("unlike the paper") == sum(len(ep["differences_from_paper"]) for ep in hand["episodes"])
    assert "certified isolation ranges" in full and len(full.splitlines()) > len(lines)


@pytest.mark.parametrize("verbose", [False, True])
def test_masfdi_run_writes_the_pages_and_prints_the_chosen_form(hand, tmp_path, monkeypatch, capsys, verbose):
    """``masfdi run`` around its scenarios (the designs and scenario runs replaced by the hand report, the
    sensor one a relabelled copy): the top-level report.html covers both, the console form follows --verbose."""
    import masfdi.jobs.workflow as wf
    figures = {}

    def fake_run(design, out_dir, **kwargs):
        scenario = design.spec.scenario
        (out_dir / "results.csv").write_text("time,agent1_observer.decision\n0,0\n")
        figures[scenario] = _figures(out_dir, RUN_FIGURES)
        return dict(hand, scenario=scenario)

    monkeypatch.setattr(wf, "design_network", lambda spec: SimpleNamespace(spec=spec))
    monkeypatch.setattr(wf, "_run_scenario", fake_run)
    out = tmp_path / "o"
    assert main(["run", "--out", str(out)] + (["--verbose"] if verbose else [])) == 0
    text = capsys.readouterr().out
    reports = [dict(hand, scenario="actuator"), dict(hand, scenario="sensor")]
    check_run_page(out / "report.html", reports, [figures["actuator"], figures["sensor"]])
    assert json.loads((out / "report.json").read_text()) == reports
    assert f"report: {out / 'report.html'}" in text and f"report: {out / 'actuator' / 'report.html'}" in text
    assert ("unlike the paper" in text) is verbose
    assert text.lstrip().splitlines()[0].startswith("== scenario actuator" if not verbose else "report: ")


def _short_spec(path: Path):
    from masfdi.model.spec import load_spec
    return load_spec(short_toml(path))


@pytest.mark.slow
def test_a_campaign_page_holds_the_numbers_of_campaign_json(tmp_path, paper_design):
    from masfdi.campaign.runner import run_campaign
    spec = _short_spec(tmp_path / "short.toml")
    design = replace(paper_design("actuator"), spec=spec.for_scenario("actuator"))
    r = run_campaign(spec, tmp_path / "camp", seeds=1, amplitudes=(0.25, 1.0), engine="numpy", workers=1,
                     thresholds={1: 0.012, 2: 0.0058, 3: 0.0059, 4: 0.0067}, thresholds_source="test",
                     design=design, plots=True)
    s = json.loads((tmp_path / "camp" / "campaign.json").read_text())
    assert tmp_path / "camp" / "report.html" in r.files
    page = read_page(tmp_path / "camp" / "report.html")
    assert page.ids[0] == "verdict"
    ov = s["isolated"]["overall"]
    head = "Isolated" if ov["count"] == ov["of"] else "NOT all isolated"
    assert f"{head}: {ov['count']} of {ov['of']} (case, agent) pairs" in page.text
    assert ov["count"] < ov["of"], "at a quarter of the amplitude some agent should miss: the page must say NOT"

    def rate(cell, r):
        return cell.startswith(f"{r['count']} of {r['of']} ") or (r["rate"] is None and cell == f"– (0 of {r['of']})")

    rows = page.table("campaign-false-alarms")
    assert rate(rows[0]["runs with a false alarm"], s["false_alarm"]["overall"])
    for row, (i, want) in zip(rows[1:], s["false_alarm"]["per_agent"].items()):
        assert row["who"] == f"agent {i}" and rate(row["runs with a false alarm"], want)
    rows = iter(page.table("campaign-missed"))
    for label, m in s["missed_detection"].items():
        for a, want in m["by_factor"].items():
            row = next(rows)
            assert (row["fault"], row["faulty agent"], row["amplitude factor"]) == (label, str(m["agent"]), a)
            assert rate(row["missed (network)"], want["network"])
            assert rate(row["every agent isolated"], want["isolated_all_agents"])
    rows = iter(page.table("campaign-delays"))
    for label in s["detection_delay"]:
        for q in (s["detection_delay"][label]["network"], s["isolation_delay"][label]["all_agents"]):
            row = next(rows)
            assert (row["n"], row["never"]) == (str(q["n"]), str(q["never"]))
            assert all(close(row[k], q[k], 3) if q[k] is not None else row[k] == "–" for k in ("p10", "p50", "max"))
    conf = s["confusion"]["counts"]
    rows = page.table("campaign-confusion")
    assert [r["true faulty agent"] for r in rows] == list(conf)
    for row in rows:
        assert [int(row[f"named {c}"]) for c in conf[row["true faulty agent"]]] == list(conf[row["true faulty agent"]].values())
    images = embedded_pngs(page)
    assert images == [(tmp_path / "camp" / f"{name}.png").read_bytes() for name in CAMPAIGN_FIGURES]
    assert all(min(decode_png(b)) > 100 for b in images)
    # without plots, stale figures in the folder are not this campaign's: the page shows none
    write_campaign_page(tmp_path / "camp" / "again.html", s, None)
    assert read_page(tmp_path / "camp" / "again.html").images == []


def test_spec_warnings_lead_the_verdict_the_page_and_the_summary(hand, tmp_path, capsys):
    """What is legal but defeats the purpose (masfdi.model.spec.purpose_warnings) is in the verdict's warnings,
    on the page and in the console's brief summary."""
    from masfdi.report.html import verdict
    report = dict(hand, spec_warnings=["spec.toml: evaluation.confirm_time: no agent can name this fault"])
    assert verdict(report)["warnings"][0] == report["spec_warnings"][0]
    page = read_page(write_run_page(tmp_path / "report.html", [report], [None], spec_name="paper"))
    assert report["spec_warnings"][0] in page.text
    print_brief(report, tmp_path / "report.html")
    assert f"WARNING: {report['spec_warnings'][0]}" in capsys.readouterr().out


def test_a_scenario_without_faults_is_not_reported_as_isolated():
    """A spec with no faults printed "isolated: 0 of 0 (agent, episode) pairs in reach", which reads like a verdict."""
    from masfdi.report.html import isolation_line
    none = {"all_isolated": True, "not_isolated": [], "pairs": {"isolated": 0, "in_reach": 0, "out_of_reach": 0,
                                                               "out_of_reach_named_someone": 0}}
    assert isolation_line(none) == "no fault to isolate: the scenario lists none (false alarms only)"
    some = {**none, "pairs": {**none["pairs"], "isolated": 3, "in_reach": 3}}
    assert isolation_line(some) == "isolated: 3 of 3 (agent, episode) pairs in reach"
