"""The checks of ``TrainConfig``'s values, by the config's sections: a table of rules for the
fields checked on their own, a function for the checks across fields.

``validate`` runs after the types are checked (``config.conform_fields``), so a rule compares
numbers with numbers. Like ``idb_jax.config``, this module imports nothing else of ``idb_jax``:
the choices of ``algo``, ``baseline`` and ``preset`` are read from the config's annotations.
"""

from __future__ import annotations

import functools
import typing
from typing import Any, Literal

import envs  # the registry only; environments import lazily
from envs.typecheck import IntRange

# The seeds' range (``config.conform_fields`` checks seed and test_seed in it).
SEEDS = IntRange(
    0,
    2**32 - 1,
    "JAX's random keys take 32-bit seeds: any other integer gives the key of one of these, "
    "2**32 that of seed 0",
)


def validate(cfg: Any) -> None:
    """Raise ``ValueError`` naming the field and what it allows; cheap, no JAX work. Expects the
    fields in their declared types (``config.conform_fields``)."""
    _check_what_to_train(cfg)
    _check_rules(cfg, HOW_MUCH)
    _check_policy_update(cfg)
    _check_rules(cfg, PPO_AND_TRPO)
    _check_baselines(cfg)
    _check_rules(cfg, EVALUATION | SPEED)


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


@functools.cache
def choices(cls: type, name: str) -> tuple[str, ...]:
    """The choices of the field ``name`` of ``cls``, annotated ``Literal[...]`` (or ``| None``)."""
    hint = typing.get_type_hints(cls)[name]
    literal = next(h for h in (hint, *typing.get_args(hint)) if typing.get_origin(h) is Literal)
    return typing.get_args(literal)


# A rule: (test, what the message says of the field: "FIELD must ..., got VALUE").
_INTEGER = (lambda v: v >= 1, "must be an integer >= 1")
_POSITIVE = (lambda v: v > 0, "must be > 0")
_FRACTION = (lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]")
_DECAYS = (lambda v: all(0.0 <= d < 1.0 for d in v), "must each be in [0, 1)")
_POSITIVE_OR_NONE = (lambda v: v is None or v > 0, "must be > 0 or None")

# The fields each section checks on their own, by the config's sections (the cross-field
# checks are in the section's function).
WHAT_TO_TRAIN = {
    "physics_threads": (lambda v: v is None or v >= 1, "must be >= 1 (or None: the CPUs)"),
    "num_seeds": _INTEGER,
}
HOW_MUCH = dict.fromkeys(("num_iterations", "num_inputs", "rollouts_per_input"), _INTEGER)
POLICY_UPDATE = {
    "gamma": _FRACTION,
    "gae_lambda": _FRACTION,
    "learning_rate": _POSITIVE,
    "entropy_decay_iterations": _INTEGER,
    "hidden_sizes": (
        lambda v: len(v) >= 1 and all(h >= 1 for h in v),
        "must be non-empty positive sizes",
    ),
    "reward_scale": (lambda v: v is None or v > 0, "must be > 0 (or None for the env's hint)"),
}
PPO_AND_TRPO = {
    "ppo_clip": _POSITIVE,
    "ppo_epochs": _INTEGER,
    "ppo_minibatches": _INTEGER,
    "trpo_max_kl": _POSITIVE,
    "trpo_cg_iterations": _INTEGER,
    "trpo_cg_damping": (lambda v: v >= 0, "must be >= 0"),
    "trpo_fisher_every": _INTEGER,
    "trpo_chunk_steps": (
        lambda v: v is None or v >= 1,
        "must be an integer >= 1 (or None: every step slot in one pass)",
    ),
    "trpo_backtrack_steps": _INTEGER,
    "trpo_backtrack_ratio": (lambda v: 0.0 < v < 1.0, "must be in (0, 1)"),
}
BASELINES_RULES = {
    "value_learning_rate": _POSITIVE,
    "meta_learning_rate": _POSITIVE,
    "inner_learning_rate": _POSITIVE,
    "value_time_frequencies": (lambda v: v >= 0, "must be >= 0"),
    "value_huber_delta": _POSITIVE_OR_NONE,
    "value_epochs": (lambda v: v >= 1, "must be >= 1"),
    "meta_head_strength": _POSITIVE,
    "lstm_size": (lambda v: v >= 1, "must be >= 1"),
    "lstm_future_decays": _DECAYS,
    "future_horizons": (lambda v: all(h >= 1 for h in v), "must each be an integer >= 1"),
    "future_decays": _DECAYS,
    "future_conv_channels": (lambda v: v >= 0, "must be an integer >= 0"),
    "future_conv_dilations": (
        lambda v: len(v) >= 1 and all(d >= 1 for d in v),
        "must be non-empty integers >= 1",
    ),
}
# meta and meta_head only (Algorithm 1's inner loop)
META_RULES = {
    "inner_steps": (lambda v: v >= 1, "must be >= 1"),
    "inner_max_grad_norm": _POSITIVE_OR_NONE,
    "inner_sample_steps": (lambda v: v is None or v >= 1, "must be >= 1 or None"),
}
EVALUATION = dict.fromkeys(("num_test_inputs", "eval_every"), _INTEGER)
SPEED = {"unroll": _INTEGER}


