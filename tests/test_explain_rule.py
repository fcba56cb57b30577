"""The explaining decision rule (issue 29, item 3): a silent block does not exonerate a hypothesis, an
unexplained fired one does, ties go to the evidence.

* masfdi.runtime.explain on synthetic patterns of the paper network: a dark faulty agent, a leak, a tie
  broken by the own blocks' margins, and against a second reading of its definition on every pattern an
  agent can see (with margins that tie and that do not);
* the spec selects it, the registry names its function and the observers' parameter code;
* the numpy reference and the batch engine decide alike under it on one short run of the paper network
  (the FMU backends: tests/test_native.py; the decision range: tests/test_decisions.py).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from masfdi.model.decision_rules import DECISION_RULES
from masfdi.model.spec import SpecError, load_spec, parse_spec, spec_to_dict
from masfdi.runtime import RULE_FUNCTIONS, block_margins, decide, explain, predicted_pattern, rule_function
from test_spec import GOOD, write

PAPER = {1: (1, 2, 3, 4), 2: (2, 1, 3), 3: (3, 1, 2), 4: (4, 1)}


def seen_by(i, fired):
    return {j: (PAPER[j], np.array(fired[j], dtype=bool)) for j in PAPER[i]}


def signature(fault):
    return {j: predicted_pattern(m, fault).astype(int).tolist() for j, m in PAPER.items()}


def by_definition(patterns, margins):
    """The rule read off its statement, written apart from masfdi.runtime.explain: per hypothesis the lit and
    missing blocks from predicted_pattern, the cheapest that explain a fired block, then the best evidence."""
    hyps = sorted({k for m, _ in patterns.values() for k in m})
    if not any(np.any(f) for _, f in patterns.values()):
        return 0
    cost, evidence = {}, {}
    for k in hyps:
        lit = missing = explained = 0
        for m, f in patterns.values():
            p = predicted_pattern(m, k)
            lit += int(np.sum(f & ~p))
            missing += int(np.sum(p & ~f))
            explained += int(np.sum(f & p))
        if explained:
            cost[k] = 2 * lit + missing
            evidence[k] = sum(float(np.sum(np.where(predicted_pattern(patterns[a][0], k), v, -np.asarray(v))))
                              for a, v in (margins or {}).items())
    low = min(cost.values())
    best = [k for k in cost if cost[k] == low]
    top = max(evidence[k] for k in best)
    winners = [k for k in best if math.isclose(evidence[k], top, rel_tol=0, abs_tol=1e-12)]
    return winners[0] if len(winners) == 1 else 0


def test_a_dark_faulty_agent_is_outvoted():
    fired = signature(1)
    fired[1] = [0, 0, 0]  # agent 1's own blocks all stay under J_th: it is below its a_detect
    for i in (1, 2, 3):
        pats = seen_by(i, fired)
        assert decide(pats) == decide(pats, 1) == 0, i  # the silent pattern exonerates agent 1 under both
        assert explain(pats) == 1, i
    # agent 4 reads nothing but its own block for 1 and agent 1's dark pattern: naming itself is cheaper
    assert explain(seen_by(4, fired)) == 4


def test_a_leak_costs_more_than_a_silent_block_but_not_the_decision():
    fired = signature(2)
    fired[4] = [1]  # agent 4's block for agent 1 leaks
    pats = seen_by(1, fired)
    assert decide(pats) == 0
    assert explain(pats) == 2
    # agent 4 reads the leak in its own pattern: agent 1's hypothesis is as cheap (two silent blocks against
    # one lit), and its own evidence (the leaking block over J_th) points at agent 1, not at agent 2
    pats = seen_by(4, fired)
    assert explain(pats) == 0 and explain(pats, 0, {4: [0.3]}) == 1 and explain(pats, 0, {4: [-0.3]}) == 2
    # a lit block is dearer than a silent one: one lit block against one missing names the missing side
    fired = signature(4)
    fired[4] = [0]  # agent 4 silent in its only block ...
    fired[2] = [1, 0]  # ... and agent 2's block for agent 1 lit
    assert explain(seen_by(1, fired)) == 4


def _ties(agent):
    """Patterns agent ``agent`` can see on which the cheapest hypotheses tie and differ on its own blocks."""
    sizes = [len(PAPER[j]) - 1 for j in PAPER[agent]]
    cut = np.cumsum([0] + sizes)
    for bits in itertools.product((0, 1), repeat=sum(sizes)):
        pats = {j: (PAPER[j], np.array(bits[cut[n]:cut[n + 1]], bool)) for n, j in enumerate(PAPER[agent])}
        if any(bits) and explain(pats) == 0:
            yield pats


def test_a_tie_is_broken_by_the_evidence():
    pats = next(_ties(2))
    own = PAPER[2]
    tied = [k for k in sorted({k for m, _ in pats.values() for k in m})
            if by_definition(pats, {2: [5.0 if predicted_pattern(own, k)[b] else -5.0 for b in range(2)]}) == k]
    assert len(tied) >= 2  # margins that favour each of them name it
    for k in tied:
        toward = [2.0 if predicted_pattern(own, k)[b] else -2.0 for b in range(2)]
        assert explain(pats, 0, {2: toward}) == k
    assert explain(pats, 0, {2: [0.0, 0.0]}) == 0  # no evidence either way: nobody


@pytest.mark.parametrize("agent", [pytest.param(1, marks=pytest.mark.slow), 2, 4])
def test_on_every_pattern_an_agent_can_see(agent):
    rng = np.random.default_rng(agent)
    sizes = [len(PAPER[j]) - 1 for j in PAPER[agent]]
    cut = np.cumsum([0] + sizes)
    named = set()
    for bits in itertools.product((0, 1), repeat=sum(sizes)):
        pats = {j: (PAPER[j], np.array(bits[cut[n]:cut[n + 1]], bool)) for n, j in enumerate(PAPER[agent])}
        for margins in (None, {agent: [0.0] * sizes[0]}, {agent: list(rng.normal(0, 2, sizes[0]))},
                        {agent: list(rng.integers(-1, 2, sizes[0]).astype(float))}):
            got = explain(pats, 0, margins)
            assert got == by_definition(pats, margins), (bits, margins)
            named.add(got)
    assert {0, *PAPER[agent]} <= named  # nobody, and every agent of the neighbourhood, on some pattern


def test_block_margins():
    J = np.array([0.0, 0.2, 0.05, 0.01])
    m = block_margins(J, 0.1, 2)
    assert m == [math.log(2.0), math.log(0.5)]
    assert block_margins(np.zeros(2), 0.1, 1) == [math.log(1e-12)] * 2  # J = 0: clamped, finite
    assert block_margins(np.array([1.0, 0.0]), 0.0, 1) == [math.log(1e12), 0.0]


def test_the_registry_names_the_function_and_its_code():
    rule = DECISION_RULES["explain"]
    assert RULE_FUNCTIONS[rule.code] == rule.function == "explain" and rule_function(rule.code) is explain
    assert rule_function(DECISION_RULES["exact"].code) is decide and rule.reads_margins and rule.c_twin
    with pytest.raises(ValueError, match="decision_rule must be one of 0..1, got 2"):
        rule_function(2)


def test_the_spec_selects_it(tmp_path):
    spec = load_spec(write(tmp_path, GOOD + '[evaluation]\ndecision_rule = "explain"\n'))
    assert (spec.evaluation.decision_rule, spec.evaluation.block_budget) == ("explain", 0)
    assert parse_spec(spec_to_dict(spec), "x").evaluation == spec.evaluation
    with pytest.raises(SpecError, match=r"evaluation\.max_mismatched_blocks: only meaningful with decision_rule"):
        load_spec(write(tmp_path, GOOD + '[evaluation]\ndecision_rule = "explain"\nmax_mismatched_blocks = 1\n',
                        "b.toml"))


@pytest.mark.slow
def test_the_reference_and_the_batch_engine_decide_alike(paper_design):
    from masfdi.engines.batch import Run, simulate_batch
    from masfdi.engines.reference import simulate
    design = paper_design("actuator")
    design = replace(design, spec=replace(design.spec, evaluation=replace(design.spec.evaluation,
                                                                          decision_rule="explain")))
    # agent 1's threshold high enough that its own pattern stays dark for its fault at 10 s
    th = {1: 0.05, 2: 0.0084, 3: 0.0092, 4: 0.0094}
    stop = 22.0
    ref = simulate(design, thresholds=th, seed=3, stop_time=stop)
    exact = simulate(design, thresholds=th, seed=3, stop_time=stop, decision_rule={i: 0 for i in design.spec.ids})
    batch = simulate_batch(design, [Run(3, design.spec.faults, stop)], thresholds=th, trace=True)
    gained = 0
    for i in design.spec.ids:
        d = ref.signals[f"agent{i}_observer.decision"].astype(int)
        assert np.array_equal(batch.decisions(0, i), d), i
        gained += int(np.count_nonzero((d == 1) & (exact.signals[f"agent{i}_observer.decision"] != 1)))
    assert gained > 0  # the rule matters on this run: it names agent 1 where the exact rule does not


def test_the_reports_name_it(paper_design, capsys):
    from masfdi.design.decision_range import decision_report
    from masfdi.report.html import _decision_ranges
    from masfdi.report.summary import print_ranges
    design = paper_design("actuator")
    design = replace(design, spec=replace(design.spec, evaluation=replace(design.spec.evaluation,
                                                                          decision_rule="explain")))
    d = decision_report(design, {1: 0.05, 2: 0.0084, 3: 0.0092, 4: 0.0094})
    assert d["rule"] == "explain" and {r["rule"] for r in d["ranges"]} == {"explain"}
    print_ranges({"certifies": "c", "ranges": [], "warnings": []}, d)
    head = capsys.readouterr().out.splitlines()[1]
    # the label comes from the registry: no budget is shown for a rule that takes none
    assert head.startswith("  and decision (explain rule:") and "max_mismatched_blocks" not in head
    assert "Certified decision ranges (explain rule)" in _decision_ranges({"scenario": "actuator",
                                                                           "decision_ranges": d})
