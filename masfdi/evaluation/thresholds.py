"""Thresholds from the per-run maxima of J, and the false-alarm rates they imply.

Pure functions over arrays: ``maxima[k]`` is the sup over t >= t_skip of
max_m J_r_i[m](t) in fault-free calibration run k, for one agent. A false alarm
of that agent in a run of the same length happens exactly when the run's
maximum exceeds J_th, so the per-run false-alarm probability is
p = P(M > J_th) = 1 - F_M(J_th).

A target is a probability ``rate`` of at least one false alarm per agent in a
period of ``period`` seconds, to hold with confidence ``confidence``. Blocks of
``run_length`` seconds (the part of a run after t_skip) are treated as
independent (the evaluation window is far shorter than a block), so
P(no alarm in a period) = (1 - p)^(period / run_length).

Rules:

``margin``          J_th = margin * max(maxima) (the simple rule; no stated rate).
``order-statistic`` J_th = the r-th largest maximum, with r the largest for which
                    P(Binomial(K, p_target) < r) <= 1 - confidence: distribution-free.
                    The exceedance probability of the r-th largest of K is
                    Beta(r, K - r + 1) distributed, which gives its interval.
``gev``/``gumbel``  fit the maxima by maximum likelihood, then choose J_th so that
                    the one-sided upper confidence bound on p (quantile ``confidence``
                    of its bootstrap confidence distribution, :func:`rate_draws`) is
                    the per-run target. GEV is the default: a run's maximum of a
                    windowed RMS of Gaussian residuals has a Gaussian-like tail, in
                    Gumbel's domain of attraction but, at a run's length, fitted by a
                    GEV with a bounded-looking tail (shape c > 0); a Gumbel fit then
                    over-states p and its thresholds are conservative.

Every rule with a stated rate also gives the distribution of p it rests on,
from which :func:`count_distribution` predicts how many of n further runs
will have a false alarm: that, not the interval of p, is what a measured
count is to be compared with.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, stats

from masfdi.model.spec import THRESHOLD_RULES as RULES

MIN_RUNS_FIT = {"gumbel": 10, "gev": 20}  # fewer maxima cannot pin down a 2- (3-) parameter tail
BOOTSTRAP = {"gumbel": 500, "gev": 500}  # refits: the 0.9 quantile of 500 draws is the 0.9 +- 0.013 one


@dataclass(frozen=True)
class Choice:
    """One agent's threshold and what it promises, per run of ``run_length`` seconds after t_skip.

    ``predicted`` is the expected per-run false-alarm probability p at
    ``threshold`` (the mean of its distribution, so the long-run share of runs
    with a false alarm) and ``interval`` its (1 - confidence, confidence)
    quantile interval (None for the margin rule without a fit). ``model`` names
    the fitted distribution and its parameters. ``draws`` is the distribution
    of p they come from, for the fitted rules and the margin rule with a fit
    (:func:`rate_draws`); the order-statistic rule's is exact, Beta(r, K - r + 1).
    """

    threshold: float
    rule: str
    predicted: float | None
    interval: tuple[float, float] | None
    model: dict | None
    draws: tuple[float, ...] | None = field(default=None, repr=False, compare=False)


def per_run_rate(rate: float, run_length: float, period: float) -> float:
    """Per-run probability p with 1 - (1 - p)^(period / run_length) = rate."""
    _check_probability("rate", rate)
    return float(-math.expm1(math.log1p(-rate) * run_length / period))


def per_period_rate(p_run: float, run_length: float, period: float) -> float:
    """Probability of at least one false alarm in ``period`` seconds, from the per-run probability."""
    if p_run >= 1.0:
        return 1.0
    return float(-math.expm1(math.log1p(-p_run) * period / run_length))


def runs_needed(p_run: float, confidence: float) -> int:
    """Fewest calibration runs K for which the largest of K maxima is a threshold with per-run false-alarm
    probability <= p_run at the given confidence: (1 - p_run)^K <= 1 - confidence."""
    _check_probability("p_run", p_run)
    _check_probability("confidence", confidence)
    return int(math.ceil(math.log1p(-confidence) / math.log1p(-p_run) - 1e-12))


def clopper_pearson(k: int, n: int, confidence: float) -> tuple[float, float]:
    """Exact two-sided binomial interval for k successes in n trials."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    a = (1.0 - confidence) / 2.0
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi


