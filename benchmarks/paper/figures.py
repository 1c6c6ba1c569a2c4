r"""Fig. 6 of the paper from the harness' rows: (a) grouped bars of success, safety and efficiency per
method, (b) box plots of the per-episode tracking error, (c) the success-safety plane with its
Pareto front.

"Efficiency" is not defined in the paper; here it is the real-time share of a decision left
unused, :math:`100\,(1 - c / 100\,\text{ms})` clipped to ``[0, 100]``, with :math:`c` the row's ms per
decision (:mod:`benchmarks.paper.tables`) and 100 ms the decision period (10 Hz).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.methods import METHODS

__all__ = ["efficiency", "figure6", "pareto_front"]

PERIOD_MS = 100.0  # the decision period (10 Hz)


def efficiency(ms_per_decision: float) -> float:
    """The share of the decision period a method leaves unused (%), module docstring."""
    return float(np.clip(100.0 * (1.0 - ms_per_decision / PERIOD_MS), 0.0, 100.0))


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points ``(x, y)`` no other point beats in both (larger is better), by ``x``."""
    idx = []
    for i, (x, y) in enumerate(points):
        if not any((u >= x and v >= y) and (u > x or v > y) for j, (u, v) in enumerate(points) if j != i):
            idx.append(i)
    return sorted(idx, key=lambda i: points[i][0])


def figure6(stats: Mapping[str, Mapping[str, Any]], methods: Sequence[str], out: Path) -> list[Path]:
    """Write ``fig6.png`` and ``fig6.svg`` into ``out`` (the rows of ``methods`` that have records);
    returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [m for m in methods if stats.get(m, {}).get("episodes")]
    if not names:
        raise ValueError("figure6: no method of `methods` has records")
    labels = [METHODS[m].label for m in names]
    success = [100 * stats[m]["success"].value for m in names]
    safety = [100 * stats[m]["safety"].value for m in names]
    eff = [efficiency(stats[m]["ms"]["total"]) for m in names]
    fig, ax = plt.subplots(1, 3, figsize=(19, 4.8))
    x = np.arange(len(names))
    w = 0.27
    for k, (vals, lab) in enumerate(((success, "success"), (safety, "safety"), (eff, "efficiency"))):
        ax[0].bar(x + (k - 1) * w, vals, w, label=lab)
    for i, m in enumerate(names):  # a decision past the period has no efficiency bar: say so
        if eff[i] == 0.0:
            ms = stats[m]["ms"]["total"]
            ax[0].text(x[i] + w, 2, f"{ms:.0f} ms", rotation=90, ha="center", va="bottom", fontsize=7, color="C2")
    ax[0].set_xticks(x, labels, rotation=35, ha="right", fontsize=8)
    ax[0].set_ylabel("%")
    ax[0].set_ylim(0, 118)
    ax[0].legend(fontsize=8, loc="upper center", ncol=3, frameon=False)
    ax[0].set_title("(a) success, safety, efficiency")
    data = [stats[m]["tracking_per_episode"] or [np.nan] for m in names]
    ax[1].boxplot(data, tick_labels=labels)
    ax[1].tick_params(axis="x", rotation=35, labelsize=8)
    for t in ax[1].get_xticklabels():
        t.set_ha("right")
    ax[1].set_ylabel("tracking error (cm, mean per episode)")
    ax[1].set_title("(b) tracking error")
    pts = list(zip(success, safety, strict=True))
    # one marker and colour per method, named in a legend beside the plane: methods that share a
    # corner (several reach 100 % safety) would overlap as annotations
    colours = plt.get_cmap("tab20")(np.linspace(0.0, 1.0, 20))
    shapes = "os^vDP*Xph<>"
    for i, ((sx, sy), lab) in enumerate(zip(pts, labels, strict=True)):
        ax[2].scatter([sx], [sy], color=colours[i % 20], marker=shapes[i % len(shapes)], s=36, label=lab, zorder=3)
    front = pareto_front(pts)
    ax[2].plot([pts[i][0] for i in front], [pts[i][1] for i in front], "--", color="gray", lw=1,
               label="Pareto front", zorder=2)  # fmt: skip
    ax[2].set_xlabel("success %")
    ax[2].set_ylabel("safety %")
    ax[2].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), frameon=False)
    ax[2].set_title("(c) success against safety")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "fig6.png", out / "fig6.svg"]
    for p in paths:
        fig.savefig(p, dpi=120)
    plt.close(fig)
    return paths
