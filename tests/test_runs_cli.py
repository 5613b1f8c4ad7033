"""train.py's command line (a saved config and overrides, --compare, --sweep, a refused resume
and bad values), and sweeps: in one program as separate runs, resumed, and sharded over four
devices (``test_runs`` has the run folders)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import train as cli
from idb_jax import TrainConfig, train
from idb_jax.run_logs import load_run, read_jsonl
from tests.conftest import tiny_config
from tests.runs_helpers import ROOT, TINY_FLAGS, copy_run


def test_cli_saves_a_config_and_runs_from_it_with_overrides(tmp_path, capsys):
    file = tmp_path / "c.json"
    # tiny_config("load_balance_2", baseline="lstm", num_iterations=2) as flags: the same
    # program as test_trainer's, so the session's compilation cache has it.
    args = [
        "--env", "load_balance_2", "--env-kwargs", '{"num_jobs": 24}', "--baseline", "lstm",
        "--num-iterations", "2", "--eval-every", "2", "--num-inputs", "2",
        "--rollouts-per-input", "2", "--num-test-inputs", "4", "--num-value-networks", "3",
        "--hidden-sizes", "16", "8", "--lstm-size", "8", "--inner-sample-steps", "8",
    ]  # fmt: skip
    assert cli.main([*args, "--save-config", str(file)]) == 0
    cfg, run = cli.parse(["--config", str(file), "--seed", "3"])
    assert cfg == tiny_config(baseline="lstm", num_iterations=2, eval_every=2, seed=3)
    assert run.config == file
    capsys.readouterr()
    run_dir = tmp_path / "run"
    overrides = ["--seed", "3", "--run-dir", str(run_dir), "--progress", "none"]
    assert cli.main(["--config", str(file), *overrides]) == 0  # it trains
    assert "test reward on 4 unseen input sequences of load_balance_2" in capsys.readouterr().out
    assert TrainConfig.load(run_dir / "config.json") == cfg
    assert [r["iteration"] for r in read_jsonl(run_dir / "metrics.jsonl")] == [1, 2]
    assert [e["iteration"] for e in read_jsonl(run_dir / "evaluations.jsonl")] == [0, 2]
    assert (run_dir / "plots" / "learning_curve.png").stat().st_size > 10_000  # the CLI draws it


def test_cli_compare_trains_each_baseline_on_the_same_inputs_into_one_table(tmp_path, capsys):
    run_dir = tmp_path / "cmp"
    args = [*TINY_FLAGS, "--baseline", "lstm", "--compare", "state", "--run-dir", str(run_dir)]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    for baseline in ("lstm", "state"):
        assert TrainConfig.load(run_dir / baseline / "config.json").baseline == baseline
        assert f"policy (a2c, {baseline})" in out
    assert "vs best heuristic" in out and "least_work_left" in out
    assert "lstm vs state: " in out and "of 4 (seed, input) pairs" in out
    # the same test inputs: the heuristics' scores in the two run folders agree
    h = [json.loads((run_dir / b / "heuristics.json").read_text()) for b in ("lstm", "state")]
    assert h[0] == h[1]
    # and one figure of both (there was none), in a folder of its own (compare-figure)
    figure = run_dir / "compare_lstm_state" / "load_balance_2_learning_curves.png"
    assert figure.is_file() and f"comparison: {figure}" in out.splitlines()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--baseline", "state", "--compare", "state"], "repeats a baseline"),
        (["--compare", "group", "group"], "repeats a baseline"),
        (["--compare", "metta"], "invalid choice 'metta' for argument '--compare'. Expected one"),
        (["--compare", "group", "--sweep", "learning_rate=1e-3,1e-2"], "cannot be combined"),
    ],
)
def test_cli_compare_refuses_bad_baselines_before_any_work(tmp_path, capsys, flags, message):
    assert cli.main([*TINY_FLAGS, *flags, "--runs-root", str(tmp_path / "runs")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # no run folder was made


def test_sweep_given_twice():
    one = cli.parse([*TINY_FLAGS, "--sweep", "learning_rate=1e-3,1e-2", "entropy_start=0.1"])[1]
    two = cli.parse(
        [*TINY_FLAGS, "--sweep", "learning_rate=1e-3,1e-2", "--sweep", "entropy_start=0.1"]
    )[1]
    expected = {"learning_rate": [1e-3, 1e-2], "entropy_start": [0.1]}
    assert cli.parse_sweep(one.sweep) == cli.parse_sweep(two.sweep) == expected
    with pytest.raises(ValueError, match=r"--sweep gives learning_rate twice \(0.001 and 0.1\)"):
        cli.parse_sweep((("learning_rate=1e-3",), ("learning_rate=0.1",)))


def test_cli_resume_refuses_changed_hyperparameters(finished_run, capsys):
    path, _, _ = finished_run
    assert cli.main(["--resume", str(path), "--learning-rate", "0.5"]) == 2
    assert (
        "only --num-iterations, --physics-threads, --unroll, --early-exit, --trpo-chunk-steps "
        "may change" in (capsys.readouterr().err)
    )


def test_cli_bad_values_fail_before_any_work(tmp_path, capsys):
    assert cli.main(["--baseline", "meta", "--rollouts-per-input", "3"]) == 2
    assert "rollouts_per_input must be even" in capsys.readouterr().err
    assert cli.main(["--env-kwargs", "num_jobs=3"]) == 2  # a malformed flag, as tyro reads it
    assert "JSON object" in capsys.readouterr().err


@pytest.fixture(scope="module")
def swept_run(tmp_path_factory):
    """A sweep of two learning rates x two seeds, written to a run folder (4 iterations)."""
    path = tmp_path_factory.mktemp("sweep") / "s"
    cfg = tiny_config(num_seeds=2, num_iterations=4)
    return path, cfg, train(cfg, sweep={"learning_rate": [1e-3, 1e-2]}, run_dir=path)


def test_a_sweep_in_one_program_equals_separate_runs_of_each_setting(swept_run):
    path, cfg, swept = swept_run
    assert [s["learning_rate"] for s in swept.sweep.settings] == [1e-3, 1e-2]
    assert swept.metrics["train_return"].shape == (4, 4)  # settings x seeds, iterations
    alone = train(cfg.replace(learning_rate=1e-2))  # the second setting, on its own
    for k, v in alone.metrics.items():
        # atol: explained variances near 0 are differences of nearly equal float32 numbers
        np.testing.assert_allclose(swept.metrics[k][2:], v, rtol=1e-5, atol=1e-5, err_msg=k)
    rows = read_jsonl(path / "metrics.jsonl")
    assert [(r["iteration"], r["setting"]) for r in rows[:3]] == [(1, 0), (1, 1), (2, 0)]
    assert load_run(path)["sweep"] == swept.sweep.settings


def test_resume_a_sweep(swept_run, tmp_path):
    """A sweep resumed from an earlier checkpoint (through train.py, which reads its settings
    from sweep.json) ends with the logs of the uninterrupted sweep."""
    path, cfg, swept = swept_run
    copy = copy_run(path, tmp_path / "copy", drop_checkpoints=(4,))
    assert cli.main(["--resume", str(copy), "--progress", "none"]) == 0
    for name in ("metrics.jsonl", "metrics.csv", "evaluations.jsonl", "sweep.json"):
        assert (copy / name).read_text() == (path / name).read_text(), name
    resumed = train(cfg, sweep={"learning_rate": [1e-3, 1e-2]}, run_dir=copy, resume=True)
    for k, v in swept.metrics.items():
        np.testing.assert_array_equal(resumed.metrics[k], v, err_msg=k)
    with pytest.raises(ValueError, match=r"resume it with the same sweep"):
        train(cfg, sweep={"learning_rate": [1e-3, 3e-3]}, run_dir=copy, resume=True)


def test_sweeping_a_shape_field_is_refused_with_the_sweepable_list():
    with pytest.raises(ValueError, match="cannot sweep 'num_inputs'.*sweepable fields"):
        train(tiny_config(), sweep={"num_inputs": [2, 4]})
    with pytest.raises(ValueError, match="learning_rate must be > 0"):
        train(tiny_config(), sweep={"learning_rate": [1e-3, -1.0]})


SHARDING_CHECK = """
import jax, numpy as np
from idb_jax import train
from tests.conftest import no_compilation, snapshot, tiny_config
assert len(jax.devices()) == 4
for changes in (dict(num_seeds=4), dict(num_inputs=4, baseline="meta")):
    cfg = tiny_config(num_iterations=2, **changes)
    everywhere, one = train(cfg), train(cfg, devices=jax.devices()[:1])
    for k, v in one.metrics.items():
        np.testing.assert_allclose(everywhere.metrics[k], v, rtol=1e-5, atol=1e-5, err_msg=k)
    np.testing.assert_allclose(
        everywhere.evaluations["test_return"], one.evaluations["test_return"], rtol=1e-5
    )
from idb_jax.sharding import placement
line = placement(tiny_config(num_seeds=8), members=8).describe(8, 2)
assert line.startswith("4 devices (") and line.endswith("8 seeds (x sweep settings), 2 per device")
line = placement(tiny_config(num_inputs=4), members=1).describe(1, 4)
assert line.endswith("each seed's 4 input sequences and their rollouts, 1 per device"), line
print("ok")
"""


@pytest.mark.slow  # 55-86 s on 2 cores (a fresh process compiling for 4 forced devices)
def test_seeds_or_inputs_sharded_over_four_devices_match_one_device():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-c", SHARDING_CHECK], env=env, cwd=ROOT, capture_output=True, text=True
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]
