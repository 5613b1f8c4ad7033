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
what is safe and how to go on. This module makes, checks and locks the folder;
``idb_jax.run_logs`` writes and reads its logs, ``idb_jax.resume`` checks a resume.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import itertools
import json
import logging
import os
import shlex
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from idb_jax.config import TrainConfig

CONFIG, METRICS, METRICS_CSV, EVALUATIONS, HEURISTICS, SWEEP = (
    "config.json",
    "metrics.jsonl",
    "metrics.csv",
    "evaluations.jsonl",
    "heuristics.json",
    "sweep.json",
)
CONFIG_CHANGES, LOCK = "config_changes.jsonl", ".lock"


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
