"""The key streams of a run: training and testing never draw from the same keys.

Whatever the seeds, every training key derives from ``fold_in(key(seed), TRAIN_STREAM)`` and
every test input (and test rollout) from ``fold_in(key(test_seed), TEST_STREAM)``, so a policy
is never tested on an input sequence that training could have drawn. Many seeds are one
program: ``seed_keys`` stacks the training keys of ``seed, seed + 1, ...``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

TRAIN_STREAM, TEST_STREAM = 0, 1


def train_key(seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), TRAIN_STREAM)


def test_key(test_seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(test_seed), TEST_STREAM)


def test_rollout_key(test_seed: int) -> jax.Array:
    """The key of the test rollouts (``idb_jax.rollout.rollout_test_inputs``), the same for
    every policy tested; the test inputs are drawn from ``test_key`` itself."""
    return jax.random.fold_in(test_key(test_seed), 1)


def seed_keys(cfg: Any) -> jax.Array:
    """``[num_seeds]`` training keys of ``cfg.seed, cfg.seed + 1, ...``."""
    return jnp.stack([train_key(cfg.seed + i) for i in range(cfg.num_seeds)])
