"""The MJX benchmark scripts: the JAX stand-ins Brax's PPO needs, the timing from progress
calls, the configurations they build, and (slow) one tiny end-to-end reproduction run."""

from __future__ import annotations

import json
import shlex

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train as train_cli
from benchmarks import mjx_throughput, reproduce_mujoco


@pytest.fixture
def patched_jax():
    """``patch_jax_for_brax`` applied, and undone afterwards."""
    names = mjx_throughput.patch_jax_for_brax()
    yield names
    for name in names:
        delattr(jax, name)


def test_device_put_replicated_stacks_one_copy_per_device():
    devices = jax.local_devices()[:1]
    value = {"a": jnp.arange(3.0), "b": 2.0, "c": np.int32(7)}
    out = mjx_throughput.device_put_replicated(value, devices)
    assert out["a"].shape == (1, 3) and out["b"].shape == (1,) and out["c"].shape == (1,)
    np.testing.assert_array_equal(out["a"][0], np.arange(3.0))
    assert out["c"].dtype == jnp.int32
    assert out["a"].sharding.mesh.axis_names == (mjx_throughput.BRAX_PMAP_AXIS,)
    with pytest.raises(ValueError):
        mjx_throughput.device_put_replicated(value, [])


def test_replicated_arrays_keep_their_sharding_through_pmap():
    # Brax feeds its training state to a pmap over axis "i" and feeds the result back: the same
    # sharding on the way in and out means one compile, not two.
    x = mjx_throughput.device_put_replicated(jnp.ones(4), jax.local_devices()[:1])
    y = jax.pmap(lambda v: v + 1, axis_name=mjx_throughput.BRAX_PMAP_AXIS)(x)
    assert y.sharding == x.sharding
    np.testing.assert_array_equal(y, 2 * np.ones((1, 4)))


def test_device_put_sharded_stacks_the_shards():
    devices = jax.local_devices()[:1]
    out = mjx_throughput.device_put_sharded([{"w": jnp.arange(2)}], devices)
    np.testing.assert_array_equal(out["w"], [[0, 1]])
    with pytest.raises(ValueError):
        mjx_throughput.device_put_sharded([{"w": 1}, {"w": 2}], devices)


def test_patch_defines_what_is_missing_and_brax_pmap_helpers_work(patched_jax):
    assert mjx_throughput._has(jax, "device_put_replicated")
    assert mjx_throughput.patch_jax_for_brax() == []  # idempotent
    brax_pmap = pytest.importorskip("brax.training.pmap")
    out = brax_pmap.bcast_local_devices({"p": jnp.zeros((2, 3))}, 1)
    assert out["p"].shape == (1, 2, 3)


def test_rate_after_first_leaves_out_the_compile_interval():
    calls = [
        {"time": 10.0, "steps": 100.0},  # after compile + first chunk
        {"time": 12.0, "steps": 300.0},
        {"time": 13.0, "steps": 400.0},
    ]
    rate = mjx_throughput.rate_after_first(calls)
    assert rate["steps_per_s"] == pytest.approx(300.0 / 3.0)
    assert rate["interval_steps_per_s"] == pytest.approx([100.0, 100.0])
    assert np.isnan(mjx_throughput.rate_after_first(calls[:1])["steps_per_s"])
    assert mjx_throughput._steady([100.0, 140.0]) and not mjx_throughput._steady([100.0, 160.0])


def test_throughput_configs_match_the_parallel_envs():
    args = mjx_throughput.parse_args(["--num-envs", "64", "--rollouts-per-input", "4"])
    cfg = mjx_throughput.ours_config("meta", args)
    assert cfg.algo == "ppo" and cfg.env == "walker2d_wind" and cfg.baseline == "meta"
    assert cfg.num_inputs * cfg.rollouts_per_input == 64
    assert cfg.env_kwargs == {"episode_length": 1000}
    assert cfg.ppo_epochs == args.brax_updates_per_batch
    assert cfg.ppo_minibatches == args.brax_num_minibatches
    open_ = mjx_throughput.ours_config("state", mjx_throughput.parse_args(["--no-termination"]))
    assert open_.env_kwargs["healthy_z_range"] == mjx_throughput.WIDE_OPEN
    quick = mjx_throughput.parse_args(["--quick", "--episode-length", "12"])
    assert quick.num_envs == 8 and quick.episode_length == 12  # --quick keeps given options
    assert (quick.brax_batch_size * quick.brax_num_minibatches) % quick.num_envs == 0
    with pytest.raises(SystemExit):
        mjx_throughput.parse_args(["--num-envs", "10", "--rollouts-per-input", "4"])


