"""Episode metrics on synthetic decision traces: the isolation verdict, the shares, the delays, the report
and the printed summary. Results objects are built by hand; no simulation."""
import numpy as np
import pytest

from masfdi.evaluation import thresholds as th
from masfdi.report.summary import print_summary
from masfdi.evaluation.calibration import Calibration, choose_thresholds
from masfdi.evaluation.isolation import _explain, agent_episode, evaluate, in_reach, isolated, observer, output_rows, run_maxima, share_after_isolation
from masfdi.model.spec import Fault
from masfdi.results import Results
from masfdi.jobs.workflow import report_dict

H = 0.01


def trace(*parts):
    """Concatenate (value, samples) runs into one decision trace."""
    return np.concatenate([np.full(n, v, dtype=float) for v, n in parts])


def episode(named, alarm, faulty, start, reachable=True):
    """agent_episode of a whole run whose observer steps in [start, start + len(named) h) decided ``named``.

    A record row at t_n holds the observer outputs of the step at t_(n-1): the trace goes into the rows
    after the fault's first step, and delays count to the row that shows the naming."""
    k0 = round(start / H)
    n = k0 + len(named) + 50
    t = np.arange(n) * H
    full_named, full_alarm = np.zeros(n), np.zeros(n, dtype=bool)
    full_named[k0 + 1:k0 + 1 + len(named)] = named
    full_alarm[k0 + 1:k0 + 1 + len(named)] = alarm
    fault = Fault(faulty, "actuator", (1.0,), start, start + len(named) * H)
    return agent_episode(t, H, full_named, full_alarm, fault, tail=0.0, reachable=reachable)


def test_named_nobody_most_of_the_time_is_not_isolated():
    named = trace((0, 20), (3, 80), (0, 900))  # right for 0.8 s of a 10 s fault, nobody for the rest
    assert not isolated(named, 3)
    m = episode(named, named > 0, 3, 30.0)
    assert (m.named_faulty, m.named_nobody, m.named_other) == pytest.approx((0.08, 0.92, 0.0))
    assert m.isolation_delay == pytest.approx(0.21) and m.most_named == 3 and not m.isolated
    assert m.verdict == "not isolated"


def test_named_right_after_a_delay_is_isolated():
    named = trace((0, 40), (2, 960))
    alarm = trace((0, 10), (1, 990)) > 0
    m = episode(named, alarm, 2, 10.0)
    assert m.isolated and m.share_after_isolation == 1.0 and m.verdict == "isolated"
    assert m.detection_delay == pytest.approx(0.11) and m.isolation_delay == pytest.approx(0.41)
    assert m.named_faulty == pytest.approx(0.96) and m.named_nobody == pytest.approx(0.04)


def test_boundary_of_ninety_percent():
    at = trace((0, 50), (1, 90), (0, 10))       # from the first naming: 90 of 100 samples
    below = trace((0, 50), (1, 89), (4, 11))    # 89 of 100
    assert isolated(at, 1) and share_after_isolation(at, 1) == pytest.approx(0.9)
    assert not isolated(below, 1) and share_after_isolation(below, 1) == pytest.approx(0.89)
    m = episode(below, below > 0, 1, 0.0)
    assert m.named_other == pytest.approx(0.11 * 100 / 150)


def test_never_named_and_wrongly_named():
    assert not isolated(trace((0, 100)), 2) and share_after_isolation(trace((0, 100)), 2) is None
    wrong = trace((4, 100))
    m = episode(wrong, wrong > 0, 2, 0.0)
    assert not m.isolated and m.isolation_delay is None and m.most_named == 4 and m.named_other == 1.0
    with pytest.raises(ValueError, match="equally long"):
        agent_episode(np.arange(3) * H, H, np.zeros(2), np.zeros(3), Fault(1, "actuator", (1.0,), 0.0, 0.02), 0.0)


def test_out_of_reach_is_its_own_verdict():
    silent = episode(trace((0, 100)), np.zeros(100, dtype=bool), 2, 1.0, reachable=False)
    assert silent.verdict == "out of reach" and not silent.isolated and silent.named_nobody == 1.0
    # out of reach and named someone: still out of reach, and the share says it named another agent
    wrong = episode(trace((0, 90), (3, 10)), np.zeros(100, dtype=bool), 2, 1.0, reachable=False)
    assert wrong.verdict == "out of reach" and wrong.named_other == pytest.approx(0.1)


def test_the_window_rows_follow_the_step_grid_of_the_fmus():
    t = np.arange(2001) * H
    rows = output_rows(t, H, 5.004)          # flags can be raised from step first_step(5.004) = 501 on
    assert np.flatnonzero(rows)[0] == 502    # which the row at t_502 shows
    on = output_rows(t, H, 10.0, 12.0)
    assert np.flatnonzero(on)[[0, -1]].tolist() == [1001, 1200] and on.sum() == 200


