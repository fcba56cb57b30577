"""Decision rules (issue 25): Algorithm 1's exact rule and the nearest-hypothesis rule, and the decision-level
isolation range.

* ``decide`` under both rules on synthetic patterns (one partial neighbour, two, a tie), and against a direct
  reading of each rule's definition on every pattern one agent of the paper network can see;
* the spec's ``decision_rule`` / ``max_mismatched_blocks`` and their errors (one line through the CLI, exit 2);
* the decision range under the exact rule is the intersection of the pattern ranges (masfdi.design.isolation_range) of
  the agent and the neighbours it reads; block by block it agrees with their a_detect, a_leak, a_leak_pulse;
* the decision range of both rules against a brute-force amplitude sweep: noise-free simulations (the numpy
  reference) of a 3x3 grid of agents of order 1-4 with one weak agent, read at the end of each pulse.
"""
from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from masfdi.design.decision_range import decision_report, network_decision_ranges, network_onsets, pattern_onsets, _pulse_block_peaks
from masfdi.runtime import decide, mismatches, predicted_pattern
from masfdi.model.spec import Fault, SpecError, load_spec, parse_spec, spec_to_dict
from masfdi.design.isolation_range import network_ranges, pulse_leak
from test_spec import GOOD, write

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from networks import grid_fault_spec  # noqa: E402

PAPER = {1: (1, 2, 3, 4), 2: (2, 1, 3), 3: (3, 1, 2), 4: (4, 1)}


def seen_by(i, fired):
    """The patterns agent i of the paper network reads, ``fired`` = {agent: blocks}."""
    return {j: (PAPER[j], np.array(fired[j], dtype=bool)) for j in PAPER[i]}


def signature(fault):
    return {j: predicted_pattern(m, fault).astype(int).tolist() for j, m in PAPER.items()}


# --------------------------------------------------------------------------- decide

def test_one_partial_neighbour_silences_the_exact_rule_not_the_nearest():
    fired = signature(1)
    fired[4] = [0]  # agent 4 misses agent 1's fault: its only block stays quiet
    pats = seen_by(1, fired)
    assert decide(pats) == 0
    assert decide(pats, 1) == 1
    cand, counts = mismatches(pats)
    assert dict(zip(cand.tolist(), counts.tolist()))[1] == 1


def test_two_partial_neighbours_need_a_budget_of_two():
    fired = signature(1)
    fired[1], fired[3] = [1, 1, 0], [0, 0]  # agent 1 misses its block for agent 4, agent 3 its block for 1
    pats = seen_by(2, fired)
    assert decide(pats) == 0
    assert decide(pats, 1) == 0
    assert decide(pats, 2) == 1
    cand, counts = mismatches(pats)
    assert dict(zip(cand.tolist(), counts.tolist())) == {1: 2, 2: 3, 3: 5, 4: 4}


def test_two_partial_neighbours_can_make_another_hypothesis_as_near():
    # At agent 1: agents 2 and 3 both miss agent 1's fault; agent 1's pattern with every block lit is then
    # agent 4's fault with two leaking blocks, as near as agent 1's (2 blocks each): nobody, whatever the budget.
    fired = signature(1)
    fired[2], fired[3] = [0, 0], [0, 0]
    pats = seen_by(1, fired)
    cand, counts = mismatches(pats)
    assert dict(zip(cand.tolist(), counts.tolist()))[1] == dict(zip(cand.tolist(), counts.tolist()))[4] == 2
    assert [decide(pats, b) for b in (0, 1, 2, 3)] == [0, 0, 0, 0]


