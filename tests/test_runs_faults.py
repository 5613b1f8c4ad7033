"""What goes wrong in a run and what it leaves: NaN during training (the divergence guard) and
a queue overflow stop it with the last good checkpoint, a damaged log line or checkpoint is
set aside on resume, and a full disk stops it in one line (``test_runs`` has the run folders)."""

import errno
import os
import re
import shlex
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train as cli
from idb_jax import Trainer, train
from idb_jax.checkpoint import Checkpointer
from idb_jax.guards import TrainingDiverged
from idb_jax.run_logs import load_run, read_jsonl
from tests.conftest import TINY_ENVS, no_compilation, snapshot, tiny_config
from tests.runs_helpers import copy_run


class PoisonedUpdate(Trainer):
    """The update of iteration 5 (from the state after 4) makes the policy NaN."""

    def iteration(self, state):
        new, metrics = super().iteration(state)
        poison = lambda x: jnp.where(state.iteration == 4, jnp.nan, x)
        return new.replace(policy_params=jax.tree.map(poison, new.policy_params)), metrics


class PoisonedFirstTest(Trainer):
    """The untrained policy scores NaN on the test inputs (iteration 0)."""

    def test_returns(self, state, test_inputs):
        return super().test_returns(state, test_inputs) * jnp.nan


@pytest.mark.parametrize(
    ("poisoned", "pattern", "last_good"),
    [
        (PoisonedUpdate, r"iteration 5 .*policy_params.*iteration 4", 4),
        (PoisonedFirstTest, r"iteration 0 \(seed 0\), before any update: the untrained", None),
    ],
    ids=["at-iteration-4", "at-iteration-0"],
)
def test_nan_during_training(tmp_path, poisoned, pattern, last_good):
    """A NaN stops training naming the iteration and the quantity, keeping the last good
    checkpoint; at iteration 0 nothing is logged or checkpointed at all."""
    cfg = tiny_config(num_iterations=8, eval_every=2)
    with pytest.raises(TrainingDiverged, match=pattern):
        train(cfg, trainer=poisoned(cfg), run_dir=tmp_path / "r")
    steps = [int(p.name) for p in (tmp_path / "r" / "checkpoints").iterdir()]
    rows = read_jsonl(tmp_path / "r" / "metrics.jsonl")
    evaluations = read_jsonl(tmp_path / "r" / "evaluations.jsonl")
    if last_good is None:
        assert steps == [] and rows == [] and evaluations == []
        assert not (tmp_path / "r" / "heuristics.json").exists()
    else:
        assert max(steps) == last_good
        assert rows[-1]["iteration"] == last_good
        assert all(np.isfinite(r["train_return"]) for r in rows)
        assert all(np.isfinite(e["test_return_mean"]) for e in evaluations)


def test_damaged_log_line(finished_run, tmp_path, recwarn):
    """Issue 30's case at a small scale: on a finished run, the last checkpoint removed and a
    line before the one left (line 2 of 6) cut to 25 characters. The plots' load_run skips
    that line alone and says so; train.py --resume rebuilds the logs from the checkpoint's
    history (before, every row after the damaged line was lost, in the jsonl and the csv) and
    keeps the damaged file."""
    path, cfg, _ = finished_run
    run_dir = copy_run(path, tmp_path / "damaged", drop_checkpoints=(6,))
    lines = (run_dir / "metrics.jsonl").read_text().splitlines(keepends=True)
    lines[1] = lines[1][:25] + "\n"
    (run_dir / "metrics.jsonl").write_text("".join(lines))
    damaged = (run_dir / "metrics.jsonl").read_bytes()
    run = load_run(run_dir)
    assert run["metrics"]["iteration"].tolist() == [1, 3, 4, 5, 6]
    assert [str(w.message) for w in recwarn] == [
        f"{run_dir / 'metrics.jsonl'}, line 2: damaged (not a complete JSON row), skipped; "
        f"the other 5 rows are read. python train.py --resume {run_dir} rebuilds the log from "
        f"the run's latest checkpoint"
    ]
    recwarn.clear()
    assert cli.main(["--resume", str(run_dir), "--progress", "none"]) == 0
    for name in ("metrics.jsonl", "metrics.csv", "evaluations.jsonl"):
        assert (run_dir / name).read_text() == (path / name).read_text(), name
    kept = run_dir / "metrics.jsonl.damaged"
    assert kept.read_bytes() == damaged
    assert [str(w.message) for w in recwarn if "rebuilt" in str(w.message)] == [
        f"{run_dir / 'metrics.jsonl'}, line 2 is damaged (not a complete JSON row): rebuilt the "
        f"log from the checkpoint of iteration 4, which holds the history of every row up to "
        f"it; the file as it was is kept as {kept}"
    ]
    assert sorted(p.name for p in run_dir.glob("*.damaged*")) == ["metrics.jsonl.damaged"]


