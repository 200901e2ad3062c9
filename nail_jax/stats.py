"""Small statistics helpers for reports: Student-t confidence intervals over seeds."""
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