def test_a_tie_names_nobody():
    # Agent 1's own pattern alone with blocks 2 and 3 lit: agents 1 (block 4 missed), 2 (block 3 lit) and
    # 3 (block 2 lit) are each one block off.
    pats = {1: (PAPER[1], np.array([1, 1, 0], bool))}
    cand, counts = mismatches(pats)
    assert dict(zip(cand.tolist(), counts.tolist())) == {1: 1, 2: 1, 3: 1, 4: 3}
    assert decide(pats, 1) == 0 and decide(pats, 5) == 0
    assert decide({1: (PAPER[1], np.array([1, 1, 1], bool))}, 1) == 1


def test_nothing_fired_names_nobody_whatever_the_budget():
    # Agent 2 of a chain 1-2-3 reading its neighbours: agent 3's fault lights one block only of what agent 2
    # reads from agent 1... here nobody fired at all, and a hypothesis one block away must not be named.
    pats = {2: ((2, 1, 3), np.array([0, 0], bool)), 3: ((3, 2, 4), np.array([0, 0], bool))}
    cand, counts = mismatches(pats)
    assert counts.min() == 1  # agent 4 predicts one block (agent 3's block 4)
    assert decide(pats, 1) == 0


def _direct(patterns, budget):
    """Each rule read off its definition: Hamming distance of every hypothesis's predicted patterns."""
    if not any(np.any(f) for _, f in patterns.values()):
        return 0
    hyps = sorted({k for m, _ in patterns.values() for k in m})
    dist = {k: sum(int(np.sum(predicted_pattern(m, k) != np.asarray(f, bool))) for m, f in patterns.values())
            for k in hyps}
    best = min(dist.values())
    nearest = [k for k in hyps if dist[k] == best]
    return nearest[0] if len(nearest) == 1 and best <= budget else 0


def _exact_as_printed(patterns):
    """The rule before issue 25: the single hypothesis that predicts every pattern exactly."""
    if not any(np.any(f) for _, f in patterns.values()):
        return 0
    hyps = sorted({k for m, _ in patterns.values() for k in m})
    ok = [k for k in hyps if all(np.array_equal(predicted_pattern(m, k), np.asarray(f, bool))
                                 for m, f in patterns.values())]
    return ok[0] if len(ok) == 1 else 0


@pytest.mark.parametrize("agent", [1, 2, 4])
def test_both_rules_on_every_pattern_an_agent_can_see(agent):
    sizes = [len(PAPER[j]) - 1 for j in PAPER[agent]]
    named = {0: set(), 1: set(), 2: set()}
    for bits in itertools.product((0, 1), repeat=sum(sizes)):
        cut = np.cumsum([0] + sizes)
        pats = {j: (PAPER[j], np.array(bits[cut[n]:cut[n + 1]], bool)) for n, j in enumerate(PAPER[agent])}
        assert decide(pats) == _exact_as_printed(pats) == _direct(pats, 0), bits
        for budget in (1, 2):
            got = decide(pats, budget)
            assert got == _direct(pats, budget), (bits, budget)
            named[budget].add(got)
        named[0].add(decide(pats))
    # a larger budget names somebody on more patterns; every agent is named by some pattern
    assert named[0] == named[1] == named[2] == {0, 1, 2, 3, 4}


# --------------------------------------------------------------------------- the spec

def test_the_rule_is_read_and_round_trips(tmp_path):
    spec = load_spec(write(tmp_path, GOOD + '[evaluation]\ndecision_rule = "nearest"\nmax_mismatched_blocks = 2\n'))
    assert (spec.evaluation.decision_rule, spec.evaluation.block_budget) == ("nearest", 2)
    assert parse_spec(spec_to_dict(spec), "x").evaluation == spec.evaluation
    near = load_spec(write(tmp_path, GOOD + '[evaluation]\ndecision_rule = "nearest"\n', "n.toml"))
    assert near.evaluation.block_budget == 1  # the default budget
    exact = load_spec(write(tmp_path, GOOD, "e.toml"))
    assert exact.evaluation.decision_rule == "exact" and exact.evaluation.block_budget == 0
    # the default rule is left out of the dict: the keys of specs written before the option stay the same
    assert not {"decision_rule", "max_mismatched_blocks"} & set(spec_to_dict(exact)["evaluation"])


