"""Bar chart of sub-metrics per table row (with bootstrap intervals when the rows carry them)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from coworld_rl.plots.style import COLORS, plt, save
from coworld_rl.rewards.scorer import METRIC_LABELS

BAR_METRICS = ("nc", "dac", "ttc", "comfort", "ep", "pdms", "epdms")
LABELS = METRIC_LABELS


def _value(v) -> tuple[float, float, float]:
    """(mean, lo, hi) from a float or a ``{mean, lo, hi}`` dict (:func:`coworld_rl.workflows.stats.row_stats`)."""
    if isinstance(v, Mapping):
        return float(v["mean"]), float(v.get("lo", v["mean"])), float(v.get("hi", v["mean"]))
    return float(v), float(v), float(v)


def metric_bars(
    rows: Mapping[str, Mapping[str, object]], path: Path | str, metrics: Sequence[str] = BAR_METRICS, title: str = ""
) -> Path:
    """Grouped bars, x100: one group per metric, one bar per row; whiskers = the intervals if given."""
    names = list(rows)
    metrics = [m for m in metrics if all(m in rows[n] for n in names)]
    width = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(metrics) * max(1, len(names)) ** 0.5), 3.6))
    x = np.arange(len(metrics))
    for i, name in enumerate(names):
        vals = np.array([_value(rows[name][m]) for m in metrics]) * 100
        err = np.stack([vals[:, 0] - vals[:, 1], vals[:, 2] - vals[:, 0]])
        has_err = bool(np.any(err > 0))
        ax.bar(
            x + (i - (len(names) - 1) / 2) * width,
            vals[:, 0],
            width,
            label=name,
            color=COLORS[i % len(COLORS)],
            yerr=err if has_err else None,
            capsize=2,
            error_kw={"lw": 0.8},
        )
    ax.set_xticks(x, [LABELS.get(m, m) for m in metrics])
    lo = min(_value(rows[n][m])[1] for n in names for m in metrics) * 100 if names and metrics else 0
    ax.set_ylim(max(0.0, lo - 10), 101)
    ax.set_ylabel("score x100")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)  # beside, never over bars
    if title:
        ax.set_title(title)
    return save(fig, path)
