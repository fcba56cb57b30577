"""Thresholds for a stated false-alarm rate (masfdi.evaluation.thresholds): the extreme-value fit, the threshold for a
requested rate, the runs needed, the binomial interval, and the [evaluation] fields of a spec."""
import numpy as np
import pytest
from scipy import stats

from masfdi.evaluation import thresholds as th
from masfdi.model.spec import SpecError, load_spec, parse_spec, spec_to_dict

from test_spec import GOOD, write


def test_gumbel_fit_recovers_the_parameters():
    rng = np.random.default_rng(7)
    sample = stats.gumbel_r.rvs(loc=2.0, scale=0.3, size=4000, random_state=rng)
    model = th.fit(sample)
    assert model["distribution"] == "gumbel_r"
    # Standard errors at n = 4000: ~0.005 (loc), ~0.004 (scale).
    assert model["loc"] == pytest.approx(2.0, abs=0.02) and model["scale"] == pytest.approx(0.3, abs=0.015)
    gev = th.fit(sample[:1000], "gev")
    assert abs(gev["shape"]) < 0.1 and gev["loc"] == pytest.approx(2.0, abs=0.05)


def test_gev_fit_of_small_maxima_is_at_least_as_likely_as_the_gumbel_fit():
    # Maxima of order 0.01, like J's: scipy's optimiser left alone stopped at shape -0.77 here.
    rng = np.random.default_rng(11)
    sample = stats.gumbel_r.rvs(loc=0.009, scale=0.0009, size=50, random_state=rng)
    gev, gum = th.fit(sample, "gev"), th.fit(sample)
    ll_gev = stats.genextreme.logpdf(sample, gev["shape"], gev["loc"], gev["scale"]).sum()
    ll_gum = stats.gumbel_r.logpdf(sample, gum["loc"], gum["scale"]).sum()
    assert ll_gev >= ll_gum - 1e-9 and abs(gev["shape"]) < 0.3
    assert (gum["loc"], gum["scale"]) == pytest.approx(stats.gumbel_r.fit(sample), rel=1e-3)


def test_threshold_for_a_requested_rate_against_a_direct_quantile():
    rng = np.random.default_rng(3)
    maxima = stats.gumbel_r.rvs(loc=1.0, scale=0.2, size=400, random_state=rng)
    p = 0.02
    choice = th.fitted_threshold(maxima, p, 0.9, draws=200)
    model = th.fit(maxima)
    point = stats.gumbel_r.ppf(1 - p, model["loc"], model["scale"])   # the fit's own quantile
    true = stats.gumbel_r.ppf(1 - p, 1.0, 0.2)
    # The confidence bound puts J_th above the point quantile, by little with 400 maxima.
    assert point < choice.threshold < point + 0.1 * 0.2 * 10
    assert choice.interval[1] == pytest.approx(p, rel=1e-6)
    assert choice.interval[0] < choice.predicted < choice.interval[1]
    assert choice.threshold == pytest.approx(true, rel=0.05)
    assert stats.gumbel_r.sf(choice.threshold, 1.0, 0.2) < 1.5 * p
    # Deterministic: same maxima, same threshold, bit for bit.
    assert th.fitted_threshold(maxima, p, 0.9, draws=200).threshold == choice.threshold


@pytest.mark.slow
def test_gumbel_bound_holds_in_the_stated_share_of_calibration_sets():
    # On true Gumbel maxima the rule's bound is exact (a location-scale pivot), up to the bootstrap's Monte
    # Carlo error: P(true p <= target) over calibration sets is the confidence, and the true p lies in the
    # (0.1, 0.9) interval in 80 % of them. Reading p off the refits at J_th instead (the percentile
    # bootstrap) held the bound in 74 % of these sets.
    rng = np.random.default_rng(23)
    true_p, inside = [], []
    for j in range(200):
        c = th.fitted_threshold(rng.gumbel(size=20), 0.05, 0.9, "gumbel", draws=100, seed=j)
        p = stats.gumbel_r.sf(c.threshold)
        true_p.append(p)
        inside.append(c.interval[0] <= p <= c.interval[1])
    # 200 sets: binomial sd 0.021 at 0.9, 0.028 at 0.8.
    assert 0.84 <= np.mean(np.array(true_p) <= 0.05) <= 0.96
    assert 0.72 <= np.mean(inside) <= 0.88


