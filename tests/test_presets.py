"""Per-environment presets: one per env, chosen by name in Python and on the command line,
recorded in config.json, overridden by explicit fields, and used by the reproduction scripts."""

import types

import numpy as np
import pytest

import envs
import train as cli
from benchmarks import reproduce_common
from idb_jax import TrainConfig, from_preset, train
from idb_jax.config import PRESETS_NAMES
from idb_jax.presets import PRESETS, preset_fields
from idb_jax.runs import save_config
from tests.conftest import TINY_ENVS

MJX_ENVS = ("walker2d_wind", "walker2d_wind_pomdp", "halfcheetah_tiles", "arm7dof_tracking")


def test_every_env_has_a_preset_named_after_it():
    assert set(PRESETS) == set(envs.registered())
    assert tuple(PRESETS) == PRESETS_NAMES  # the Literal that --preset's choices come from
    for name, preset in PRESETS.items():
        cfg = from_preset(name)
        assert cfg.env == name and cfg.preset == name
        assert preset.description and "\n" not in preset.description
        for field, value in preset.fields.items():
            assert getattr(cfg, field) == value, (name, field)


def test_the_mujoco_presets_are_the_papers_figure_4_setup():
    for name in MJX_ENVS:
        cfg = from_preset(name)
        assert (cfg.algo, cfg.gamma, cfg.gae_lambda, cfg.hidden_sizes) == (
            "trpo", 0.99, 1.0, (128, 64)
        )  # fmt: skip
        assert cfg.trpo_max_kl == 0.01 and cfg.value_learning_rate == 1e-3
        assert cfg.entropy_start == cfg.entropy_end == 0.0 and cfg.normalize_advantages
        ppo = from_preset(name, algo="ppo")  # figure 8
        assert (ppo.learning_rate, ppo.ppo_clip, ppo.ppo_epochs, ppo.ppo_minibatches) == (
            3e-4, 0.2, 10, 32
        )  # fmt: skip


def test_fields_given_with_a_preset_override_it_and_the_name_is_saved(tmp_path):
    cfg = from_preset("abr", entropy_end=1e-4, seed=3)
    assert cfg.entropy_end == 1e-4 and cfg.seed == 3
    assert cfg.entropy_start == preset_fields("abr")["entropy_start"]
    loaded = TrainConfig.load(save_config(cfg, tmp_path / "c.json"))
    assert loaded == cfg and loaded.preset == "abr"


def test_an_unknown_preset_is_an_error_naming_the_presets(capsys):
    for make in (lambda: from_preset("abrr"), lambda: TrainConfig(preset="abrr")):
        with pytest.raises(ValueError, match="abrr.*unknown.*load_balance, load_balance_2"):
            make()
    assert cli.main(["--preset", "abrr", "--save-config", "unused.json"]) == 2
    assert "choose one of" in capsys.readouterr().err


def test_cli_preset_then_flags_in_either_order(tmp_path):
    for argv in (
        ["--preset", "abr", "--entropy-end", "1e-4"],
        ["--entropy-end", "1e-4", "--preset", "abr"],
    ):
        cfg, _ = cli.parse(argv)
        assert cfg == from_preset("abr", entropy_end=1e-4), argv
    file = tmp_path / "c.json"
    assert cli.main(["--preset", "walker2d_wind", "--seed", "2", "--save-config", str(file)]) == 0
    assert TrainConfig.load(file) == from_preset("walker2d_wind", seed=2)
    with pytest.raises(ValueError, match="--preset and --config"):
        cli.parse(["--preset", "abr", "--config", str(file)])


def test_help_lists_the_presets(capsys):
    with pytest.raises(SystemExit):
        cli.parse(["--help"])
    out = capsys.readouterr().out
    for name, preset in PRESETS.items():
        assert name in out and preset.description[:30] in out


def test_the_reproduction_scripts_build_their_configs_from_the_presets():
    args = types.SimpleNamespace(seed=0, seeds=3, iterations=100, eval_every=10)
    for env in ("abr", "load_balance", "load_balance_2"):
        cfg = reproduce_common.baseline_config(env, {}, "meta", args)
        expected = from_preset(
            env, baseline="meta", num_seeds=3, num_iterations=100, eval_every=10,
            num_test_inputs=100,
        )  # fmt: skip
        assert cfg == expected
    args.entropy_start = 1.0  # the scripts' --entropy-start overrides the preset's
    assert reproduce_common.baseline_config("abr", {}, "state", args).entropy_start == 1.0


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PRESETS))
def test_each_preset_trains_without_nan(name):
    """The preset's own hyperparameters, networks included, at short episodes (in the default
    run, test_trainer's training cases start from the discrete envs' presets at small
    shapes)."""
    env_kwargs = TINY_ENVS.get(name, {"episode_length": 8})
    cfg = from_preset(
        name, env_kwargs=env_kwargs, num_iterations=2, eval_every=2, num_inputs=2,
        rollouts_per_input=2, num_test_inputs=2, baseline="meta", inner_sample_steps=8,
    )  # fmt: skip
    result = train(cfg)
    for metric, values in result.metrics.items():
        assert np.all(np.isfinite(values)), metric
    assert np.all(np.isfinite(result.evaluations["test_return"]))
