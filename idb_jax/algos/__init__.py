"""Policy-update algorithms behind one interface (``base.Algorithm``)."""

from __future__ import annotations

from typing import Any

from idb_jax.algos.a2c import A2C
from idb_jax.algos.base import Algorithm, PolicyBatch
from idb_jax.algos.ppo import PPO
from idb_jax.algos.trpo import TRPO

REGISTRY = {"a2c": A2C, "ppo": PPO, "trpo": TRPO}


def make_algorithm(cfg: Any, policy_net: Any, dist: Any) -> Algorithm:
    return REGISTRY[cfg.algo](policy_net, dist, cfg)


__all__ = ["REGISTRY", "Algorithm", "PolicyBatch", "make_algorithm"]
