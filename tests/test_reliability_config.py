"""Rows of docs/RELIABILITY.md (``test_reliability`` has the table): every config field and
env parameter refuses a value of another type or out of range, old config files load as what
they ran, the choices are the registries', and an env with nothing to learn (one action, an
offered load out of range) is refused, all before any work."""

import ast
import json
import math
import re
import typing

import pytest

import envs
import train as cli
from idb_jax import TrainConfig, Trainer, train
from idb_jax.config import field_types
from tests.conftest import TINY_ENVS, no_compilation, tiny_config
from tests.reliability_helpers import ROOT, one_line, write


def test_config_seed_not_a_number(tmp_path, capsys):
    """A config file's bad value fails in one line, before the run folder is created."""
    file = write(tmp_path / "c.json", json.dumps({"env": "grid_world_1d", "seed": "abc"}))
    with no_compilation():
        assert cli.main(["--config", str(file), "--runs-root", str(tmp_path / "runs")]) == 2
    assert re.fullmatch(
        r"train.py: error: config file .*c.json: seed must be an integer, got 'abc' \(str\)",
        one_line(capsys.readouterr().err),
    )
    assert not (tmp_path / "runs").exists()


def _wrong_values(hint) -> list:
    """Values of the wrong type for an annotation: always an object(); True where an integer
    is allowed (bool is an int in Python), the string "1" for a number, and inf, nan and
    1e39 (float32's inf) where a float is."""
    options = typing.get_args(hint) or (hint,)
    wrong = [object()]
    if int in options or float in options:
        wrong += [True, "1"]
    if float in options:
        wrong += [math.inf, math.nan, 1e39]
    return wrong


def test_every_field_type_checked():
    """Every TrainConfig field, read from the dataclass (a field added later is covered),
    refuses values of another type, in one line naming it, before any work."""
    assert len(field_types()) >= 40
    for name, hint in field_types().items():
        for value in _wrong_values(hint):
            with no_compilation(), pytest.raises(ValueError) as raised:
                TrainConfig(**{name: value})
            assert re.fullmatch(rf"{name} must be .*, got .*", str(raised.value)), str(raised.value)
    defaults = TrainConfig()
    assert TrainConfig.from_dict(json.loads(json.dumps(defaults.to_dict()))) == defaults


def test_every_int_field_range_checked(tmp_path, capsys):
    """Every integer field of TrainConfig (read from the dataclass: a field added later is
    covered) refuses a value past int32, the seeds one past 2**32 - 1 or below 0, naming the
    field, the bound and the value; in a config file or a flag, train.py exits 2 before it
    creates a run folder (before, num_iterations=2**31 overflowed after config.json,
    heuristics.json and checkpoint 0 were written)."""
    ints = [n for n, h in field_types().items() if int in (typing.get_args(h) or (h,))]
    ints += [n for n, h in field_types().items() if typing.get_args(h) == (int, ...)]
    assert len(ints) >= 20 and "hidden_sizes" in ints
    seeds = {"seed", "test_seed"}
    tuples = {n for n, h in field_types().items() if typing.get_args(h) == (int, ...)}
    for name in ints:
        too_big = 2**32 if name in seeds else 2**31
        value = (16, too_big) if name == "hidden_sizes" else too_big
        value = (too_big,) if name in tuples and name != "hidden_sizes" else value
        with no_compilation(), pytest.raises(ValueError) as raised:
            TrainConfig(**{name: value})
        bound = 2**32 - 1 if name in seeds else 2**31 - 1
        assert re.fullmatch(
            rf"{name} must be (integers of )?at most {bound} \(.*\), got {re.escape(repr(value))}",
            str(raised.value),
        ), str(raised.value)
        try:  # the bound itself is allowed (another check may still refuse it)
            TrainConfig(
                **{
                    name: (16, bound)
                    if name == "hidden_sizes"
                    else (bound,)
                    if name in tuples
                    else bound
                }
            )
        except ValueError as e:
            assert "at most" not in str(e), str(e)
    for name in seeds:
        with pytest.raises(ValueError, match=rf"^{name} must be at least 0 \(JAX's random keys"):
            TrainConfig(**{name: -1})
    runs = tmp_path / "runs"
    file = write(tmp_path / "c.json", json.dumps({"env": "grid_world_1d", "seed": 10**20}))
    with no_compilation():
        assert cli.main(["--config", str(file), "--runs-root", str(runs)]) == 2
    assert re.fullmatch(
        r"train.py: error: config file .*c.json: seed must be at most 4294967295 .*",
        one_line(capsys.readouterr().err),
    )
    flags = ["--env", "grid_world_1d", "--num-iterations", str(2**31), "--runs-root", str(runs)]
    with no_compilation():
        assert cli.main(flags) == 2  # one train.py: error line, as every error of the parser
    assert "num_iterations must be at most 2147483647" in " ".join(capsys.readouterr().err.split())
    assert not runs.exists()


def test_a_config_file_from_before_meta_head_loads_as_what_it_ran():
    """Before 2026-12-18 ``meta`` had a ``meta_step_head`` switch, on by default: such a file
    is today's ``meta_head``; with the switch off it is ``meta``, Algorithm 1."""
    old = TrainConfig(baseline="meta").to_dict()
    assert TrainConfig.from_dict({**old, "meta_step_head": True}).baseline == "meta_head"
    assert TrainConfig.from_dict({**old, "meta_step_head": False}).baseline == "meta"
    state = TrainConfig(baseline="state").to_dict()
    assert TrainConfig.from_dict({**state, "meta_step_head": True}).baseline == "state"


