"""What the ``test_runs*`` tests share: the repository root, the flags of a tiny run of
train.py, and a copy of a run folder without some of its checkpoints. The finished run most of
them read (fixture ``finished_run``) is session-scoped in ``tests/conftest.py``, so that it is
trained once for all of them."""

import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


TINY_FLAGS = [
    "--env", "load_balance_2", "--env-kwargs", '{"num_jobs": 24}', "--num-iterations", "2",
    "--eval-every", "2", "--num-inputs", "2", "--rollouts-per-input", "2",
    "--num-test-inputs", "4", "--num-value-networks", "3", "--hidden-sizes", "16", "8",
    "--lstm-size", "8", "--inner-sample-steps", "8", "--progress", "none",
]  # fmt: skip


def copy_run(path: Path, to: Path, drop_checkpoints: tuple[int, ...] = ()) -> Path:
    """A copy of a run folder without some of its checkpoints, as a run killed earlier."""
    shutil.copytree(path, to)
    for step in drop_checkpoints:
        shutil.rmtree(to / "checkpoints" / str(step))
    return to
