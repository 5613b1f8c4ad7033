"""A run folder's logs: ``RunWriter`` writes them as training goes, ``read_jsonl`` and
``load_run`` read them back (a damaged line is skipped, and rebuilt on resume)."""

from __future__ import annotations

import csv
import io
import itertools
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from idb_jax.config import TrainConfig
from idb_jax.runs import (
    CONFIG,
    CONFIG_CHANGES,
    EVALUATIONS,
    HEURISTICS,
    METRICS,
    METRICS_CSV,
    SWEEP,
    read_sweep,
    save_config,
    write_atomic,
)


class DamagedLogWarning(UserWarning):
    """A log line is damaged (not a complete JSON row): it is skipped, or, on resume, the log
    is rebuilt from the checkpoint and the damaged file kept beside it."""


class RunWriter:
    """Writes a run folder as training goes (a folder ``loop.preflight`` checked and locked);
    ``tensorboard`` adds a TensorBoard log."""

    def __init__(
        self,
        path: str | Path,
        cfg: TrainConfig,
        tensorboard: bool = False,
        sweep: list[dict[str, float]] | None = None,
    ):
        self.path = Path(path)
        self.cfg = cfg
        self.sweep = sweep if sweep and sweep != [{}] else None
        (self.path / "plots").mkdir(exist_ok=True)
        self.tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                raise ImportError(
                    "TensorBoard logging needs tensorboardX: pip install -e '.[tensorboard]'"
                ) from None
            self.tb = SummaryWriter(str(self.path / "tensorboard"))
        self._columns: list[str] | None = None

    def start(
        self,
        heuristics: dict[str, np.ndarray],
        resumed: tuple[int, list[dict[str, Any]], list[dict[str, Any]]] | None = None,
        changes: dict[str, tuple[Any, Any]] | None = None,
    ) -> None:
        """A new run writes its config and heuristics. A resumed one, ``resumed=(iteration,
        metric rows, evaluation rows)`` (the logs of its checkpoint's history, ``iteration``
        iterations), rewrites its logs to those rows (``_restore_log``) and records the
        ``changes`` to its config that ``--allow-config-change`` let through."""
        if resumed is None:
            save_config(self.cfg, self.path / CONFIG)
            if self.sweep is not None:
                write_atomic(self.path / SWEEP, json.dumps(self.sweep, indent=2) + "\n")
        else:
            if read_sweep(self.path) != self.sweep:
                raise ValueError(
                    f"{self.path} was run with sweep {read_sweep(self.path)}; resume it with "
                    f"the same sweep, not {self.sweep}"
                )
            iteration, rows, evaluations = resumed
            if changes:
                change = {"iteration": iteration, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
                change["changes"] = {k: {"before": a, "after": b} for k, (a, b) in changes.items()}
                with open(self.path / CONFIG_CHANGES, "a") as f:
                    f.write(json.dumps(change) + "\n")
            save_config(self.cfg, self.path / CONFIG)  # a resume may have raised num_iterations
            self._columns = list(rows[0]) if rows else None
            self._restore_log(METRICS, _jsonl(rows), iteration)
            self._restore_log(METRICS_CSV, _csv(rows, self._columns) if rows else "", iteration)
            self._restore_log(EVALUATIONS, _jsonl(evaluations), iteration)
        scores = {
            k: {"mean": float(v.mean()), "std": float(v.std())} for k, v in heuristics.items()
        }
        write_atomic(self.path / HEURISTICS, json.dumps(scores, indent=2) + "\n")

    def _restore_log(self, name: str, text: str, iteration: int) -> None:
        """Make the log ``name`` hold ``text``, what the checkpoint of ``iteration`` says it
        held. A log that starts with it is cut back (its rows past the checkpoint are done
        again); any other is damaged or was changed, and is kept as ``NAME.damaged`` (a
        ``DamagedLogWarning`` says which line and where the copy is) before it is rebuilt."""
        file, expected = self.path / name, text.encode()
        current = file.read_bytes() if file.exists() else b""
        if current.startswith(expected):
            if current != expected:
                write_atomic(file, text)
            return
        # A log that does not start with the text differs from it in some line (or lacks it).
        old, new = current.split(b"\n"), expected.split(b"\n")
        line = next(i for i, (a, b) in enumerate(zip(old, new, strict=False)) if a != b) + 1
        damaged = name.endswith(".jsonl") and line in _scan_jsonl(file)[1]
        if current:
            kept = _free_name(self.path, f"{name}.damaged")
            os.replace(file, kept)
            where = f"the file as it was is kept as {kept}"
        else:
            where = "the file was missing or empty"
        what = "is damaged (not a complete JSON row)" if damaged else "differs from it"
        write_atomic(file, text)
        warnings.warn(
            f"{file}, line {line} {what}: rebuilt the log from the checkpoint of iteration "
            f"{iteration}, which holds the history of every row up to it; {where}",
            DamagedLogWarning,
            stacklevel=3,
        )

    def log(self, rows: list[dict[str, Any]], evaluation: dict[str, Any]) -> None:
        """Append one chunk: its per-iteration ``rows`` and the evaluation that ends it."""
        with open(self.path / METRICS, "a") as f:
            f.writelines(json.dumps(r) + "\n" for r in rows)
        if rows:
            new = self._columns is None
            self._columns = self._columns or list(rows[0])
            text = _csv(rows, self._columns)
            with open(self.path / METRICS_CSV, "a") as f:
                f.write(text if new else text.split("\n", 1)[1])
        with open(self.path / EVALUATIONS, "a") as f:
            f.write(json.dumps(evaluation) + "\n")
        if self.tb is not None:
            for r in rows:
                tag = f"/setting{r['setting']}" if "setting" in r else ""
                for k, v in r.items():
                    if k not in ("iteration", "env_steps", "setting"):
                        self.tb.add_scalar(f"train/{k}{tag}", v, r["env_steps"])
            self.tb.add_scalar(
                "test/return", evaluation["test_return_mean"], evaluation["env_steps"]
            )
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _free_name(folder: Path, name: str) -> Path:
    """``folder / name``, or with the first free suffix ``-2``, ``-3``, ...: never an existing
    file, which may be an earlier copy of a damaged log."""
    for suffix in itertools.chain([""], (f"-{i}" for i in itertools.count(2))):
        if not (folder / f"{name}{suffix}").exists():
            return folder / f"{name}{suffix}"
    raise AssertionError("unreachable: the suffixes never end")


def _jsonl(rows: list[dict[str, Any]]) -> str:
    return "".join(json.dumps(r) + "\n" for r in rows)


def _csv(rows: list[dict[str, Any]], columns: list[str]) -> str:
    out = io.StringIO()
    # A run resumed from an older version keeps its columns (a metric added since is in the
    # JSON lines only).
    writer = csv.DictWriter(out, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def _scan_jsonl(path: Path) -> tuple[list[dict[str, Any]], list[int]]:
    """The rows of a JSON-lines log and the numbers of its damaged lines: complete lines that
    are no JSON row (an object with an iteration). A last line without its newline is neither:
    a crash tore it, or it is being written."""
    if not path.exists():
        return [], []
    rows, damaged = [], []
    *lines, _torn = path.read_bytes().split(b"\n")
    for number, line in enumerate(lines, start=1):
        try:
            row = json.loads(line)
        except ValueError:  # not JSON, or not text
            row = None
        if isinstance(row, dict) and "iteration" in row:
            rows.append(row)
        else:
            damaged.append(number)
    return rows, damaged


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The rows of a JSON-lines log. A damaged line is skipped with a ``DamagedLogWarning``
    naming the file and the line (every other row is kept); a last line torn by a crash is
    dropped."""
    rows, damaged = _scan_jsonl(path)
    if damaged:
        lines = ", ".join(map(str, damaged))
        warnings.warn(
            f"{path}, line{'s' if len(damaged) > 1 else ''} {lines}: damaged (not a complete "
            f"JSON row), skipped; the other {len(rows)} rows are read. python train.py "
            f"--resume {path.parent} rebuilds the log from the run's latest checkpoint",
            DamagedLogWarning,
            stacklevel=2,
        )
    return rows


def load_run(path: str | Path) -> dict[str, Any]:
    """A run folder's logs as arrays: ``config``, ``metrics`` (column -> [rows]),
    ``evaluations`` (``iteration``, ``env_steps`` [E], ``test_return`` [members, E]),
    ``heuristics`` (name -> mean test return) and ``sweep`` (settings, or None)."""
    path = Path(path)
    if not (path / CONFIG).is_file():
        raise FileNotFoundError(f"{path} is not a run folder (it has no {CONFIG})")
    cfg = TrainConfig.load(path / CONFIG)
    rows = read_jsonl(path / METRICS)
    metrics = {k: np.asarray([r[k] for r in rows]) for k in (rows[0] if rows else {})}
    evals = read_jsonl(path / EVALUATIONS)
    evaluations = {
        "iteration": np.asarray([e["iteration"] for e in evals]),
        "env_steps": np.asarray([e["env_steps"] for e in evals]),
        "test_return": np.asarray([e["test_return_per_seed"] for e in evals]).T,
    }
    heuristics_file = path / HEURISTICS
    heuristics = (
        {k: v["mean"] for k, v in json.loads(heuristics_file.read_text()).items()}
        if heuristics_file.exists()
        else {}
    )
    return {
        "config": cfg,
        "metrics": metrics,
        "evaluations": evaluations,
        "heuristics": heuristics,
        "sweep": read_sweep(path),
    }