def test_order_statistic_threshold_and_its_interval():
    maxima = np.arange(1.0, 60.0)  # 59 distinct maxima, largest 59
    choice = th.order_statistic_threshold(maxima, 0.05, 0.9)
    # (0.95)^59 = 0.0485 <= 0.1 but P(Bin(59, 0.05) <= 1) = 0.196 > 0.1: only the largest qualifies.
    assert choice.threshold == 59.0 and choice.model["order"] == 1
    assert choice.interval == pytest.approx((stats.beta.ppf(0.1, 1, 59), stats.beta.ppf(0.9, 1, 59)))
    many = th.order_statistic_threshold(np.arange(1.0, 301.0), 0.05, 0.9)
    # r = largest with P(Bin(300, 0.05) <= r - 1) <= 0.1.
    r = max(k for k in range(1, 301) if stats.binom.cdf(k - 1, 300, 0.05) <= 0.1)
    assert many.model["order"] == r and many.threshold == 301.0 - r
    with pytest.raises(ValueError, match="needs at least 45 calibration runs"):
        th.order_statistic_threshold(np.arange(10.0), 0.05, 0.9)


def test_runs_needed_against_hand_values():
    # (1 - p)^K <= 1 - c:  K = ceil(ln(1 - c) / ln(1 - p)).
    assert th.runs_needed(0.05, 0.9) == 45       # ln 0.1 / ln 0.95 = 44.89
    assert th.runs_needed(0.1, 0.9) == 22        # 21.85
    assert th.runs_needed(0.01, 0.95) == 299     # 298.07
    assert th.runs_needed(0.5, 0.75) == 2        # exactly 2: 0.5^2 = 0.25
    assert th.runs_needed(0.5, 0.5) == 1
    with pytest.raises(ValueError, match="confidence must be in"):
        th.runs_needed(0.1, 1.0)


def test_rates_per_run_and_per_period():
    # One false alarm per 10 h at most, runs of 75 s: p_run = 1 - (1 - r)^(75 / 36000).
    p = th.per_run_rate(0.1, 75.0, 36000.0)
    assert p == pytest.approx(1 - 0.9 ** (75 / 36000), rel=1e-12)
    assert th.per_period_rate(p, 75.0, 36000.0) == pytest.approx(0.1, rel=1e-12)
    assert th.per_run_rate(0.05, 20.0, 20.0) == pytest.approx(0.05)


def test_clopper_pearson_against_hand_values():
    assert th.clopper_pearson(0, 10, 0.95) == pytest.approx((0.0, 1 - 0.025 ** 0.1))
    lo, hi = th.clopper_pearson(3, 200, 0.95)
    assert stats.binom.sf(2, 200, lo) == pytest.approx(0.025) and stats.binom.cdf(3, 200, hi) == pytest.approx(0.025)
    assert th.clopper_pearson(5, 5, 0.9) == pytest.approx((0.05 ** 0.2, 1.0))


def test_margin_rule_states_a_prediction_only_from_enough_runs():
    assert th.choose(np.array([1.0, 2.0, 1.5]), "margin", margin=1.2) == th.Choice(2.4, "margin", None, None, None)
    rng = np.random.default_rng(1)
    m = stats.gumbel_r.rvs(loc=1.0, scale=0.1, size=30, random_state=rng)
    c = th.choose(m, "margin", margin=1.2, confidence=0.9)
    assert c.threshold == pytest.approx(1.2 * m.max()) and c.model["distribution"] == "gumbel_r"
    assert c.interval[0] <= c.predicted <= c.interval[1]
    with pytest.raises(ValueError, match="need at least 10"):
        th.fitted_threshold(m[:5], 0.05, 0.9)


TARGET = GOOD + "[evaluation]\nfalse_alarm_rate = 0.01\nfalse_alarm_period = 3600.0\nfalse_alarm_confidence = 0.9\n"