@pytest.mark.parametrize("algo", ["trpo", "ppo"])
def test_mujoco_config_has_the_papers_hyperparameters(algo):
    args = reproduce_mujoco.parse_args(["--algo", algo])
    for baseline in reproduce_mujoco.BASELINES:
        cfg = reproduce_mujoco.mujoco_config(baseline, args)
        assert (cfg.algo, cfg.env, cfg.baseline, cfg.num_seeds) == (
            algo,
            "walker2d_wind",
            baseline,
            3,
        )
        assert cfg.gamma == 0.99 and cfg.gae_lambda == 1.0
        assert cfg.hidden_sizes == (128, 64)
        assert cfg.value_learning_rate == 1e-3 and cfg.trpo_max_kl == 0.01
        assert cfg.entropy_start == cfg.entropy_end == 0.0
        assert cfg.num_test_inputs == 100 and cfg.env_kwargs == {}
    quick = reproduce_mujoco.parse_args(["--quick", "--env", "arm7dof_tracking"])
    cfg = reproduce_mujoco.mujoco_config("meta", quick)
    assert cfg.env_kwargs == {"episode_length": 30} and cfg.env == "arm7dof_tracking"


@pytest.mark.parametrize("algo", ["trpo", "ppo"])
def test_printed_train_args_give_train_py_the_same_config(algo, capsys):
    argv = ["--algo", algo, "--num-inputs", "8", "--hidden", "32", "16", "--unroll", "2"]
    reproduce_mujoco.main([*argv, "--print-train-args"])
    flags = shlex.split(capsys.readouterr().out)
    cfg, _ = train_cli.parse([*flags, "--preset", "walker2d_wind", "--baseline", "meta"])
    expected = reproduce_mujoco.mujoco_config("meta", reproduce_mujoco.parse_args(argv))
    differ = set(cfg.differences(expected)) - set(reproduce_mujoco.PER_RUN_FIELDS)
    assert not differ, differ
    assert cfg.normalize_advantages and cfg.hidden_sizes == (32, 16) and cfg.num_inputs == 8


def test_earlier_results_are_extended_only_with_the_same_settings(tmp_path):
    args = reproduce_mujoco.parse_args(["--quick"])
    settings = reproduce_mujoco.settings_of(args)
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"settings": settings, "baselines": {"meta": {"x": 1}}}))
    assert reproduce_mujoco.load_previous(path, settings, fresh=False) == {"meta": {"x": 1}}
    assert reproduce_mujoco.load_previous(path, settings, fresh=True) == {}
    other = reproduce_mujoco.settings_of(reproduce_mujoco.parse_args(["--quick", "--seeds", "4"]))
    assert reproduce_mujoco.load_previous(path, other, fresh=False) == {}
    assert list(reproduce_mujoco.ordered({"meta": 1, "state": 2, "group": 3})) == [
        "state",
        "group",
        "meta",
    ]


@pytest.mark.manual
def test_reproduce_mujoco_quick_writes_curves_for_three_seeds(tmp_path):
    argv = ["--quick", "--baselines", "state", "--episode-length", "10", "--out", str(tmp_path)]
    argv += ["--algo", "trpo", "--iterations", "2", "--eval-every", "1"]
    results = reproduce_mujoco.main(argv)
    record = results["baselines"]["state"]
    assert record["iteration"] == [0, 1, 2] and record["traces"] == 1
    per_seed = np.asarray(record["test_return_per_seed"])
    assert per_seed.shape == (3, 3) and np.all(np.isfinite(per_seed))
    assert np.asarray(record["final_test_return_per_input"]).shape == (3, 4)
    assert record["env_steps"] == [0, 40, 80]  # 2 inputs x 2 rollouts x 10 steps
    valid = np.asarray(record["valid_env_steps_per_seed"])
    assert valid.shape == (3, 3) and np.all(valid[:, -1] <= 80) and np.all(valid[:, -1] > 0)
    assert (tmp_path / "mujoco_trpo_walker2d_wind.png").stat().st_size > 0
    saved = json.loads((tmp_path / "mujoco_trpo_walker2d_wind.json").read_text())
    assert saved["baselines"]["state"]["final_mean"] == pytest.approx(record["final_mean"])


@pytest.mark.manual
def test_brax_ppo_runs_with_the_stand_ins_and_is_timed_after_its_compile():
    pytest.importorskip("brax.training.agents.ppo.train")
    out = mjx_throughput.main(["--quick", "--skip-ours", "--episode-length", "20"])
    brax = out["brax"]
    assert "error" not in brax, brax.get("error")
    assert brax["steps_per_s"] > 0 and len(brax["interval_steps_per_s"]) == 2
    assert brax["config"]["env_steps_per_training_step"] == 80  # 8 x 2 sequences of 5 steps
    assert mjx_throughput._has(jax, "device_put_replicated")
