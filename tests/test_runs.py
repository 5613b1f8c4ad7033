"""Run folders, config files, checkpoints and resume, the divergence guard, the CLI, and
sharding over devices."""

import errno
import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train as cli
from idb_jax import TrainConfig, Trainer, train
from idb_jax.checkpoint import Checkpointer, CheckpointMismatch
from idb_jax.guards import TrainingDiverged
from idb_jax.plot import plot_run
from idb_jax.run_logs import load_run, read_jsonl
from idb_jax.runs import save_config
from tests.conftest import TINY_ENVS, no_compilation, snapshot, tiny_config

ROOT = Path(__file__).resolve().parents[1]


def test_config_round_trips_through_a_json_file(tmp_path):
    cfg = tiny_config(baseline="meta", hidden_sizes=(7, 5), reward_scale=3.0, seed=4)
    back = TrainConfig.load(save_config(cfg, tmp_path / "c.json"))
    assert back == cfg
    assert back.differences(cfg.replace(seed=5)) == {"seed": (4, 5)}


@pytest.mark.parametrize("name", ["config_defaults.json", "config_abr_preset.json"])
def test_a_config_file_of_an_earlier_version_loads(name):
    """config.json files as main wrote them at commit 7696bfa (tests/data/: the defaults, and
    the abr preset with tuples, Nones and env_kwargs changed) load to the TrainConfig of their
    values, each field as the file gives it."""
    path = ROOT / "tests" / "data" / name
    values = json.loads(path.read_text())
    loaded = TrainConfig.load(path)
    assert loaded == TrainConfig(**values)
    assert {k: v for k, v in loaded.to_dict().items() if k in values} == values
    assert loaded.to_json() == path.read_text()


def test_a_config_file_with_an_unknown_field_is_an_error(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"env": "abr", "learning_rte": 0.1}))
    with pytest.raises(ValueError, match="learning_rte.*the fields are"):
        TrainConfig.load(tmp_path / "c.json")


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """One tiny run written to a folder (6 iterations, evaluations every 2)."""
    path = tmp_path_factory.mktemp("run") / "r"
    cfg = tiny_config(num_iterations=6, eval_every=2)
    tensorboard = importlib.util.find_spec("tensorboardX") is not None
    return path, cfg, train(cfg, run_dir=path, tensorboard=tensorboard)


def test_a_run_folder_holds_config_logs_checkpoints_and_a_plot(finished_run):
    path, cfg, result = finished_run
    assert TrainConfig.load(path / "config.json") == cfg
    rows = read_jsonl(path / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose([r["train_return"] for r in rows], result.metrics["train_return"])
    assert (path / "metrics.csv").read_text().splitlines()[0].startswith("iteration,env_steps")
    assert len((path / "metrics.csv").read_text().splitlines()) == 7
    run = load_run(path)
    assert run["evaluations"]["iteration"].tolist() == [0, 2, 4, 6]
    np.testing.assert_allclose(
        run["evaluations"]["test_return"][0], result.evaluations["test_return"].mean(-1)
    )
    assert set(run["heuristics"]) == set(result.heuristics)
    assert not (path / "plots" / "learning_curve.png").exists()  # train() draws no figures
    assert plot_run(path) == path / "plots" / "learning_curve.png"
    assert (path / "plots" / "learning_curve.png").stat().st_size > 10_000
    assert sorted(int(p.name) for p in (path / "checkpoints").iterdir()) == [4, 6]


def test_resume_from_an_earlier_checkpoint_ends_where_the_uninterrupted_run_did(
    finished_run, tmp_path, recwarn
):
    path, cfg, result = finished_run
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(path), str(copy)], check=True)
    subprocess.run(["rm", "-rf", str(copy / "checkpoints" / "6")], check=True)
    resumed = train(cfg, run_dir=copy, resume=True)
    for k, v in result.metrics.items():
        np.testing.assert_array_equal(resumed.metrics[k], v, err_msg=k)
    np.testing.assert_array_equal(
        resumed.evaluations["test_return"], result.evaluations["test_return"]
    )
    assert (copy / "metrics.jsonl").read_text() == (path / "metrics.jsonl").read_text()
    assert (copy / "evaluations.jsonl").read_text() == (path / "evaluations.jsonl").read_text()
    # logs that hold the checkpoint's history are cut back to it, not rebuilt
    assert not [w for w in recwarn if "rebuilt the log" in str(w.message)]
    assert not list(copy.glob("*.damaged*"))