def test_in_reach_on_a_chain():
    """On a chain 1-2-3-4-5-6, Algorithm 1 at agent i reads the patterns of i and its neighbours:
    a fault of agent 1 is in reach of agents 1, 2, 3 only (agent 3 reads agent 2's pattern)."""
    from masfdi.model.spec import parse_spec
    from masfdi.model.relative import relative_model
    agents = [{"id": i, "neighbors": [j for j in (i - 1, i + 1) if 1 <= j <= 6], "A": [[-1.0]], "B": [[1.0]],
               "C": [[1.0]], "u": [1.0], "Bf": [[1.0]], "Bd": [[0.1]], "Df": [[0.0]],
               "Dd": [[0.0]], "x0": [0.0]} for i in range(1, 7)]
    spec = parse_spec({"agents": agents, "faults": [{"agent": 1, "kind": "actuator", "amplitude": 1.0,
                                                     "start": 10.0, "stop": 20.0}]}, "chain")
    models = {i: relative_model(spec, i) for i in spec.ids}
    assert [i for i in spec.ids if in_reach(models, i, 1)] == [1, 2, 3]
    assert [i for i in spec.ids if in_reach(models, i, 3)] == [1, 2, 3, 4, 5]


def test_explanation_compares_the_steady_state_effect_with_the_threshold():
    leak = _explain(1, 2, 1, True, peak=0.12, effect=0.10, threshold=0.074)["reason"]
    assert "leaks" in leak and "noise" not in leak
    noise = _explain(1, 2, 1, True, peak=0.08, effect=0.01, threshold=0.074)["reason"]
    assert "noise peak" in noise
    both = _explain(1, 2, 1, True, peak=0.08, effect=0.01, threshold=0.074, concurrent=(3,))["reason"]
    assert "the fault of agent 3 acts in the same interval" in both and "noise peak" not in both
    assert "below J_th" in _explain(1, 2, 1, False, peak=0.01, effect=0.005, threshold=0.074)["reason"]
    assert "too short" in _explain(1, 2, 1, False, peak=0.07, effect=0.1, threshold=0.074)["reason"]


def _hand_results(design, named_by_agent, stop=80.0):
    t = np.arange(int(round(stop / H)) + 1) * H
    signals = {}
    for a in design.agents:
        m = a.model
        for c in range(m.nz):
            signals[f"{observer(m.agent)}.J[{c + 1}]"] = np.full(t.size, 0.001 * m.agent)
            signals[f"{observer(m.agent)}.flag[{c + 1}]"] = np.zeros(t.size)
        signals[f"{observer(m.agent)}.decision"] = named_by_agent(m.agent, t)
    return Results(t, signals)


def hand_calibration(design, maxima):
    """A margin-rule Calibration of one calibration and one validation run (no false alarm)."""
    choices = {i: th.margin_threshold(m, 1.2) for i, m in maxima.items()}
    return Calibration("hand", [1], [2], maxima, {i: np.zeros(1) for i in maxima}, choices)


def test_evaluate_report_and_summary_say_plainly_who_did_not_isolate(paper_design, capsys):
    design = paper_design("actuator")   # faults of agents 1 on [10, 20), 4 on [30, 40), 3 on [60, 70)

    def named(agent, t):
        d = np.zeros(t.size)
        for f in design.spec.faults:
            on = (t >= f.start + 0.5) & (t < f.stop)
            d[on] = f.agent
        if agent == 3:  # agent 3 names agent 4 for 1 s of f4, nobody for the rest: not isolated
            d[(t >= 30.0) & (t < 40.0)] = 0
            d[(t >= 31.0) & (t < 32.0)] = 4
        if agent == 2:  # agent 2 names someone outside the episodes for 0.5 s
            d[(t >= 50.0) & (t < 50.5)] = 1
        return d

    res = _hand_results(design, named)
    models = [a.model for a in design.agents]
    thresholds = {a.model.agent: 1.0 for a in design.agents}
    ev = evaluate(res, design.spec, models, {a.model.agent: a.L for a in design.agents}, thresholds)
    assert [(ep.fault.agent, i) for ep, i in ev.not_isolated()] == [(4, 3)]
    f4 = ev.episodes[1].agents[3]
    assert f4.named_faulty == pytest.approx(0.1) and f4.named_nobody == pytest.approx(0.9)
    assert f4.isolation_delay == pytest.approx(1.0) and f4.share_after_isolation == pytest.approx(100 / 901)  # rows 3100..4000 of the steps 3000..3999
    assert ev.episodes[0].agents[1].isolation_delay == pytest.approx(0.5) and ev.episodes[0].all_isolated
    assert ev.wrong_naming_time == {1: 0.0, 2: 0.5, 3: 0.0, 4: 0.0}

    maxima = run_maxima([res], models, design.spec.evaluation.t_skip, H)
    assert maxima[2][0] == pytest.approx(0.002)
    report = report_dict(design, hand_calibration(design, maxima), ev)
    assert report["all_isolated"] is False
    assert report["not_isolated"] == [{"fault_agent": 4, "start": 30.0, "agent": 3, "named_nobody_share": 0.9,
                                       "named_other_share": 0.0, "named_faulty_share": pytest.approx(0.1)}]
    assert report["episodes"][1]["isolated"] == {"1": True, "2": True, "3": False, "4": True}
    assert report["episodes"][1]["verdict"]["3"] == "not isolated" and report["out_of_reach"] == []
    assert report["pairs"] == {"total": 12, "in_reach": 12, "isolated": 11, "out_of_reach": 0,
                               "out_of_reach_named_someone": 0}
    assert "decisions" not in report["episodes"][0]
    print_summary(report)
    out = capsys.readouterr().out
    assert "NOT isolated: 1 of 12 (agent, episode) pairs in reach" in out
    assert ("NOT isolated: agent 3 in episode f4 on [30, 40) s (named nobody 90%, another agent 0%, "
            "agent 4 10% of the time)") in out
    assert "isolated: 12 of 12" not in out and "wrong naming time agent 2 0.5 s" in out