BAD_RULES = [
    ('decision_rule = "closest"\n', r"evaluation\.decision_rule: unknown rule 'closest'; expected one of exact, nearest"),
    ("decision_rule = 1\n", r"evaluation\.decision_rule: unknown rule 1"),
    ('decision_rule = "nearest"\nmax_mismatched_blocks = -1\n', r"evaluation\.max_mismatched_blocks: must be >= 0, got -1"),
    ('decision_rule = "nearest"\nmax_mismatched_blocks = 1.5\n', r"evaluation\.max_mismatched_blocks: must be an integer"),
    ("max_mismatched_blocks = 1\n", r"evaluation\.max_mismatched_blocks: only meaningful with decision_rule 'nearest'"),
]


@pytest.mark.parametrize("text,message", BAD_RULES)
def test_bad_rules_name_the_field(tmp_path, text, message):
    with pytest.raises(SpecError, match=message):
        load_spec(write(tmp_path, GOOD + "[evaluation]\n" + text))


@pytest.mark.slow
@pytest.mark.parametrize("text,field", [('decision_rule = "closest"\n', "evaluation.decision_rule"),
                                        ('decision_rule = "nearest"\nmax_mismatched_blocks = -2\n',
                                         "evaluation.max_mismatched_blocks")])
def test_cli_bad_rule_is_one_line_exit_2(tmp_path, text, field):
    path = write(tmp_path, GOOD + "[evaluation]\n" + text)
    proc = subprocess.run([sys.executable, "-m", "masfdi", "run", str(path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"masfdi: error: {path}: {field}: "), proc.stderr
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- against the pattern ranges

@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_exact_decision_range_is_the_intersection_of_the_pattern_ranges(paper_design, scenario):
    design = paper_design(scenario)
    rng = np.random.default_rng(5)
    for trial in range(3):  # a few threshold sets, so that different readers limit the range
        th = {i: float(x) for i, x in zip(design.spec.ids, rng.uniform(0.005, 0.1, 4))}
        pattern = {(r.fault_agent, r.agent): r for r in network_ranges(design, th)}
        decisions = network_decision_ranges(design, th, (0,))[0]
        assert decisions
        for d in decisions:
            readers = [pattern[(d.fault_agent, k)] for k in d.readers if (d.fault_agent, k) in pattern]
            lo, hi = max(r.a_detect for r in readers), min(r.upper for r in readers)
            want = ((lo, hi),) if lo < hi else ()
            assert d.unique
            assert len(d.intervals) == len(want)
            for (a, b), (c, e) in zip(d.intervals, want):
                assert a == pytest.approx(c, rel=1e-12) and (b == e or b == pytest.approx(e, rel=1e-12))


def test_unique_is_in_reach(grid):
    """A decision range is non-empty only where masfdi.evaluation.isolation.in_reach says Algorithm 1 can name the fault."""
    from masfdi.evaluation.isolation import in_reach
    designs, th = grid
    design = designs["structured"]
    models = {a.model.agent: a.model for a in design.agents}
    ranges = network_decision_ranges(design, th, (0,))[0]
    assert {(r.fault_agent, r.agent) for r in ranges} == {(WEAK, i) for i in design.spec.ids if in_reach(models, i, WEAK)}
    assert all(r.unique for r in ranges)


def test_block_onsets_agree_with_the_pattern_range(paper_design):
    design = paper_design("actuator")
    th = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.0094}
    spec = design.spec
    for r in network_ranges(design, th):
        f = next(f for f in spec.faults if f.agent == r.fault_agent)
        o = network_onsets(design, th, f)[r.agent]
        assert r.a_detect == pytest.approx(o.steady[o.signature].max(), rel=1e-12)
        quiet = ~o.signature
        if quiet.any():
            assert r.a_leak == pytest.approx(o.steady[quiet].min(), rel=1e-12) or r.a_leak == o.steady[quiet].min()
            assert r.a_leak_pulse == pytest.approx(o.transient[quiet].min(), rel=1e-9) or \
                r.a_leak_pulse == o.transient[quiet].min()
        ad = design.agent(r.agent)
        vec = f.vector(spec.agent(f.agent).nf)
        v = vec / np.abs(vec).max()
        peaks = _pulse_block_peaks(ad.model, ad.L, f.agent, v, duration=f.stop - f.start, step=spec.simulation.step,
                                   window=spec.evaluation.window)
        assert peaks.max() == pytest.approx(pulse_leak(ad.model, ad.L, f.agent, v, duration=f.stop - f.start,
                                                       step=spec.simulation.step, window=spec.evaluation.window),
                                            rel=1e-12, abs=1e-300)


@pytest.mark.parametrize("budget", [0, 1, 2])
def test_tolerance_is_the_number_of_block_flips_the_decision_survives(paper_design, budget):
    """Flip every set of up to tolerance + 1 blocks of the patterns read at the listed amplitude: the decision
    survives every set of ``tolerance`` flips, and some set of one more changes it."""
    design = paper_design("actuator")
    th = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.0094}
    checked = set()
    for r in network_decision_ranges(design, th, (budget,))[budget]:
        assert r.decision == r.fault_agent and r.tolerance is not None
        f = next(f for f in design.spec.faults if f.agent == r.fault_agent)
        onsets = network_onsets(design, th, f)
        base = {k: onsets[k].fired(r.amplitude) for k in r.readers}
        slots = [(k, b) for k in r.readers for b in range(base[k].size)]

        def flipped(which):
            pats = {k: (onsets[k].members, base[k].copy()) for k in r.readers}
            for k, b in which:
                pats[k][1][b] = not pats[k][1][b]
            return decide(pats, budget)

        for n in range(r.tolerance + 1):
            assert all(flipped(w) == r.fault_agent for w in itertools.combinations(slots, n)), (r, n)
        assert any(flipped(w) != r.fault_agent for w in itertools.combinations(slots, r.tolerance + 1)), r
        checked.add(r.tolerance)
    assert checked == ({0} if budget == 0 else {0, 1})  # both kinds of agent occur for the nearest rule


