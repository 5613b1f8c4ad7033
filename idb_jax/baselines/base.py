"""The one interface every baseline implements.

A baseline turns a batch of rollouts, ``[n input sequences, k rollouts each, T steps]``, into
a value per step to subtract from the return-to-go, and learns from the same batch. An
algorithm never knows which baseline it got; the trainer calls

    values = baseline.values(state, batch)          # before the policy update
    state, metrics = baseline.update(state, batch)  # after it

Theorem 1 of the paper is the contract: ``values[i, j, t]`` may depend on the observation at
``t``, on the input sequence (``batch.input_features``, ``batch.input_index``) and on the
*other* rollouts, but never on rollout ``(i, j)``'s own actions at or after ``t``; then the
policy gradient stays unbiased.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp


class BaselineBatch(NamedTuple):
    obs: jax.Array  # [n, k, T, obs_size], normalized observations
    returns: jax.Array  # [n, k, T], discounted return-to-go (scaled), 0 where masked
    mask: jax.Array  # [n, k, T], 1 for steps taken before the episode ended
    input_features: jax.Array  # [n, T, F], env.input_features of each input sequence
    input_index: jax.Array  # [n] int32, index into the fixed input pool (multi), else 0
    key: jax.Array  # randomness a baseline may use (meta's subsample of steps)


class EnvSpec(NamedTuple):
    obs_size: int
    input_feature_size: int
    episode_length: int


class Baseline(abc.ABC):
    name: ClassVar[str]
    #: N input sequences fixed before training (appendix I); None: fresh inputs every iteration
    num_fixed_inputs: int | None = None

    @abc.abstractmethod
    def init(self, key: jax.Array, spec: EnvSpec) -> Any:
        """The baseline's learnable state (a pytree; ``None`` if it learns nothing)."""

    @abc.abstractmethod
    def values(self, state: Any, batch: BaselineBatch) -> jax.Array:
        """Baseline value of every step, ``[n, k, T]``."""

    def update(self, state: Any, batch: BaselineBatch) -> tuple[Any, dict[str, jax.Array]]:
        """Learn from the batch; returns the new state and scalar metrics."""
        return state, {}

    def values_and_update(
        self, state: Any, batch: BaselineBatch
    ) -> tuple[jax.Array, Any, dict[str, jax.Array]]:
        """``values`` (with the state before the update) and ``update`` in one call.

        What the trainer calls; a baseline whose values and update share work (the MAML
        inner loops of ``meta``) overrides it to do that work once.
        """
        values = self.values(state, batch)
        state, metrics = self.update(state, batch)
        return values, state, metrics


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)
