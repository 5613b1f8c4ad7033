"""Sweeps inside one program: every combination of some hyperparameters' values, each with
``num_seeds`` seeds, trained as the members of one vmapped program.

Only the fields in ``SWEEPABLE`` may vary this way: every use of them is arithmetic on a traced
value, so all members share one compiled program. ``make_sweep`` lays the members out (their
settings, the per-member values and training keys); ``Trainer.with_swept`` builds a member's
algorithm and baseline from its traced values (``with_values``).
"""

from __future__ import annotations

import copy
import itertools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from idb_jax.config import TrainConfig
from idb_jax.keys import seed_keys

# Fields a sweep may vary inside one program: every use of them is arithmetic on the traced
# value (optimizer step sizes, schedule ends, clip ranges), so no shape or Python branch
# depends on them.
SWEEPABLE = (
    "learning_rate",
    "value_learning_rate",
    "meta_learning_rate",
    "inner_learning_rate",
    "entropy_start",
    "entropy_end",
    "ppo_clip",
    "trpo_max_kl",
    "trpo_cg_damping",
)


class Sweep(NamedTuple):
    """The members of one program: every combination of the swept values, ``num_seeds``
    seeds each. Member ``m`` runs ``settings[m // num_seeds]`` with seed
    ``cfg.seed + m % num_seeds``."""

    settings: list[dict[str, float]]
    values: dict[str, np.ndarray]  # field -> [members], float32
    keys: jax.Array  # [members] training keys

    @property
    def size(self) -> int:
        return int(self.keys.shape[0])


def check_sweep(cfg: TrainConfig, sweep: dict[str, Any] | None) -> dict[str, list[float]]:
    """Validate a sweep ``{field: [values]}`` on the host, each value through
    ``TrainConfig``'s own checks; returns it with float values."""
    out = {}
    for name, values in dict(sweep or {}).items():
        if name not in SWEEPABLE:
            raise ValueError(
                f"cannot sweep {name!r} inside one program; sweepable fields: "
                f"{', '.join(SWEEPABLE)} (run other fields as separate runs)"
            )
        if len(values) < 1:
            raise ValueError(f"sweep over {name} needs at least one value")
        out[name] = [float(v) for v in values]
        for v in out[name]:
            cfg.replace(**{name: v})  # raises naming the field and what it allows
    return out


def make_sweep(cfg: TrainConfig, sweep: dict[str, list[float]] | None = None) -> Sweep:
    """Lay out the members of a sweep (``check_sweep``'s, or a run folder's): settings in
    ``itertools.product`` order."""
    sweep = sweep or {}
    names = list(sweep)
    settings = [
        dict(zip(names, combo, strict=True)) for combo in itertools.product(*sweep.values())
    ]
    seeds = cfg.num_seeds
    values = {n: np.repeat([st[n] for st in settings], seeds).astype(np.float32) for n in names}
    keys = jnp.concatenate([seed_keys(cfg)] * len(settings))
    return Sweep(settings, values, keys)


def with_values(cfg: TrainConfig, values: dict[str, jax.Array]) -> TrainConfig:
    """``cfg`` with swept fields holding traced values (validated in ``make_sweep``)."""
    out = copy.copy(cfg)
    for name, value in values.items():
        object.__setattr__(out, name, value)
    return out


__all__ = ["SWEEPABLE", "Sweep", "check_sweep", "make_sweep", "seed_keys", "with_values"]
