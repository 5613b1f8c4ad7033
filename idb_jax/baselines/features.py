"""What a value network may read besides the observation: the step index, and summaries of
the future input sequence. Pure functions of array shapes and of ``input_features``; none of
them reads a rollout's actions or rewards, so any baseline built on them keeps Theorem 1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def time_features(num_steps: int, frequencies: int) -> jax.Array:
    """``[T, 1 + 2 * frequencies]``: ``t / T`` and ``sin, cos(pi f t / T)`` for ``frequencies``
    frequencies ``f`` spaced geometrically from 1 to ``T / 2`` (the finest a step can
    resolve). A return-to-go curve with jumps (a large job arriving at step 300) needs the
    high ones; ``t / T`` alone gives a ReLU network only a smooth ramp to build them from.
    ``frequencies = 0``: ``[T, 0]``, no time input."""
    if frequencies == 0:
        return jnp.zeros((num_steps, 0))
    phase = np.arange(num_steps) / num_steps
    f = np.geomspace(1.0, max(num_steps / 2.0, 1.0), frequencies)
    angle = np.pi * phase[:, None] * f[None, :]
    out = np.concatenate([phase[:, None], np.sin(angle), np.cos(angle)], axis=-1)
    return jnp.asarray(out, jnp.float32)


def with_features(obs: jax.Array, features: jax.Array) -> jax.Array:
    """``obs [..., T, D]`` and per-step ``features [T, F]`` (shared by the leading axes) ->
    ``[..., T, D + F]``."""
    if features.shape[-1] == 0:
        return obs
    features = jnp.broadcast_to(features, obs.shape[:-1] + features.shape[-1:])
    return jnp.concatenate([obs, features.astype(obs.dtype)], axis=-1)


def future_summaries(features: jax.Array, decays: tuple[float, ...]) -> jax.Array:
    """``[T, F] -> [T, F * len(decays)]``: for each decay ``d`` the discounted mean of every
    input feature from step ``t`` on, ``(1 - d) sum_{u >= t} d^(u - t) x_u``, which weighs
    the near future most, over a horizon of about ``1 / (1 - d)`` steps. A handful of decays
    summarizes ``z_{t:}`` at several horizons with no parameters to learn (what an LSTM run
    backwards over the inputs has to learn to compute)."""

    def one(d):
        def back(acc, x):
            acc = (1.0 - d) * x + d * acc
            return acc, acc

        _, out = jax.lax.scan(back, jnp.zeros(features.shape[-1]), features, reverse=True)
        return out

    return jnp.concatenate([one(d) for d in decays], axis=-1)


def window_means(features: jax.Array, horizons: tuple[int, ...]) -> jax.Array:
    """``[T, F] -> [T, F * len(horizons)]``: for each horizon ``h`` the sum of every input
    feature over steps ``t .. t + h - 1`` divided by ``h``, steps past the episode's end
    counting 0 (on load balancing: the work arriving within the next ``h`` jobs, and the time
    they take to arrive). One reverse cumulative sum, ``R_t = sum_{u >= t} x_u``, gives every
    window as ``R_t - R_{t + h}``: O(T) per input sequence whatever the horizons."""
    num_steps = features.shape[0]
    reverse = jnp.cumsum(features[::-1], axis=0)[::-1]  # R_t, [T, F]
    reverse = jnp.concatenate([reverse, jnp.zeros_like(reverse[:1])])  # R_T = 0
    out = []
    for h in horizons:
        end = jnp.minimum(jnp.arange(num_steps) + h, num_steps)
        out.append((reverse[:-1] - reverse[end]) / h)
    return jnp.concatenate(out, axis=-1)


def symlog(x: jax.Array) -> jax.Array:
    """``sign(x) log(1 + |x|)``: the identity near 0, logarithmic growth beyond, so that a
    Pareto job hundreds of times the mean size enters a network as a few units."""
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))
