"""``state``: the standard value-network baseline V(s) (paper section 2).

The network reads the normalized observation and, with ``time_frequencies > 0``, features of
the step index (``features.time_features``); with ``epochs > 1`` it takes that many Adam
steps on each batch instead of one.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec, regression_error
from idb_jax.baselines.features import time_features, with_features
from idb_jax.networks import ValueNetwork
from idb_jax.ops import apply_gradients, masked_mean


@struct.dataclass
class ValueState:
    params: dict
    opt_state: optax.OptState


def value_loss(net: ValueNetwork, params, obs, returns, mask, huber_delta=None) -> jax.Array:
    """Mean squared (or Huber) error of V against the Monte Carlo return-to-go over the valid
    steps."""
    return masked_mean(regression_error(net.apply(params, obs), returns, huber_delta), mask)


class TimedInputs:
    """The inputs of a value network: the observation, plus the step features."""

    time_frequencies: int = 0

    def inputs(self, obs: jax.Array) -> jax.Array:
        """``obs [..., T, D]`` -> the network's input ``[..., T, D + F]``."""
        return with_features(obs, time_features(obs.shape[-2], self.time_frequencies))

    def input_size(self, spec: EnvSpec) -> int:
        return spec.obs_size + time_features(1, self.time_frequencies).shape[-1]


def fit_steps(loss_fn, optimizer, params, opt_state, epochs: int):
    """``epochs`` optimizer steps on one loss; the new params, state and the first loss."""

    def step(carry, _):
        p, o = carry
        loss, grads = jax.value_and_grad(loss_fn)(p)
        return apply_gradients(optimizer, p, o, grads), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), None, length=epochs)
    return params, opt_state, losses[0]


class StateBaseline(TimedInputs, Baseline):
    name = "state"

    def __init__(
        self,
        *,
        hidden_sizes: Sequence[int],
        value_learning_rate: float,
        value_time_frequencies: int = 0,
        value_epochs: int = 1,
        value_huber_delta: float | None = None,
    ):
        self.net = ValueNetwork(tuple(hidden_sizes))
        self.optimizer = optax.adam(value_learning_rate)
        self.time_frequencies = value_time_frequencies
        self.epochs = value_epochs
        self.huber_delta = value_huber_delta

    def init(self, key: jax.Array, spec: EnvSpec) -> ValueState:
        params = self.net.init(key, jnp.zeros((self.input_size(spec),)))
        return ValueState(params, self.optimizer.init(params))

    def values(self, state: ValueState, batch: BaselineBatch) -> jax.Array:
        return self.net.apply(state.params, self.inputs(batch.obs))

    def fit(self, state: ValueState, batch: BaselineBatch):
        values = self.values(state, batch)
        inputs = self.inputs(batch.obs)
        loss_fn = lambda p: value_loss(
            self.net, p, inputs, batch.returns, batch.mask, self.huber_delta
        )
        params, opt_state, loss = fit_steps(
            loss_fn, self.optimizer, state.params, state.opt_state, self.epochs
        )
        return values, ValueState(params, opt_state), {"value_loss": loss}
