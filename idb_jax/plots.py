"""Figures in the paper's style: learning curves with one standard deviation shaded and the
heuristics as horizontal lines, and the ``load_balance_2`` policy heatmap (figure 2c)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {
    "state": "tab:green",
    "group": "tab:orange",
    "multi": "tab:purple",
    "meta": "tab:blue",
    "lstm": "tab:olive",
}


def learning_curves(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    heuristics: Mapping[str, float],
    path: str | Path,
    title: str,
    xlabel: str = "environment steps",
    ylabel: str = "test reward",
) -> Path:
    """``curves[name] = (x [E], test_return [S, E])``: mean over seeds, shaded +- one std."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, (x, y) in curves.items():
        y = np.atleast_2d(y)
        mean, std = y.mean(0), y.std(0)
        color = COLORS.get(name)
        ax.plot(x, mean, label=name, color=color, lw=1.8)
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    styles = ["--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1))]
    for i, (name, value) in enumerate(heuristics.items()):
        ax.axhline(value, color="0.35", ls=styles[i % len(styles)], lw=1.0, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def policy_heatmaps(
    grids: Mapping[str, np.ndarray], extent: Sequence[float], path: str | Path, title: str
) -> Path:
    """``grids[name][i, j]`` = P(server 1 | q1 = x_j, q2 = y_i); one panel per baseline."""
    fig, axes = plt.subplots(
        1, len(grids), figsize=(3.8 * len(grids), 3.4), squeeze=False, layout="constrained"
    )
    for ax, (name, grid) in zip(axes[0], grids.items(), strict=True):
        im = ax.imshow(
            grid, origin="lower", extent=extent, vmin=0, vmax=1, cmap="RdBu_r", aspect="auto"
        )
        ax.plot(extent[:2], extent[2:], color="k", lw=0.6, ls="--")
        ax.set_title(f"{name} baseline", fontsize=9)
        ax.set_xlabel("work at server 1")
        ax.set_ylabel("work at server 2")
    fig.colorbar(im, ax=axes[0].tolist(), label="P(send to server 1)")
    fig.suptitle(title, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path