def test_summary_of_a_fully_isolated_run(paper_design, capsys):
    design = paper_design("actuator")

    def named(agent, t):
        d = np.zeros(t.size)
        for f in design.spec.faults:
            d[(t >= f.start + 0.3) & (t < f.stop)] = f.agent
        return d

    res = _hand_results(design, named)
    models = [a.model for a in design.agents]
    ev = evaluate(res, design.spec, models, {a.model.agent: a.L for a in design.agents},
                  {a.model.agent: 1.0 for a in design.agents})
    maxima = run_maxima([res], models, design.spec.evaluation.t_skip, H)
    print_summary(report_dict(design, hand_calibration(design, maxima), ev))
    out = capsys.readouterr().out
    assert "isolated: 12 of 12 (agent, episode) pairs in reach" in out and "NOT" not in out


def test_report_and_summary_with_a_false_alarm_target(paper_design, capsys):
    from dataclasses import replace
    design = paper_design("sensor")
    spec = design.spec
    spec = replace(spec, evaluation=replace(spec.evaluation, threshold_rule="gumbel", false_alarm_rate=0.01,
                                            false_alarm_period=3600.0, false_alarm_confidence=0.9))
    design = replace(design, spec=spec)
    res = _hand_results(design, lambda agent, t: np.zeros(t.size))
    models = [a.model for a in design.agents]
    ev = evaluate(res, spec, models, {a.model.agent: a.L for a in design.agents},
                  {a.model.agent: 1.0 for a in design.agents})
    rng = np.random.default_rng(0)
    maxima = {a.model.agent: 0.1 + 0.01 * rng.gumbel(size=12) for a in design.agents}
    choices = choose_thresholds(spec, maxima)
    # four validation runs; agent 1's first one is above its threshold, no other
    validation = {i: np.where(np.arange(4) == 0, 2.0 if i == 1 else 0.0, 0.0) for i in maxima}
    cal = Calibration("hand", list(range(12)), [0, 1, 2, 3], maxima, validation, choices)
    report = report_dict(design, cal, ev)
    assert report["false_alarm_rate"] == 1 / 16
    p_run = th.per_run_rate(0.01, 75.0, 3600.0)
    assert report["false_alarm_target"] == {"rate": 0.01, "period": 3600.0, "confidence": 0.9, "per_run": p_run,
                                            "run_length": 75.0,
                                            "runs_needed_order_statistic": th.runs_needed(p_run, 0.9)}
    one = report["threshold_calibration"]["1"]
    assert one["rule"] == "gumbel" and one["threshold"] == report["thresholds"]["1"] > maxima[1].max() * 0.9
    assert one["predicted_interval_per_run"][1] == pytest.approx(p_run, rel=1e-6)
    assert one["predicted_interval_per_period"][1] == pytest.approx(0.01, rel=1e-5)
    assert (one["validation_runs_with_alarm"], one["validation_runs"], one["measured_per_run"]) == (1, 4, 0.25)
    assert one["measured_interval_per_run"] == pytest.approx(list(th.clopper_pearson(1, 4, 0.9)))
    # The count the 4 validation runs should show, at the level of the (0.1, 0.9) interval of p.
    assert one["predicted_validation_count_level"] == pytest.approx(0.8)
    lo, hi = one["predicted_validation_count_interval"]
    assert [lo, hi] == list(th.predicted_count_interval(choices[1], 4, 0.8)) and 0 <= lo <= hi <= 4
    assert one["measured_inside_predicted_count_interval"] == (lo <= 1 <= hi)
    assert report["calibration"]["threshold_margin"] is None and report["calibration"]["threshold_rule"] == "gumbel"
    print_summary(report)
    out = capsys.readouterr().out
    assert "false-alarm target: 0.01 per agent per 3600 s at confidence 0.9" in out
    assert f"order-statistic bound needs {th.runs_needed(p_run, 0.9)} runs" in out
    assert "1 of 4 [" in out
