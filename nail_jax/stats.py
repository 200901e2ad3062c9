"""Small statistics helpers for reports: Student-t confidence intervals over seeds, normalised scores, and
rliable-style interquartile means with stratified-bootstrap confidence intervals."""
from __future__ import annotations

import numpy as np
from scipy import stats


def mean_ci95(x) -> tuple[float, float]:
    """(mean, half-width of the 95% Student-t confidence interval of the mean); half-width 0 for one value.
    NaNs are ignored."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size == 1:
        return float(x[0]), 0.0
    half = stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    return float(x.mean()), float(half)


def normalized_score(ret, expert_return, random_return):
    """(R - R_random) / (R_expert - R_random); NaN when either reference is missing."""
    if expert_return is None or random_return is None or expert_return == random_return:
        return np.full(np.shape(ret), np.nan)
    return (np.asarray(ret, np.float64) - random_return) / (expert_return - random_return)


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% of the values (Agarwal et al. 2021, rliable), which
    is robust to outlier seeds yet less noisy than the median. Over all entries of x; NaNs ignored."""
    x = np.sort(np.asarray(x, np.float64).ravel())
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan")
    n = x.size
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(x[lo:hi].mean()) if hi > lo else float(x.mean())


def bootstrap_ci(scores: np.ndarray, statistic=iqm, num_resamples: int = 2000, seed: int = 0,
                 level: float = 0.95) -> tuple[float, float, float]:
    """(statistic, lower, upper): a percentile bootstrap confidence interval of `statistic` over seeds,
    resampling the seeds of each task independently (rliable's stratified bootstrap).

    scores [seeds, tasks] (one column per environment / number of demos), or [seeds] for one task.
    """
    s = np.asarray(scores, np.float64)
    if s.ndim == 1:
        s = s[:, None]
    rng = np.random.default_rng(seed)
    n = s.shape[0]
    idx = rng.integers(0, n, size=(num_resamples, n, s.shape[1]))
    resampled = np.take_along_axis(s[None], idx, axis=1)  # [R, seeds, tasks]
    stats_ = np.array([statistic(r) for r in resampled])
    a = (1.0 - level) / 2.0
    return float(statistic(s)), float(np.nanquantile(stats_, a)), float(np.nanquantile(stats_, 1.0 - a))
