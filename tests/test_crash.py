"""Crash safety: a run killed with SIGKILL mid-run, right after a checkpoint or in the middle of
writing one, resumes from its last complete checkpoint and ends with the logs of an
uninterrupted run."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from idb_jax import train
from idb_jax.checkpoint import Checkpointer
from tests.conftest import TINY_ENVS, snapshot, tiny_config

ROOT = Path(__file__).resolve().parents[1]
EVAL_EVERY, ITERATIONS = 3, 60
KILL_AT = 4 * EVAL_EVERY
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

# train.py, killed by itself in the middle of writing the checkpoint of iteration KILL_AT: its
# arrays and metadata are on disk in orbax's temporary folder, which is about to be renamed
# into place (the commit).
KILL_DURING_WRITE = """
import os, signal, sys
step, real_rename = sys.argv[1], os.rename
def rename(src, dst, *args, **kwargs):
    if os.path.basename(os.fspath(dst)) == step and os.fspath(src).endswith("checkpoint-tmp"):
        os.kill(os.getpid(), signal.SIGKILL)
    return real_rename(src, dst, *args, **kwargs)
os.rename = rename
sys.argv = ["train.py", *sys.argv[2:]]
import train
sys.exit(train.main())
"""


# train.py, stopped in its run before any work on the folder (at the heuristics' test) until a
# line arrives on stdin: meanwhile it holds the run folder as a run in progress does.
PAUSED = """
import sys
import idb_jax.loop as loop
real = loop.heuristic_test_returns
def paused(*args):
    print("paused", flush=True)
    sys.stdin.readline()
    return real(*args)
loop.heuristic_test_returns = paused
sys.argv = ["train.py", *sys.argv[1:]]
import train
sys.exit(train.main())
"""


def wait_until_paused(proc: subprocess.Popen) -> None:
    for line in proc.stdout:  # "resuming: RUN" comes first
        if line == "paused\n":
            return
    raise AssertionError(f"it ended before it paused: {proc.communicate()[1][-3000:]}")


def cli_args(run_dir: Path) -> list[str]:
    return [
        "--env", "load_balance_2",
        "--env-kwargs", json.dumps(TINY_ENVS["load_balance_2"]),
        "--num-iterations", str(ITERATIONS),
        "--eval-every", str(EVAL_EVERY),
        "--num-inputs", "2",
        "--rollouts-per-input", "2",
        "--num-test-inputs", "4",
        "--num-value-networks", "3",
        "--hidden-sizes", "16", "8",
        "--lstm-size", "8",
        "--inner-sample-steps", "8",
        "--progress", "lines",
        "--run-dir", str(run_dir),
    ]  # fmt: skip


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """The same run, uninterrupted (in this process; it also fills the compilation cache the
    subprocesses read)."""
    path = tmp_path_factory.mktemp("crash") / "uninterrupted"
    train(tiny_config(num_iterations=ITERATIONS, eval_every=EVAL_EVERY), run_dir=path)
    return path


def kill_after_a_checkpoint(run_dir: Path) -> int:
    """Start the run and SIGKILL it once it has announced a few evaluations (each is
    announced after its checkpoint); returns the last iteration announced."""
    proc = subprocess.Popen(
        [sys.executable, "train.py", *cli_args(run_dir)], cwd=ROOT, env=ENV,
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    seen = 0
    for line in proc.stderr:  # progress lines, one per evaluation, after its checkpoint
        if line.startswith("iteration"):
            seen = int(line.split()[1].split("/")[0])
            if seen >= KILL_AT:
                break
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return seen


def kill_during_a_checkpoint_write(run_dir: Path) -> int:
    proc = subprocess.run(
        [sys.executable, "-c", KILL_DURING_WRITE, str(KILL_AT), *cli_args(run_dir)], cwd=ROOT,
        env=ENV, capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    torn = [p.name for p in (run_dir / "checkpoints").iterdir() if "tmp" in p.name]
    assert torn and torn[0].startswith(f"{KILL_AT}."), torn  # the write was cut short
    return KILL_AT - EVAL_EVERY  # the last complete checkpoint


@pytest.mark.parametrize(
    "kill", [kill_after_a_checkpoint, kill_during_a_checkpoint_write],
    ids=["after-a-checkpoint", "during-a-checkpoint-write"],
)  # fmt: skip
def test_sigkill_mid_run_then_resume_matches_an_uninterrupted_run(tmp_path, uninterrupted, kill):
    run_dir = tmp_path / "killed"
    announced = kill(run_dir)
    checkpoints = Checkpointer(run_dir / "checkpoints")
    latest = checkpoints.latest()
    checkpoints.close()
    assert announced <= latest < ITERATIONS  # nothing checkpointed before the kill was lost

    resumed = subprocess.run(
        [sys.executable, "train.py", "--resume", str(run_dir), "--progress", "none"],
        cwd=ROOT, env=ENV, capture_output=True, text=True,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for name in ("metrics.jsonl", "evaluations.jsonl", "metrics.csv"):
        assert (run_dir / name).read_text() == (uninterrupted / name).read_text(), name


def test_concurrent_resume(tmp_path, uninterrupted):
    """Issue 30's case: two --resume of one folder at once (before: one failed in orbax, the
    other exited 0, and the logs held rows twice). The second fails at once with a clear
    error and changes nothing; the first ends with the logs of an uninterrupted run. A run
    killed while it holds the folder leaves no lock behind that blocks the next."""
    run_dir = tmp_path / "r"
    shutil.copytree(uninterrupted, run_dir)
    shutil.rmtree(run_dir / "checkpoints" / str(ITERATIONS))
    resume = ["--resume", str(run_dir), "--progress", "none"]
    first = subprocess.Popen(
        [sys.executable, "-c", PAUSED, *resume], cwd=ROOT, env=ENV, text=True,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        wait_until_paused(first)
        before = snapshot(run_dir)
        second = subprocess.run(
            [sys.executable, "train.py", *resume], cwd=ROOT, env=ENV, capture_output=True,
            text=True,
        )  # fmt: skip
        assert second.returncode == 2, second.stderr[-3000:]
        assert re.fullmatch(
            rf"train.py: error: the run folder .*/r is in use by another process \(pid "
            rf"{first.pid}\), which is training into it; two runs must never write one "
            rf"folder\. Wait for it to end \(or stop it\) and resume then, or choose another "
            rf"folder\n",
            second.stderr,
        )
        assert snapshot(run_dir) == before
        out, err = first.communicate("go\n", timeout=600)
    finally:
        if first.poll() is None:  # the test failed while it waited
            first.kill()
    assert first.returncode == 0, err[-3000:]
    for name in ("metrics.jsonl", "evaluations.jsonl", "metrics.csv"):
        assert (run_dir / name).read_text() == (uninterrupted / name).read_text(), name

    killed = subprocess.Popen(
        [sys.executable, "-c", PAUSED, *resume], cwd=ROOT, env=ENV, text=True,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    wait_until_paused(killed)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    assert (run_dir / ".lock").exists()
    from idb_jax.runs import lock_run

    with lock_run(run_dir):  # the lock died with its process
        pass
