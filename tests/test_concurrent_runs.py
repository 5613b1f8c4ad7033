"""Many runs at once, as a sweep launcher starts them: every run gets its own folder (created
atomically, even by runs started in the same second), no log mixes with another run's, and
each run's result is the one it gives alone."""

import re
import subprocess
import sys
import threading
from pathlib import Path

from idb_jax import train
from idb_jax.runs import default_run_dir, save_config
from tests.conftest import tiny_config

ROOT = Path(__file__).resolve().parents[1]
PROCESSES, SEEDS = 4, (0, 1)
LOGS = ("config.json", "metrics.jsonl", "metrics.csv", "evaluations.jsonl", "heuristics.json")


def test_default_run_dir_in_the_same_second(tmp_path, monkeypatch):
    """Threads that all ask for a run folder in the same second each get their own."""
    monkeypatch.setattr("time.strftime", lambda fmt: "20270101-000000")
    cfg, folders, start = tiny_config(), [], threading.Barrier(16)

    def claim():
        start.wait()
        folders.append(default_run_dir(cfg, tmp_path / "runs"))

    threads = [threading.Thread(target=claim) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    base = "load_balance_2-a2c-state-20270101-000000"
    assert sorted(p.name for p in folders) == sorted([base] + [f"{base}-{i}" for i in range(2, 17)])
    assert all(p.is_dir() for p in folders)
    sweep = default_run_dir(cfg, tmp_path / "runs", sweep=True)  # a sweep's folder says so
    assert sweep.name == "load_balance_2-a2c-state-sweep-20270101-000000"


# 4 processes on 2 cores (twice the cores, so they contend), mostly each one's tracing (8 took
# about a minute, the suite's slowest test); in the default run, as the
# only check of runs started together
def test_concurrent_run_folders(tmp_path):
    """PROCESSES train.py runs started together into one runs/ root (two seeds, two runs
    each): PROCESSES folders, each with the logs of the same run made alone, byte for byte."""
    cfg = tiny_config("grid_world_1d")
    alone = {}
    for seed in SEEDS:  # in this process; it also fills the compilation cache the runs read
        alone[seed] = tmp_path / "alone" / str(seed)
        train(cfg.replace(seed=seed), run_dir=alone[seed])
    config = save_config(cfg, tmp_path / "c.json")
    root = tmp_path / "runs"
    seeds = [SEEDS[i % len(SEEDS)] for i in range(PROCESSES)]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "train.py",
                "--config",
                str(config),
                "--seed",
                str(seed),
                "--runs-root",
                str(root),
                "--progress",
                "lines",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for seed in seeds
    ]  # all started before any has imported JAX, let alone picked its folder
    folders = []
    for proc in procs:
        out, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err[-3000:]
        folders.append(Path(re.search(r"^run folder: (.+)$", out, re.M).group(1)))
        assert len(re.findall(r"^iteration ", err, re.M)) == 2, err[-3000:]  # its own progress
    assert len(set(folders)) == PROCESSES
    assert sorted(root.iterdir()) == sorted(folders)
    for folder, seed in zip(folders, seeds, strict=True):
        for name in LOGS:
            assert (folder / name).read_text() == (alone[seed] / name).read_text(), (folder, name)
