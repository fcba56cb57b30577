"""The numpy-only numerics every FMU carries, and Algorithm 1 on synthetic flag patterns."""
import numpy as np
import pytest
from scipy.linalg import expm as scipy_expm

from masfdi.runtime import (BandLimitedNoise, Confirmation, WindowedRMS, block_pattern, decide,
                            predicted_pattern, steps_per, zoh)
from masfdi.runtime import expm

PAPER = {1: (1, 2, 3, 4), 2: (2, 1, 3), 3: (3, 1, 2), 4: (4, 1)}


@pytest.mark.parametrize("n,scale", [(1, 0.01), (3, 1.0), (11, 0.5), (15, 2.0)])
def test_expm_matches_scipy(n, scale):
    M = np.random.default_rng(n).standard_normal((n, n)) * scale
    ref = scipy_expm(M)
    assert np.abs(expm(M) - ref).max() <= 1e-13 * max(1.0, np.abs(ref).max())


def test_zoh_is_exact_for_a_held_input():
    A, B, h = np.array([[-2.0, 1.0], [0.0, -3.0]]), np.array([[0.0], [1.0]]), 0.05
    Phi, Gam = zoh(A, B, h)
    np.testing.assert_allclose(Phi, scipy_expm(A * h), rtol=1e-14)
    # Gamma = A^-1 (e^{Ah} - I) B for invertible A
    np.testing.assert_allclose(Gam, np.linalg.solve(A, scipy_expm(A * h) - np.eye(2)) @ B, rtol=1e-12)


def test_steps_per_rejects_fractions():
    assert steps_per(0.1, 0.01, "t_c") == 10
    with pytest.raises(ValueError, match="not a whole multiple"):
        steps_per(0.015, 0.01, "t_c")


def test_noise_is_held_and_scaled():
    noise = BandLimitedNoise(power=0.001, correlation_time=0.1, seed=3, agent=2, size=1)
    samples = np.array([noise.sample(n)[0] for n in range(20000)])
    assert samples.var() == pytest.approx(0.001 / 0.1, rel=0.05)
    again = BandLimitedNoise(0.001, 0.1, 3, 2, 1)
    assert again.sample(5)[0] == samples[5]  # drawn in order: skipping ahead gives the same sample
    other = BandLimitedNoise(0.001, 0.1, 3, 1, 1)
    assert other.sample(0)[0] != samples[0]  # agents have their own streams


def test_windowed_rms_is_eq_17a():
    r = np.random.default_rng(0).standard_normal((50, 2))
    w = WindowedRMS(samples=10, size=2)
    for k in range(50):
        J = w.push(r[k])
    np.testing.assert_allclose(J, np.sqrt((r[-10:] ** 2).sum(axis=0) / 10), rtol=1e-14)


def patterns_for(faulty):
    return {i: (m, predicted_pattern(m, faulty)) for i, m in PAPER.items()}


def seen_by(i, patterns):
    return {j: patterns[j] for j in PAPER[i]}


@pytest.mark.parametrize("faulty", [1, 2, 3, 4])
def test_every_agent_isolates_a_single_fault_from_its_neighbourhood(faulty):
    pats = patterns_for(faulty)
    assert [decide(seen_by(i, pats)) for i in PAPER] == [faulty] * 4


def test_rules_one_and_two_use_the_own_pattern_only():
    assert decide({1: (PAPER[1], np.array([1, 1, 1], bool))}) == 1       # all blocks: agent itself
    assert decide({1: (PAPER[1], np.array([0, 0, 1], bool))}) == 4       # one block: that neighbour
    assert decide({2: (PAPER[2], np.array([0, 1], bool))}) == 3


def test_single_neighbour_ambiguity_of_agent_4():
    # Agent 4 has one neighbour: its own fault and agent 1's both light its only block.
    assert decide({4: (PAPER[4], np.array([1], bool))}) == 0
    # Agent 1's pattern decides: only block 4 lit -> agent 4; every block lit -> agent 1.
    assert decide({4: (PAPER[4], np.array([1], bool)), 1: (PAPER[1], np.array([0, 0, 1], bool))}) == 4
    assert decide({4: (PAPER[4], np.array([1], bool)), 1: (PAPER[1], np.array([1, 1, 1], bool))}) == 1


def test_no_flags_and_inconsistent_patterns_name_nobody():
    assert decide({1: (PAPER[1], np.zeros(3, bool))}) == 0
    assert decide({1: (PAPER[1], np.array([1, 1, 0], bool))}) == 0   # two of three blocks: no single fault
    assert decide({2: (PAPER[2], np.array([1, 0], bool)), 1: (PAPER[1], np.array([0, 0, 1], bool))}) == 0


def test_block_pattern_is_any_channel():
    np.testing.assert_array_equal(block_pattern([0, 1, 0, 0, 1, 1], 2), [True, False, True])


def test_confirmation_filters_short_transients():
    c = Confirmation(3)
    seq = [0, 4, 4, 1, 1, 1, 1, 0, 0, 0]
    assert [c.update(x) for x in seq] == [0, 0, 0, 0, 0, 1, 1, 1, 1, 0]


# Section IV of the paper, scenario 1, as printed: Υ_i per fault, blocks in neighbour order.
PRINTED = {
    4: {1: [[0, 0], [0, 0], [1, 1]], 2: [[0, 0], [0, 0]], 3: [[0, 0], [0, 0]], 4: [[1, 1]]},
    1: {1: [[1, 1], [1, 1], [1, 1]], 2: [[1, 1], [0, 0]], 3: [[1, 1], [0, 0]], 4: [[1, 1]]},
    3: {1: [[0, 0], [1, 1], [0, 0]], 2: [[0, 0], [1, 1]], 3: [[1, 1], [1, 1]], 4: [[0, 0]]},
}


@pytest.mark.parametrize("faulty", [4, 1, 3])
def test_signature_is_the_pattern_the_paper_prints(faulty):
    for i, members in PAPER.items():
        expected = [[int(s)] * 2 for s in predicted_pattern(members, faulty)]
        assert expected == PRINTED[faulty][i]