def test_resuming_with_another_config_is_refused(finished_run):
    """Refused as a change of the config; and, when the user lets the config change, because
    the checkpoint does not fit it."""
    path, cfg, _ = finished_run
    other = cfg.replace(hidden_sizes=(32, 8))
    with pytest.raises(ValueError, match=r"cannot resume .* hidden_sizes \(\[16, 8\] -> "):
        train(other, run_dir=path, resume=True)
    with pytest.raises(CheckpointMismatch, match="does not match this config"):
        train(other, run_dir=path, resume=True, allow_config_change=True)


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


TINY_FLAGS = [
    "--env", "load_balance_2", "--env-kwargs", '{"num_jobs": 24}', "--num-iterations", "2",
    "--eval-every", "2", "--num-inputs", "2", "--rollouts-per-input", "2",
    "--num-test-inputs", "4", "--num-value-networks", "3", "--hidden-sizes", "16", "8",
    "--lstm-size", "8", "--inner-sample-steps", "8", "--progress", "none",
]  # fmt: skip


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


def copy_run(path: Path, to: Path, drop_checkpoints: tuple[int, ...] = ()) -> Path:
    """A copy of a run folder without some of its checkpoints, as a run killed earlier."""
    shutil.copytree(path, to)
    for step in drop_checkpoints:
        shutil.rmtree(to / "checkpoints" / str(step))
    return to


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


def test_resume_more_iterations(finished_run, tmp_path, capsys):
    """Extending a finished 4-iteration run to 6 with --resume --num-iterations (as
    benchmarks/reproduce_paper_scale.py does) gives the config, logs and checkpoints of a run
    made for 6 from the start."""
    path, cfg, _ = finished_run
    short = tmp_path / "short"
    train(cfg.replace(num_iterations=4), run_dir=short)
    assert TrainConfig.load(short / "config.json").num_iterations == 4
    assert cli.main(["--resume", str(short), "--num-iterations", "6", "--progress", "none"]) == 0
    assert TrainConfig.load(short / "config.json") == cfg
    for name in ("metrics.jsonl", "metrics.csv", "evaluations.jsonl"):
        assert (short / name).read_text() == (path / name).read_text(), name
    assert sorted(int(p.name) for p in (short / "checkpoints").iterdir()) == [4, 6]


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


def test_plot_before_first_evaluation(finished_run, tmp_path, capsys):
    """python -m idb_jax.plot on a folder with only config.json, or with an empty
    evaluations.jsonl (before: a FileNotFoundError), names it and what is missing on stderr,
    plots the other folders (one without a checkpoint: its learning curve, and a note for
    the policy heatmap), and exits 1."""
    from idb_jax import plot

    path, cfg, _ = finished_run
    config_only, empty = tmp_path / "config-only", tmp_path / "empty"
    for folder in (config_only, empty):
        folder.mkdir()
        save_config(cfg, folder / "config.json")
    (empty / "evaluations.jsonl").touch()
    (empty / "metrics.jsonl").touch()
    (empty / "checkpoints").mkdir()
    no_checkpoint = copy_run(path, tmp_path / "no-checkpoint", drop_checkpoints=(4, 6))
    shutil.rmtree(no_checkpoint / "plots")
    with no_compilation(), pytest.raises(SystemExit) as exit:
        plot.main([str(config_only), str(empty), str(no_checkpoint)])
    assert exit.value.code == 1
    out, err = capsys.readouterr()
    nothing = (
        r"python -m idb_jax.plot: .*/{} has no evaluation to plot yet \(evaluations.jsonl is "
        r"missing or empty\): the run may not have reached its first evaluation \(the untrained "
        r"policy's test, after the first compiles\), or it stopped before it; plot it once it has"
    )
    assert re.fullmatch(
        "\n".join([
            nothing.format("config-only"),
            nothing.format("empty"),
            r"python -m idb_jax.plot: .*/no-checkpoint has no complete checkpoint yet, so no "
            r"figure of its policy \(heatmap\)",
        ]) + "\n",
        err,
    ), err  # fmt: skip
    assert (no_checkpoint / "plots" / "learning_curve.png").is_file()
    assert str(no_checkpoint / "plots" / "learning_curve.png") in out
    assert not (config_only / "plots").exists() and not (empty / "plots").exists()


