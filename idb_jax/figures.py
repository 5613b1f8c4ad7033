"""Figures in the paper's style: learning curves with one standard deviation shaded and the
heuristics as horizontal lines, the ``load_balance_2`` policy heatmap (figure 2c), the
policy-gradient variance of each baseline, and an ``abr`` session timeline.

Functions of arrays that write one image each; ``idb_jax.plot`` (``python -m idb_jax.plot
RUN``) reads run folders and calls them."""

from __future__ import annotations

import textwrap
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
    "meta_head": "tab:cyan",
    "group_residual": "tab:brown",
    "lstm": "tab:olive",
    "future": "tab:red",
}


def reward_label(description: str | None, what: str = "test reward") -> str:
    """A reward axis's label from an env's ``reward_description`` (``envs.reward_description``,
    the caption of train.py's table), e.g. "test reward, higher is better: minus the jobs'
    time in the system ..., in time units", wrapped to fit beside a plot."""
    if not description:
        return what
    core = description.removeprefix("total reward = ").removesuffix(" (higher is better)")
    better = ", higher is better" if description.endswith("(higher is better)") else ""
    return f"{what}{better}:\n" + textwrap.fill(core, 48)


def learning_curves(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    heuristics: Mapping[str, float],
    path: str | Path,
    title: str,
    xlabel: str = "environment steps",
    ylabel: str = "test reward",
    zoom_past_first: bool = False,
) -> Path:
    """``curves[name] = (x [E], test_return [S, E])``: mean over seeds, shaded +- one std.

    ``zoom_past_first`` fits the y axis to the tests after the first one (and the heuristics),
    so that an untrained policy's far-off first score does not flatten the curves; the first
    segment then leaves the plot."""
    fig, ax = plt.subplots(figsize=(8.0, 4.2))
    for name, (x, y) in curves.items():
        y = np.atleast_2d(y)
        mean, std = y.mean(0), y.std(0)
        color = COLORS.get(name)
        ax.plot(x, mean, label=name, color=color, lw=1.8)
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    for i, (label, value) in enumerate(heuristic_lines(heuristics)):
        color, style = HEURISTIC_STYLES[i % len(HEURISTIC_STYLES)]
        ax.axhline(value, color=color, ls=style, lw=1.1, label=label)
    if zoom_past_first:
        later = [np.atleast_2d(y).mean(0)[1:] for _, y in curves.values()]
        later = np.concatenate([*later, np.asarray(list(heuristics.values()), float)])
        if later.size and np.all(np.isfinite(later)):
            low, high = later.min(), later.max()
            pad = 0.08 * max(high - low, 1e-9)
            ax.set_ylim(low - pad, high + pad)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel, fontsize=8 if "\n" in ylabel else None)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))  # off the curves
    fig.tight_layout()
    return _save(fig, path)


# Heuristic lines: a colour and a dash pattern each, apart from the learned curves' solid colours.
HEURISTIC_STYLES = [
    ("0.15", "--"),
    ("tab:brown", ":"),
    ("0.45", "-."),
    ("tab:pink", (0, (5, 1))),
    ("tab:cyan", (0, (3, 1, 1, 1))),
    ("0.65", (0, (1, 2))),
]


def heuristic_lines(heuristics: Mapping[str, float]) -> list[tuple[str, float]]:
    """One ``(label, value)`` per distinct score: heuristics that score the same (e.g. least
    work left and earliest finish on equal servers) share a line labelled with every name,
    instead of hiding under one another."""
    lines: dict[float, list[str]] = {}
    for name, value in heuristics.items():
        lines.setdefault(float(value), []).append(name)
    return [(" = ".join(names), value) for value, names in lines.items()]


def policy_grid(trainer, params, size: int = 41) -> tuple[np.ndarray, list[float]]:
    """``load_balance_2``: P(server 1) over a (q1, q2) grid of work left, at the mean job size;
    ``params`` is ``(policy_params, obs_stats)`` of one seed."""
    import jax
    import jax.numpy as jnp

    policy_params, stats = params
    job = float(trainer.env_params.mean_job_size)
    top = 4 * job
    q = np.linspace(0, top, size)
    q1, q2 = np.meshgrid(q, q)  # rows: q2, columns: q1
    obs = jnp.stack([jnp.full(q1.shape, job), q1, q2], axis=-1).astype(jnp.float32)
    logits = trainer.policy_net.apply(policy_params, stats.normalize(obs))
    return np.asarray(jax.nn.softmax(logits)[..., 0]), [0.0, top, 0.0, top]


