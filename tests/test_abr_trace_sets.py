"""The ``abr`` env's per-session statistics and its other trace sets: a test trace folder in
place of the held-out Norway traces, several training folders with weights, coarse and
irregular sampling, folders changed between runs, and train.py's trace flags.
"""

from __future__ import annotations

import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import abr, heuristics
from tests.abr_helpers import (
    COMPARED,
    ENV,
    F32,
    PARAMS,
    N,
    check_against_reference,
    policy_rollout,
    random_actions,
    rollout,
)
from tests.conftest import no_compilation


# --- per-session statistics and other test trace sets ---------------------------------------------
def test_session_stats_match_the_steps_info():
    """``session_stats`` reads rebuffering back from the reward; the step's own info agrees."""
    from envs.abr.sessions import session_stats, session_table

    inputs = ENV.test_traces(PARAMS)
    inputs = jax.tree.map(lambda x: x[:3], inputs)
    actions = np.stack([random_actions(seed)[:N] for seed in range(3)])
    mask = np.ones((3, N), np.float32)
    mask[2, N - 5 :] = 0  # a session cut short counts only its valid chunks
    rewards, infos = [], []
    for i in range(3):
        _, (_, reward, _, info) = rollout(
            PARAMS, jax.tree.map(lambda x, i=i: x[i], inputs), jnp.asarray(actions[i])
        )
        rewards.append(np.asarray(reward))
        infos.append({k: np.asarray(v) for k, v in info.items()})
    stats = session_stats(PARAMS, actions, np.stack(rewards) * mask, mask)
    for i in range(3):
        valid = mask[i] > 0
        np.testing.assert_allclose(stats["rebuffer_s"][i], infos[i]["rebuffer_s"][valid].sum(),
                                   rtol=1e-4, atol=1e-3)  # fmt: skip
        np.testing.assert_allclose(
            stats["bitrate_kbps"][i], infos[i]["bitrate_kbps"][valid].mean(), rtol=1e-6
        )
        a = actions[i][valid]
        assert stats["switches"][i] == np.sum(a[1:] != a[:-1])
        np.testing.assert_allclose(stats["qoe"][i], rewards[i][valid].sum(), rtol=1e-6)
        np.testing.assert_allclose(
            stats["bitrate_share"][i], np.bincount(a, minlength=6) / valid.sum(), rtol=1e-6
        )
    assert stats["rebuffer_s"].max() > 1.0  # the random actions do rebuffer: the check bites
    table = session_table({"random": stats}, "title")
    assert table.splitlines()[0] == "title" and "| random |" in table


def test_a_test_trace_dir_replaces_the_test_set_and_may_hold_longer_traces(tmp_path):
    folder = tmp_path / "public"
    folder.mkdir()
    long = np.stack([np.arange(700) * 0.5, 1.0 + np.arange(700) % 3], 1)  # 700 > 512 samples
    np.savetxt(folder / "long_trace", long)
    (folder / "short").write_text("0 2.5\n1 0.5\n2 3.0\n")
    env = envs.make("abr", test_trace_dir=folder, num_chunks=8)
    p = env.default_params
    assert p.test_names == ("long_trace", "short")
    assert p.train_names == PARAMS.train_names  # training keeps the Norway training traces
    assert p.max_trace_len == 700 and p.train_traces.time_s.shape[1] == 700
    assert p.test_sessions == "per_trace"  # the default with a test_trace_dir
    test = env.test_inputs(jax.random.key(1), p, 6)
    assert np.asarray(test.length).tolist() == [700, 3]  # one session per trace, in name order
    assert np.all(np.asarray(test.start_s) == 0)  # each from its start
    for i in range(2):
        env.validate_inputs(jax.tree.map(lambda x, i=i: x[i], test), p)
    assert env.describe_test_set(p, 2) == (
        f"one session from the start of each of the 2 traces of {folder.resolve()}"
    )
    actions, reward, _ = policy_rollout(p, test, heuristics.for_env("abr")["robust_mpc"])
    assert np.all(np.isfinite(np.asarray(reward)))
    sampled = envs.make("abr", test_trace_dir=folder, num_chunks=8, test_sessions="sample")
    q = sampled.default_params
    test = sampled.test_inputs(jax.random.key(1), q, 6)  # the behaviour before per_trace
    assert test.length.shape == (6,) and set(np.asarray(test.length).tolist()) == {700, 3}
    assert np.any(np.asarray(test.start_s) > 0)
    assert sampled.describe_test_set(q, 6).startswith("6 draws (trace, random offset) of the 2")
    with pytest.raises(ValueError, match="max_trace_len = 512 is shorter.*public.*700 samples"):
        envs.make("abr", test_trace_dir=folder, max_trace_len=512)


