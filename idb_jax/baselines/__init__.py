"""Baselines behind one interface (``base.Baseline``); one file each, one registry line each."""

from __future__ import annotations

from typing import Any

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec
from idb_jax.baselines.future import FutureBaseline
from idb_jax.baselines.group import GroupBaseline
from idb_jax.baselines.group_residual import GroupResidualBaseline
from idb_jax.baselines.lstm import LSTMBaseline
from idb_jax.baselines.meta import MetaBaseline, MetaHeadBaseline
from idb_jax.baselines.multi import MultiValueBaseline
from idb_jax.baselines.state import StateBaseline

REGISTRY: dict[str, type[Baseline]] = {
    "state": StateBaseline,
    "group": GroupBaseline,
    "group_residual": GroupResidualBaseline,
    "multi": MultiValueBaseline,
    "meta": MetaBaseline,
    "meta_head": MetaHeadBaseline,
    "lstm": LSTMBaseline,
    "future": FutureBaseline,
}


def make_baseline(cfg: Any) -> Baseline:
    """``cfg.baseline``'s baseline, its keywords read from ``cfg``'s fields of those names."""
    return REGISTRY[cfg.baseline].from_config(cfg)


__all__ = ["REGISTRY", "Baseline", "BaselineBatch", "EnvSpec", "make_baseline"]
