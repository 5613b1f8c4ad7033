"""Run folders: everything a run leaves behind, in one place a user can point tools at.

::

    runs/load_balance-a2c-meta-20261212-091500/
        config.json         the TrainConfig (python train.py --config it runs it again)
        metrics.jsonl       one line per iteration: iteration, env_steps, train metrics
        metrics.csv         the same table as CSV
        evaluations.jsonl   one line per evaluation: test return per seed, mean, std
        heuristics.json     each heuristic's test return on the same test inputs
        sweep.json          a sweep's settings (metrics rows then carry a "setting" index;
                            evaluations list members setting-major, num_seeds per setting)
        checkpoints/        orbax checkpoints (train state + history), see checkpoint.py
        plots/              learning_curve.png (python -m idb_jax.plot RUN for more)
        tensorboard/        when asked for
        config_changes.jsonl  what a resume with --allow-config-change changed, and when
        .lock               the lock a run holds on its folder while it runs (``lock_run``)

Metric means are over seeds; per-seed histories live in the checkpoints. Every file is
rewritten atomically or appended line by line. A resumed run first rewrites the logs from its
checkpoint's history, so they never hold iterations the train state does not, and a log that
does not match that history (a damaged line, say) is kept beside it as ``NAME.damaged``
before it is rebuilt. A new run never writes into a folder that holds a run, and one process
at a time writes a run folder. A full disk stops a run with one ``DiskFull`` error that says
what is safe and how to go on.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import io
import itertools
import json
import logging
import os
import shlex
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from idb_jax.config import TrainConfig, migrated

CONFIG, METRICS, METRICS_CSV, EVALUATIONS, HEURISTICS, SWEEP = (
    "config.json",
    "metrics.jsonl",
    "metrics.csv",
    "evaluations.jsonl",
    "heuristics.json",
    "sweep.json",
)
CONFIG_CHANGES, LOCK = "config_changes.jsonl", ".lock"

RESUME_MAY_CHANGE = (
    "num_iterations",
    "physics_threads",
    "unroll",
    "early_exit",
    "trpo_chunk_steps",
)
"""The fields a resume may change without ``allow_config_change``: ``num_iterations`` extends
the run (never below what is done), and the others set only how fast it runs (the C physics'
host threads, the rollout loop's unroll, stopping a batch once its episodes ended, TRPO's
passes over the valid steps alone), never what it computes (beyond floating-point order).
Every other field defines the experiment (``physics`` among them: it chooses the
simulator)."""


def write_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename, so
    readers (and a resumed run after a crash) see the old file or the new one, never a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide the file from other users
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_config(cfg: TrainConfig, path: str | Path) -> Path:
    """Write ``cfg`` to the config file ``path`` (``TrainConfig.load`` reads it), atomically."""
    return write_atomic(Path(path), cfg.to_json())


class DamagedLogWarning(UserWarning):
    """A log line is damaged (not a complete JSON row): it is skipped, or, on resume, the log
    is rebuilt from the checkpoint and the damaged file kept beside it."""


class RunFolderInUse(RuntimeError):
    """Another process holds the run folder's lock: it is training into that folder."""


class DiskFull(OSError):
    """The disk of a run folder filled up while the run wrote it (``errno`` is ENOSPC or
    EDQUOT; the error of the write is chained). Its message says which checkpoint is intact
    and how to continue once space is free."""


_FULL = {errno.ENOSPC, errno.EDQUOT}
_FULL_TEXTS = tuple(os.strerror(code) for code in sorted(_FULL))  # "No space left on device"


def _full_code(error: BaseException | None) -> int | None:
    """ENOSPC or EDQUOT when ``error``, or an error it was raised from, is a full disk (or
    quota): an ``OSError`` with that errno, or one of tensorstore's errors (orbax's writes),
    which say so in their text only; else None."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, OSError) and error.errno in _FULL:
            return error.errno
        for code in sorted(_FULL):
            if os.strerror(code) in str(error):
                return code
        error = error.__cause__ or error.__context__
    return None


def is_disk_full(error: BaseException) -> bool:
    """Whether ``error``, or an error it was raised from, is a full disk (or quota)."""
    return _full_code(error) is not None


class _DiskFullNoise(logging.Filter):
    """Drops the log records of a full disk that orbax's writer threads (and asyncio, for their
    futures) print with a traceback each, dozens per checkpoint: the same error reaches the run,
    which raises one ``DiskFull`` for all of them."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(text in record.getMessage() for text in _FULL_TEXTS)