def count_distribution(choice: Choice, n: int) -> np.ndarray | None:
    """P(k of n further independent runs have a false alarm), k = 0..n, as ``choice`` predicts it.

    A measured k/n has the binomial noise of n runs on top of the uncertainty of
    p that ``interval`` states, so a measurement is judged against this
    distribution: Binomial(n, p) mixed over the distribution of p. For the
    order-statistic rule that is exact and distribution-free: p ~ Beta(r, K - r + 1)
    over calibration sets, so k is Beta-binomial. For the fitted rules p is
    spread as the parametric bootstrap spreads it (``draws``), the same
    approximation the interval rests on. None when the choice states no rate.
    """
    if n < 1:
        raise ValueError(f"need n >= 1 runs, got {n}")
    k = np.arange(n + 1)
    if choice.rule == "order-statistic":
        r, runs = choice.model["order"], choice.model["runs"]
        return stats.betabinom.pmf(k, n, r, runs - r + 1)
    if choice.draws is None:
        return None
    p = np.asarray(choice.draws, dtype=float)
    # scipy's binomial pmf overflows (boost's ibeta_derivative) for p near the smallest normal double, which
    # a fitted tail gives far beyond its maxima; below 1e-300 a run's rate is 0 for any count of runs.
    p = np.where(p < 1e-300, 0.0, p)
    return stats.binom.pmf(k[:, None], n, p[None, :]).mean(axis=1)


def count_interval(pmf: np.ndarray, level: float) -> tuple[int, int]:
    """Central interval [lo, hi] of a distribution on 0..n with P(k < lo) <= (1 - level)/2 and
    P(k > hi) <= (1 - level)/2, the narrowest such: so P(lo <= k <= hi) >= level."""
    _check_probability("level", level)
    tail = (1.0 - level) / 2.0
    cdf = np.cumsum(pmf)
    # 1e-12: a sum of rounded probabilities must not shift an end by one (0.05 + ... vs 1 - 0.95).
    lo = int(np.searchsorted(cdf, tail + 1e-12, side="right"))  # first k with P(<= k) > tail
    hi = int(np.searchsorted(cdf, 1.0 - tail - 1e-12, side="left"))  # first k with P(<= k) >= 1 - tail
    return lo, min(hi, len(pmf) - 1)


def predicted_count_interval(choice: Choice, n: int, level: float) -> tuple[int, int] | None:
    """The interval of :func:`count_distribution` at ``level``: where k of n validation runs with a false
    alarm should fall (None if the choice states no rate)."""
    pmf = count_distribution(choice, n)
    return None if pmf is None else count_interval(pmf, level)


def margin_threshold(maxima: np.ndarray, margin: float) -> Choice:
    m = _maxima(maxima, 1)
    return Choice(margin * float(m.max()), "margin", None, None, None)


def order_statistic_threshold(maxima: np.ndarray, p_run: float, confidence: float) -> Choice:
    m = np.sort(_maxima(maxima, 1))[::-1]
    K = m.size
    need = runs_needed(p_run, confidence)
    if K < need:
        raise ValueError(f"the order-statistic rule needs at least {need} calibration runs for a per-run "
                         f"false-alarm probability of {p_run:.3g} at confidence {confidence:g}, got {K}")
    # Largest r with P(Bin(K, p) <= r - 1) <= 1 - confidence: a lower threshold still meeting the target.
    r = 1
    while r < K and stats.binom.cdf(r, K, p_run) <= 1.0 - confidence:
        r += 1
    beta = stats.beta(r, K - r + 1)
    return Choice(float(m[r - 1]), "order-statistic", float(r / (K + 1)),
                  (float(beta.ppf(1.0 - confidence)), float(beta.ppf(confidence))),
                  {"distribution": "none (distribution-free)", "order": r, "runs": K})