def test_norway_test_sessions():
    """The held-out Norway traces: sampled by default (as always); per_trace on request."""
    assert PARAMS.test_sessions == "sample"
    assert ENV.describe_test_set(PARAMS, 100) == (
        "100 draws (trace, random offset) of the 16 traces held out of bundled: norway_hsdpa"
    )
    p = PARAMS.replace(test_sessions="per_trace")
    test = ENV.test_inputs(jax.random.key(0), p, 100)
    assert test.length.shape == (16,) and np.all(np.asarray(test.start_s) == 0)
    np.testing.assert_array_equal(test.bandwidth_mbps, PARAMS.test_traces.bandwidth_mbps)


def test_train_py_test_trace_dir_sets_the_env_parameter(tmp_path):
    import train as cli

    cfg, _ = cli.parse(["--preset", "abr", "--test-trace-dir", str(tmp_path)])
    assert cfg.env_kwargs == {"test_trace_dir": str(tmp_path), "test_sessions": "per_trace"}
    argv = ["--preset", "abr", "--test-trace-dir", str(tmp_path), "--test-trace-sample"]
    cfg, _ = cli.parse(argv)
    assert cfg.env_kwargs == {"test_trace_dir": str(tmp_path), "test_sessions": "sample"}
    with pytest.raises(ValueError, match="--test-trace-sample applies to --test-trace-dir"):
        cli.parse(["--preset", "abr", "--test-trace-sample"])
    with pytest.raises(ValueError, match="--test-trace-dir is for --env abr"):
        cli.parse(["--env", "load_balance", "--test-trace-dir", str(tmp_path)])
    with pytest.raises(ValueError, match="no such folder"):
        cli.parse(["--preset", "abr", "--test-trace-dir", str(tmp_path / "nowhere")])


def test_config_files_of_older_versions_keep_their_test_sessions(tmp_path):
    """A config of an abr run with a test_trace_dir written before test_sessions existed
    sampled num_test_inputs sessions: loaded, it still does (and a resume sees no change);
    a config built now says per_trace, and keeps it through a save and a load."""
    from idb_jax import TrainConfig
    from idb_jax.resume import config_changes
    from idb_jax.runs import save_config

    folder = str(tmp_path)
    old = {**TrainConfig(env="abr").to_dict(), "env_kwargs": {"test_trace_dir": folder}}
    loaded = TrainConfig.from_dict(old)
    assert loaded.env_kwargs == {"test_trace_dir": folder, "test_sessions": "sample"}
    assert config_changes(old, loaded) == {}
    per_trace = loaded.replace(env_kwargs={"test_trace_dir": folder})  # the new default
    assert per_trace.env_kwargs["test_sessions"] == "per_trace"
    assert "env_kwargs" in config_changes(old, per_trace)  # a resume would see the change
    new = TrainConfig(env="abr", env_kwargs={"test_trace_dir": folder})
    assert new.env_kwargs["test_sessions"] == "per_trace"
    assert TrainConfig.load(save_config(new, tmp_path / "c.json")) == new
    norway = TrainConfig.from_dict(TrainConfig(env="abr").to_dict())
    assert norway.env_kwargs == {}  # no test_trace_dir: nothing added


