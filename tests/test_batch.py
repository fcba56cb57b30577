"""The batched engine (masfdi.engines.batch) against the per-run numpy reference (masfdi.engines.reference), run by run."""
from __future__ import annotations

import itertools
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from masfdi.engines.batch import Network, Run, _Confirm, _Window, simulate_batch, squared_threshold
from masfdi.campaign.cases import case_metrics
from masfdi.design.synthesis import AgentDesign, Design, h2_gain
from masfdi.evaluation.isolation import in_reach, run_maxima
from masfdi.model.relative import relative_model
from masfdi.runtime import BandLimitedNoise, Confirmation, decide
from masfdi.engines.reference import simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from networks import random_fault_spec  # noqa: E402

TOL = 1e-12


def _generated(scenario: str) -> Design:
    """A generated 6-agent network (benchmarks/networks.py) with H2 gains: the engine needs a gain, not a
    certified one, and this keeps the test free of the LMI synthesis."""
    spec = random_fault_spec(6, 2, duration=3.0, gap=2.0, t_first=6.0).for_scenario(scenario)
    agents = []
    for a in spec.agents:
        m = relative_model(spec, a.id)
        L = h2_gain(m)
        agents.append(AgentDesign(m, L, L))
    return Design(spec, tuple(agents))


def _reference(design: Design, run: Run, thresholds):
    spec = design.spec
    return simulate(replace(design, spec=replace(spec, faults=run.faults)), thresholds=thresholds, seed=run.seed,
                    stop_time=run.stop_time)


def _thresholds(design: Design, factor: float, stop: float) -> dict[int, float]:
    """Thresholds low enough that noise alone sometimes flags (so flags and decisions are exercised)."""
    res = simulate_batch(design, [Run(seed=900 + s, stop_time=stop) for s in range(4)])
    return {i: factor * float(np.nanmax(v)) for i, v in res.maxima.items()}


def _compare(design: Design, runs: list[Run], thresholds, **kw) -> dict:
    """Every recorded J, flag and decision of every run against the reference; returns what was seen."""
    res = simulate_batch(design, runs, thresholds=thresholds, trace=True, **kw)
    seen = {"flags": 0, "named": set(), "worst": 0.0}
    t_skip, h = design.spec.evaluation.t_skip, design.spec.simulation.step
    models = {a.model.agent: a.model for a in design.agents}
    for n, run in enumerate(runs):
        ref = _reference(design, run, thresholds)
        assert res.steps[n] + 1 == ref.time.size
        np.testing.assert_array_equal(res.time(n), ref.time)
        alarms, named, alarms_b, named_b = {}, {}, {}, {}
        for a in design.agents:
            i, nz = a.model.agent, a.model.nz
            J = ref.block(f"agent{i}_observer", "J", nz)
            Jb = res.trace[i]["J"][n, :ref.time.size]
            err = np.abs(Jb - J) / np.maximum(1.0, np.abs(J))
            assert err.max() <= TOL, (n, i, err.max())
            seen["worst"] = max(seen["worst"], float(err.max()))
            flags = ref.block(f"agent{i}_observer", "flag", nz) > 0.5
            np.testing.assert_array_equal(res.trace[i]["flag"][n, :ref.time.size], flags)
            decision = ref.signals[f"agent{i}_observer.decision"].astype(int)
            np.testing.assert_array_equal(res.trace[i]["decision"][n, :ref.time.size], decision)
            # What the batch keeps without the trace rebuilds the same signals.
            np.testing.assert_array_equal(res.decisions(n, i), decision)
            np.testing.assert_array_equal(res.alarms(n, i), flags.any(axis=1))
            assert abs(res.maxima[i][n] - run_maxima([ref], [a.model], t_skip, h)[i][0]) <= TOL
            seen["flags"] += int(flags.sum())
            seen["named"] |= set(np.unique(decision).tolist())
            alarms[i], named[i] = flags.any(axis=1), decision
            alarms_b[i], named_b[i] = res.alarms(n, i), res.decisions(n, i)
        if len(run.faults) <= 1 and (not run.faults or run.faults[0].start < run.stop_time):
            fault = run.faults[0] if run.faults else None
            reach = None if fault is None else {i: in_reach(models, i, fault.agent) for i in models}
            tail = design.spec.evaluation.tail
            assert case_metrics(ref.time, h, alarms, named, fault, t_skip, tail, reach) == \
                case_metrics(res.time(n), h, alarms_b, named_b, fault, t_skip, tail, reach)
    return seen