def fit(maxima: np.ndarray, family: str = "gumbel") -> dict:
    """Maximum-likelihood fit of the maxima: {"distribution", "loc", "scale"[, "shape"]} (scipy's conventions;
    GEV shape c > 0 is a bounded upper tail)."""
    m = _maxima(maxima, 3)
    if family not in ("gumbel", "gev"):
        raise ValueError(f"unknown family {family!r}; expected 'gumbel' or 'gev'")
    # Fit standardised maxima, the GEV from the Gumbel fit: scipy's own GEV fit starts from loc 0,
    # scale 1 and, on maxima of order 0.01, stopped at fits less likely than the Gumbel one it
    # contains; it is also ~15 times slower than this direct minimisation, which a bootstrap of
    # hundreds of refits feels.
    mu, sd = float(m.mean()), float(m.std()) or 1.0
    z = (m - mu) / sd
    g_loc, g_scale = stats.gumbel_r.fit(z)
    if family == "gumbel":
        return {"distribution": "gumbel_r", "loc": mu + sd * float(g_loc), "scale": sd * float(g_scale)}
    gumbel = np.array([0.0, g_loc, math.log(g_scale)])
    best = optimize.minimize(_gev_nll, gumbel, args=(z,), method="Nelder-Mead",
                             options={"xatol": 1e-8, "fatol": 1e-10, "maxiter": 4000})
    c, loc, log_scale = best.x if best.fun <= _gev_nll(gumbel, z) else gumbel  # Gumbel is a GEV fit too
    return {"distribution": "genextreme", "shape": float(c), "loc": mu + sd * float(loc),
            "scale": sd * math.exp(float(log_scale))}


def _gev_nll(params, z):
    """-log L of GEV(c, loc, e^log_scale) in scipy's convention; inf outside the support."""
    c, loc, log_scale = params
    u = (z - loc) / math.exp(log_scale)
    if np.any(c * u >= 1.0):
        return np.inf
    y = u if abs(c) < 1e-9 else -np.log1p(-c * u) / c  # (1 - c u)^(1/c) = e^-y; y -> u as c -> 0
    return float(z.size * log_scale + ((1.0 - c) * y + np.exp(-y)).sum())


def exceedance(model: dict, threshold: float | np.ndarray) -> np.ndarray:
    """P(M > threshold) under a fitted model."""
    if model["distribution"] == "gumbel_r":
        return stats.gumbel_r.sf(threshold, model["loc"], model["scale"])
    return stats.genextreme.sf(threshold, model["shape"], model["loc"], model["scale"])


def _quantile(model: dict, q):
    if model["distribution"] == "gumbel_r":
        return stats.gumbel_r.ppf(q, model["loc"], model["scale"])
    return stats.genextreme.ppf(q, model["shape"], model["loc"], model["scale"])


def bootstrap_models(model: dict, size: int, *, draws: int | None = None, seed: int = 0) -> list[dict]:
    """Refits of ``draws`` samples of ``size`` maxima drawn from ``model`` (deterministic per seed)."""
    rng = np.random.default_rng(seed)
    family = "gumbel" if model["distribution"] == "gumbel_r" else "gev"
    out = []
    for _ in range(draws or BOOTSTRAP[family]):
        out.append(fit(_quantile(model, rng.random(size)), family))
    return out


def rate_draws(model: dict, boot: list[dict], threshold: float) -> np.ndarray:
    """The per-run false-alarm probability at ``threshold``, one value per bootstrap refit: its
    confidence distribution, which the interval and the count prediction are read from.

    A refit errs from ``model`` as ``model`` errs from the truth, so the truth's exceedance at
    ``threshold`` is read as ``model``'s exceedance at the refit's quantile of the level ``model``
    gives the threshold: p_b = S_model(S_b^-1(S_model(threshold))). For the Gumbel family this is
    exact: with the pivot (U, V) = ((loc_hat - loc) / scale, scale_hat / scale), whose law is free
    of the parameters and is what the refits sample, the true exceedance at loc_hat + scale_hat z
    is S_0(U + V z) and p_b = S_0(U_b + V_b z). For the GEV it is the same map with the shape's
    sampling error taken at the fitted shape (approximate). Reading p off the refits at the
    threshold instead (S_b(threshold), the percentile bootstrap) inverts the pivot the wrong way
    round: on true Gumbel maxima (K = 50) its 0.9 bound held in only ~80 % of calibration sets.
    """
    p_hat = float(exceedance(model, threshold))
    loc = np.array([b["loc"] for b in boot])
    scale = np.array([b["scale"] for b in boot])
    shape = np.array([b.get("shape", 0.0) for b in boot])  # a Gumbel refit is the GEV of shape 0
    if p_hat <= 0.0:
        return np.zeros(len(boot))
    at = (stats.gumbel_r.isf(p_hat, loc, scale) if not shape.any()
          else stats.genextreme.isf(p_hat, shape, loc, scale))
    return np.asarray(exceedance(model, at), dtype=float)


