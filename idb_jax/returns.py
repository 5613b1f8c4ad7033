"""Discounted returns and advantages: pure functions over one rollout's time axis.

Arrays are time-major within a rollout, ``[T]``; ``batch_returns`` and ``advantages`` apply them
to a training batch, ``[n, k, T]``. ``mask[t]`` is 1 where step ``t`` was taken before the
episode ended and 0 after; masked steps have zero reward and get a zero return, so episodes that
end early need no special casing downstream.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def discounted_returns(rewards: jax.Array, mask: jax.Array, gamma: float) -> jax.Array:
    """Return-to-go ``G_t = sum_{t' >= t} gamma^(t'-t) r_t'`` over the valid steps.

    The Monte Carlo target of the value loss of Algorithm 1 (``L_T[V]``) and of every
    baseline; episodes that reach the last step of the scan are treated as finished (the
    paper's episodes all end: the drained queue, the last video chunk, the 1000-step cap).
    """
    chex.assert_equal_shape([rewards, mask])
    chex.assert_rank(rewards, 1)
    rewards = rewards * mask

    def back(g, x):
        r, m = x
        g = r + gamma * g * m
        return g, g

    _, out = jax.lax.scan(back, jnp.zeros((), rewards.dtype), (rewards, mask), reverse=True)
    return out * mask


def gae(
    rewards: jax.Array, values: jax.Array, mask: jax.Array, gamma: float, lam: float
) -> jax.Array:
    """Generalized advantage estimation (Schulman et al. 2016, eq. 16) over the valid steps.

    With ``lam = 1`` this is ``discounted_returns - values``: the paper's setting (GAE off,
    appendix K), under which any baseline, input-dependent or not, leaves the estimate
    unbiased (Theorem 1).
    """
    chex.assert_equal_shape([rewards, values, mask])
    chex.assert_rank(rewards, 1)
    next_values = jnp.concatenate([values[1:], jnp.zeros((1,), values.dtype)]) * jnp.concatenate(
        [mask[1:], jnp.zeros((1,), mask.dtype)]
    )
    deltas = (rewards + gamma * next_values - values) * mask

    def back(a, x):
        d, m = x
        a = d + gamma * lam * a * m
        return a, a

    _, adv = jax.lax.scan(back, jnp.zeros((), rewards.dtype), (deltas, mask), reverse=True)
    return adv * mask


def batch_returns(rewards: jax.Array, mask: jax.Array, gamma: float) -> jax.Array:
    """``discounted_returns`` of every rollout of a batch ``[n, k, T]``."""
    over_batch = jax.vmap(jax.vmap(discounted_returns, (0, 0, None)), (0, 0, None))
    return over_batch(rewards, mask, gamma)


def advantages(
    rewards: jax.Array,
    returns: jax.Array,
    values: jax.Array,
    mask: jax.Array,
    gamma: float,
    lam: float,
) -> jax.Array:
    """The advantage of every step of a batch ``[n, k, T]``: ``G_t - b_t`` with ``lam = 1`` (GAE
    off, the paper's setting; ``gae`` equals it up to rounding), else ``gae``."""
    if lam == 1.0:
        return (returns - values) * mask
    over_batch = jax.vmap(jax.vmap(gae, (0, 0, 0, None, None)), (0, 0, 0, None, None))
    return over_batch(rewards, values, mask, gamma, lam)