def _scaled(fault, factor, start=None, stop=None):
    return replace(fault, amplitude=tuple(factor * v for v in fault.amplitude),
                   start=fault.start if start is None else start, stop=fault.stop if stop is None else stop)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_paper_network_equals_the_reference(paper_design, scenario):
    design = paper_design(scenario)
    faults = design.spec.faults
    stop = 45.0  # two of the three faults and their tails
    th = _thresholds(design, 0.95, stop)
    runs = [Run(1, faults, stop),                              # the spec's pulses, as `masfdi run` has them
            Run(2, faults, stop),
            Run(31, (), stop),                                 # fault-free
            Run(32, (_scaled(faults[0], 0.5),), 26.0),         # a campaign case: one scaled fault, shorter
            Run(33, (_scaled(faults[1], 2.0, 3.337, 9.0),), stop),  # a start off the step grid
            Run(34, (_scaled(faults[0], 1.0, 0.0, 4.0), _scaled(faults[0], -1.0, 2.0, 12.0)), 20.0)]  # at t=0, overlapping
    seen = _compare(design, runs, th)
    assert seen["flags"] > 100 and {1, 4} <= seen["named"]  # the comparison saw flags and decisions


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_generated_network_equals_the_reference(scenario):
    design = _generated(scenario)
    faults = design.spec.faults
    stop = design.spec.simulation.stop_time
    th = _thresholds(design, 1.0, stop)
    runs = [Run(5, faults, stop), Run(6, (), stop), Run(7, (_scaled(faults[1], 3.0),), 14.0),
            Run(8, (_scaled(faults[2], 0.3, 1.005, 5.0),), stop)]
    seen = _compare(design, runs, th)
    assert seen["flags"] > 100 and len(seen["named"]) >= 2  # some agent named besides nobody


@pytest.mark.slow
@pytest.mark.parametrize("block", [30, 7, 250])
def test_other_block_lengths_equal_the_reference(paper_design, block):
    # 30: blocks and windows misaligned (the general window path); 7: blocks inside one noise sample
    # (rounded to 5); 250: blocks longer than the window.
    design = paper_design("actuator")
    faults = design.spec.faults
    net = Network(design, block=block)
    assert net.T == {30: 30, 7: 5, 250: 250}[block] and net.q == {30: 3, 7: 1, 250: 25}[block]
    _compare(design, [Run(3, faults, 23.0), Run(4, (), 12.5)], {1: 0.02, 2: 0.011, 3: 0.011, 4: 0.012}, block=block)


def test_noise_drawn_in_blocks_is_the_sample_stream():
    for size in (1, 2, 3):
        one = BandLimitedNoise(0.001, 0.1, 17, 3, size)
        stream = np.array([one.sample(n).copy() for n in range(3000)])
        blocks = BandLimitedNoise(0.001, 0.1, 17, 3, size)
        drawn = np.vstack([blocks.take(c) for c in (1, 0, 99, 900, 2000)])
        np.testing.assert_array_equal(drawn, stream)  # bit for bit
        assert np.array_equal(blocks.sample(2999), stream[-1])  # and sample() continues from there
        np.testing.assert_array_equal(blocks.take(5), [one.sample(n).copy() for n in range(3000, 3005)])


@pytest.mark.slow
@pytest.mark.parametrize("which", ["paper", "generated"])
def test_decisions_are_algorithm_1_on_the_flags(paper_design, which):
    # Each agent's own fired blocks at step t and its neighbours' at t - 1, coded and decided by the
    # engine, against runtime.decide on the same blocks.
    design = paper_design("actuator") if which == "paper" else _generated("actuator")
    net = Network(design)
    rng = np.random.default_rng(0)
    T, R = 30, 16
    fired = {i: rng.random((T, len(m.neighbors), R)) < 0.15 for i, m in net.models.items()}
    last = {i: rng.random((len(m.neighbors), R)) < 0.15 for i, m in net.models.items()}
    named = set()
    for i, dec in net.deciders.items():
        got = dec(dec.codes(fired, last))
        for t in range(T):
            for r in range(R):
                patterns = {i: (net.models[i].members, fired[i][t, :, r])}
                for j in net.models[i].neighbors:
                    patterns[j] = (net.models[j].members, fired[j][t - 1, :, r] if t else last[j][:, r])
                assert got[t, r] == decide(patterns), (i, t, r)
        named |= set(np.unique(got).tolist())
    assert len(named) >= 3  # the patterns were varied enough to name agents, not only nobody


