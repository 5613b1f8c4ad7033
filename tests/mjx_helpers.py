"""What the MJX env tests share (``test_mjx_envs``, ``test_mjx_physics``): the batch size of
their compiled programs and a few operations on pytrees of batched arrays."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

BATCH = 2


def _stack(*trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _row(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _trees_differ(a, b) -> bool:
    return any(
        not np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
