"""Baselines behind one interface (``base.Baseline``); one file each, one registry line each."""

from __future__ import annotations

from typing import Any

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec
from idb_jax.baselines.future import FutureBaseline
from idb_jax.baselines.group import GroupBaseline
from idb_jax.baselines.group_residual import GroupResidualBaseline
from idb_jax.baselines.lstm import LSTMBaseline
from idb_jax.baselines.meta import MetaBaseline
from idb_jax.baselines.multi import MultiValueBaseline
from idb_jax.baselines.state import StateBaseline


def _meta(cfg: Any, step_head: bool) -> MetaBaseline:
    return MetaBaseline(
        cfg.hidden_sizes,
        cfg.meta_learning_rate,
        cfg.inner_learning_rate,
        cfg.inner_steps,
        cfg.first_order,
        cfg.inner_sample_steps,
        cfg.inner_max_grad_norm,
        cfg.value_time_frequencies,
        step_head,
        cfg.value_huber_delta,
        cfg.meta_head_strength,
    )


REGISTRY = {
    "state": lambda cfg: StateBaseline(
        cfg.hidden_sizes,
        cfg.value_learning_rate,
        cfg.value_time_frequencies,
        cfg.value_epochs,
        cfg.value_huber_delta,
    ),
    "group": lambda cfg: GroupBaseline(),
    "group_residual": lambda cfg: GroupResidualBaseline(
        cfg.hidden_sizes,
        cfg.value_learning_rate,
        cfg.value_time_frequencies,
        cfg.value_epochs,
        cfg.value_huber_delta,
    ),
    "multi": lambda cfg: MultiValueBaseline(
        cfg.hidden_sizes,
        cfg.value_learning_rate,
        cfg.num_value_networks,
        cfg.value_time_frequencies,
        cfg.value_epochs,
        cfg.value_huber_delta,
    ),
    "meta": lambda cfg: _meta(cfg, step_head=False),
    "meta_head": lambda cfg: _meta(cfg, step_head=True),
    "lstm": lambda cfg: LSTMBaseline(
        cfg.hidden_sizes,
        cfg.value_learning_rate,
        cfg.lstm_size,
        cfg.lstm_future_decays,
        cfg.value_time_frequencies,
        cfg.value_epochs,
        cfg.value_huber_delta,
    ),
    "future": lambda cfg: FutureBaseline(
        cfg.hidden_sizes,
        cfg.value_learning_rate,
        cfg.future_horizons,
        cfg.future_decays,
        cfg.future_conv_channels,
        cfg.future_conv_dilations,
        cfg.value_time_frequencies,
        cfg.value_epochs,
        cfg.value_huber_delta,
    ),
}


def make_baseline(cfg: Any) -> Baseline:
    return REGISTRY[cfg.baseline](cfg)


__all__ = ["REGISTRY", "Baseline", "BaselineBatch", "EnvSpec", "make_baseline"]