def test_sampling_is_hold_until_the_next_time_stamp(tmp_path):
    """Irregular and coarse sampling: a sample holds until the next time stamp, so a trace
    sampled every few seconds and the same bandwidth written out second by second are the same
    input, step for step. The coarse file ends on a sample that should hold 5 s, like the
    others: ``last_sample_s="interval"`` (its median interval) makes it so, where the default
    holds it 1 s (and the period is 4 s short)."""
    coarse_t, coarse_bw = [0.0, 5.0, 7.0, 12.0, 20.0], [3.0, 0.5, 0.0, 2.0, 1.5]
    fine_t = np.arange(25.0)
    fine_bw = np.asarray(coarse_bw)[np.searchsorted(coarse_t, fine_t, side="right") - 1]
    folder = tmp_path / "traces"
    folder.mkdir()
    np.savetxt(folder / "coarse", np.stack([coarse_t, coarse_bw], 1))
    np.savetxt(folder / "fine", np.stack([fine_t, fine_bw], 1))
    params = envs.make("abr", trace_dir=folder, last_sample_s="interval").default_params
    assert params.train_names == ("coarse", "fine")
    bank = params.train_traces
    periods = [float(bank.time_s[i, bank.length[i] - 1]) + 1.0 for i in range(2)]
    assert periods == [25.0, 25.0]
    runs = []
    for i in range(2):
        inputs = jax.tree.map(lambda x, i=i: x[i], bank).replace(start_s=jnp.float32(3.5))
        runs.append(check_against_reference(params, inputs, random_actions(40)))
    for key in COMPARED:
        np.testing.assert_allclose(runs[0][key], runs[1][key], err_msg=key, **F32)
    default = envs.make("abr", trace_dir=folder).default_params.train_traces
    assert float(default.time_s[0, default.length[0] - 1]) + 1.0 == 21.0  # the 1 s convention
    t, bw = abr.hold_last_sample(np.array([0.0, 5.0]), np.array([1.0, 2.0]), 3.0)
    np.testing.assert_array_equal(t, [0.0, 5.0, 7.0])
    np.testing.assert_array_equal(bw, [1.0, 2.0, 2.0])  # the last sample now holds 3 s
    t, _ = abr.hold_last_sample(np.array([0.0, 0.5, 1.0]), np.ones(3), "interval")
    assert t.tolist() == [0.0, 0.5, 1.0]  # sub-second sampling: the last still holds 1 s
    for bad in (0.5, "median", float("nan"), True):
        with pytest.raises(ValueError, match="last_sample_s"):
            envs.make("abr", trace_dir=folder, last_sample_s=bad)


def test_resample_trace_keeps_the_bytes_of_each_window():
    coarse_t, coarse_bw = np.array([0.0, 5.0, 7.0, 12.0, 20.0]), np.array([3.0, 0.5, 0, 2, 1.5])
    t, bw = abr.resample_trace(coarse_t, coarse_bw, 5.0, last_sample_s="interval")
    np.testing.assert_array_equal(t, [0.0, 5.0, 10.0, 15.0, 20.0])
    # [5, 10): 0.5 Mbps for 2 s, nothing for 3 s; [10, 15): nothing for 2 s, 2 Mbps for 3 s
    np.testing.assert_allclose(bw, [3.0, 0.2, 1.2, 2.0, 1.5])
    fine_t = np.arange(25.0) + 100.0
    fine_bw = np.arange(25.0) % 4
    t, bw = abr.resample_trace(fine_t, fine_bw, 1.0)
    np.testing.assert_array_equal(t, fine_t - 100.0)  # a 1 s trace on a 1 s grid: as it was
    np.testing.assert_array_equal(bw, fine_bw)
    dense_t, dense_bw = np.arange(10_000) * 1e-3, np.where(np.arange(10_000) < 5000, 2.0, 4.0)
    t, bw = abr.resample_trace(dense_t, dense_bw, 0.5, last_sample_s="interval")
    assert t.size == 20  # 10 s of 1 ms samples, the last one holding 1 ms: 20 of 0.5 s
    np.testing.assert_allclose(bw, np.repeat([2.0, 4.0], 10))
    assert abr.resample_trace(dense_t, dense_bw, 0.5)[0].size == 21  # the last holds 1 s
    for bad, match in ((0.0, "sample_s"), (60.0, "shorter than one window")):
        with pytest.raises(ValueError, match=match):
            abr.resample_trace(fine_t, fine_bw, bad)