def test_a_fault_outside_the_neighbourhood_lights_nothing(paper_design):
    design = paper_design("actuator")
    o = pattern_onsets(design.agent(4).model, design.agent(4).L, 0.01, 2, np.ones(1))
    assert not o.signature.any() and np.isinf(o.steady).all() and not o.fired(1e9).any()


# --------------------------------------------------------------------------- brute force on a grid

GRID_TH = 0.05
WEAK = 2        # the faulty edge agent: a high threshold makes its own pattern partial
WEAK_TH = 0.15
PULSE, GAP = 14.0, 8.0


@pytest.fixture(scope="module")
def grid():
    """3x3 grid, agents of order 1-4, actuator faults, no noise, step 0.05 s; the structured gain
    (zero leak: the lower ends are exercised) and L0 (leaking: the upper ends too)."""
    from masfdi.design.synthesis import AgentDesign, Design, design_network
    spec = grid_fault_spec(3, 3, 0, {WEAK: 0.4}, extra={"simulation": {"step": 0.05},
                                                       "disturbance": {"power": 0.0},
                                                       "design": {"isolation": "structured"}})
    d = design_network(spec.for_scenario("actuator"))
    assert sorted(a.n for a in d.spec.agents) != [d.spec.agents[0].n] * 9  # heterogeneous orders
    l0 = Design(d.spec, tuple(AgentDesign(a.model, a.L0, a.L0) for a in d.agents))
    th = {i: GRID_TH for i in d.spec.ids}
    th[WEAK] = WEAK_TH
    return {"structured": d, "L0": l0}, th