def test_config_choices_are_the_registries():
    """TrainConfig's ``Literal`` choices of algo and baseline (which the command line offers and
    the messages list) are the registries' keys, in their order, so the two cannot drift; and
    the config (config.py and its checks, config_checks.py), like every env module, imports no
    other module of idb_jax."""
    from idb_jax.algos import REGISTRY as ALGOS
    from idb_jax.baselines import REGISTRY as BASELINES

    assert typing.get_args(field_types()["algo"]) == tuple(ALGOS)
    assert typing.get_args(field_types()["baseline"]) == tuple(BASELINES)
    config = [ROOT / "idb_jax" / "config.py", ROOT / "idb_jax" / "config_checks.py"]
    for file in [*config, *sorted((ROOT / "envs").rglob("*.py"))]:
        for node in ast.walk(ast.parse(file.read_text())):
            modules = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                modules = [node.module or ""]
            others = [m for m in modules if m != "idb_jax.config_checks"]
            assert not any(m.split(".")[0] == "idb_jax" for m in others), (file, modules)


def test_every_env_parameter_type_checked():
    """Every parameter of every registered environment's ``make_params`` (read from its
    annotations) refuses values of another type, before the environment is built."""
    checked = 0
    for name in envs.registered():
        env_cls = envs.make(name).__class__
        hints = typing.get_type_hints(env_cls.make_params)
        hints.pop("return", None)
        for param, hint in hints.items():
            for value in _wrong_values(hint):
                with no_compilation(), pytest.raises(ValueError) as raised:
                    envs.make(name, **{param: value})
                assert re.fullmatch(rf"{name} parameter {param} must be .*", str(raised.value))
                checked += 1
    assert checked >= 100


TINY_FLAGS = [  # a run that is short if it starts at all
    "--num-iterations", "2", "--eval-every", "2", "--num-inputs", "2",
    "--rollouts-per-input", "2", "--num-test-inputs", "4", "--hidden-sizes", "16", "8",
    "--progress", "none",
]  # fmt: skip


def test_one_action_env(tmp_path, capsys):
    """load_balance with num_servers=1 has one action (before: it trained, and after 5
    iterations warned "policy collapsed ..., lower the learning rate"): refused before any
    work, from train.py (exit 2, no run folder) and from train() (the training chunk never
    traced); the env itself still runs."""
    kwargs = {"num_jobs": 24, "num_servers": 1}
    envs.make("load_balance", **kwargs)  # (its first jnp.asarray compiles a conversion)
    runs = tmp_path / "runs"
    flags = ["--env", "load_balance", "--env-kwargs", json.dumps(kwargs), "--runs-root", str(runs)]
    with no_compilation():
        assert cli.main([*flags, *TINY_FLAGS]) == 2
    assert re.fullmatch(
        r"train.py: error: load_balance with env_kwargs \{'num_jobs': 24, 'num_servers': 1\} "
        r"has a single action, so every policy is the same policy and there is nothing to learn "
        r"\(its policy gradient is exactly 0\); give it at least 2 actions in env_kwargs "
        r"\(load_balance: num_servers >= 2\)\. The env itself runs with one \(envs.make, its "
        r"heuristics\)",
        one_line(capsys.readouterr().err),
    )
    assert not runs.exists()
    cfg = tiny_config("load_balance", env_kwargs=kwargs)
    trainer = Trainer(cfg)
    with pytest.raises(ValueError, match=r"has a single action"):
        train(cfg, trainer=trainer, run_dir=tmp_path / "r")
    assert trainer.traces == 0 and not (tmp_path / "r").exists()


def test_load_out_of_range(tmp_path, capsys):
    """mean_interarrival=1e-30 (an offered load of 1.5e32: before, training diverged at
    iteration 1 with a hint to lower the learning rates) is refused before any work, naming
    the load, the parameters it comes from and the allowed range; so is an absurdly low load;
    a reward_scale given is used as given."""
    runs = tmp_path / "runs"
    for interarrival, load in ((1e-30, "1.5e\\+32"), (1e30, "1.5e-28")):
        kwargs = {"num_jobs": 24, "mean_interarrival": interarrival}
        envs.make("load_balance_2", **kwargs)  # (its first jnp.asarray compiles a conversion)
        flags = ["--env", "load_balance_2", "--env-kwargs", json.dumps(kwargs)]
        with no_compilation():
            assert cli.main([*flags, "--runs-root", str(runs), *TINY_FLAGS]) == 2
        assert re.fullmatch(
            rf"train.py: error: load_balance_2: reward_scale=None divides the rewards by the "
            rf"env's hint of a step's reward \(2e[-+]30\), but the offered load is {load} \(mean "
            rf"job size 300 / mean_interarrival 1e[-+]30 / sum\(service_rates\) 2\), where a "
            rf"step's reward is about {load} times the hint; the load must be from 1e-06 to "
            rf"1e\+06 \(mean_interarrival from 0.00015 to 1.5e\+08 here, 150 for a load of 1\)\. "
            rf"Change env_kwargs, or set reward_scale \(the size of a step's reward times the "
            rf"horizon 1 / \(1 - gamma\)\), which is used as given",
            one_line(capsys.readouterr().err),
        )
    assert not runs.exists()
    kwargs = {**TINY_ENVS["load_balance_2"], "mean_interarrival": 1e-30}
    cfg = tiny_config(env_kwargs=kwargs)
    trainer = Trainer(cfg)
    with pytest.raises(ValueError, match=r"the offered load is 1.5e\+32"):
        train(cfg, trainer=trainer)
    assert trainer.traces == 0
    from idb_jax.trainer import check_trainable

    check_trainable(cfg.replace(reward_scale=1e3), trainer.env, trainer.env_params)
