"""Rows of docs/RELIABILITY.md (``test_reliability`` has the table): train.py's errors, each
one line ``train.py: error: ...`` with exit code 2 (a flag it cannot read, --env-kwargs that is
not JSON, a preset whose env was overridden), and its --help (the config's choices, 80
columns)."""

import os
import re

import pytest

import envs
import train as cli
from idb_jax import TrainConfig
from idb_jax.config import BASELINES
from tests.conftest import no_compilation
from tests.reliability_helpers import ROOT, one_line


def test_cli_offers_the_config_choices(capsys):
    """train.py lists the choices of --algo and --baseline and refuses another (exit 2)."""
    with pytest.raises(SystemExit) as exit:
        cli.main(["--help"])
    assert exit.value.code == 0
    out = capsys.readouterr().out
    assert "{a2c,ppo,trpo}" in out and "{" + ",".join(BASELINES) + "}" in out
    with no_compilation():
        assert cli.main(["--baseline", "bogus"]) == 2
    assert "'bogus'" in capsys.readouterr().err


def test_env_kwargs_not_json(capsys):
    with no_compilation():
        assert cli.main(["--env-kwargs", "{num_jobs: 3}"]) == 2
    assert one_line(capsys.readouterr().err).startswith(
        "train.py: error: --env-kwargs must be a JSON object, e.g. '{\"num_jobs\": 100}': "
    )


def test_preset_env_overridden(tmp_path, capsys):
    """--preset abr --env load_balance recorded preset abr for a load_balance run."""
    file = tmp_path / "c.json"
    with no_compilation():
        assert (
            cli.main(["--preset", "abr", "--env", "load_balance", "--save-config", str(file)]) == 2
        )
    assert one_line(capsys.readouterr().err).startswith(
        "train.py: error: preset='abr' is the settings of env 'abr', but env='load_balance'"
    )
    assert not file.exists()


def test_two_error_styles(tmp_path, capsys):
    """train.py had two styles of error: tyro's box ("Error parsing cfg: ..." over several
    lines) for a flag it could not read or a config it could not build, and one line
    ``train.py: error: ...`` for the rest. Every one is now that line, with exit code 2."""
    cases = {
        ("--baseline", "bogus"): r"invalid choice 'bogus' for argument '--baseline'\. Expected "
        r"one of \('state', 'group', .*\)\.",
        ("--env", "load_balancer"): r"invalid choice 'load_balancer' for argument '--env'\. "
        r"Expected one of \('grid_world_1d', 'load_balance', .*\)\.",
        ("--seed", "abc"): r"--seed: invalid literal for int\(\) with base 10: 'abc' \(usage: "
        r"--seed INT\)",
        ("--learning-rat", "0.1"): r"unrecognized options: --learning-rat, 0\.1; perhaps you "
        r"meant .*--learning-rate.*",
        ("--env-kwargs", "{x"): r"--env-kwargs must be a JSON object, e.g. .*",
        ("--baseline", "meta", "--rollouts-per-input", "3"): r"baseline='meta' adapts on one "
        r"half .*rollouts_per_input must be even and >= 2, got 3",
        ("--gamma", "2"): r"gamma must be in \[0, 1\], got 2\.0",
    }
    for argv, message in cases.items():
        with no_compilation():
            assert cli.main([*argv, "--runs-root", str(tmp_path / "runs")]) == 2, argv
        assert re.fullmatch("train.py: error: " + message, one_line(capsys.readouterr().err))
    assert not (tmp_path / "runs").exists()
    # tyro draws its box in ASCII when stdout is not UTF-8 (as under pytest), else in UTF-8
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "train.py", "--seed", "abc"], cwd=ROOT, capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT), "PYTHONIOENCODING": "utf-8"}, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr == (
        "train.py: error: --seed: invalid literal for int() with base 10: 'abc' (usage: --seed "
        "INT)\n"
    )


def test_help_at_80_columns(capsys, monkeypatch):
    """``--help`` was 243 lines at 80 columns, one box of 52 options, ``--env STR`` with no
    names, and descriptions broken wherever their docstring's line broke. Now: the options in
    groups, one line each with its choices (``-H``, ``--help-verbose``, adds the
    descriptions, each wrapped as a paragraph), in half the lines."""
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit) as exit:
        cli.main(["--help"])
    assert exit.value.code == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert len(lines) < 140, len(lines)
    assert all(len(line) <= 80 for line in lines)
    # the choices, wrapped over two lines of the box: its borders off, the lines joined
    unboxed = "".join(re.sub(r"^[│ ] ?|[│ ]*$", "", line) for line in lines)
    assert "--env {" + ",".join(envs.registered()) + "}" in unboxed
    boxes = re.findall(r"^[╭ ]─? ?(\w[\w ]*?) options", out, re.M)
    assert boxes == ["what to train", "how much", "the policy update", "ppo and trpo",
                         "baselines", "evaluation", "speed", "run"]  # fmt: skip
    for flag in ("--learning-rate FLOAT (default: 0.001)", "--compare [{state,group,",
                 "--physics {auto,c,mjx}", "--algo {a2c,ppo,trpo}"):  # fmt: skip
        assert flag in out, flag
    # -H: every option's description, wrapped as one paragraph (it broke where its docstring
    # did: "... (sets --env too, which", "must then stay", "the preset's; ..."): a help line
    # ends only where the next word would not fit in the box's 76 columns
    with pytest.raises(SystemExit):
        cli.main(["-H"])
    verbose = [
        re.sub(r"^(│ |  )|\s*│?$", "", line) for line in capsys.readouterr().out.splitlines()
    ]
    helps = [line if line.startswith("      ") else None for line in verbose]
    pairs = [(a, b) for a, b in zip(helps, helps[1:], strict=False) if a and b]
    assert len(pairs) > 30
    for a, b in pairs:
        assert len(a) + 1 + len(b.split()[0]) > 76, (a, b)
    flat = " ".join(" ".join(verbose).split())
    for text in [*cli.help_texts(TrainConfig).values(), *cli.help_texts(cli.RunOptions).values()]:
        assert text in flat, text
