"""Running mean and variance of observations (Welford/Chan merge), kept in the train state.

Observation scales differ by orders of magnitude across environments (job sizes in the
hundreds, queue work in the thousands, joint angles near 1); the policy and every baseline
see ``(obs - mean) / std``, clipped, with statistics frozen during each iteration's rollouts
and updated from them afterwards.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

CLIP = 10.0


@struct.dataclass
class RunningStats:
    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> RunningStats:
        return cls(jnp.zeros(size), jnp.ones(size), jnp.zeros(()))

    def update(self, x: jax.Array, mask: jax.Array) -> RunningStats:
        """Merge the valid rows of ``x`` (``[..., size]``, ``mask`` of shape ``[...]``)."""
        x = x.reshape(-1, x.shape[-1])
        w = mask.reshape(-1).astype(x.dtype)
        n = jnp.sum(w)
        safe_n = jnp.maximum(n, 1.0)
        mean = jnp.sum(x * w[:, None], axis=0) / safe_n
        var = jnp.sum(((x - mean) ** 2) * w[:, None], axis=0) / safe_n
        total = self.count + n
        delta = mean - self.mean
        new_mean = self.mean + delta * n / jnp.maximum(total, 1.0)
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / jnp.maximum(total, 1.0)
        new_var = jnp.where(total > 0, m2 / jnp.maximum(total, 1.0), self.var)
        return RunningStats(new_mean, new_var, total)

    def normalize(self, x: jax.Array) -> jax.Array:
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + 1e-8), -CLIP, CLIP)


@struct.dataclass
class Identity:
    """Stand-in when normalization is off: same interface, no statistics."""

    def update(self, x: jax.Array, mask: jax.Array) -> Identity:
        return self

    def normalize(self, x: jax.Array) -> jax.Array:
        return x
