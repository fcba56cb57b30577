"""Both paper scenarios end to end: design, FMUs, calibration, co-simulation, isolation, report.

Fewer calibration seeds than the default keep this under a minute; the
acceptance criteria are the issue's: every agent names the right faulty agent
in every fault episode, nobody names anyone outside them, and the fault
patterns match the paper's block for block.
"""
import json
import subprocess
import sys

import numpy as np

from masfdi.model.spec import default_spec
from test_report_html import check_run_page
from masfdi.jobs.workflow import read_report, run_scenario
import pytest


def check_acceptance(report: dict):
    assert set(report) >= {"scenario", "thresholds", "false_alarm_rate", "episodes"}
    assert set(report["thresholds"]) == {"1", "2", "3", "4"}
    assert all(v > 0 for v in report["thresholds"].values())
    assert 0.0 <= report["false_alarm_rate"] <= 1.0
    assert [(e["fault_agent"], e["start"], e["stop"]) for e in report["episodes"]] == [
        (1, 10.0, 20.0), (4, 30.0, 40.0), (3, 60.0, 70.0)]
    for ep in report["episodes"]:
        assert ep["isolated"] == {str(i): True for i in (1, 2, 3, 4)}, ep
        assert all(v >= 0.9 for v in ep["share_after_isolation"].values()), ep
        for i, pattern in ep["patterns"].items():
            blocks = [int(any(b)) for b in pattern]
            paper = [int(any(b)) for b in ep["paper_patterns"][i]]
            assert blocks == paper, (ep["fault_agent"], i, pattern)
        # Agents that see the fault in their own residual detect it, within a second.
        for i, pattern in ep["patterns"].items():
            if any(any(b) for b in pattern):
                assert 0.0 <= ep["detection_delay"][i] < 1.0
        listed = {(d["agent"], d["neighbor"], d["channel"]) for d in ep["differences_from_paper"]}
        unlike = {(int(i), j, k + 1) for i, p in ep["patterns"].items()
                  for b, j in enumerate(default_spec().agent(int(i)).neighbors)
                  for k in range(2) if p[b][k] != ep["paper_patterns"][i][b][k]}
        assert listed == unlike and all(d["reason"] for d in ep["differences_from_paper"])
    assert all(v == 0.0 for v in report["outside_episodes"]["wrong_naming_time"].values())
    # every agent's decision is certified for every listed fault, and every agent isolated it
    decisions = report["decision_ranges"]
    assert decisions["rule"] == "exact" and decisions["warnings"] == []
    assert {(r["fault_agent"], r["agent"]) for r in decisions["ranges"]} == {
        (e["fault_agent"], int(i)) for e in report["episodes"] for i in e["isolated"]}
    assert all(r["in_range"] and r["decision"] == r["fault_agent"] for r in decisions["ranges"])


@pytest.mark.slow
def test_sensor_scenario_through_the_api(tmp_path):
    report = run_scenario(default_spec(), "sensor", tmp_path, seeds=2, backend="native")  # the CLI test below: pythonfmu
    check_acceptance(report)
    assert report == read_report(tmp_path / "report.json")
    header = (tmp_path / "results.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time" and "agent1_observer.decision" in header and "agent4_plant.x[3]" in header
    for png in ("residual_evaluation.png", "decisions.png", "estimation_errors.png", "topology.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    # report.html: the report's numbers, and every figure embedded as the PNG file it is
    check_run_page(tmp_path / "report.html", [report],
                   [{n: (tmp_path / f"{n}.png").read_bytes() for n in ("residual_evaluation", "decisions",
                                                                      "estimation_errors", "topology")}])


@pytest.mark.slow
def test_actuator_scenario_through_the_cli(tmp_path):
    out = tmp_path / "out"
    # the fault run through the pythonfmu FMUs, as `masfdi run` does; the calibration on the batched engine
    # (the same maxima to rounding: tests/test_campaign_batch.py), through the FMUs in test_one_path.py
    proc = subprocess.run([sys.executable, "-m", "masfdi", "run", "--scenario", "actuator", "--seeds", "2",
                           "--calibration-engine", "batch", "--out", str(out), "--no-plots"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "actuator" / "report.json").read_text())
    check_acceptance(report)
    assert json.loads((out / "report.json").read_text()) == [report]   # the same layout as a run of all scenarios
    assert "thresholds J_th =" in proc.stdout and "fault of agent 4" in proc.stdout
    # the console starts with the verdict and the page; the per-channel explanations are in the page only
    first = proc.stdout.lstrip().splitlines()[:2]
    assert first == ["== scenario actuator (engine fmpy): isolated: 12 of 12 (agent, episode) pairs in reach ==",
                     f"report: {out / 'actuator' / 'report.html'}"]
    assert "unlike the paper" not in proc.stdout and f"report: {out / 'report.html'}" in proc.stdout
    for page in (out / "report.html", out / "actuator" / "report.html"):
        check_run_page(page, [report], [{}])
    assert json.loads((out / "status.json").read_text()) == {"state": "complete"}
    assert json.loads((out / "actuator" / "status.json").read_text()) == {"state": "complete"}
    # the folder's FMUs carry the calibrated thresholds (and say nothing of a missing one)
    network = json.loads((out / "actuator" / "fmus" / "network.json").read_text())
    assert {i: network["parameters"][f"agent{i}_observer"]["J_th"] for i in (1, 2, 3, 4)} == \
        {int(i): v for i, v in report["thresholds"].items()}


@pytest.mark.slow
def test_same_spec_and_seed_give_bit_identical_results(tmp_path):
    from masfdi.design.synthesis import design_network
    from masfdi.build_fmus.builder import build_network
    from masfdi.network import run_parameters
    from masfdi.orchestrator.master import run_network
    design = design_network(default_spec().for_scenario("actuator"))
    net = build_network(design, tmp_path / "fmus")
    params = run_parameters(design, seed=5, thresholds={1: 0.01, 2: 0.01, 3: 0.01, 4: 0.01})
    a = run_network(net, stop_time=12.0, parameters=params)
    b = run_network(net, stop_time=12.0, parameters=params)
    for name in a.signals:
        assert np.array_equal(a.signals[name], b.signals[name]), name
    c = run_network(net, stop_time=12.0, parameters=run_parameters(design, seed=6, thresholds=None))
    assert not np.array_equal(a.signals["agent1_plant.x[1]"], c.signals["agent1_plant.x[1]"])


def test_bad_run_arguments_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "masfdi", "run", "--seeds", "0", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "seeds" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