def _folder(path, traces):
    path.mkdir()
    for name, mbps in traces.items():
        (path / name).write_text("".join(f"{t} {mbps}\n" for t in range(3)))
    return path


def test_training_on_several_trace_folders(tmp_path):
    """Every trace of each folder trains; a draw picks a folder by its weight, then a trace of
    it uniformly: about 1 in 4 draws from a (weight 1) and 3 in 4 from b (weight 3), and by
    default each trace alike (3 of 5 from a). The test set stays the Norway held-out traces."""
    a = _folder(tmp_path / "a", {"a1": 1.0, "a2": 1.5, "a3": 2.0})
    b = _folder(tmp_path / "b", {"b1": 7.0, "b2": 9.0})
    draw = jax.jit(jax.vmap(ENV.sample_inputs, in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(3), 4000)
    for weights, share_b in (([1.0, 3.0], 0.75), (None, 0.4)):
        env = envs.make("abr", train_trace_dirs=[str(a), str(b)], train_trace_weights=weights,
                        num_chunks=8)  # fmt: skip
        p = env.default_params
        assert p.train_names == ("a/a1", "a/a2", "a/a3", "b/b1", "b/b2")
        assert p.test_names == PARAMS.test_names
        first = np.asarray(draw(keys, p).bandwidth_mbps[:, 0])
        assert set(np.unique(first).tolist()) == {1.0, 1.5, 2.0, 7.0, 9.0}
        assert np.mean(first > 5) == pytest.approx(share_b, abs=0.03)
        within_b = first[first > 5]
        assert np.mean(within_b == 7.0) == pytest.approx(0.5, abs=0.04)  # uniform within b
        assert set(env.input_data(p)) == {"trace_dir", "train_trace_dirs[0]",
                                          "train_trace_dirs[1]"}  # fmt: skip
    norway = envs.make("abr", train_trace_dirs=[str(abr.NORWAY_TRACE_DIR), str(b)], num_chunks=8)
    names = norway.default_params.train_names
    assert len(names) == 64 + 2  # the Norway folder gives its training traces only
    assert not {n.split("/")[1] for n in names} & set(PARAMS.test_names)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"train_trace_dirs": "A"}, "train_trace_dirs must be a list"),
        ({"train_trace_dirs": []}, "at least one folder"),
        ({"train_trace_dirs": ["A", "nowhere"]}, r"train_trace_dirs\[1\].*nowhere.*not a folder"),
        ({"train_trace_dirs": ["A", "A"]}, "twice"),
        ({"train_trace_dirs": ["A"], "train_trace_weights": [1.0, 2.0]}, "list of 1 numbers"),
        ({"train_trace_dirs": ["A"], "train_trace_weights": [0.0]}, "finite numbers > 0"),
        ({"train_trace_weights": [1.0]}, "needs train_trace_dirs"),
        ({"train_trace_dirs": ["A"], "test_trace_dir": "A"}, "tested on the traces it trained"),
        ({"train_trace_dirs": ["bad"]}, r"bad.*line 2"),
    ],
)
def test_training_trace_folders_are_checked_up_front(tmp_path, kwargs, match):
    _folder(tmp_path / "A", {"t": 1.0})
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "t").write_text("0 1\n1 x\n")
    resolve = lambda v: str(tmp_path / v) if isinstance(v, str) else [str(tmp_path / x) for x in v]
    kwargs = {k: resolve(v) if "dir" in k else v for k, v in kwargs.items()}
    with no_compilation(), pytest.raises(ValueError, match=match):
        envs.make("abr", num_chunks=8, **kwargs)


def test_train_py_train_trace_dirs(tmp_path):
    import train as cli

    a, b = _folder(tmp_path / "a", {"t": 1.0}), _folder(tmp_path / "b", {"t": 2.0})
    argv = ["--preset", "abr", "--train-trace-dir", str(a), "--train-trace-dir", str(b)]
    cfg, _ = cli.parse([*argv, "--train-trace-weight", "1", "--train-trace-weight", "3"])
    assert cfg.env_kwargs == {"train_trace_dirs": [str(a), str(b)], "train_trace_weights": [1, 3]}
    cfg, _ = cli.parse(argv)
    assert cfg.env_kwargs == {"train_trace_dirs": [str(a), str(b)]}
    for extra, match in (
        (["--train-trace-weight", "1"], "one --train-trace-weight for each"),
        (["--train-trace-dir", str(tmp_path / "c")], "no such folder"),
    ):
        with pytest.raises(ValueError, match=match):
            cli.parse([*argv, *extra])
    with pytest.raises(ValueError, match="needs --train-trace-dir"):
        cli.parse(["--preset", "abr", "--train-trace-weight", "1"])