def damage(checkpoint: Path, how: str) -> None:
    """Flip a bit in the middle of a checkpoint's array data, or cut it to half its length."""
    [data] = [p for p in (checkpoint / "default" / "d").iterdir() if p.is_file()]
    raw = bytearray(data.read_bytes())
    if how == "flip":
        raw[len(raw) // 2] ^= 0x10
    else:
        raw = raw[: len(raw) // 2]
    data.write_bytes(bytes(raw))


@pytest.mark.parametrize("how", ["flip", "truncate"])
def test_damaged_checkpoint(finished_run, tmp_path, capsys, how):
    """A bit-flipped or truncated latest checkpoint (before: 1.5 KB of tensorstore text, and no
    hint) is refused in one line, before any work, naming the damaged checkpoint and the intact
    one before it, with how to resume from that; the original error is chained. Done as it
    says, the resume ends with the uninterrupted run's logs."""
    path, cfg, _ = finished_run
    run_dir = copy_run(path, tmp_path / "r")
    damage(run_dir / "checkpoints" / "6", how)
    before = snapshot(run_dir)
    with no_compilation():
        assert cli.main(["--resume", str(run_dir), "--progress", "none"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    match = re.fullmatch(
        r"train.py: error: the checkpoint of iteration 6 in .*/r/checkpoints is damaged \(a file "
        r"of it is truncated or corrupted\) and cannot be read: ValueError: .{20,210}\. The "
        r"checkpoint of iteration 4 is intact: to resume from iteration 4, move the damaged one "
        r"aside \((mv .*); a folder not named by an iteration is ignored\) and run python "
        r"train.py --resume .*/r again, which trains the iterations after 4 again, to the same "
        r"result\n",
        err,
    )
    assert match, err
    with no_compilation(), pytest.raises(ValueError, match=r"iteration 6 .* is damaged") as e:
        train(cfg, run_dir=run_dir, resume=True)
    assert e.value.__cause__ is not None  # the original error, chained
    assert snapshot(run_dir) == before
    subprocess.run(shlex.split(match.group(1)), check=True)  # as the message says
    train(cfg, run_dir=run_dir, resume=True)
    for name in ("metrics.jsonl", "metrics.csv", "evaluations.jsonl"):
        assert (run_dir / name).read_text() == (path / name).read_text(), name


def test_damaged_checkpoint_without_an_intact_one(finished_run, tmp_path, capsys):
    path, _, _ = finished_run
    run_dir = copy_run(path, tmp_path / "r")
    for step in (4, 6):
        damage(run_dir / "checkpoints" / str(step), "flip")
    with no_compilation():
        assert cli.main(["--resume", str(run_dir), "--progress", "none"]) == 2
    assert re.search(
        r"iteration 6 .* is damaged .*\. No earlier checkpoint of this run is intact, so there "
        r"is nothing to resume from: start the run again in a new folder \(python train.py "
        r"--config .*/r/config.json\)\n",
        capsys.readouterr().err,
    )


ENOSPC_OF_ORBAX = (  # what a checkpoint's write raised on a full disk (tensorstore, via orbax)
    'RESOURCE_EXHAUSTED: Error writing "history.eval_iteration/0" in OCDBT database at local '
    'file "RUN/checkpoints/6.orbax-checkpoint-tmp/default.orbax-checkpoint-tmp/": Failed to '
    "write 270 bytes to file 15: No space left on device [os_error_code='28']"
)


@pytest.mark.parametrize("where", ["log", "checkpoint"])
def test_disk_full(finished_run, tmp_path, capsys, caplog, monkeypatch, where):
    """The disk fills up as a run (here resumed from iteration 4) writes its logs or its next
    checkpoint (before: 26 tracebacks): one line says the disk is full, that the checkpoint of
    iteration 4 is intact and that --resume after freeing space continues byte for byte,
    which the resume then does (after the failed write of a log)."""
    from idb_jax.run_logs import RunWriter

    path, cfg, _ = finished_run
    run_dir = copy_run(path, tmp_path / "r", drop_checkpoints=(6,))

    def full(*args, **kwargs):
        if where == "log":
            no_space = os.strerror(errno.ENOSPC)
            raise OSError(errno.ENOSPC, no_space, str(run_dir / "metrics.jsonl"))
        raise ValueError(ENOSPC_OF_ORBAX)

    if where == "log":
        monkeypatch.setattr(RunWriter, "log", full)
    else:
        monkeypatch.setattr(Checkpointer, "save", full)
    assert cli.main(["--resume", str(run_dir), "--progress", "none"]) == 1
    written = r", writing .*/r/metrics.jsonl" if where == "log" else ""
    assert re.fullmatch(
        rf"train.py: error: the disk holding the run folder .*/r is full \(No space left on "
        rf"device{written}\)\. Nothing saved was lost: the checkpoint of iteration 4 is intact, "
        rf"and a resume rebuilds the logs from it\. Free some space, then python train.py "
        rf"--resume .*/r \(in Python: train\(\.\.\., resume=True\)\) continues the run from "
        rf"iteration 4 and ends with the logs and results of a run never interrupted, byte for "
        rf"byte\n",
        capsys.readouterr().err,
    )
    # orbax's writer threads log each failed write with a traceback: dropped, the line says it
    import logging

    logging.getLogger("absl").error("raised an exception: %s", ENOSPC_OF_ORBAX)
    assert not [r for r in caplog.records if "No space left" in r.getMessage()]
    if where == "checkpoint":
        return  # (resumed as the other case, which does it)
    monkeypatch.undo()  # space freed
    train(cfg, run_dir=run_dir, resume=True)
    for name in ("metrics.jsonl", "metrics.csv", "evaluations.jsonl"):
        assert (run_dir / name).read_text() == (path / name).read_text(), name


def test_disk_full_before_any_work(tmp_path, monkeypatch):
    """A disk already full when a run starts: one line, before any work."""
    from idb_jax.runs import check_writable

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Path, "write_text", full)
    with no_compilation(), pytest.raises(OSError) as raised:
        check_writable(tmp_path / "r")
    assert raised.value.errno == errno.ENOSPC
    assert re.fullmatch(
        r"cannot write the run folder .*/r: the disk is full \(No space left on device\); free "
        r"some space \(or choose a folder on another disk with --run-dir or --runs-root\) and "
        r"run the command again",
        str(raised.value),
    )


def test_queue_overflow_stops_training_naming_max_queue(tmp_path):
    """load_balance's NaN rewards past max_queue (a ring of far bookings outgrown) stop the
    run before any update, and the error says which limit to raise."""
    env_kwargs = {**TINY_ENVS["load_balance_2"], "window": 2, "max_queue": 1}
    cfg = tiny_config(env_kwargs=env_kwargs)
    with pytest.raises(TrainingDiverged, match=r"not finite\. Perhaps .*max_queue=1 far bookings"):
        train(cfg, run_dir=tmp_path / "r")
