"""What a run has measured (``History``, saved with each checkpoint) and the rows its logs
write of it (metrics.jsonl, evaluations.jsonl: ``idb_jax.runs``)."""

from __future__ import annotations

import numpy as np


class History:
    """What a run has measured so far, per seed: the per-iteration metrics and the test
    returns of every evaluation. It is saved with each checkpoint, so a resumed run returns
    the whole history."""

    def __init__(self, arrays: dict[str, np.ndarray] | None = None):
        arrays = arrays or {}
        self.metrics = {
            k.removeprefix("metrics/"): [v] for k, v in arrays.items() if k.startswith("metrics/")
        }
        self.eval_iteration = [int(i) for i in arrays.get("eval_iteration", [])]
        self.test_return = list(np.moveaxis(arrays["test_return"], 1, 0)) if arrays else []

    @property
    def iterations(self) -> int:
        return self.eval_iteration[-1] if self.eval_iteration else 0

    def add_metrics(self, metrics: dict[str, np.ndarray]) -> None:
        for k, v in metrics.items():
            self.metrics.setdefault(k, []).append(v)

    def add_evaluation(self, iteration: int, test_return: np.ndarray) -> None:
        self.eval_iteration.append(iteration)
        self.test_return.append(test_return)

    def metric_arrays(self, num_iterations: int) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v, 1)[:, :num_iterations] for k, v in self.metrics.items()}

    def arrays(self) -> dict[str, np.ndarray]:
        out = {f"metrics/{k}": v for k, v in self.metric_arrays(self.iterations).items()}
        out["eval_iteration"] = np.asarray(self.eval_iteration)
        out["test_return"] = np.stack(self.test_return, axis=1)
        return out


def chunk_rows(
    metrics: dict[str, np.ndarray],
    first: int,
    env_steps: float,
    num_iterations: int,
    settings: int,
) -> tuple[list[dict], float]:
    """Per-iteration log rows (means over seeds) of a chunk that starts after ``first``
    iterations and ``env_steps`` steps per seed; a sweep gets one row per iteration and
    setting (a ``setting`` column indexes the run folder's sweep.json)."""
    rows = []
    length = min(next(iter(metrics.values())).shape[1], num_iterations - first)
    grouped = {k: v.reshape(settings, -1, v.shape[1]) for k, v in metrics.items()}
    for i in range(length):
        env_steps += float(np.mean(metrics["env_steps"][:, i]))
        for g in range(settings):
            row = {"iteration": first + i + 1, "env_steps": env_steps}
            if settings > 1:
                row["setting"] = g
            row.update(
                {k: float(np.mean(v[g, :, i])) for k, v in grouped.items() if k != "env_steps"}
            )
            rows.append(row)
    return rows, env_steps


def history_logs(history: History, settings: int) -> tuple[list[dict], list[dict]]:
    """The metric rows and evaluation rows of everything ``history`` holds, as the run logged
    them chunk by chunk (the same sums in the same order, so the same bytes)."""
    metrics = history.metric_arrays(history.iterations)
    rows = chunk_rows(metrics, 0, 0.0, history.iterations, settings)[0] if metrics else []
    env_steps = {r["iteration"]: r["env_steps"] for r in rows}
    evaluations = [
        evaluation_row(i, env_steps.get(i, 0.0), test_return, settings)
        for i, test_return in zip(history.eval_iteration, history.test_return, strict=True)
    ]
    return rows, evaluations


def evaluation_row(
    iteration: int, env_steps: float, test_returns: np.ndarray, settings: int = 1
) -> dict:
    """Mean test return of each member (seed, or setting x seed of a sweep), and over them."""
    per_seed = np.asarray(test_returns).mean(-1)
    row = {
        "iteration": iteration,
        "env_steps": env_steps,
        "test_return_mean": float(per_seed.mean()),
        "test_return_std": float(per_seed.std()),
        "test_return_per_seed": per_seed.tolist(),
    }
    if settings > 1:
        row["test_return_per_setting"] = per_seed.reshape(settings, -1).mean(1).tolist()
    return row