def _check_rules(cfg: Any, rules: dict[str, tuple[Any, str]]) -> None:
    for name, (ok, allowed) in rules.items():
        value = getattr(cfg, name)
        _check(ok(value), f"{name} {allowed}, got {value!r}")


def _check_what_to_train(cfg: Any) -> None:
    """The env (and how a MuJoCo one is stepped), the preset, algo, baseline and the seeds."""
    _check(
        cfg.env in envs.registered(),
        f"env={cfg.env!r} is not registered; choose one of: {', '.join(envs.registered())}",
    )
    if not envs.has_physics(cfg.env):
        _check(
            cfg.physics == "auto" and cfg.physics_threads is None,
            f"physics={cfg.physics!r} and physics_threads={cfg.physics_threads!r} choose how a "
            f"MuJoCo env is stepped; {cfg.env} has one simulator: leave them at auto and None",
        )
    for name in envs.PHYSICS_OPTIONS:
        given = cfg.env_kwargs.get(name)
        ours = getattr(cfg, name)
        _check(
            given is None or ours in (given, "auto", None),
            f"env_kwargs gives {name}={given!r} but the config's {name} is {ours!r}; give it once",
        )
    presets = choices(type(cfg), "preset")
    _check(
        cfg.preset is None or cfg.preset in presets,
        f"preset={cfg.preset!r} is unknown; choose one of: {', '.join(presets)}",
    )
    # A preset is named after its env. The field only records where the values came from
    # (from_preset sets them): a config that names a preset must at least train its env.
    if cfg.preset is not None and cfg.env != cfg.preset:
        own = f" or use preset {cfg.env!r}" if cfg.env in presets else ""
        raise ValueError(
            f"preset={cfg.preset!r} is the settings of env {cfg.preset!r}, but env={cfg.env!r}: "
            f"the preset field only records where a config's values came from and sets none of "
            f"them. Start from the preset with idb_jax.from_preset({cfg.preset!r}, ...) or "
            f"train.py --preset {cfg.preset} (and keep its env), or, to train {cfg.env}, drop "
            f"the preset{own}"
        )
    for name in ("algo", "baseline"):
        value, allowed = getattr(cfg, name), choices(type(cfg), name)
        _check(
            value in allowed, f"{name}={value!r} is unknown; choose one of: {', '.join(allowed)}"
        )
    _check_rules(cfg, WHAT_TO_TRAIN)
    last_seed = cfg.seed + cfg.num_seeds - 1
    _check(
        last_seed <= SEEDS.high,
        f"seed={cfg.seed} with num_seeds={cfg.num_seeds} trains seeds up to {last_seed}, but a "
        f"seed is at most {SEEDS.high} ({SEEDS.why}); lower seed or num_seeds",
    )


def _check_policy_update(cfg: Any) -> None:
    _check_rules(cfg, POLICY_UPDATE)
    _check(cfg.entropy_start >= 0 and cfg.entropy_end >= 0, "entropy weights must be >= 0")
    _check(
        cfg.max_grad_norm is None or cfg.max_grad_norm > 0,
        f"max_grad_norm must be > 0 or None (no clipping), got {cfg.max_grad_norm}: 0 would "
        f"freeze the policy and a negative norm flip the gradient",
    )
    _check(
        cfg.policy_network != "pensieve" or cfg.env == "abr",
        f"policy_network='pensieve' is Pensieve's ABR network and reads abr's observation "
        f"layout; env={cfg.env!r} takes policy_network='mlp'",
    )


def _check_baselines(cfg: Any) -> None:
    """Every baseline's fields, and what the chosen baseline needs of the batch."""
    _check_rules(cfg, BASELINES_RULES)
    k = cfg.rollouts_per_input
    if cfg.baseline in ("group", "group_residual"):
        _check(
            k >= 2,
            f"baseline={cfg.baseline!r} needs rollouts_per_input >= 2 (the other rollouts of the "
            f"same input), got {k}",
        )
    if cfg.baseline in ("meta", "meta_head"):
        _check(
            k >= 2 and k % 2 == 0,
            f"baseline={cfg.baseline!r} adapts on one half of the k rollouts of an input and "
            f"predicts the other (Algorithm 1), so rollouts_per_input must be even and >= 2, "
            f"got {k}",
        )
        _check_rules(cfg, META_RULES)
    if cfg.baseline == "multi":
        _check(
            cfg.num_value_networks >= 1,
            f"baseline='multi' needs num_value_networks >= 1, got {cfg.num_value_networks}",
        )
        _check(
            cfg.num_inputs <= cfg.num_value_networks,
            f"baseline='multi' draws num_inputs={cfg.num_inputs} distinct sequences per "
            f"iteration from num_value_networks={cfg.num_value_networks}; need num_inputs <= "
            f"num_value_networks",
        )
    _check(
        cfg.baseline != "future"
        or bool(cfg.future_horizons or cfg.future_decays or cfg.future_conv_channels),
        "baseline='future' with no future_horizons, future_decays nor future_conv_channels "
        "reads nothing of the future inputs: that is the state baseline",
    )