def _late_wakeup(unraisable: Any) -> bool:
    """Whether an unraisable exception is tensorstore's thread waking an asyncio loop that orbax
    closed already, because the write it waited for failed (a full disk: one per pending
    write, each a traceback): nothing is left to act on it."""
    error, tb = unraisable.exc_value, unraisable.exc_traceback
    return (
        isinstance(error, RuntimeError)
        and str(error) == "Event loop is closed"
        and tb is not None
        and tb.tb_frame.f_code.co_name == "call_soon_threadsafe"
    )


def quiet_disk_full_logs() -> None:
    """Install ``_DiskFullNoise`` on the loggers orbax's threads use, and a
    ``sys.unraisablehook`` that drops ``_late_wakeup``s and passes on everything else (once)."""
    for name in ("absl", "asyncio"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, _DiskFullNoise) for f in logger.filters):
            logger.addFilter(_DiskFullNoise())
    previous = sys.unraisablehook
    if getattr(previous, "_drops_late_wakeups", False):
        return

    def hook(unraisable: Any) -> None:
        if not _late_wakeup(unraisable):
            previous(unraisable)

    hook._drops_late_wakeups = True
    sys.unraisablehook = hook


def _first_line(error: BaseException, most: int = 160) -> str:
    line = (str(error).strip().splitlines() or [type(error).__name__])[0]
    return line if len(line) <= most else line[:most] + "..."


def disk_full(run_dir: Path, error: BaseException) -> DiskFull:
    """The ``DiskFull`` error of a run in ``run_dir`` whose write failed with ``error``: what
    is kept (its latest checkpoint, from which a resume rebuilds the logs) and how to go on."""
    from idb_jax.checkpoint import Checkpointer  # orbax: no compiled work

    latest = None
    try:
        if (run_dir / "checkpoints").is_dir():  # (a Checkpointer would make the folder)
            checkpoints = Checkpointer(run_dir / "checkpoints")
            try:
                latest = checkpoints.latest()
            finally:
                checkpoints.close()
    except Exception:  # the message says what it can
        pass
    code = _full_code(error) or errno.ENOSPC
    where = getattr(error, "filename", None)
    what = f"{os.strerror(code)}, writing {where}" if where else os.strerror(code)
    if latest is not None:
        resume = shlex.join(["python", "train.py", "--resume", str(run_dir)])
        advice = (
            f"Nothing saved was lost: the checkpoint of iteration {latest} is intact, and a "
            f"resume rebuilds the logs from it. Free some space, then {resume} (in Python: "
            f"train(..., resume=True)) continues the run from iteration {latest} and ends with "
            f"the logs and results of a run never interrupted, byte for byte"
        )
    else:
        again = (
            shlex.join(["python", "train.py", "--config", str(run_dir / CONFIG)])
            if (run_dir / CONFIG).is_file()
            else "the same command"
        )
        advice = (
            "The run had saved no checkpoint yet, so there is nothing to resume: free some "
            f"space and start it again in a new folder ({again})"
        )
    full = DiskFull(f"the disk holding the run folder {run_dir} is full ({what}). {advice}")
    full.errno = code
    return full


def _unwritable(folder: Path, which: str, error: OSError) -> OSError:
    """The error for a run folder that cannot be written: ``DiskFull`` when the disk is full,
    else a ``PermissionError`` line naming the folder."""
    code = _full_code(error)
    if code is not None:
        full = DiskFull(
            f"cannot write the {which} {folder}: the disk is full ({os.strerror(code)}); free "
            f"some space (or choose a folder on another disk with --run-dir or --runs-root) "
            f"and run the command again"
        )
        full.errno = code
        return full
    return PermissionError(
        f"cannot write the {which} {folder}: {error.strerror or error}; choose a writable "
        f"folder with --run-dir (or --runs-root)"
    )


def default_run_dir(cfg: TrainConfig, root: str | Path = "runs", sweep: bool = False) -> Path:
    """Create and return a new run folder ``ROOT/ENV-ALGO-BASELINE-DATE-TIME`` (with ``-sweep``
    after the baseline for a sweep, ``ROOT/ENV-ALGO-BASELINE-sweep-DATE-TIME``). The folder is
    made atomically (``mkdir`` without ``exist_ok``), and a name another run took first, even
    in the same second, moves on to the next suffix (``-2``, ``-3``, ...): runs started
    together by a sweep launcher each get their own folder."""
    root = Path(root)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"{cfg.env}-{cfg.algo}-{cfg.baseline}{'-sweep' if sweep else ''}-{stamp}"
    suffixes = itertools.chain([""], (f"-{i}" for i in itertools.count(2)))
    try:
        root.mkdir(parents=True, exist_ok=True)
        for suffix in suffixes:
            path = root / f"{name}{suffix}"
            try:
                path.mkdir()  # atomic: exactly one of the runs asking for this name gets it
            except FileExistsError:
                continue
            return path
    except OSError as e:
        raise PermissionError(
            f"cannot create a run folder in {root}: {e.strerror or e}; choose a writable "
            f"folder with --runs-root (or --run-dir)"
        ) from None
    raise AssertionError("unreachable: the suffixes never end")


