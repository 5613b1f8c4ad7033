"""Run folders, config files, checkpoints and resume. The other run tests:
``test_runs_faults`` (the divergence guard, damaged logs and checkpoints, a full disk) and
``test_runs_cli`` (train.py's config files and flags, --compare, sweeps and sharding over
devices). The finished run most of them read is the session's (fixture ``finished_run``,
``tests/conftest.py``)."""

import json
import os
import re
import shutil
import subprocess
import threading

import numpy as np
import pytest

import train as cli
from idb_jax import TrainConfig, train
from idb_jax.checkpoint import Checkpointer, CheckpointMismatch
from idb_jax.plot import plot_run
from idb_jax.run_logs import load_run, read_jsonl
from idb_jax.runs import save_config
from tests.conftest import no_compilation, snapshot, tiny_config
from tests.runs_helpers import ROOT, TINY_FLAGS, copy_run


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
    shutil.rmtree(no_checkpoint / "plots", ignore_errors=True)  # there once another test plotted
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


def test_tensorboard_logging_writes_event_files(finished_run):
    pytest.importorskip("tensorboardX")
    path, _, _ = finished_run
    assert list((path / "tensorboard").glob("events.out.tfevents.*"))
