"""Small numerical pieces every layer uses: means over the valid steps, advantage
normalization, one optimizer step, and the host's check for NaN and inf in a pytree.

A bottom-layer module: it imports only JAX and optax, so the algorithms, the baselines and the
trainer can all use it without importing one another.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over the steps where ``mask`` is 1 (0 when there are none)."""
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def normalize(advantage: jax.Array, mask: jax.Array) -> jax.Array:
    """Advantages scaled to zero mean and unit standard deviation over the valid steps."""
    mean = masked_mean(advantage, mask)
    std = jnp.sqrt(masked_mean((advantage - mean) ** 2, mask))
    return (advantage - mean) / (std + 1e-8) * mask


def apply_gradients(
    optimizer: optax.GradientTransformation, params: Any, opt_state: Any, grads: Any
) -> tuple[Any, Any]:
    """One optimizer step: ``grads`` through ``optimizer.update``, then applied to ``params``;
    returns the new ``(params, opt_state)``."""
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def is_prng_key(x: Any) -> bool:
    """Whether ``x`` (an array, or an abstract one) holds typed PRNG keys."""
    dtype = getattr(x, "dtype", None)  # a Python number in a pytree has none
    return dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key)


def first_nonfinite(tree: Any, name: str = "") -> str | None:
    """The path of the first floating-point leaf of ``tree`` holding NaN or inf, after
    ``name`` (``name['params']``, ``name.mean``; None: all finite); checked on the host."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if is_prng_key(leaf):
            continue
        value = np.asarray(leaf)
        if np.issubdtype(value.dtype, np.inexact) and not np.all(np.isfinite(value)):
            return (name + jax.tree_util.keystr(path)).lstrip(".") or "the value"
    return None
