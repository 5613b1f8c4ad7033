"""``future``, ours: V(s_t, z_{t:}) from fixed and learned summaries of the future inputs.

For inputs that cannot be replayed (k = 1 allowed): one network across inputs, like
``state``'s, that also reads window means, discounted means and a forward-only convolution of
the input rows from ``t`` on, computed once per input sequence; it reads no rollout's actions
or rewards, so Theorem 1 holds. The defaults and why: docs/CONFIG.md, "The future baseline";
which function computes what: docs/DESIGN.md, "``idb_jax/baselines/future.py``".
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from idb_jax.baselines.features import future_summaries, symlog, time_features, window_means
from idb_jax.baselines.lstm import LSTMBaseline
from idb_jax.networks import MLP

KERNEL_SIZE = 4


class ForwardConv(nn.Module):
    """Dilated 1-D convolutions over ``[T, F]`` whose output at ``t`` reads rows ``>= t`` only
    (zero padding past the end)."""

    channels: int
    dilations: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        num_steps = x.shape[0]
        for d in self.dilations:
            # after the sequence only: row t reads rows t, t + d, ..., t + (KERNEL_SIZE - 1) d,
            # as one matrix product of the shifted copies side by side
            x = jnp.pad(x, ((0, (KERNEL_SIZE - 1) * d), (0, 0)))
            taps = [x[i * d : i * d + num_steps] for i in range(KERNEL_SIZE)]
            x = nn.relu(nn.Dense(self.channels)(jnp.concatenate(taps, axis=-1)))
        return x


class FutureSummaryValue(nn.Module):
    hidden_sizes: Sequence[int]
    horizons: tuple[int, ...] = (1, 4, 16, 64)
    decays: tuple[float, ...] = (0.9, 0.98, 0.995)
    conv_channels: int = 8
    conv_dilations: tuple[int, ...] = (1, 4, 16)
    time_frequencies: int = 0

    def summary(self, features: jax.Array) -> jax.Array:
        """``[T, F] -> [T, S]``, row ``t`` a function of ``features[t:]`` (and of ``t``)."""
        fixed = []
        if self.horizons:
            fixed.append(window_means(features, self.horizons))
        if self.decays:
            fixed.append(future_summaries(features, self.decays))
        out = [symlog(jnp.concatenate(fixed, axis=-1))] if fixed else []
        if self.conv_channels:
            out.append(ForwardConv(self.conv_channels, self.conv_dilations)(symlog(features)))
        out.append(time_features(features.shape[0], self.time_frequencies))
        return jnp.concatenate(out, axis=-1)

    @nn.compact
    def __call__(self, obs: jax.Array, features: jax.Array) -> jax.Array:
        """``obs [..., T, D]`` of rollouts sharing ``features [T, F]`` -> values ``[..., T]``."""
        future = self.summary(features)  # once per input sequence
        future = jnp.broadcast_to(future, obs.shape[:-1] + future.shape[-1:])
        return MLP(self.hidden_sizes, 1)(jnp.concatenate([obs, future], axis=-1))[..., 0]


class FutureBaseline(LSTMBaseline):
    """``lstm``'s fitting and application (one network of ``(obs, input_features)``, vmapped
    over the input sequences) with ``FutureSummaryValue`` in place of the LSTM."""

    name = "future"

    def __init__(
        self,
        *,
        hidden_sizes: Sequence[int],
        value_learning_rate: float,
        future_horizons: Sequence[int] = (1, 4, 16, 64),
        future_decays: Sequence[float] = (0.9, 0.98, 0.995),
        future_conv_channels: int = 8,
        future_conv_dilations: Sequence[int] = (1, 4, 16),
        value_time_frequencies: int = 0,
        value_epochs: int = 1,
        value_huber_delta: float | None = None,
    ):
        self.huber_delta = value_huber_delta
        self.optimizer = optax.adam(value_learning_rate)
        self.epochs = value_epochs
        self.net = FutureSummaryValue(
            tuple(hidden_sizes),
            tuple(future_horizons),
            tuple(future_decays),
            future_conv_channels,
            tuple(future_conv_dilations),
            value_time_frequencies,
        )
