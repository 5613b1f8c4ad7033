"""``group``: the leave-one-out mean return of the other rollouts of the same input sequence.

For rollout ``j`` of input sequence ``i`` at step ``t`` the baseline is the mean of ``G_t``
over the other ``k - 1`` rollouts that replayed the same ``z``. It is input-dependent (they
saw the same future inputs), learns nothing, and is unbiased because it never sees rollout
``j``'s own actions (Theorem 1). A rollout that ended before ``t`` counts with its true
return-to-go there, 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec


def leave_one_out_mean(returns: jax.Array) -> jax.Array:
    """``[n, k, T] -> [n, k, T]``: mean over the other rollouts along axis 1."""
    k = returns.shape[1]
    return (jnp.sum(returns, axis=1, keepdims=True) - returns) / (k - 1)


class GroupBaseline(Baseline):
    name = "group"

    def init(self, key: jax.Array, spec: EnvSpec) -> None:
        return None

    def values(self, state: None, batch: BaselineBatch) -> jax.Array:
        return leave_one_out_mean(batch.returns * batch.mask)

    def fit(self, state: None, batch: BaselineBatch):
        return self.values(state, batch), state, {}