def test_spec_with_a_target_loads_and_round_trips(tmp_path):
    spec = load_spec(write(tmp_path, TARGET))
    ev = spec.evaluation
    assert (ev.threshold_rule, ev.false_alarm_rate, ev.false_alarm_period, ev.false_alarm_confidence) == \
        ("gev", 0.01, 3600.0, 0.9)
    assert parse_spec(spec_to_dict(spec), "again").evaluation == ev
    plain = load_spec(write(tmp_path, GOOD))
    assert plain.evaluation.threshold_rule == "margin" and plain.evaluation.false_alarm_rate is None
    assert plain.evaluation.period(plain.simulation.stop_time) == plain.simulation.stop_time - plain.evaluation.t_skip
    assert parse_spec(spec_to_dict(plain), "again").evaluation == plain.evaluation


BAD_TARGET = [
    ("rate above 1", "false_alarm_rate = 1.5\n", r"evaluation\.false_alarm_rate: must be a probability strictly"),
    ("rate zero", "false_alarm_rate = 0.0\n", r"evaluation\.false_alarm_rate: must be a probability strictly"),
    ("rate a string", 'false_alarm_rate = "1 per hour"\n', r"evaluation\.false_alarm_rate: must be a number"),
    ("confidence 1", "false_alarm_rate = 0.1\nfalse_alarm_confidence = 1.0\n",
     r"evaluation\.false_alarm_confidence: must be a probability"),
    ("negative period", "false_alarm_rate = 0.1\nfalse_alarm_period = -3.0\n", r"evaluation\.false_alarm_period: must be > 0"),
    ("unknown rule", 'threshold_rule = "weibull"\nfalse_alarm_rate = 0.1\n', r"evaluation\.threshold_rule: unknown rule 'weibull'"),
    ("rule without target", 'threshold_rule = "gumbel"\n', r"evaluation\.false_alarm_rate: missing: threshold_rule 'gumbel'"),
    ("margin with target", 'threshold_rule = "margin"\nfalse_alarm_rate = 0.1\n',
     r"evaluation\.false_alarm_rate: a target needs threshold_rule"),
    ("margin and target", "threshold_margin = 1.5\nfalse_alarm_rate = 0.1\n", r"evaluation\.threshold_margin: not used"),
    ("period without target", "false_alarm_period = 60.0\n", r"evaluation\.false_alarm_period: only meaningful"),
]


@pytest.mark.parametrize("label,text,message", BAD_TARGET, ids=[b[0] for b in BAD_TARGET])
def test_bad_target_is_one_line_naming_the_field(tmp_path, label, text, message):
    path = write(tmp_path, GOOD + "[evaluation]\n" + text)
    with pytest.raises(SpecError, match=message) as err:
        load_spec(path)
    assert str(err.value).startswith(str(path) + ": ") and "\n" not in str(err.value)


def test_run_needs_enough_calibration_seeds_for_the_rule(tmp_path):
    from masfdi.evaluation.calibration import runs_required
    from masfdi.jobs.workflow import run_scenario
    spec = load_spec(write(tmp_path, GOOD + '[evaluation]\nthreshold_rule = "order-statistic"\n'
                                            "false_alarm_rate = 0.05\nfalse_alarm_confidence = 0.9\n"))
    run_len = spec.simulation.stop_time - spec.evaluation.t_skip
    assert runs_required(spec) == th.runs_needed(th.per_run_rate(0.05, run_len, run_len), 0.9) == 45
    with pytest.raises(SpecError, match=r"evaluation\.false_alarm_rate: threshold_rule 'order-statistic' needs "
                                        r"at least 45 calibration runs .* got 5 \(use --seeds 45\)"):
        run_scenario(spec, "as-given", tmp_path / "out", seeds=5)