def test_confirmation_equals_the_runtime_rule():
    rng = np.random.default_rng(1)
    R, T, blocks = 40, 13, 9
    # Candidates that persist for random stretches, so that the rule both holds and switches.
    seq = np.repeat(rng.integers(0, 4, (R, T * blocks // 3 + 1)), 3, axis=1)[:, :T * blocks]
    seq[rng.random(seq.shape) < 0.1] = 0
    batched, ref = _Confirm(R, 5), [Confirmation(5) for _ in range(R)]
    out = np.hstack([batched.update(seq[:, b * T:(b + 1) * T].T).T for b in range(blocks)])
    expect = np.array([[c.update(int(v)) for v in row] for c, row in zip(ref, seq)])
    np.testing.assert_array_equal(out, expect)
    assert len(np.unique(expect)) > 2


def test_squared_threshold_is_the_flag_boundary():
    rng = np.random.default_rng(2)
    for J_th, W in itertools.chain(zip(rng.uniform(1e-4, 3.0, 200), rng.integers(1, 1000, 200)),
                                   [(0.0147, 100), (1e-300, 7), (0.0, 5)]):
        S = squared_threshold(float(J_th), int(W))
        assert math.sqrt(S / W) <= J_th < math.sqrt(np.nextafter(S, np.inf) / W)
    assert squared_threshold(math.inf, 100) == math.inf


@pytest.mark.parametrize("T", [100, 37, 250])
def test_window_sums_are_exact_sums_of_the_last_W_squares(T):
    rng = np.random.default_rng(3)
    W, steps, R = 100, 1000, 3
    # Squares over 12 decades: a window that has just dropped a large value must not keep its rounding.
    Q = np.exp(rng.uniform(-14, 14, (steps, 2, R)))
    Q[300:400] *= 1e6
    win = _Window(R, W, 2)
    S = np.concatenate([win.push(Q[k:k + T]) for k in range(0, steps, T)])[:steps]
    exact = np.array([[[math.fsum(Q[max(0, k - W + 1):k + 1, c, r]) for r in range(R)] for c in range(2)]
                      for k in range(steps)])
    assert (np.abs(S - exact) / exact).max() < 2 * W * np.finfo(float).eps


def test_results_depend_on_the_runs_only_through_the_chunk(paper_design):
    design = paper_design("actuator")
    runs = [Run(s, (), 12.0) for s in range(10, 16)]
    a = simulate_batch(design, runs, trace=True)
    b = simulate_batch(design, runs, trace=True)
    for i in a.maxima:
        np.testing.assert_array_equal(a.trace[i]["J"], b.trace[i]["J"])  # deterministic, bit for bit
    c = simulate_batch(design, runs[2:4], trace=True)  # the same runs in another chunk: equal to rounding
    for i in a.maxima:
        assert np.abs(c.trace[i]["J"] - a.trace[i]["J"][2:4]).max() <= TOL


@pytest.mark.slow
def test_a_nan_amplitude_fails_the_run_as_the_campaign_reports_it(paper_design):
    from masfdi.campaign.cases import Case, case_seed
    from masfdi.campaign.runner import case_job, run_case
    from masfdi.campaign.batched import chunk_job, run_chunk
    design = paper_design("actuator")
    cases = [Case("nan", 0, float("nan"), 1, case_seed(design.spec, 0, 1)), Case("free", None, None, 1, 77)]
    batch = run_chunk(chunk_job(design, cases, None))
    assert batch[0] == run_case(case_job(design, None, "numpy", cases[0], None))
    assert batch[0]["status"] == "failed" and "J is not finite from t = " in batch[0]["reason"]
    assert batch[1]["status"] == "ok"
    res = simulate_batch(design, chunk_job(design, cases, None)["runs"])
    assert np.isnan(res.maxima[1][0]) and np.isfinite(res.maxima[1][1])


def test_bad_runs_are_refused(paper_design):
    design = paper_design("actuator")
    with pytest.raises(ValueError, match="at least one run"):
        simulate_batch(design, [])
    with pytest.raises(ValueError, match="agent 9"):
        simulate_batch(design, [Run(1, (replace(design.spec.faults[0], agent=9),))])


@pytest.mark.slow
@pytest.mark.parametrize("groups", [0, 16])
def test_pulses_one_by_one_and_by_timing_equal_the_reference(paper_design, monkeypatch, groups):
    # GROUPS = 0: every pulse's response gathered on its own; 16: one product per shared timing.
    from masfdi.engines import batch
    monkeypatch.setattr(batch, "GROUPS", groups)
    design = paper_design("sensor")
    f = design.spec.faults
    runs = [Run(21, (_scaled(f[0], 1.0, 1.234, 6.0), _scaled(f[0], 0.5, 4.0, 9.0)), 14.0),   # two of one agent
            Run(22, (_scaled(f[0], 1.0, 1.234, 6.0),), 14.0),                                  # shares a timing
            Run(23, (_scaled(f[2], -2.0, 7.77, 30.0),), 14.0)]                                 # beyond the stop
    _compare(design, runs, {1: 0.09, 2: 0.1, 3: 0.1, 4: 0.06})


def test_a_network_whose_patterns_exceed_the_code_is_refused_in_one_line(tmp_path):
    from masfdi.engines.batch import unsupported
    from masfdi.campaign.runner import CampaignError, run_campaign
    from masfdi.model.spec import parse_spec
    ids = range(1, 10)   # the complete graph on 9 agents: each reads 8 own and 8 x 8 neighbour blocks
    agents = [{"id": i, "neighbors": [j for j in ids if j != i], "A": [[-1.0 - 0.1 * i]], "B": [[1.0]], "C": [[1.0]],
               "Bf": [[1.0]], "Bd": [[0.3]], "Df": [[0.0]], "Dd": [[0.1]]} for i in ids]
    spec = parse_spec({"name": "k9", "agents": agents, "simulation": {"stop_time": 10.0},
                       "faults": [{"agent": 1, "kind": "actuator", "amplitude": 0.5, "start": 6.0, "stop": 8.0}],
                       "evaluation": {"tail": 1.0}}, "<k9>").for_scenario("actuator")
    design = Design(spec, tuple(AgentDesign(m, h2_gain(m), h2_gain(m)) for m in
                                (relative_model(spec, i) for i in ids)))
    assert unsupported(design) == ("agent 1 reads 72 pattern blocks (its own and its neighbours'); the batched "
                                   "engine codes at most 62")
    with pytest.raises(CampaignError, match="batch: agent 1 reads 72 .* use --engine numpy or fmpy"):
        run_campaign(spec, tmp_path, design=design, engine="batch", seeds=1, amplitudes=(1.0,))
    with pytest.raises(ValueError, match="72 pattern blocks"):
        Network(design)


@pytest.mark.slow
def test_the_nearest_rule_equals_the_reference(paper_design):
    # evaluation.decision_rule = "nearest": decide's block budget reaches the batched decisions too.
    design = paper_design("sensor")
    ev = replace(design.spec.evaluation, decision_rule="nearest", max_mismatched_blocks=1)
    nearest = replace(design, spec=replace(design.spec, evaluation=ev))
    f = design.spec.faults
    runs = [Run(41, f, 45.0), Run(42, (_scaled(f[0], 0.3),), 26.0)]
    th = _thresholds(design, 0.9, 45.0)
    _compare(nearest, runs, th)
    near, exact = (simulate_batch(d, runs, thresholds=th) for d in (nearest, design))
    assert any(not np.array_equal(near.decisions(n, i), exact.decisions(n, i)) for n in range(2) for i in near.maxima)
    budget = simulate_batch(nearest, runs, thresholds=th, max_mismatched_blocks={i: 0 for i in near.maxima})
    assert all(np.array_equal(budget.decisions(n, i), exact.decisions(n, i)) for n in range(2) for i in near.maxima)


@pytest.mark.slow
def test_the_batched_engine_refuses_a_network_with_plant_fmus(plant_fmu, tmp_path):
    from masfdi.engines.batch import unsupported
    from masfdi.design.synthesis import design_network
    from masfdi.errors import SpecError
    from masfdi.model.spec import load_spec
    from test_external_plants import statespace_network
    path = statespace_network(tmp_path, plant_fmu("StateSpace"), agents=(3,))
    design = design_network(load_spec(path).for_scenario("actuator"))
    why = "agents [3] run on plant FMUs, which the batched engine cannot run (it simulates the spec's matrices)"
    assert unsupported(design) == why
    with pytest.raises(SpecError) as err:
        Network(design)
    assert str(err.value) == f"{path}: agents[2].plant.fmu: {why}: co-simulate them with the fmpy master (or libcosim)"
