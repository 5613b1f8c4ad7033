"""Crash safety: a run killed with SIGKILL mid-run resumes from its last checkpoint and ends
with the metrics of an uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from idb_jax import train
from idb_jax.checkpoint import Checkpointer
from tests.conftest import TINY_ENVS, tiny_config

ROOT = Path(__file__).resolve().parents[1]
EVAL_EVERY, ITERATIONS = 3, 60


def cli_args(run_dir: Path) -> list[str]:
    return [
        sys.executable,
        "train.py",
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


def test_sigkill_mid_run_then_resume_matches_an_uninterrupted_run(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen(
        cli_args(run_dir), cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
        text=True,
    )  # fmt: skip
    seen = 0
    for line in proc.stderr:  # progress lines, one per evaluation, after its checkpoint
        if line.startswith("iteration"):
            seen = int(line.split()[1].split("/")[0])
            if seen >= 4 * EVAL_EVERY:
                break
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    checkpoints = Checkpointer(run_dir / "checkpoints")
    latest = checkpoints.latest()
    checkpoints.close()
    assert seen <= latest < ITERATIONS  # nothing checkpointed before the kill was lost

    resumed = subprocess.run(
        [sys.executable, "train.py", "--resume", str(run_dir), "--progress", "none"],
        cwd=ROOT, env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-3000:]

    cfg = tiny_config(num_iterations=ITERATIONS, eval_every=EVAL_EVERY)
    train(cfg, run_dir=tmp_path / "uninterrupted")
    for name in ("metrics.jsonl", "evaluations.jsonl", "metrics.csv"):
        assert (run_dir / name).read_text() == (tmp_path / "uninterrupted" / name).read_text()