def _sweep(design, th, amplitudes, budget):
    """Noise-free run with one pulse per amplitude; per amplitude, every agent's decision and flag pattern
    at the pulse's last step."""
    from masfdi.design.synthesis import Design
    from masfdi.engines.reference import simulate
    spec = design.spec
    faults = tuple(Fault(WEAK, "actuator", (float(a),), 10.0 + k * (PULSE + GAP), 10.0 + k * (PULSE + GAP) + PULSE)
                   for k, a in enumerate(amplitudes))
    ev = spec.evaluation
    if isinstance(budget, str):  # a rule by name
        ev = replace(ev, decision_rule=budget)
    elif budget:
        ev = replace(ev, decision_rule="nearest", max_mismatched_blocks=budget)
    run = Design(replace(spec, faults=faults, evaluation=ev,
                         simulation=replace(spec.simulation, stop_time=faults[-1].stop + 1.0)), design.agents)
    res = simulate(run, thresholds=th)
    out = []
    for f in faults:
        k = int(np.searchsorted(res.time, f.stop - 0.5 * spec.simulation.step)) - 1
        decisions = {i: int(res.signals[f"agent{i}_observer.decision"][k]) for i in spec.ids}
        flags = {}
        for a in design.agents:
            m = a.model
            fl = np.array([res.signals[f"agent{m.agent}_observer.flag[{c + 1}]"][k] for c in range(m.nz)])
            flags[m.agent] = fl.reshape(-1, m.ny).max(axis=1) > 0.5
        out.append((decisions, flags))
    return out


def _amplitudes(onsets):
    """Geometric midpoints between consecutive steady-state breakpoints that are >= 4 % apart, and one
    point beyond each end: amplitudes safely inside each piece on which the patterns are constant."""
    points = sorted({float(x) for o in onsets.values() for x in o.steady if math.isfinite(x)})
    amps = [0.5 * points[0]] + [math.sqrt(a * b) for a, b in zip(points, points[1:]) if b > 1.04 * a]
    return amps + [2.0 * points[-1]]


@pytest.mark.slow
@pytest.mark.parametrize("gain", ["structured", "L0"])
def test_decision_range_against_a_brute_force_amplitude_sweep(grid, gain):
    designs, th = grid
    design = designs[gain]
    fault = design.spec.faults[0]
    onsets = network_onsets(design, th, fault)
    amps = _amplitudes(onsets)
    assert len(amps) >= 6
    ranges = network_decision_ranges(design, th, (0, 1))
    pattern = {(r.fault_agent, r.agent): r for r in network_ranges(design, th)}
    shown, named = 0, {}
    for budget in (0, 1):
        sweep = _sweep(design, th, amps, budget)
        named[budget] = [d for d, _ in sweep]
        for a, (decisions, flags) in zip(amps, sweep):
            for i, o in onsets.items():  # the simulated steady state lights exactly the predicted blocks
                assert np.array_equal(flags[i], o.fired(a, transient=False)), (gain, a, i)
            for r in ranges[budget]:
                certified = any(lo < a < hi for lo, hi in r.steady_intervals)
                assert (decisions[r.agent] == WEAK) == certified, (gain, budget, a, r.agent, r.steady_intervals)
                p = pattern.get((WEAK, r.agent))
                if budget == 0 and p is not None and p.a_detect < a < p.a_leak and not certified:
                    shown += 1  # own pattern certified, decision not: the weak neighbour at work
    if gain == "structured":
        assert shown > 0
    # the sweep tells the rules apart: some agent names the fault under the nearest rule only
    assert any(n[i] == WEAK and e[i] != WEAK for e, n in zip(named[0], named[1]) for i in e)


