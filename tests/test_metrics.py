"""Episode metrics on synthetic decision traces: the isolation verdict, the shares, the delays, the report
and the printed summary. Results objects are built by hand; no simulation."""
import numpy as np
import pytest

from masfdi import thresholds as th
from masfdi.cli import _print_summary
from masfdi.isolation import (_explain, agent_episode, evaluate, isolated, observer, run_maxima,
                              share_after_isolation)
from masfdi.results import Results
from masfdi.workflow import report_dict

H = 0.01


def trace(*parts):
    """Concatenate (value, samples) runs into one decision trace."""
    return np.concatenate([np.full(n, v, dtype=float) for v, n in parts])


def test_named_nobody_most_of_the_time_is_not_isolated():
    named = trace((0, 20), (3, 80), (0, 900))  # right for 0.8 s of a 10 s fault, nobody for the rest
    assert not isolated(named, 3)
    m = agent_episode(np.arange(1000) * H + 30.0, named, named > 0, 3, 30.0)
    assert (m.named_faulty, m.named_nobody, m.named_other) == pytest.approx((0.08, 0.92, 0.0))
    assert m.isolation_delay == pytest.approx(0.2) and m.most_named == 3 and not m.isolated


def test_named_right_after_a_delay_is_isolated():
    named = trace((0, 40), (2, 960))
    alarm = trace((0, 10), (1, 990)) > 0
    m = agent_episode(np.arange(1000) * H + 10.0, named, alarm, 2, 10.0)
    assert m.isolated and m.share_after_isolation == 1.0
    assert m.detection_delay == pytest.approx(0.1) and m.isolation_delay == pytest.approx(0.4)
    assert m.named_faulty == pytest.approx(0.96) and m.named_nobody == pytest.approx(0.04)


def test_boundary_of_ninety_percent():
    at = trace((0, 50), (1, 90), (0, 10))       # from the first naming: 90 of 100 samples
    below = trace((0, 50), (1, 89), (4, 11))    # 89 of 100
    assert isolated(at, 1) and share_after_isolation(at, 1) == pytest.approx(0.9)
    assert not isolated(below, 1) and share_after_isolation(below, 1) == pytest.approx(0.89)
    m = agent_episode(np.arange(below.size) * H, below, below > 0, 1, 0.0)
    assert m.named_other == pytest.approx(0.11 * 100 / 150)


def test_never_named_and_wrongly_named():
    assert not isolated(trace((0, 100)), 2) and share_after_isolation(trace((0, 100)), 2) is None
    wrong = trace((4, 100))
    m = agent_episode(np.arange(100) * H, wrong, wrong > 0, 2, 0.0)
    assert not m.isolated and m.isolation_delay is None and m.most_named == 4 and m.named_other == 1.0
    with pytest.raises(ValueError, match="equally long"):
        agent_episode(np.arange(3) * H, np.zeros(2), np.zeros(3), 1, 0.0)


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
    assert f4.isolation_delay == pytest.approx(1.0) and f4.share_after_isolation == pytest.approx(1 / 9)
    assert ev.episodes[0].agents[1].isolation_delay == pytest.approx(0.5) and ev.episodes[0].all_isolated
    assert ev.wrong_naming_time == {1: 0.0, 2: 0.5, 3: 0.0, 4: 0.0}

    maxima = run_maxima([res], models, design.spec.evaluation.t_skip)
    assert maxima[2][0] == pytest.approx(0.002)
    choices = {i: th.margin_threshold(m, 1.2) for i, m in maxima.items()}
    report = report_dict(design, choices, maxima, 0.0, {i: 0 for i in maxima}, ev, ([1], [2]), "hand")
    assert report["all_isolated"] is False
    assert report["not_isolated"] == [{"fault_agent": 4, "start": 30.0, "agent": 3, "named_nobody_share": 0.9,
                                       "named_other_share": 0.0, "named_faulty_share": pytest.approx(0.1)}]
    assert report["episodes"][1]["isolated"] == {"1": True, "2": True, "3": False, "4": True}
    assert "decisions" not in report["episodes"][0]
    _print_summary(report)
    out = capsys.readouterr().out
    assert "NOT isolated: 1 of 12 (agent, episode) pairs" in out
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
    maxima = run_maxima([res], models, design.spec.evaluation.t_skip)
    choices = {i: th.margin_threshold(m, 1.2) for i, m in maxima.items()}
    _print_summary(report_dict(design, choices, maxima, 0.0, {i: 0 for i in maxima}, ev, ([1], [2]), "hand"))
    out = capsys.readouterr().out
    assert "isolated: 12 of 12 (agent, episode) pairs" in out and "NOT" not in out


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
    from masfdi.workflow import choose_thresholds
    choices = choose_thresholds(spec, maxima)
    report = report_dict(design, choices, maxima, 0.25, {1: 1, 2: 0, 3: 0, 4: 0}, ev, (list(range(12)), [0, 1, 2, 3]),
                         "hand")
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
    _print_summary(report)
    out = capsys.readouterr().out
    assert "false-alarm target: 0.01 per agent per 3600 s at confidence 0.9" in out
    assert f"order-statistic bound needs {th.runs_needed(p_run, 0.9)} runs" in out
    assert "1 of 4 [" in out
