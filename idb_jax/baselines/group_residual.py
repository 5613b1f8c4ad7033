"""``group_residual``, ours: the state network V(s) corrected by the other rollouts' residuals.

For rollout ``j`` of input sequence ``i`` at step ``t`` the baseline is ``V(s_jt)`` plus the mean
of ``G - V(s)`` at step ``t`` over the other rollouts of the same input that are still running
there: the input-dependent correction that ``meta_head``'s per-step head computes, with a state
network learned across inputs like ``state``'s and no meta-learning, as a control for whether
meta-learning matters. Theorem 1 holds: rollout ``j``'s value reads its own observation and the
other rollouts only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from idb_jax.baselines.base import BaselineBatch
from idb_jax.baselines.state import StateBaseline, ValueState


def leave_one_out_residual(residual: jax.Array, mask: jax.Array) -> jax.Array:
    """``[n, k, T] -> [n, k, T]``: the mean residual over the other rollouts valid at each step
    (0 where none is)."""
    total = jnp.sum(residual * mask, axis=1, keepdims=True) - residual * mask
    count = jnp.sum(mask, axis=1, keepdims=True) - mask
    return total / jnp.maximum(count, 1.0)


class GroupResidualBaseline(StateBaseline):
    name = "group_residual"

    def values(self, state: ValueState, batch: BaselineBatch) -> jax.Array:
        v = super().values(state, batch)
        return v + leave_one_out_residual(batch.returns - v, batch.mask)