def test_run_dir_holds_a_run(finished_run, tmp_path, capsys):
    """--run-dir naming a finished run without --resume (before, it deleted the run's logs and
    checkpoints and started over there) is refused before any work, from train.py and from
    train(), and nothing in the folder changes."""
    path, cfg, _ = finished_run
    run_dir = copy_run(path, tmp_path / "r")
    before = snapshot(run_dir)
    with no_compilation():
        assert cli.main([*TINY_FLAGS, "--num-iterations", "5", "--run-dir", str(run_dir)]) == 2
    assert re.fullmatch(
        r"train.py: error: the run folder .*/r already holds a run \(config.json, "
        r"metrics.jsonl, metrics.csv, evaluations.jsonl, heuristics.json, checkpoints/\), and "
        r"a new run never overwrites one: continue it with --resume .*/r \(in Python: "
        r"train\(..., resume=True\)\), or choose another folder \(or delete this one first\)\n",
        capsys.readouterr().err,
    )
    with no_compilation(), pytest.raises(FileExistsError, match=r"already holds a run"):
        train(cfg, run_dir=run_dir)
    assert snapshot(run_dir) == before


def test_a_running_train_holds_its_run_folder_lock(finished_run, tmp_path):
    """While train() writes a run folder, nothing else can take the folder's lock (tried from
    another thread, which opens the lock file anew as another process would); it is free
    again once train() has returned, or raised."""
    from idb_jax.runs import RunFolderInUse, lock_run

    _, cfg, _ = finished_run
    run_dir, seen = tmp_path / "r", []

    def try_lock(*args):
        def other():
            try:
                with lock_run(run_dir):
                    seen.append("free")
            except RunFolderInUse as e:
                seen.append(str(e))

        thread = threading.Thread(target=other)
        thread.start()
        thread.join()

    train(cfg, run_dir=run_dir, progress_fn=try_lock)
    assert len(seen) == 3, seen  # one try per evaluation
    assert all(f"{run_dir} is in use by another process (pid {os.getpid()})" in m for m in seen)
    seen.clear()
    with pytest.raises(CheckpointMismatch):  # raised inside the lock: two members, not one
        train(cfg, run_dir=run_dir, resume=True, sweep={"learning_rate": [1e-3, 1e-2]})
    try_lock()
    assert seen == ["free"]