@pytest.mark.slow
def test_explaining_rule_range_against_a_brute_force_amplitude_sweep(grid):
    # The decision range under the explaining rule (breakpoints: the blocks' onsets and where two hypotheses'
    # evidence, affine in log a, cross) against noise-free simulations that decide with the rule itself.
    from masfdi.design.decision_range import _evidence_points
    designs, th = grid
    design = designs["structured"]
    onsets = network_onsets(design, th, design.spec.faults[0])
    ranges = network_decision_ranges(design, th, ("explain", 0))
    points = sorted({float(x) for o in onsets.values() for x in o.steady if math.isfinite(x)}
                    | {p for r in ranges["explain"] for p in _evidence_points(onsets[r.agent], False)
                       if p < 1e3})
    amps = [0.5 * points[0]] + [math.sqrt(a * b) for a, b in zip(points, points[1:]) if b > 1.04 * a]
    amps.append(2.0 * points[-1])
    sweep = _sweep(design, th, amps, "explain")
    gained = 0
    for a, (decisions, _) in zip(amps, sweep):
        for r, e in zip(ranges["explain"], ranges[0]):
            certified = any(lo < a < hi for lo, hi in r.steady_intervals)
            assert (decisions[r.agent] == WEAK) == certified, (a, r.agent, r.steady_intervals)
            gained += certified and not any(lo < a < hi for lo, hi in e.steady_intervals)
    assert gained > 0  # the sweep passes where the explaining rule names the fault and the exact one does not
    assert all(r.rule == "explain" and r.tolerance is None for r in ranges["explain"])


def test_the_weak_agent_silences_the_centre_and_the_warning_names_it(grid):
    from masfdi.design.synthesis import Design
    designs, th = grid
    design = designs["structured"]
    exact, near = (next(r for r in network_decision_ranges(design, th, (b,))[b] if r.agent == 5) for b in (0, 1))
    own = next(r for r in network_ranges(design, th) if (r.fault_agent, r.agent) == (WEAK, 5))
    # agent 5's own pattern is certified from a lower amplitude than its decision under the exact rule; the
    # nearest rule closes part of the gap (agent 2's own pattern one block short)
    assert own.a_detect < near.intervals[0][0] < exact.intervals[0][0]
    a = math.sqrt(near.intervals[0][0] * exact.intervals[0][0])
    f = design.spec.faults[0]
    at = Design(replace(design.spec, faults=(replace(f, amplitude=(a,)),)), design.agents)
    report = decision_report(at, th)
    row = next(r for r in report["ranges"] if r["agent"] == 5)
    assert (row["rule"], row["in_range"], row["decision"]) == ("exact", False, 0)
    assert list(row["wrong_blocks"]) == [str(WEAK)] and len(row["wrong_blocks"][str(WEAK)]) == 1
    line = next(w for w in report["warnings"] if "agent 5's own pattern is certified" in w)
    assert f"neighbour {WEAK}'s pattern" in line and "names nobody" in line
    assert "the nearest rule with max_mismatched_blocks = 1 names agent 2 here" in line
    nearest = Design(replace(at.spec, evaluation=replace(at.spec.evaluation, decision_rule="nearest")), at.agents)
    row = next(r for r in decision_report(nearest, th)["ranges"] if r["agent"] == 5)
    assert (row["rule"], row["in_range"], row["decision"], row["tolerance_blocks"]) == ("nearest", True, WEAK, 0)


