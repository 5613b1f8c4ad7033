"""Input-driven environments in pure JAX (the interface: ``envs.base.InputDrivenEnv``).

>>> import jax, envs
>>> env = envs.make("load_balance")
>>> params = env.default_params
>>> z = env.sample_inputs(jax.random.key(0), params)
>>> obs, state = env.reset(jax.random.key(1), params, z)
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import typing
from typing import Any

import numpy as np

from envs.base import InputDrivenEnv
from envs.typecheck import FLOAT32_MAX, check_all

# name -> (module, class, default overrides). Modules import lazily, so that `import envs`
# stays cheap and the MJX environments load MuJoCo only when asked for.
_REGISTRY: dict[str, tuple[str, str, dict[str, Any]]] = {
    "grid_world_1d": ("envs.grid_world", "GridWorld1D", {}),
    "load_balance": ("envs.load_balance", "LoadBalance", {}),
    "load_balance_2": (
        "envs.load_balance",
        "LoadBalance",
        {"num_servers": 2, "service_rates": (1.0, 1.0), "mean_interarrival": 300.0 / 1.8},
    ),
    "abr": ("envs.abr", "ABR", {}),
    "walker2d_wind": ("envs.mjx.walker2d_wind", "Walker2dWind", {}),
    "walker2d_wind_pomdp": ("envs.mjx.walker2d_wind", "Walker2dWind", {"observe_wind": False}),
    "halfcheetah_tiles": ("envs.mjx.halfcheetah_tiles", "HalfCheetahTiles", {}),
    "arm7dof_tracking": ("envs.mjx.arm7dof_tracking", "Arm7DofTracking", {}),
}


def _available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # a parent package (envs.mjx) is absent
        return False


def registered() -> list[str]:
    """Names ``make`` accepts whose module is present in this installation."""
    return [n for n, (mod, _, _) in _REGISTRY.items() if _available(mod)]


PHYSICS_OPTIONS = ("physics", "physics_threads")
"""``make``'s options of the MuJoCo environments, which choose how the model is stepped
(``envs.mjx.physics``) rather than what it is."""


def has_physics(name: str) -> bool:
    """Whether ``name`` is a MuJoCo environment, whose ``make`` takes ``PHYSICS_OPTIONS``
    (``physics="auto" | "c" | "mjx"``, ``physics_threads``); imports nothing."""
    return name in _REGISTRY and _REGISTRY[name][0].startswith("envs.mjx.")


def reward_description(name: str) -> str:
    """What an episode's total reward of env ``name`` measures, with its unit (its class's
    ``reward_description``: the caption of result tables, the label of reward axes). Imports
    the env's module; builds nothing."""
    if name not in registered():
        raise ValueError(f"unknown env {name!r}; registered envs: {', '.join(registered())}")
    module, cls, _ = _REGISTRY[name]
    return getattr(importlib.import_module(module), cls).reward_description


def make(name: str, **overrides: Any) -> InputDrivenEnv:
    """Build a registered environment; keyword overrides replace default parameters.

    Each override is checked against its annotation in the class's ``make_params``
    (``envs.typecheck``: an int size refuses ``True``, a float must be finite in float32, ...)
    before the environment checks its values, and the built parameters' arrays must all be
    finite (float32): a parameter that overflows is an error here, not a NaN in training.

    The MuJoCo environments (``has_physics``) also take ``physics`` (``"auto"``, the default:
    MuJoCo's C engine when JAX computes on the CPU, MJX otherwise; ``"c"``; ``"mjx"``) and
    ``physics_threads`` (host threads of ``"c"``; default: the CPUs)."""
    if name not in registered():
        raise ValueError(f"unknown env {name!r}; registered envs: {', '.join(registered())}")
    module, cls, defaults = _REGISTRY[name]
    options = {k: overrides.pop(k) for k in PHYSICS_OPTIONS if k in overrides}
    if options and not has_physics(name):
        mujoco_envs = ", ".join(n for n in registered() if has_physics(n))
        raise ValueError(
            f"{name} has no physics backend to choose: {' and '.join(options)} apply to the "
            f"MuJoCo envs ({mujoco_envs})"
        )
    env_cls = getattr(importlib.import_module(module), cls)
    allowed = [
        p.name
        for p in inspect.signature(env_cls.make_params).parameters.values()
        if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    ]
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise ValueError(
            f"{name} has no parameter {', '.join(map(repr, unknown))}; its parameters are: "
            f"{', '.join(allowed)}"
        )
    hints = typing.get_type_hints(env_cls.make_params)
    values = check_all(f"{name} parameter ", hints, {**defaults, **overrides})
    env = env_cls(**options, **values)
    env.name = name
    _check_finite_params(name, env.default_params)
    return env


def _check_finite_params(name: str, params: Any) -> None:
    import jax  # envs.base imports it already

    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        value = np.asarray(leaf)  # on the host: no compiled work
        if np.issubdtype(value.dtype, np.inexact) and not np.all(np.isfinite(value)):
            raise ValueError(
                f"{name} parameter {jax.tree_util.keystr(path).lstrip('.')} holds "
                f"{value.tolist() if value.size <= 8 else 'non-finite values'} in float32: "
                f"parameters must be finite and fit float32 (|x| <= {FLOAT32_MAX:.4g})"
            )


__all__ = [
    "PHYSICS_OPTIONS",
    "InputDrivenEnv",
    "has_physics",
    "make",
    "registered",
    "reward_description",
]