def test_count_interval_on_a_hand_made_distribution():
    pmf = np.array([0.05, 0.1, 0.7, 0.1, 0.05])
    # level 0.8: tails of 0.1 each; P(k < 1) = 0.05 <= 0.1 < P(k < 2), P(k > 3) = 0.05 <= 0.1 < P(k > 2).
    assert th.count_interval(pmf, 0.8) == (1, 3)
    assert th.count_interval(pmf, 0.9) == (1, 3)      # P(k < 1) = 0.05 is still <= 0.05
    assert th.count_interval(pmf, 0.5) == (2, 2)
    assert th.count_interval(np.array([1.0, 0.0, 0.0]), 0.8) == (0, 0)


def test_count_distribution_is_the_binomial_mixture_over_the_draws():
    # Draws of p from a known Beta: the mixture must approach the Beta-binomial, and contain more than the
    # binomial noise at the mean p or the spread of p alone.
    draws = stats.beta.rvs(3, 120, size=5000, random_state=np.random.default_rng(5))
    choice = th.Choice(1.0, "gumbel", float(draws.mean()), tuple(np.quantile(draws, [0.1, 0.9])), None,
                       tuple(draws.tolist()))
    pmf = th.count_distribution(choice, 200)
    exact = stats.betabinom.pmf(np.arange(201), 200, 3, 120)
    assert pmf.sum() == pytest.approx(1.0) and 0.5 * np.abs(pmf - exact).sum() < 0.01
    lo, hi = th.predicted_count_interval(choice, 200, 0.8)
    assert (lo, hi) == th.count_interval(exact, 0.8)
    # The 80 % interval of n * p alone, and of Binomial(n, mean p) alone, are both narrower.
    p_lo, p_hi = choice.interval
    assert lo <= 200 * p_lo and hi >= 200 * p_hi
    assert hi - lo > np.diff(stats.binom.ppf([0.1, 0.9], 200, draws.mean()))[0]
    assert th.count_distribution(th.Choice(2.0, "margin", None, None, None), 200) is None


def test_count_distribution_of_rates_near_the_smallest_double():
    # A fitted tail far beyond its maxima gives draws of p near 1e-307, where scipy's binomial pmf overflowed;
    # such a p is 0 for any count: the mixture is the binomial mixture over the other draws.
    draws = (1e-307, 6.2e-308, 0.0, 0.002, 0.004)
    pmf = th.count_distribution(th.Choice(1.0, "gev", 0.0012, (0.0, 0.004), None, draws), 5000)
    k = np.arange(5001)
    expect = (3 * (k == 0) + stats.binom.pmf(k, 5000, 0.002) + stats.binom.pmf(k, 5000, 0.004)) / 5
    assert pmf.sum() == pytest.approx(1.0) and np.abs(pmf - expect).max() < 1e-15


@pytest.mark.slow
def test_order_statistic_count_distribution_against_a_monte_carlo_of_the_whole_procedure():
    # K maxima from a known continuous distribution, J_th by the order-statistic rule, then n validation
    # runs: over calibration sets the count of validation runs above J_th is Beta-binomial exactly.
    rng = np.random.default_rng(17)
    K, n, reps = 60, 200, 2000
    counts = np.empty(reps, dtype=int)
    for j in range(reps):
        c = th.order_statistic_threshold(rng.exponential(size=K), 0.05, 0.9)
        counts[j] = rng.binomial(n, np.exp(-c.threshold))  # P(M > J_th) for a unit exponential
    pmf = th.count_distribution(c, n)
    assert c.model["order"] == 1  # the same r on every set: it depends on K, p and the confidence only
    observed = np.bincount(counts, minlength=n + 1)
    # Chi-square of the observed counts against the Beta-binomial, on bins with >= 5 expected.
    expected = reps * pmf
    keep = expected >= 5
    obs = np.append(observed[keep], observed[~keep].sum())
    exp = np.append(expected[keep], expected[~keep].sum())
    chi2 = ((obs - exp) ** 2 / exp).sum()
    assert stats.chi2.sf(chi2, obs.size - 1) > 1e-3
    lo, hi = th.predicted_count_interval(c, n, 0.8)
    assert np.mean((counts >= lo) & (counts <= hi)) >= 0.8 - 3 * np.sqrt(0.16 / reps)
