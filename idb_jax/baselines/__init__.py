"""Baselines behind one interface (``base.Baseline``); one file each, one registry line each."""

from __future__ import annotations

from typing import Any

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec
from idb_jax.baselines.group import GroupBaseline
from idb_jax.baselines.state import StateBaseline

REGISTRY = {
    "state": lambda cfg: StateBaseline(cfg.hidden_sizes, cfg.value_learning_rate),
    "group": lambda cfg: GroupBaseline(),
}


def make_baseline(cfg: Any) -> Baseline:
    return REGISTRY[cfg.baseline](cfg)


__all__ = ["REGISTRY", "Baseline", "BaselineBatch", "EnvSpec", "make_baseline"]
