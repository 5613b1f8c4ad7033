"""What every policy-update algorithm receives, and its interface."""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import jax


class PolicyBatch(NamedTuple):
    obs: jax.Array  # [..., obs_size], normalized
    action: jax.Array  # [...] or [..., action_size]
    log_prob: jax.Array  # [...], under the policy that collected the batch
    advantage: jax.Array  # [...], return-to-go minus baseline, 0 where masked; a constant
    mask: jax.Array  # [...]


class Algorithm(abc.ABC):
    """The policy update only; baselines and rollouts are the trainer's business."""

    name: ClassVar[str]

    @abc.abstractmethod
    def init(self, policy_params: Any) -> Any:
        """Optimizer (or other) state of the algorithm."""

    @abc.abstractmethod
    def update(
        self, policy_params: Any, algo_state: Any, batch: PolicyBatch, iteration: jax.Array
    ) -> tuple[Any, Any, dict[str, jax.Array]]:
        """One policy update; returns ``(policy_params, algo_state, metrics)``."""