def test_trace_folder_changed(tmp_path):
    """Issue 30's case: a trace folder edited, or deleted, then envs.make again in the same
    process (before, the cache keyed on the path returned the old traces both times)."""
    folder = tmp_path / "traces"
    folder.mkdir()
    (folder / "a").write_text("0 1\n1 2\n")
    (folder / "b").write_text("0 3\n1 4\n")

    def bandwidths():
        params = envs.make("abr", trace_dir=folder, num_chunks=8).default_params
        bank = params.train_traces
        return {n: np.asarray(bank.bandwidth_mbps[i, :2]).tolist()
                for i, n in enumerate(params.train_names)}  # fmt: skip

    assert bandwidths() == {"a": [1.0, 2.0], "b": [3.0, 4.0]}
    (folder / "a").write_text("0 5\n1 6\n")
    assert bandwidths() == {"a": [5.0, 6.0], "b": [3.0, 4.0]}
    (folder / "c").write_text("0 7\n1 8\n")
    assert bandwidths() == {"a": [5.0, 6.0], "b": [3.0, 4.0], "c": [7.0, 8.0]}
    shutil.rmtree(folder)
    with pytest.raises(ValueError, match=r"trace_dir '.*traces' does not exist or is not a folder"):
        bandwidths()


def test_relative_test_trace_dir(tmp_path, monkeypatch, capsys):
    """Issue 30's case: a relative --test-trace-dir (before, stored as given, so a resume from
    another working directory tested on that directory's traces). It is stored resolved, and
    each checkpoint records the traces' fingerprint: a resume after they changed is refused,
    naming the folder."""
    import train as cli

    for where, mbps in (("a", 1.0), ("b", 3.0)):
        (tmp_path / where / "traces").mkdir(parents=True)
        (tmp_path / where / "traces" / "t").write_text(f"0 {mbps}\n1 {mbps}\n")
    monkeypatch.chdir(tmp_path / "a")
    argv = ["--preset", "abr", "--env-kwargs", '{"num_chunks": 8}', "--test-trace-dir", "traces"]
    cfg, _ = cli.parse(argv)
    assert cfg.env_kwargs["test_trace_dir"] == str((tmp_path / "a" / "traces").resolve())
    from idb_jax.checkpoint import Checkpointer
    from idb_jax.resume import run_record
    from idb_jax.runs import save_config

    # the run folder of this config at its first checkpoint, as train() writes it
    run_dir = tmp_path / "run"
    save_config(cfg, run_dir / "config.json")
    env = cfg.make_env()
    checkpoints = Checkpointer(run_dir / "checkpoints")
    record = run_record(cfg, env.input_data(env.default_params))
    checkpoints.save(0, {"x": np.zeros(2)}, {"eval_iteration": np.arange(1)}, record)
    checkpoints.close()

    monkeypatch.chdir(tmp_path / "b")  # another working directory, with a traces/ of its own
    resumed, _ = cli.parse(["--resume", str(run_dir)])
    assert resumed.make_env().default_params.test_traces.bandwidth_mbps[0, 0] == 1.0  # a's
    (tmp_path / "a" / "traces" / "t").write_text("0 2\n1 2\n")  # edited since the run began
    assert cli.main(["--resume", str(run_dir)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot resume .*/run: it differs from what its checkpoint of "
        r"iteration 0 recorded in the files of test_trace_dir \(.*/a/traces, sha256 "
        r"[0-9a-f]{12}\.\.\.; now .*/a/traces, sha256 [0-9a-f]{12}\.\.\.\), on which the "
        r"earlier iterations trained or tested\. .* --allow-config-change .*\n",
        capsys.readouterr().err,
    )
