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
``gumbel``/``gev``  fit the maxima by maximum likelihood (scipy.stats), then choose
                    J_th so that the one-sided upper confidence bound on p, from a
                    parametric bootstrap of the fit, equals the per-run target.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, stats

RULES = ("margin", "order-statistic", "gumbel", "gev")
MIN_RUNS_FIT = {"gumbel": 10, "gev": 20}  # fewer maxima cannot pin down a 2- (3-) parameter tail
BOOTSTRAP = {"gumbel": 500, "gev": 200}  # refits; a GEV refit is ~20 times slower


@dataclass(frozen=True)
class Choice:
    """One agent's threshold and what it promises, per run of ``run_length`` seconds after t_skip.

    ``predicted`` is the point estimate of the per-run false-alarm probability
    at ``threshold`` and ``interval`` its (1 - confidence, confidence) quantile
    interval (None for the margin rule without a fit). ``model`` names the
    fitted distribution and its parameters.
    """

    threshold: float
    rule: str
    predicted: float | None
    interval: tuple[float, float] | None
    model: dict | None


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
    # Fit standardised maxima: scipy's optimiser starts from loc 0, scale 1 and, on maxima of
    # order 0.01, stops at GEV fits less likely than the Gumbel one it contains.
    mu, sd = float(m.mean()), float(m.std()) or 1.0
    z = (m - mu) / sd
    g_loc, g_scale = stats.gumbel_r.fit(z)
    if family == "gumbel":
        return {"distribution": "gumbel_r", "loc": mu + sd * float(g_loc), "scale": sd * float(g_scale)}
    c, loc, scale = stats.genextreme.fit(z, 0.0, loc=g_loc, scale=g_scale)
    if stats.genextreme.logpdf(z, c, loc, scale).sum() < stats.gumbel_r.logpdf(z, g_loc, g_scale).sum():
        c, loc, scale = 0.0, g_loc, g_scale  # the Gumbel fit is a GEV fit, and a likelier one
    return {"distribution": "genextreme", "shape": float(c), "loc": mu + sd * float(loc), "scale": sd * float(scale)}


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


def predicted_rate(model: dict, boot: list[dict], threshold: float, confidence: float) -> tuple[float, tuple]:
    """Point estimate of P(M > threshold) and its (1 - confidence, confidence) bootstrap quantile interval."""
    if all(b["distribution"] == "gumbel_r" for b in boot):  # one vectorised call instead of one per refit
        p = stats.gumbel_r.sf(threshold, np.array([b["loc"] for b in boot]), np.array([b["scale"] for b in boot]))
    else:
        p = np.array([exceedance(b, threshold) for b in boot], dtype=float)
    return float(exceedance(model, threshold)), (float(np.quantile(p, 1.0 - confidence)),
                                                 float(np.quantile(p, confidence)))


def fitted_threshold(maxima: np.ndarray, p_run: float, confidence: float, family: str = "gumbel", *,
                     draws: int | None = None, seed: int = 0) -> Choice:
    """J_th at which the bootstrap's one-sided upper bound (quantile ``confidence``) on P(M > J_th) is p_run."""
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
    return Choice(float(x), family, point, interval, model)


def predict_for(maxima: np.ndarray, threshold: float, confidence: float, *, draws: int | None = None,
                seed: int = 0) -> tuple[dict, float, tuple]:
    """A Gumbel fit of the maxima and the per-run false-alarm probability it predicts at a given threshold
    (used to state what the margin rule promises)."""
    m = _maxima(maxima, 3)
    model = fit(m, "gumbel")
    point, interval = predicted_rate(model, bootstrap_models(model, m.size, draws=draws, seed=seed),
                                     threshold, confidence)
    return model, point, interval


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
        model, point, interval = predict_for(maxima, choice.threshold, confidence)
        return Choice(choice.threshold, "margin", point, interval, model)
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
