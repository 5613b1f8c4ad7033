"""Per-environment hyperparameters: ``from_preset("abr")``, ``train.py --preset abr``.

A preset sets ``env`` and the fields that environment trains best with; every other field
keeps ``TrainConfig``'s default, fields given alongside override the preset's, and the config
records the preset's name (``TrainConfig.preset``). The reproduction scripts build their
configs from here, so each setting lives in one place. Where each preset's values come from:
docs/CONFIG.md, "Presets".
"""

from __future__ import annotations

from typing import Any, NamedTuple

from idb_jax.config import PRESETS_NAMES, TrainConfig


class Preset(NamedTuple):
    description: str  # one line, shown by ``train.py --help``
    fields: dict[str, Any]  # TrainConfig fields, ``env`` among them


_MUJOCO = {
    "algo": "trpo",
    "gamma": 0.99,
    "gae_lambda": 1.0,
    "hidden_sizes": (128, 64),
    "value_learning_rate": 1e-3,
    "trpo_max_kl": 0.01,
    "learning_rate": 3e-4,
    "ppo_clip": 0.2,
    "ppo_epochs": 10,
    "ppo_minibatches": 32,
    "entropy_start": 0.0,
    "entropy_end": 0.0,
    "normalize_advantages": True,
}

PRESETS: dict[str, Preset] = {
    "load_balance": Preset("10 servers, the paper's A2C (figure 5 left)", {"env": "load_balance"}),
    "load_balance_2": Preset("2 servers, the paper's A2C (figure 2b)", {"env": "load_balance_2"}),
    "grid_world_1d": Preset("the paper's A2C (appendix A's example)", {"env": "grid_world_1d"}),
    "abr": Preset(
        "video streaming: A2C, entropy 0.01 -> 0.001 over 1,500 iterations, greedy test",
        {
            "env": "abr",
            "entropy_start": 0.01,
            "entropy_end": 1e-3,
            "entropy_decay_iterations": 1500,
            "eval_mode": "greedy",
        },
    ),
    "walker2d_wind": Preset(
        "TRPO as in figure 4 (--algo ppo: figure 8)", {"env": "walker2d_wind", **_MUJOCO}
    ),
    "walker2d_wind_pomdp": Preset(
        "TRPO as in figure 4 (appendix H's POMDP walker)", {"env": "walker2d_wind_pomdp", **_MUJOCO}
    ),
    "halfcheetah_tiles": Preset(
        "TRPO as in figure 4 (--algo ppo: figure 8)", {"env": "halfcheetah_tiles", **_MUJOCO}
    ),
    "arm7dof_tracking": Preset(
        "TRPO as in figure 4 (--algo ppo: figure 8)", {"env": "arm7dof_tracking", **_MUJOCO}
    ),
}
assert tuple(PRESETS) == PRESETS_NAMES, "config.Preset must list the presets, in this order"


def preset_fields(name: str) -> dict[str, Any]:
    """The fields preset ``name`` sets (``env`` among them), or a ValueError naming the choices."""
    if name not in PRESETS:
        raise ValueError(f"preset {name!r} is unknown; choose one of: {', '.join(PRESETS)}")
    return dict(PRESETS[name].fields)


def from_preset(name: str, **overrides: Any) -> TrainConfig:
    """``TrainConfig`` with preset ``name``'s fields, then ``overrides`` on top."""
    return TrainConfig(**{**preset_fields(name), "preset": name, **overrides})