def run_files(path: Path) -> list[str]:
    """The files of a run that ``path`` holds (its checkpoints among them): what a new run
    writing there would overwrite."""
    names = (CONFIG, METRICS, METRICS_CSV, EVALUATIONS, HEURISTICS, SWEEP)
    found = [name for name in names if (path / name).exists()]
    checkpoints = path / "checkpoints"
    if checkpoints.is_dir() and any(not p.name.startswith(".") for p in checkpoints.iterdir()):
        found.append("checkpoints/")
    return found


def check_new_run_dir(path: Path) -> None:
    """A new run never overwrites one: ``FileExistsError`` when ``path`` holds a run."""
    found = run_files(path)
    if found:
        raise FileExistsError(
            f"the run folder {path} already holds a run ({', '.join(found)}), and a new run "
            f"never overwrites one: continue it with --resume {path} (in Python: train(..., "
            f"resume=True)), or choose another folder (or delete this one first)"
        )


_HELD: dict[tuple[Path, int], Any] = {}  # (folder, thread) -> its open lock file


@contextlib.contextmanager
def lock_run(path: str | Path) -> Iterator[None]:
    """Hold the run folder's lock (``flock`` on ``RUN/.lock``) for the ``with`` block, or raise
    ``RunFolderInUse`` at once when another process (or thread) holds it.

    The operating system releases the lock when its process ends, however it ends, so a crash
    never leaves a stale lock behind (the file stays; only the lock on it counts). The thread
    that holds it may take it again (``train.py`` takes it, then ``train()``)."""
    path = Path(path)
    key = (path.resolve(), threading.get_ident())
    if key in _HELD:
        yield
        return
    try:
        file = open(path / LOCK, "a+")  # noqa: SIM115 (held until the block ends)
    except OSError as e:
        raise _unwritable(path, "run folder", e) from None
    try:
        fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        file.seek(0)
        holder = file.read().strip()
        file.close()
        pid = f" (pid {holder})" if holder.isdigit() else ""
        raise RunFolderInUse(
            f"the run folder {path} is in use by another process{pid}, which is training into "
            f"it; two runs must never write one folder. Wait for it to end (or stop it) and "
            f"resume then, or choose another folder"
        ) from None
    try:
        file.seek(0)
        file.truncate()
        file.write(f"{os.getpid()}\n")  # for the message above, in the next process that tries
        file.flush()
    except OSError as e:
        file.close()
        raise _unwritable(path, "run folder", e) from None
    _HELD[key] = file
    try:
        yield
    finally:
        del _HELD[key]
        file.close()  # releases the lock


def check_writable(path: Path) -> None:
    """Fail now, not after hours of training, when the run folder or its ``checkpoints/``
    cannot be written: one ``PermissionError`` line naming the folder (``DiskFull`` when its
    disk is full)."""
    for folder in (path, path / "checkpoints"):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            probe = folder / ".write-test"
            probe.write_text("ok")
            probe.unlink()
        except OSError as e:
            which = "run folder" if folder == path else "run folder's checkpoints/ folder"
            raise _unwritable(folder, which, e) from None


def run_record(cfg: TrainConfig, input_data: dict[str, Any]) -> dict[str, Any]:
    """What each checkpoint records of the run that wrote it (``Checkpointer.save``): the
    config (the physics backend resolved) and the fingerprints of the environment's input
    data (``InputDrivenEnv.input_data``)."""
    return {"config": cfg.to_dict(), "input_data": input_data}


