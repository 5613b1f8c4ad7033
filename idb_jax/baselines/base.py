"""The one interface every baseline implements.

A baseline turns a batch of rollouts, ``[n input sequences, k rollouts each, T steps]``, into
a value per step to subtract from the return-to-go, and learns from the same batch. An
algorithm never knows which baseline it got; the trainer calls

    values, state, metrics = baseline.fit(state, batch)

where ``values`` are those of the state *before* it fits this batch. Theorem 1 of the paper is
the contract: ``values[i, j, t]`` may depend on the observation at ``t``, on the input sequence
(``batch.input_features``, ``batch.input_index``) and on the *other* rollouts, but never on
rollout ``(i, j)``'s own actions at or after ``t``; then the policy gradient stays unbiased.

A baseline is built from a config by name: each keyword of its constructor is the
``TrainConfig`` field of that name (``from_config``).
"""

from __future__ import annotations

import abc
import inspect
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import optax

from idb_jax.ops import masked_mean


class BaselineBatch(NamedTuple):
    obs: jax.Array  # [n, k, T, obs_size], normalized observations
    returns: jax.Array  # [n, k, T], discounted return-to-go (scaled), 0 where masked
    mask: jax.Array  # [n, k, T], 1 for steps taken before the episode ended
    input_features: jax.Array  # [n, T, F], env.input_features of each input sequence
    input_index: jax.Array  # [n] int32, index into the input pool (multi), else 0
    key: jax.Array  # randomness a baseline may use (meta's subsample of steps)


class EnvSpec(NamedTuple):
    obs_size: int
    input_feature_size: int
    episode_length: int


class Baseline(abc.ABC):
    name: ClassVar[str]
    #: The size N of the input pool: N input sequences fixed before training that every
    #: iteration draws from, one value network each (``multi``, appendix I). None: no pool,
    #: fresh input sequences every iteration.
    num_value_networks: int | None = None

    @classmethod
    def from_config(cls, cfg: Any) -> Baseline:
        """The baseline with each keyword of its constructor read from ``cfg``'s field of that
        name (a ``TrainConfig``, or one with traced fields, ``Trainer.with_swept``)."""
        return cls(**{name: getattr(cfg, name) for name in inspect.signature(cls).parameters})

    @abc.abstractmethod
    def init(self, key: jax.Array, spec: EnvSpec) -> Any:
        """The baseline's learnable state (a pytree; ``None`` if it learns nothing)."""

    @abc.abstractmethod
    def fit(self, state: Any, batch: BaselineBatch) -> tuple[jax.Array, Any, dict[str, jax.Array]]:
        """The value of every step, ``[n, k, T]``, from ``state`` as it was *before* this
        batch; then learn from the batch. Returns ``(values, new state, scalar metrics)``."""

    def values(self, state: Any, batch: BaselineBatch) -> jax.Array:
        """``fit``'s values alone, ``[n, k, T]``; the state is not updated."""
        return self.fit(state, batch)[0]


def regression_error(
    pred: jax.Array, target: jax.Array, huber_delta: float | None = None
) -> jax.Array:
    """Per-step error of a value prediction: squared, or with ``huber_delta`` Huber's (the
    same within ``huber_delta`` of the target, linear beyond, so a rare huge return pulls the
    fit with a bounded force)."""
    if huber_delta is None:
        return (pred - target) ** 2
    return 2.0 * optax.huber_loss(pred, target, delta=huber_delta)


def explained_variance(returns: jax.Array, values: jax.Array, mask: jax.Array) -> jax.Array:
    """``1 - Var(G - b) / Var(G)`` over the valid steps of a batch ``[..., T]``: 1 for a
    baseline that predicts every return-to-go, 0 for one that predicts only their mean,
    negative for one worse than that. 0 when the returns do not vary."""
    mean_g = masked_mean(returns, mask)
    resid = returns - values
    mean_r = masked_mean(resid, mask)
    var_g = masked_mean((returns - mean_g) ** 2, mask)
    var_r = masked_mean((resid - mean_r) ** 2, mask)
    return _one_minus_ratio(var_r, var_g)


def _one_minus_ratio(num: jax.Array, den: jax.Array) -> jax.Array:
    return jnp.where(den > 0, 1.0 - num / jnp.where(den > 0, den, 1.0), 0.0)


def _split_spread(x: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sums of squares of ``x [n, k, T]`` over the valid steps, split into the spread across
    the rollouts of one input at one step (within) and the spread of those per-(input, step)
    means around the batch mean (between, each mean weighted by its valid rollouts). Only
    steps where at least two rollouts of the input are valid count."""
    count = jnp.sum(mask, axis=1, keepdims=True)  # [n, 1, T]
    shared = (count >= 2).astype(x.dtype)
    mean_it = jnp.sum(x * mask, axis=1, keepdims=True) / jnp.maximum(count, 1.0)
    weight = count * shared
    grand = jnp.sum(mean_it * weight) / jnp.maximum(jnp.sum(weight), 1.0)
    within = jnp.sum(((x - mean_it) ** 2) * mask * shared)
    between = jnp.sum(((mean_it - grand) ** 2) * weight)
    return within, between


def within_input_explained_variance(
    returns: jax.Array, values: jax.Array, mask: jax.Array
) -> jax.Array:
    """What a baseline explains of the differences between rollouts of the same input
    ``[n, k, T]``: ``1 - S_w(G - b) / S_w(G)``, ``S_w`` the spread across the valid rollouts of
    one input at one step. Those differences come from the actions, so only the state part of a
    baseline explains them; ``group`` (the other rollouts' mean, the same for every rollout but
    its own) scores ``1 - (k / (k - 1))^2 < 0``."""
    w_r, _ = _split_spread(returns - values, mask)
    w_g, _ = _split_spread(returns, mask)
    return _one_minus_ratio(w_r, w_g)


def input_explained_variance(returns: jax.Array, values: jax.Array, mask: jax.Array) -> jax.Array:
    """What a baseline explains of the input-driven variation of the return ``[n, k, T]``:
    ``1 - S_b(G - b) / S_b(G)``, ``S_b`` the spread of the per-(input, step) means over the
    rollouts. This is the part that input dependence is for: ``group`` scores exactly 1, a
    baseline that cannot tell inputs apart only what the state reveals of them."""
    _, b_r = _split_spread(returns - values, mask)
    _, b_g = _split_spread(returns, mask)
    return _one_minus_ratio(b_r, b_g)
