"""Learning-curve figures in the manner of the paper's Figure 1."""
from __future__ import annotations

import io

import numpy as np

from nail_jax.stats import mean_ci95


def pyplot():
    """matplotlib.pyplot on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_png(fig) -> bytes:
    """The PNG bytes of a matplotlib figure, which is then closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    pyplot().close(fig)
    return buf.getvalue()


def learning_curve_png(steps: np.ndarray, returns: np.ndarray, label: str, title: str,
                       bc_returns: np.ndarray | None = None, expert_return: float | None = None,
                       xlabel: str = "gradient steps") -> bytes:
    """PNG bytes: mean return +- 95% CI over seeds against `xlabel` (gradient or environment steps), each seed as a thin line, and
    the BC warm start's returns as a 95% band. steps [E], returns [seeds, E], bc_returns [seeds]."""
    fig, ax = pyplot().subplots(figsize=(6, 4), dpi=110)
    for r in returns:
        ax.plot(steps, r, color="C0", lw=0.6, alpha=0.35)
    stats = np.array([mean_ci95(returns[:, i]) for i in range(returns.shape[1])])
    ax.plot(steps, stats[:, 0], color="C0", lw=2, label=f"{label} (mean, {returns.shape[0]} seeds)")
    ax.fill_between(steps, stats[:, 0] - stats[:, 1], stats[:, 0] + stats[:, 1], color="C0", alpha=0.25)
    if bc_returns is not None and np.isfinite(bc_returns).any():
        m, h = mean_ci95(bc_returns)
        ax.axhspan(m - h, m + h, color="C1", alpha=0.25, label="BC 95% CI")
        ax.axhline(m, color="C1", lw=1)
    if expert_return is not None:
        ax.axhline(expert_return, color="k", ls="--", lw=1, label="expert")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("return (stochastic policy)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return figure_png(fig)
