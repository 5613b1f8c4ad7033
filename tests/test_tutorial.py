"""docs/TUTORIAL.md runs as written: its python blocks in order in one namespace, and its
bash blocks that start with ``python`` in a shell, all in a scratch folder. The full run is a
``manual`` test (``pytest -m manual tests/test_tutorial.py``): CI's 15 minutes do not hold
it; CI checks the tutorial's blocks still parse as Python."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "docs" / "TUTORIAL.md"
BLOCK = re.compile(r"^```(python|bash)\n(.*?)^```", re.S | re.M)


def blocks() -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for m in BLOCK.finditer(TUTORIAL.read_text())]


def test_the_tutorial_has_python_and_shell_steps_that_parse():
    kinds = [k for k, _ in blocks()]
    assert kinds.count("python") >= 4 and kinds.count("bash") >= 2
    for kind, code in blocks():
        if kind == "python":
            compile(code, str(TUTORIAL), "exec")


@pytest.mark.manual  # about 3 minutes of compiles: outside CI's budget; run with -m manual
def test_every_tutorial_block_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    namespace: dict = {}
    for kind, code in blocks():
        if kind == "python":
            exec(compile(code, str(TUTORIAL), "exec"), namespace)
            continue
        for line in code.strip().splitlines():
            args = shlex.split(line)
            if args[0] != "python":
                continue
            if args[1] == "train.py":
                args[1] = str(ROOT / "train.py")
            out = subprocess.run(
                [sys.executable, *args[1:]], env=env, capture_output=True, text=True
            )
            assert out.returncode == 0, f"{line}\n{out.stderr[-3000:]}"
    plots = tmp_path / "runs" / "tutorial-meta" / "plots"
    assert (plots / "learning_curve.png").exists() and (plots / "policy_heatmap.png").exists()
    assert (tmp_path / "runs" / "tutorial-plots" / "load_balance_2_learning_curves.png").exists()