def test_the_summary_prints_both_ranges_and_the_warning(grid, capsys):
    import json

    from masfdi.report.summary import print_ranges
    from masfdi.design.synthesis import Design
    from masfdi.design.isolation_range import range_report
    designs, th = grid
    design = designs["structured"]
    f = design.spec.faults[0]
    exact = next(r for r in network_decision_ranges(design, th, (0,))[0] if r.agent == 5)
    a = 0.9 * exact.intervals[0][0]
    at = Design(replace(design.spec, faults=(replace(f, amplitude=(a,)),)), design.agents)
    for rule, head in (("exact", "and decision (exact rule:"),
                       ("nearest", "and decision (nearest rule, max_mismatched_blocks = 1:")):
        run = Design(replace(at.spec, evaluation=replace(at.spec.evaluation, decision_rule=rule)), at.agents) \
            if rule == "nearest" else at
        # what the CLI prints is read back from report.json
        print_ranges(json.loads(json.dumps(range_report(run, th))), json.loads(json.dumps(decision_report(run, th))))
        out = capsys.readouterr().out
        assert head in out
        row = next(line for line in out.splitlines() if line.split()[:1] == ["5"])
        own = next(r for r in network_ranges(run, th) if r.agent == 5)
        assert row.split()[1] == f"[{own.a_detect:.3g}," and ("nobody" in row) == (rule == "exact")
        warned = [line for line in out.splitlines() if "agent 5's own pattern is certified" in line]
        assert len(warned) == (rule == "exact")


@pytest.mark.slow
def test_the_batched_engine_decides_by_the_spec_rule(paper_design):
    """masfdi.engines.batch (the campaigns' engine) decides under the spec's rule, as the reference does; with agent
    4's threshold so high that it misses agent 1's fault, the nearest rule names agent 1 where the exact
    rule names nobody."""
    from masfdi.engines.batch import Run
    from masfdi.design.synthesis import Design
    from masfdi.engines.reference import simulate
    from test_batch import _compare
    exact = paper_design("actuator")
    near = Design(replace(exact.spec, evaluation=replace(exact.spec.evaluation, decision_rule="nearest")),
                  exact.agents)
    th = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.1}
    runs = [Run(3, near.spec.faults, 25.0), Run(4, (), 25.0)]
    seen = _compare(near, runs, th)
    assert 1 in seen["named"]
    a = simulate(exact, thresholds=th, seed=3, stop_time=25.0).signals["agent1_observer.decision"]
    b = simulate(near, thresholds=th, seed=3, stop_time=25.0).signals["agent1_observer.decision"]
    assert np.count_nonzero((b == 1) & (a != 1)) > 100  # the rule matters in these runs


def test_the_page_and_the_console_show_the_decision_ranges(paper_design, tmp_path, capsys):
    """report.html has a table of the decision ranges and lists their warnings; the console's brief summary
    (masfdi run without --verbose) prints the warnings too."""
    from html_check import close, read_page
    from masfdi.report.summary import print_brief
    from masfdi.report.html import verdict, write_run_page
    from test_report_html import _hand_report
    design = paper_design("actuator")
    report = _hand_report(design)
    th = {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.1}  # agent 4 misses f1: agent 1's decision is not certified
    report["decision_ranges"] = json.loads(json.dumps(decision_report(design, th)))
    warned = report["decision_ranges"]["warnings"]
    assert any("agent 1's own pattern is certified" in w and "neighbour 4's pattern" in w for w in warned)
    assert set(warned) <= set(verdict(report)["warnings"])
    print_brief(report, Path("out/actuator/report.html"))
    assert all(f"WARNING: {w}" in capsys.readouterr().out for w in warned)
    page = read_page(write_run_page(tmp_path / "report.html", [report], [None], spec_name="paper"))
    rows = page.table("decisions-actuator")
    assert len(rows) == len(report["decision_ranges"]["ranges"])
    for row, r in zip(rows, report["decision_ranges"]["ranges"]):
        assert (row["fault"], row["agent"]) == (f"f{r['fault_agent']}", str(r["agent"]))
        assert row["listed amplitude inside"] == ("yes" if r["in_range"] else "NO")
        assert row["at the listed amplitude it names"] == ("nobody" if r["decision"] == 0 else f"agent {r['decision']}")
        lo = row["decision names the faulty agent for"].split(",")[0].strip("[")
        assert (lo == "empty") == (not r["intervals"]) and (lo == "empty" or close(lo, r["intervals"][0][0], 3))
    assert all(w in page.text for w in warned)