def pg_variance_bars(results: Mapping[str, Mapping[str, float]], path: str | Path) -> Path:
    """``results[env][baseline]`` = variance (``benchmarks/pg_variance.py --json``): one panel
    per environment, log scale, each bar labelled with its ratio to the state baseline."""
    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.4), squeeze=False)
    for ax, (env, variances) in zip(axes[0], results.items(), strict=True):
        names = [n for n in variances if isinstance(variances[n], int | float)]
        values = [variances[n] for n in names]
        ax.bar(names, values, color=[COLORS.get(n, "0.5") for n in names])
        ax.set_yscale("log")
        ax.set_title(env, fontsize=9)
        ax.set_ylabel("variance of the gradient estimate")
        state = variances.get("state")
        for i, v in enumerate(values):
            if state:
                ax.annotate(f"{state / v:.1f}x", (i, v), ha="center", va="bottom", fontsize=7)
        ax.tick_params(axis="x", labelsize=8)
    fig.suptitle("labels: variance with state / variance with this baseline", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


EXPLAINED = {
    "explained_variance": "in total",
    "input_explained_variance": "of the input-driven part",
    "within_input_explained_variance": "within one input",
}


def smoothed(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (shorter at the start), so each point uses only the past."""
    y = np.asarray(y, float)
    window = max(1, min(window, y.size))
    c = np.cumsum(np.insert(y, 0, 0.0))
    n = np.minimum(np.arange(1, y.size + 1), window)
    return (c[1:] - c[np.maximum(np.arange(1, y.size + 1) - window, 0)]) / n


EXPLAINED_FLOOR = -0.5  # the y axis's lower end: below it a baseline is worse than useless


def explained_variance_curves(
    curves: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]],
    path: str | Path,
    title: str,
    window: int = 50,
    floor: float = EXPLAINED_FLOOR,
) -> Path:
    """How well each baseline predicts the return-to-go during training: one panel per
    quantity of ``EXPLAINED`` (``curves[quantity][label] = (iteration, values)``), each line
    a trailing mean over ``window`` iterations, 1 = perfect, 0 = no better than the batch
    mean. The y axis runs from ``floor`` to 1.05, so that the range that tells baselines
    apart stays readable; a mean below ``floor`` (say -16, early in training) is drawn dotted
    along the bottom of the panel, and the panel says how low it went."""
    panels = [q for q in EXPLAINED if q in curves]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, quantity in zip(axes[0], panels, strict=True):
        lowest = np.inf
        for label, (x, y) in curves[quantity].items():
            mean = smoothed(y, window)
            below = mean < floor
            (line,) = ax.plot(
                x, np.where(below, np.nan, mean), color=COLORS.get(label), lw=1.4, label=label
            )
            if below.any():
                ax.plot(x, np.where(below, floor, np.nan), color=line.get_color(), lw=2.2, ls=":")
                lowest = min(lowest, float(mean[below].min()))
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.set_ylim(floor - 0.05, 1.05)
        if np.isfinite(lowest):
            ax.text(
                0.02, 0.05, f"dotted: below {floor:g}, down to {lowest:.3g}",
                transform=ax.transAxes, fontsize=7, va="bottom",
            )  # fmt: skip
        ax.set_title(f"explained variance {EXPLAINED[quantity]}", fontsize=9)
        ax.set_xlabel("iteration")
        ax.set_ylabel(
            f"{window}-iteration trailing mean\n(1: perfect, 0: the batch mean)", fontsize=8
        )
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle(f"{title}: explained variance of the return-to-go, {window}-iteration trailing "
                 f"means", fontsize=9)  # fmt: skip
    fig.tight_layout()
    return _save(fig, path)


def pg_variance_curves(details: Mapping[str, Mapping], path: str | Path) -> Path:
    """Policy-gradient variance along the checkpoints of ``benchmarks/pg_variance.py``
    (figure 2b, left): per env a row for each measured set (inputs from the pool, fresh
    inputs), the trace of the covariance on a log scale (dashed: the trimmed trace, without the
    top 1 % of batches) next to the median per-batch ratio to ``state`` and the ratio of the
    trimmed traces, each with its bootstrap 95 % interval."""
    rows = [(env, where) for env, d in details.items() for where in d["checkpoints"]]
    fig, axes = plt.subplots(len(rows), 3, figsize=(13.6, 3.0 * len(rows)), squeeze=False)
    for (env, where), (left, middle, right) in zip(rows, axes, strict=True):
        d = details[env]
        x = np.asarray(d["iterations"])
        summaries = d["checkpoints"][where]
        names = list(summaries[-1]["baselines"])
        for name in names:
            color = COLORS.get(name, "0.4")
            rows_ = [s["baselines"][name] for s in summaries]
            left.plot(x, [r["variance"] for r in rows_], marker="o", ms=3, color=color, label=name)
            if "trimmed_variance" in rows_[-1]:
                trimmed = [r["trimmed_variance"] for r in rows_]
                left.plot(x, trimmed, ls="--", lw=0.9, color=color)
            if name == "state" or "median_ratio_to_state" not in rows_[-1]:
                continue
            for ax, stat in ((middle, "median_ratio"), (right, "trimmed_trace_ratio")):
                if f"{stat}_to_state" not in rows_[-1]:
                    continue
                ratio = np.array([r[f"{stat}_to_state"] for r in rows_])
                band = np.array([r[f"{stat}_interval"] for r in rows_])
                ax.plot(x, ratio, marker="o", ms=3, color=color, label=name)
                ax.fill_between(x, band[:, 0], band[:, 1], color=color, alpha=0.15, lw=0)
        mode = f"training with {d['driver']}" if d.get("train") else "frozen policy"
        left.set_title(f"{env}, {where} inputs, {mode}", fontsize=9)
        left.set_ylabel("tr Cov(policy gradient)\n(dashed: top 1 % of batches dropped)")
        left.set_yscale("log")
        middle.set_ylabel("median per-batch ratio to state")
        right.set_ylabel("trimmed-trace ratio to state")
        for ax in (middle, right):
            ax.set_yscale("log")
            ax.axhline(1.0, color="0.5", lw=0.8)
        for ax in (left, middle, right):
            ax.set_xlabel("iteration")
            ax.grid(alpha=0.3)
        handles, labels = left.get_legend_handles_labels()
        right.legend(handles, labels, fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    return _save(fig, path)


def abr_timeline(
    info: Mapping[str, np.ndarray],
    bandwidth: tuple[np.ndarray, np.ndarray],
    path: str | Path,
    title: str | None = None,
) -> Path:
    """One ``abr`` session: bitrate chosen and bandwidth over wall time, and the buffer.
    ``info`` holds the per-chunk ``wall_time_s``, ``bitrate_kbps``, ``buffer_s``,
    ``rebuffer_s``; ``bandwidth`` is the trace's (time, Mbps) over the same wall times;
    ``title`` says whose session it is (the policy, its iteration, the trace)."""
    t = np.asarray(info["wall_time_s"])
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 4.8), sharex=True)
    top.step(bandwidth[0], bandwidth[1], where="post", color="0.6", lw=1.0, label="bandwidth")
    top.step(
        t,
        np.asarray(info["bitrate_kbps"]) / 1000,
        where="post",
        color="tab:blue",
        lw=1.4,
        label="bitrate",
    )
    top.set_ylabel("Mbps")
    top.legend(fontsize=7, loc="upper right")
    bottom.plot(t, info["buffer_s"], color="tab:green", lw=1.2, label="buffer")
    stalls = np.asarray(info["rebuffer_s"]) > 0
    bottom.scatter(t[stalls], np.zeros(stalls.sum()), color="tab:red", s=8, label="rebuffering")
    bottom.set_ylabel("buffer (s)")
    bottom.set_xlabel("wall time (s)")
    bottom.legend(fontsize=7, loc="upper right")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    if title:
        top.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def policy_heatmaps(
    grids: Mapping[str, np.ndarray], extent: Sequence[float], path: str | Path, title: str
) -> Path:
    """``grids[name][i, j]`` = P(server 1 | q1 = x_j, q2 = y_i); one panel per baseline. The
    dashed diagonal is where both servers hold the same work: with equal servers, joining the
    shorter queue sends a job to server 1 above it (red) and to server 2 below it (blue)."""
    fig, axes = plt.subplots(
        1, len(grids), figsize=(3.8 * len(grids), 3.4), squeeze=False, layout="constrained"
    )
    for ax, (name, grid) in zip(axes[0], grids.items(), strict=True):
        im = ax.imshow(
            grid, origin="lower", extent=extent, vmin=0, vmax=1, cmap="RdBu_r", aspect="auto"
        )
        ax.plot(
            extent[:2], extent[2:], color="k", lw=0.6, ls="--", label="equal work at both servers"
        )
        ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
        ax.set_title(f"{name} baseline", fontsize=9)
        ax.set_xlabel("work at server 1")
        ax.set_ylabel("work at server 2")
    fig.colorbar(im, ax=axes[0].tolist(), label="P(send to server 1)")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path, bbox_inches="tight")


def _save(fig, path: str | Path, **kwargs) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # a run folder copied without its plots/
    fig.savefig(path, dpi=130, **kwargs)
    plt.close(fig)
    return path