def config_changes(before: dict[str, Any], after: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """``{field: (before, after)}`` for the fields a resume must not change silently (all
    but ``RESUME_MAY_CHANGE``); ``before`` is ``TrainConfig.to_dict`` of a config, as JSON
    gives it back (a field it lacks, added by a later version, counts as its default; an
    older version's fields count as ``TrainConfig.from_dict`` reads them, ``migrated``)."""
    new, defaults = after.to_dict(), TrainConfig().to_dict()
    before = migrated(before)
    old = {k: before.get(k, defaults[k]) for k in new}
    return {k: (old[k], new[k]) for k in new if old[k] != new[k] and k not in RESUME_MAY_CHANGE}


def describe_changes(changes: dict[str, tuple[Any, Any]]) -> str:
    return ", ".join(f"{k} ({a!r} -> {b!r})" for k, (a, b) in changes.items())


def check_resume(path: Path, num_iterations: int) -> int:
    """The iterations the run in ``path`` has done (its latest checkpoint, which ``--resume``
    continues from). A resume may keep ``num_iterations`` or raise it (to extend a finished
    run), never lower it below what is done: config.json would then contradict the logs."""
    from idb_jax.checkpoint import Checkpointer  # orbax: no compiled work

    checkpoints = Checkpointer(path / "checkpoints")
    try:
        done = checkpoints.latest()
    finally:
        checkpoints.close()
    if done is None:
        raise FileNotFoundError(
            f"cannot resume {path}: its checkpoints/ holds no checkpoint (the run stopped before "
            f"its first one); start it again in another folder, e.g. python train.py --config "
            f"{path / CONFIG}"
        )
    if num_iterations < done:
        raise ValueError(
            f"cannot resume {path} with num_iterations={num_iterations}: it has done {done} "
            f"iterations (its latest checkpoint); give --num-iterations {done} or more (more "
            f"extends the run), or start a new run"
        )
    return done


def resume_changes(
    path: Path,
    cfg: TrainConfig,
    input_data: dict[str, Any],
    allow_config_change: bool = False,
) -> dict[str, tuple[Any, Any]]:
    """What resuming the run in ``path`` with ``cfg`` and ``input_data`` (the environment's,
    ``InputDrivenEnv.input_data``) changes of what its latest checkpoint recorded: ``{field:
    (before, after)}``, and ``{"input_data.NAME": (before, after)}`` for input data whose
    fingerprint changed (a trace folder edited since, or a relative path that now names
    another folder).

    Any such change, made by a flag or by editing config.json, is refused with a
    ``ValueError`` unless ``allow_config_change``: a resume continues the same experiment, and
    only ``RESUME_MAY_CHANGE`` may differ. A checkpoint of a version that recorded nothing is
    checked against config.json."""
    from idb_jax.checkpoint import Checkpointer  # orbax: no compiled work

    checkpoints = Checkpointer(path / "checkpoints")
    try:
        done, record = checkpoints.latest(), checkpoints.record()
    finally:
        checkpoints.close()
    if record is not None:
        before, source = record["config"], f"its checkpoint of iteration {done}"
    elif (path / CONFIG).is_file():
        before, source = json.loads((path / CONFIG).read_text()), CONFIG
    else:
        return {}
    changes = config_changes(before, cfg)
    changed = describe_changes(changes)
    for name, now in input_data.items():
        then = (record or {}).get("input_data", {}).get(name)
        if then is None:
            continue
        if then["sha256"] != now["sha256"]:
            changes[f"input_data.{name}"] = (then, now)
            changed += (", " if changed else "") + (
                f"the files of {name} ({then['path']}, sha256 {then['sha256'][:12]}...; now "
                f"{now['path']}, sha256 {now['sha256'][:12]}...), on which the earlier "
                f"iterations trained or tested"
            )
        elif then["path"] != now["path"]:
            warnings.warn(
                f"resuming {path}: {name} is now {now['path']} (it was {then['path']}); its "
                f"files are the same (sha256 {now['sha256'][:12]}...), so the run goes on",
                stacklevel=2,
            )
    if changes and not allow_config_change:
        raise ValueError(
            f"cannot resume {path}: it differs from what {source} recorded in {changed}. A "
            f"resume continues the same experiment; only {', '.join(RESUME_MAY_CHANGE)} may "
            f"change. Undo the change (in config.json, the flags or the data), start a new run, "
            f"or pass --allow-config-change (in Python: train(..., allow_config_change=True)) "
            f"to continue with it anyway, recorded in {path / CONFIG_CHANGES}"
        )
    return changes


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


def read_sweep(path: Path) -> list[dict[str, float]] | None:
    file = Path(path) / SWEEP
    return json.loads(file.read_text()) if file.exists() else None


def sweep_from_settings(settings: list[dict[str, float]] | None) -> dict[str, list[float]]:
    """The ``{field: values}`` whose combinations (in ``itertools.product`` order) are
    ``settings``."""
    out: dict[str, list[float]] = {}
    for setting in settings or []:
        for k, v in setting.items():
            if v not in out.setdefault(k, []):
                out[k].append(v)
    return out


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
