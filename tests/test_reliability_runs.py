"""Rows of docs/RELIABILITY.md (``test_reliability`` has the table): run folders that
cannot be written, resuming (fewer iterations, a changed config, a missing folder, the Ctrl-C
hint) and checkpoints that hold NaN or inf or another config's arrays."""

import json
import os
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

import idb_jax
import train as cli
from idb_jax import TrainConfig, Trainer, train
from idb_jax.checkpoint import Checkpointer, CheckpointMismatch, NonFiniteCheckpoint
from idb_jax.guards import TrainingDiverged
from idb_jax.runs import check_writable, save_config
from tests.conftest import TINY_ENVS, no_compilation, tiny_config
from tests.reliability_helpers import one_line, write


def test_unwritable_run_folder(tmp_path, capsys):
    """Also as root (CI): a run folder under a regular file cannot be created."""
    write(tmp_path / "file", "x")
    run_dir = tmp_path / "file" / "run"
    with no_compilation():
        assert cli.main(["--env", "grid_world_1d", "--run-dir", str(run_dir)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot write the run folder .*file/run: Not a directory; choose a "
        r"writable folder with --run-dir \(or --runs-root\)",
        one_line(capsys.readouterr().err),
    )
    with no_compilation(), pytest.raises(PermissionError, match=r"cannot write the run folder"):
        check_writable(run_dir)


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into a read-only folder")
def test_unwritable_run_folder_read_only(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    with no_compilation(), pytest.raises(PermissionError, match=r"cannot write the run folder"):
        check_writable(locked / "run")


def test_unwritable_checkpoints_folder(tmp_path, capsys):
    """A run folder whose checkpoints/ cannot be written (here a file, so that it holds as
    root too; a read-only folder takes the same path) fails in one line before any work, from
    train.py and from train()."""
    run_dir = tmp_path / "r"
    write(run_dir / "checkpoints", "not a folder")
    with no_compilation():
        assert cli.main(["--env", "grid_world_1d", "--run-dir", str(run_dir)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot write the run folder's checkpoints/ folder .*r/checkpoints: "
        r".*; choose a writable folder with --run-dir \(or --runs-root\)",
        one_line(capsys.readouterr().err),
    )
    cfg = tiny_config("grid_world_1d")
    trainer = Trainer(cfg)
    with pytest.raises(PermissionError, match=r"cannot write the run folder's checkpoints/"):
        train(cfg, trainer=trainer, run_dir=run_dir)
    assert trainer.traces == 0  # the training program was never even traced


def tiny_checkpoint(run_dir: Path, cfg: TrainConfig, iteration: int) -> None:
    """A run folder with config.json and a checkpoint at ``iteration`` (numpy only)."""
    save_config(cfg, run_dir / "config.json")
    checkpoints = Checkpointer(run_dir / "checkpoints")
    checkpoints.save(iteration, {"x": np.zeros(2)}, {"eval_iteration": np.arange(2)})
    checkpoints.close()


def test_resume_fewer_iterations(tmp_path, capsys):
    """A run that has done 6 iterations refuses --num-iterations 2 (config.json would say 2
    while the logs hold 6), before any work, and leaves config.json as it was."""
    run_dir = tmp_path / "r"
    tiny_checkpoint(run_dir, tiny_config(num_iterations=6), 6)
    before = (run_dir / "config.json").read_text()
    # The env's parameters (make_params) are built before the check, with a few scalar
    # conversions that XLA compiles the first time in a process: not the work this test means.
    tiny_config().make_env()
    with no_compilation():
        assert cli.main(["--resume", str(run_dir), "--num-iterations", "2"]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot resume .*r with num_iterations=2: it has done 6 iterations "
        r"\(its latest checkpoint\); give --num-iterations 6 or more \(more extends the run\), "
        r"or start a new run",
        one_line(capsys.readouterr().err),
    )
    with no_compilation(), pytest.raises(ValueError, match=r"it has done 6 iterations"):
        train(tiny_config(num_iterations=5), run_dir=run_dir, resume=True)
    assert (run_dir / "config.json").read_text() == before


def test_resume_hint_with_a_space(tmp_path, capsys, monkeypatch):
    """Ctrl-C prints a --resume command that pastes back into a shell as it is."""

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(idb_jax, "train", interrupted)
    run_dir = tmp_path / "my runs" / "it's here"
    args = ["--env", "grid_world_1d", "--run-dir", str(run_dir), "--progress", "none"]
    assert cli.main(args) == 130
    hint = capsys.readouterr().err.strip().splitlines()[-1]
    command = hint.removeprefix("interrupted; continue with: ")
    assert shlex.split(command) == ["python", "train.py", "--resume", str(run_dir)]


def test_nan_checkpoint_refused(tmp_path):
    """A state holding NaN or inf is never written as a checkpoint, and one on disk (from an
    older version) is never restored."""
    checkpoints = Checkpointer(tmp_path / "checkpoints")
    history = {"eval_iteration": np.arange(2)}
    with no_compilation(), pytest.raises(NonFiniteCheckpoint, match=r"refusing to checkpoint"):
        checkpoints.save(2, {"w": np.array([1.0, np.nan])}, history)
    with pytest.raises(NonFiniteCheckpoint, match=r"history.* NaN or inf|NaN or inf"):
        checkpoints.save(2, {"w": np.ones(2)}, {"test_return": np.array([np.inf])})
    assert checkpoints.latest() is None
    item = {"state": {"00000": np.array([np.inf])}, "history": history}
    import orbax.checkpoint as ocp

    checkpoints.manager.save(4, args=ocp.args.StandardSave(item), force=True)
    checkpoints.manager.wait_until_finished()
    with pytest.raises(NonFiniteCheckpoint, match=r"iteration 4 .* holds NaN or inf"):
        checkpoints.restore({"w": np.ones(1)})
    checkpoints.close()


def test_nan_at_iteration_0(tmp_path):
    """Job sizes that overflow float32 in the very first batch (the scale itself fits): the
    run stops at iteration 0, before writing heuristics, evaluations or a checkpoint. (With a
    reward_scale given: by the env's hint, the load of 9e35 is refused first, load-out-of-range.)"""
    kwargs = {**TINY_ENVS["load_balance_2"], "job_size_scale": 1e38}
    cfg = tiny_config(env_kwargs=kwargs, reward_scale=1.0)
    with pytest.raises(TrainingDiverged, match=r"iteration 0 \(seed 0\), before any update"):
        train(cfg, run_dir=tmp_path / "r")
    assert not (tmp_path / "r" / "heuristics.json").exists()
    assert not (tmp_path / "r" / "evaluations.jsonl").exists()
    assert not list((tmp_path / "r" / "checkpoints").iterdir())


def test_checkpoint_of_another_config(tmp_path):
    """With --allow-config-change (without it, the change itself is refused first)."""
    cfg = tiny_config(num_iterations=2, eval_every=2)
    train(cfg, run_dir=tmp_path / "r")
    resume = {"run_dir": tmp_path / "r", "resume": True, "allow_config_change": True}
    with pytest.raises(CheckpointMismatch, match=r"does not match this config: array \d+"):
        train(cfg.replace(hidden_sizes=(8, 8)), **resume)
    with pytest.raises(CheckpointMismatch, match=r"holds \d+ arrays but this config"):
        train(cfg.replace(baseline="multi"), **resume)


def test_resume_changed_config(tmp_path, capsys):
    write(tmp_path / "r" / "config.json", json.dumps(tiny_config().to_dict()))
    (tmp_path / "r" / "checkpoints").mkdir()
    with no_compilation():
        assert cli.main(["--resume", str(tmp_path / "r"), "--gamma", "0.9"]) == 2
    assert re.search(
        r"only --num-iterations, --physics-threads, --unroll, --early-exit, --trpo-chunk-steps "
        r"may change, but these "
        r"differ: gamma \(0.995 -> 0.9\) \(pass --allow-config-change to continue with them "
        r"anyway, recorded in the run folder\)",
        capsys.readouterr().err,
    )


def test_resume_missing_folder(tmp_path, capsys):
    """``--resume runs/does-not-exist`` said "it has no config.json"; it says the folder does
    not exist, from train.py and from train()."""
    missing = tmp_path / "runs" / "does-not-exist"
    with no_compilation():
        assert cli.main(["--resume", str(missing)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot resume .*runs/does-not-exist: that folder does not exist "
        r"\(--resume takes a run folder, which train.py prints when it starts one\)",
        one_line(capsys.readouterr().err),
    )
    with no_compilation(), pytest.raises(FileNotFoundError, match=r"that folder does not exist"):
        train(tiny_config(), run_dir=missing, resume=True)
    write(tmp_path / "file", "x")
    with no_compilation():
        assert cli.main(["--resume", str(tmp_path / "file")]) == 2
    assert re.match(
        r"train.py: error: cannot resume .*file: it is not a folder \(",
        one_line(capsys.readouterr().err),
    )
