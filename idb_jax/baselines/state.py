"""``state``: the standard value-network baseline V(s) (paper section 2)."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec, masked_mean
from idb_jax.networks import ValueNetwork


@struct.dataclass
class ValueState:
    params: dict
    opt_state: optax.OptState


def value_loss(net: ValueNetwork, params, obs, returns, mask) -> jax.Array:
    """Mean squared error of V against the Monte Carlo return-to-go over the valid steps."""
    return masked_mean((net.apply(params, obs) - returns) ** 2, mask)


class StateBaseline(Baseline):
    name = "state"

    def __init__(self, hidden_sizes: Sequence[int], learning_rate: float):
        self.net = ValueNetwork(tuple(hidden_sizes))
        self.optimizer = optax.adam(learning_rate)

    def init(self, key: jax.Array, spec: EnvSpec) -> ValueState:
        params = self.net.init(key, jnp.zeros((spec.obs_size,)))
        return ValueState(params, self.optimizer.init(params))

    def values(self, state: ValueState, batch: BaselineBatch) -> jax.Array:
        return self.net.apply(state.params, batch.obs)

    def update(self, state: ValueState, batch: BaselineBatch):
        loss, grads = jax.value_and_grad(value_loss, argnums=1)(
            self.net, state.params, batch.obs, batch.returns, batch.mask
        )
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params)
        return ValueState(optax.apply_updates(state.params, updates), opt_state), {
            "value_loss": loss
        }