def test_resume_edited_config(finished_run, tmp_path, capsys):
    """Issue 30's case: config.json edited (test_seed, learning_rate, env_kwargs) and resumed
    (before, it ran on, two experiments in one log). Refused before any work, naming each
    change, and nothing changes; --allow-config-change goes on, says so on stdout and
    records it in the run folder."""
    path, cfg, _ = finished_run
    run_dir = copy_run(path, tmp_path / "edited")
    edited = cfg.replace(test_seed=1, learning_rate=0.01, env_kwargs={"num_jobs": 12})
    save_config(edited, run_dir / "config.json")
    before = snapshot(run_dir)
    with no_compilation():
        assert cli.main(["--resume", str(run_dir), "--progress", "none"]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot resume .*/edited: it differs from what its checkpoint of "
        r"iteration 6 recorded in env_kwargs \(\{'num_jobs': 24\} -> \{'num_jobs': 12\}\), "
        r"learning_rate \(0.001 -> 0.01\), test_seed \(12345 -> 1\)\. A resume continues the "
        r"same experiment; only num_iterations, physics_threads, unroll, early_exit, "
        r"trpo_chunk_steps may change\. .* pass --allow-config-change .* recorded in "
        r".*/edited/config_changes.jsonl\n",
        capsys.readouterr().err,
    )
    assert snapshot(run_dir) == before

    # seed: a field that defines the run, though no compiled program depends on it
    run_dir = copy_run(path, tmp_path / "allowed", drop_checkpoints=(6,))
    save_config(cfg.replace(seed=5), run_dir / "config.json")
    assert cli.main(["--resume", str(run_dir), "--progress", "none"]) == 2
    capsys.readouterr()
    args = ["--resume", str(run_dir), "--progress", "none", "--allow-config-change"]
    assert cli.main(args) == 0
    assert (
        f"resuming with a changed config (--allow-config-change): seed (0 -> 5); recorded in "
        f"{run_dir / 'config_changes.jsonl'}"
    ) in capsys.readouterr().out
    [change] = read_jsonl(run_dir / "config_changes.jsonl")
    assert change["iteration"] == 4 and change["changes"] == {"seed": {"before": 0, "after": 5}}
    assert TrainConfig.load(run_dir / "config.json") == cfg.replace(seed=5)
    # the checkpoints written since record the new config: a plain resume is one again
    assert cli.main(["--resume", str(run_dir), "--progress", "none"]) == 0


def test_checkpoint_every_2(finished_run, tmp_path, monkeypatch):
    """checkpoint_every=2 saves every second evaluation and the last iteration; a run killed
    after logging past its last checkpoint resumes from it (cutting the logs back) and ends
    with the logs of the uninterrupted run."""
    path, cfg, result = finished_run
    saved = []
    save = Checkpointer.save
    monkeypatch.setattr(
        Checkpointer, "save", lambda self, i, *a: saved.append(i) or save(self, i, *a)
    )
    run_dir = tmp_path / "every2"
    train(cfg, run_dir=run_dir, checkpoint_every=2)
    assert saved == [0, 4, 6]  # iteration 0, then every second evaluation (of 2, 4, 6), the last
    for name in ("metrics.jsonl", "evaluations.jsonl"):
        assert (run_dir / name).read_text() == (path / name).read_text(), name
    killed = copy_run(run_dir, tmp_path / "killed", drop_checkpoints=(6,))  # logs hold 6
    saved.clear()
    resumed = train(cfg, run_dir=killed, resume=True, checkpoint_every=2)
    assert saved == [6]
    for name in ("metrics.jsonl", "metrics.csv", "evaluations.jsonl"):
        assert (killed / name).read_text() == (path / name).read_text(), name
    for k, v in result.metrics.items():
        np.testing.assert_array_equal(resumed.metrics[k], v, err_msg=k)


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


def test_tensorboard_logging_writes_event_files(finished_run):
    pytest.importorskip("tensorboardX")
    path, _, _ = finished_run
    assert list((path / "tensorboard").glob("events.out.tfevents.*"))


def test_queue_overflow_stops_training_naming_max_queue(tmp_path):
    """load_balance's NaN rewards past max_queue (a ring of far bookings outgrown) stop the
    run before any update, and the error says which limit to raise."""
    env_kwargs = {**TINY_ENVS["load_balance_2"], "window": 2, "max_queue": 1}
    cfg = tiny_config(env_kwargs=env_kwargs)
    with pytest.raises(TrainingDiverged, match=r"not finite\. Perhaps .*max_queue=1 far bookings"):
        train(cfg, run_dir=tmp_path / "r")
