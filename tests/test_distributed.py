"""Multi-process runs: ``train.py`` started twice on this machine, joined by ``jax.distributed``
(``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``) over CPU collectives
(gloo), each process with its own CPU device. The seeds split over the processes; process 0
alone writes the run folder, which holds what one process writes, and a resume by two
processes continues it. ``benchmarks/distributed.py`` starts the processes and compares."""

import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from benchmarks.distributed import compare, launch, log_arrays, process_env
from idb_jax import train
from idb_jax.runs import save_config
from tests.conftest import tiny_config

ROOT = Path(__file__).resolve().parents[1]


def test_a_coordinator_without_the_process_count_is_one_line(tmp_path):
    """JAX_COORDINATOR_ADDRESS alone (no JAX_NUM_PROCESSES, no cluster to detect them from):
    train.py says which variables to set, with exit code 2, before any work."""
    env = process_env(1, JAX_COORDINATOR_ADDRESS="127.0.0.1:1")
    for name in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(name, None)
    out = subprocess.run(
        [sys.executable, "train.py", "--run-dir", str(tmp_path / "r")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2, out.stderr[-3000:]
    assert "JAX_COORDINATOR_ADDRESS=127.0.0.1:1 is set" in out.stderr
    assert "Set JAX_NUM_PROCESSES" in out.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow  # two launches of two processes, each compiling from scratch: minutes here
def test_two_processes_write_the_run_of_one(tmp_path):
    """A 4-seed run split over two processes (two seeds each), to iteration 2 and resumed by
    two processes to 4: its logs and last checkpoint equal one process's uninterrupted run
    on one device, to float rounding (the seeds batched by two, not four); only process 0
    wrote (one folder), and both processes report the same test rewards."""
    cfg = tiny_config("grid_world_1d", num_seeds=4)
    config = save_config(cfg, tmp_path / "config.json")
    alone = train(cfg, run_dir=tmp_path / "alone", devices=jax.devices()[:1])
    two = tmp_path / "two"
    flags = ["--config", str(config), "--progress", "lines"]
    first = launch([*flags, "--num-iterations", "2", "--run-dir", str(two)], processes=2)
    assert "its run folder is process 0's" in first[1].stdout
    assert f"run folder: {two}" in first[0].stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["alone", "config.json", "two"]
    resumed = launch(["--resume", str(two), "--num-iterations", "4", "--progress", "lines"])
    reports = [p.stdout[p.stdout.index("test reward on") :] for p in resumed]
    assert reports[0].startswith(reports[1]), reports  # process 1 stops after the table
    agreement = compare(two, alone.run_dir)
    assert agreement["logs_max_relative_difference"] < 1e-5, agreement
    assert agreement["checkpoint_max_relative_difference"] < 1e-5, agreement
    logs = log_arrays(two)
    np.testing.assert_array_equal(logs["evaluations.jsonl/iteration"], [0, 2, 4])
