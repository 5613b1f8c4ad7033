"""``lstm``: V(omega_t, z_{t:T}) with an LSTM over the future input sequence (appendix G).

An LSTM runs backwards over the input features of the sequence (``env.input_features``,
rows ``T-1`` down to ``0``), so its state at step ``t`` summarizes ``z_{t:}``; an MLP maps the
observation concatenated with that state to the value. It is input-dependent but sees no
rollout's actions, so it is unbiased (Theorem 1); appendix G reports that it learns too
slowly to help much, which ``benchmarks/reproduce_load_balance.py`` lets you check.

``future_decays`` adds fixed summaries of ``z_{t:}`` to the MLP's input, the discounted means
of every input feature from ``t`` on at those decays (``features.future_summaries``), and
``time_frequencies`` the step features; ``epochs`` Adam steps per batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec, regression_error
from idb_jax.baselines.features import future_summaries, time_features
from idb_jax.baselines.state import ValueState, fit_steps
from idb_jax.networks import MLP
from idb_jax.ops import masked_mean


class FutureInputValue(nn.Module):
    hidden_sizes: Sequence[int]
    lstm_size: int
    future_decays: tuple[float, ...] = ()
    time_frequencies: int = 0

    @nn.compact
    def __call__(self, obs: jax.Array, features: jax.Array) -> jax.Array:
        """``obs [..., T, D]`` of rollouts sharing ``features [T, F]`` -> values ``[..., T]``."""
        rnn = nn.RNN(nn.OptimizedLSTMCell(self.lstm_size), reverse=True, keep_order=True)
        future = [rnn(features[None])[0]]  # [T, lstm_size]; row t has read z_{T-1} .. z_t
        if self.future_decays:
            future.append(future_summaries(features, self.future_decays))
        future.append(time_features(features.shape[0], self.time_frequencies))
        future = jnp.concatenate(future, axis=-1)
        future = jnp.broadcast_to(future, obs.shape[:-1] + future.shape[-1:])
        return MLP(self.hidden_sizes, 1)(jnp.concatenate([obs, future], axis=-1))[..., 0]


class LSTMBaseline(Baseline):
    name = "lstm"

    def __init__(
        self,
        *,
        hidden_sizes: Sequence[int],
        value_learning_rate: float,
        lstm_size: int,
        lstm_future_decays: Sequence[float] = (),
        value_time_frequencies: int = 0,
        value_epochs: int = 1,
        value_huber_delta: float | None = None,
    ):
        self.huber_delta = value_huber_delta
        self.net = FutureInputValue(
            tuple(hidden_sizes), lstm_size, tuple(lstm_future_decays), value_time_frequencies
        )
        self.optimizer = optax.adam(value_learning_rate)
        self.epochs = value_epochs

    def init(self, key: jax.Array, spec: EnvSpec) -> ValueState:
        obs = jnp.zeros((1, spec.episode_length, spec.obs_size))
        features = jnp.zeros((spec.episode_length, spec.input_feature_size))
        params = self.net.init(key, obs, features)
        return ValueState(params, self.optimizer.init(params))

    def _apply(self, params, batch: BaselineBatch) -> jax.Array:
        return jax.vmap(self.net.apply, in_axes=(None, 0, 0))(
            params, batch.obs, batch.input_features
        )

    def values(self, state: ValueState, batch: BaselineBatch) -> jax.Array:
        return self._apply(state.params, batch)

    def _loss(self, params, batch: BaselineBatch):
        error = regression_error(self._apply(params, batch), batch.returns, self.huber_delta)
        return masked_mean(error, batch.mask)

    def fit(self, state: ValueState, batch: BaselineBatch):
        values = self.values(state, batch)
        params, opt_state, loss = fit_steps(
            lambda p: self._loss(p, batch),
            self.optimizer,
            state.params,
            state.opt_state,
            self.epochs,
        )
        return values, ValueState(params, opt_state), {"value_loss": loss}