def predicted_rate(model: dict, boot: list[dict], threshold: float, confidence: float) -> tuple[float, tuple]:
    """Expected per-run false-alarm probability at ``threshold`` and its (1 - confidence, confidence)
    interval, both from :func:`rate_draws`."""
    p = rate_draws(model, boot, threshold)
    return float(p.mean()), (float(np.quantile(p, 1.0 - confidence)), float(np.quantile(p, confidence)))


def fitted_threshold(maxima: np.ndarray, p_run: float, confidence: float, family: str = "gumbel", *,
                     draws: int | None = None, seed: int = 0) -> Choice:
    """J_th at which the one-sided upper bound (quantile ``confidence`` of :func:`rate_draws`) on P(M > J_th)
    is p_run. With the model right the bound holds in a share ``confidence`` of calibration sets (exactly
    for Gumbel up to the bootstrap's Monte Carlo error, approximately for the GEV)."""
    m = _maxima(maxima, MIN_RUNS_FIT.get(family, 3))
    _check_probability("p_run", p_run)
    model = fit(m, family)
    boot = bootstrap_models(model, m.size, draws=draws, seed=seed)

    def gap(x):
        return math.log(max(predicted_rate(model, boot, x, confidence)[1][1], 1e-300)) - math.log(p_run)

    step = max(float(m.std()), 1e-12)
    lo = hi = float(_quantile(model, 1.0 - p_run))  # where the point estimate alone meets the target
    while gap(lo) < 0:
        lo -= step
    while gap(hi) > 0:
        hi += step
        step *= 2.0
    x = optimize.brentq(gap, lo, hi, xtol=1e-12 * max(abs(hi), 1.0), rtol=1e-12)
    point, interval = predicted_rate(model, boot, x, confidence)
    return Choice(float(x), family, point, interval, model, tuple(rate_draws(model, boot, x).tolist()))


def predict_for(maxima: np.ndarray, threshold: float, confidence: float, *, draws: int | None = None,
                seed: int = 0) -> tuple[dict, float, tuple, np.ndarray]:
    """A Gumbel fit of the maxima and the per-run false-alarm probability it predicts at a given threshold
    (used to state what the margin rule promises): model, point, interval, bootstrap draws."""
    m = _maxima(maxima, 3)
    model = fit(m, "gumbel")
    boot = bootstrap_models(model, m.size, draws=draws, seed=seed)
    point, interval = predicted_rate(model, boot, threshold, confidence)
    return model, point, interval, rate_draws(model, boot, threshold)


def _maxima(maxima, at_least: int) -> np.ndarray:
    m = np.asarray(maxima, dtype=float).ravel()
    if m.size < at_least:
        raise ValueError(f"need at least {at_least} per-run maxima, got {m.size}")
    if not np.all(np.isfinite(m)):
        raise ValueError("the per-run maxima must be finite")
    return m


def _check_probability(name: str, p: float):
    if not 0.0 < p < 1.0:
        raise ValueError(f"{name} must be in (0, 1), got {p!r}")


def choose(maxima: np.ndarray, rule: str, *, margin: float = 1.2, p_run: float | None = None,
           confidence: float = 0.95) -> Choice:
    """One agent's threshold by ``rule``. The margin rule's promise is stated too when the maxima are enough
    for a Gumbel fit (MIN_RUNS_FIT); from fewer, any predicted rate would be a guess."""
    if rule == "margin":
        choice = margin_threshold(maxima, margin)
        if np.asarray(maxima).size < MIN_RUNS_FIT["gumbel"]:
            return choice
        model, point, interval, draws = predict_for(maxima, choice.threshold, confidence)
        return Choice(choice.threshold, "margin", point, interval, model, tuple(draws.tolist()))
    if p_run is None:
        raise ValueError(f"rule {rule!r} needs a target per-run false-alarm probability")
    if rule == "order-statistic":
        return order_statistic_threshold(maxima, p_run, confidence)
    if rule in ("gumbel", "gev"):
        return fitted_threshold(maxima, p_run, confidence, rule)
    raise ValueError(f"unknown rule {rule!r}; expected one of {', '.join(RULES)}")


def runs_required(rule: str, p_run: float, confidence: float) -> int:
    """Calibration runs a rule needs: the order-statistic bound's K, or the fit's minimum."""
    return runs_needed(p_run, confidence) if rule == "order-statistic" else MIN_RUNS_FIT.get(rule, 1)
