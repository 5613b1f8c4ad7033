"""The statistics of ``benchmarks/pg_variance.py``, on the host: from the probe's measured
batches (``pg_variance_probe.run_probe``), per baseline and checkpoint, the trace of the
covariance, the trimmed trace, the median per-batch ratio to the state baseline with bootstrap
intervals, and the between/within decomposition's means (``summarize``)."""

from __future__ import annotations

from typing import Any

import numpy as np

TRIM_PERCENT = 1  # the trimmed trace drops the top 1 % of the batches (trim_count)
PARTS = ("between", "within")  # the decomposition of the per-rollout gradient's variance


def bootstrap_interval(
    stat, samples: np.ndarray, rng: np.random.Generator, resamples: int = 2000
) -> tuple[float, float]:
    """95 % percentile interval of ``stat`` over resamples of the rows of ``samples``."""
    index = rng.integers(0, samples.shape[0], (resamples, samples.shape[0]))
    values = np.array([stat(samples[i]) for i in index])
    return float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))


def trim_count(batches: int) -> int:
    """How many of B batches the trimmed trace drops: ``ceil(B / 100)`` (the top 1 %, at least
    one) for ``B >= 20``; none below (too few batches to call one an outlier)."""
    return -(-batches * TRIM_PERCENT // 100) if batches >= 20 else 0


def trimmed_trace(deviation: np.ndarray) -> float:
    """The trace of the covariance without the ``trim_count(B)`` batches of largest squared
    deviation ``||g_b - mean g||^2`` (each baseline's own; the mean stays that of all B)."""
    kept = np.sort(deviation)[: deviation.shape[0] - trim_count(deviation.shape[0])]
    return float(np.mean(kept))


def summarize(
    out: dict[str, np.ndarray],
    names: list[str],
    checkpoint: int,
    shape: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """The statistics of one checkpoint of one measured set, batches of every seed pooled
    (paired by batch); baselines measured as NaN (multi on fresh inputs) are left out.
    ``shape`` is (n, k), the inputs and rollouts per input of a batch, for the shares of the
    decomposition."""
    rng = np.random.default_rng(0)
    dev = out["deviation"][:, checkpoint].reshape(-1, len(names))  # [seeds * B, baselines]
    rows = {}
    ref = names.index("state") if "state" in names else None
    for j, name in enumerate(names):
        if np.all(np.isnan(dev[:, j])):
            continue
        row = {
            "variance": float(np.mean(dev[:, j])),
            "trimmed_variance": trimmed_trace(dev[:, j]),
            "trimmed_batches": trim_count(dev.shape[0]),
            "median_deviation": float(np.median(dev[:, j])),
        }
        if "between" in out and not np.all(np.isnan(out["between"][:, checkpoint][..., j])):
            parts = np.stack(
                [out[p][:, checkpoint].reshape(-1, len(names))[:, j] for p in PARTS], axis=-1
            )
            for i, part in enumerate(PARTS):
                row[part] = float(np.mean(parts[:, i]))
                row[f"{part}_interval"] = bootstrap_interval(
                    lambda p, i=i: float(np.mean(p[:, i])), parts, rng
                )
            if shape is not None:  # E tr Cov(batch) = (between + within / k) / n
                n, k = shape
                between, within = row["between"] / n, row["within"] / (n * k)
                row["between_share"] = between / (between + within)
        for stat in (
            "explained_variance",
            "input_explained_variance",
            "within_input_explained_variance",
        ):
            if name != "none":
                row[stat] = float(np.median(out[stat][:, checkpoint].reshape(-1, len(names))[:, j]))
        if ref is not None and name != "state":
            pair = dev[:, [ref, j]]
            ratio = lambda p: float(np.median(p[:, 0] / np.maximum(p[:, 1], 1e-30)))
            trace = lambda p: float(np.mean(p[:, 0]) / max(np.mean(p[:, 1]), 1e-30))
            row["median_ratio_to_state"] = ratio(pair)
            row["median_ratio_interval"] = bootstrap_interval(ratio, pair, rng)
            row["trace_ratio_to_state"] = trace(pair)
            row["trace_ratio_interval"] = bootstrap_interval(trace, pair, rng)
            trimmed = lambda p: trimmed_trace(p[:, 0]) / max(trimmed_trace(p[:, 1]), 1e-30)
            row["trimmed_trace_ratio_to_state"] = trimmed(pair)
            row["trimmed_trace_ratio_interval"] = bootstrap_interval(trimmed, pair, rng)
        rows[name] = row
    spread = out["return_variance"][:, checkpoint].reshape(-1)
    return {
        "baselines": rows,
        "return_variance_percentiles": {
            p: float(np.percentile(spread, p)) for p in (0, 5, 50, 95, 100)
        },
    }
