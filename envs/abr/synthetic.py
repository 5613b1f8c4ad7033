"""The synthetic input source (``input_source="synthetic"``): unlimited training traces.

``fit_synthetic`` fits a Markov-modulated bandwidth model to the training traces, once, on the
host; ``sample_synthetic`` draws a fresh trace of ``max_trace_len`` samples of ``sample_s``
(1 s) each from it, in JAX, starting at 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.abr.traces import Inputs, window_means

_MIN_SYNTHETIC_MBPS = 1e-3  # floor before taking logs when fitting the synthetic model


@struct.dataclass
class SyntheticModel:
    """A Markov-modulated bandwidth process on a grid of ``sample_s``-second samples.

    A hidden state ``k`` (one of ``K`` bands of log-bandwidth) follows a Markov chain; in state
    ``k`` the log-bandwidth is ``N(log_mean[k], log_std[k])`` clipped to the band
    ``[log_edges[k], log_edges[k + 1]]``.
    """

    log_initial: jax.Array  # f32[K], log of the chain's starting distribution
    log_transition: jax.Array  # f32[K, K], log of the row-stochastic transition matrix
    log_mean: jax.Array  # f32[K]
    log_std: jax.Array  # f32[K]
    log_edges: jax.Array  # f32[K + 1]
    sample_s: jax.Array  # f32, the duration of one sample


_window_means = window_means  # its name before it moved to traces.py


def fit_synthetic(
    traces: list[tuple[np.ndarray, np.ndarray]], num_states: int = 8, sample_s: float = 1.0
) -> dict[str, np.ndarray]:
    """Fit ``SyntheticModel`` (as numpy arrays) to traces, on the host.

    Each trace is resampled to mean bandwidths over ``sample_s`` windows; the bands are the
    quantiles of the pooled log-bandwidths (floored at 1e-3 Mbps), the chain starts from the
    bands' frequencies and moves by the transition counts between consecutive samples (plus
    one, so no transition is impossible), and each band's mean and spread are those of its
    samples.
    """
    series = [
        np.log(np.maximum(_window_means(t, bw, sample_s), _MIN_SYNTHETIC_MBPS)) for t, bw in traces
    ]
    pooled = np.concatenate(series)
    edges = np.quantile(pooled, np.linspace(0.0, 1.0, num_states + 1))
    state_of = lambda x: np.clip(np.searchsorted(edges, x, side="right") - 1, 0, num_states - 1)
    counts = np.ones((num_states, num_states))
    for s in series:
        k = state_of(s)
        np.add.at(counts, (k[:-1], k[1:]), 1.0)
    k = state_of(pooled)
    freq = np.bincount(k, minlength=num_states) + 1.0
    mean = np.array(
        [
            pooled[k == j].mean() if np.any(k == j) else 0.5 * (edges[j] + edges[j + 1])
            for j in range(num_states)
        ]
    )
    std = np.array([pooled[k == j].std() if np.any(k == j) else 0.0 for j in range(num_states)])
    return {
        "log_initial": np.log(freq / freq.sum()),
        "log_transition": np.log(counts / counts.sum(axis=1, keepdims=True)),
        "log_mean": mean,
        "log_std": std,
        "log_edges": edges,
        "sample_s": np.float64(sample_s),
    }


def sample_synthetic(key: jax.Array, model: SyntheticModel, length: int) -> Inputs:
    """A synthetic trace of ``length`` samples (``length * sample_s`` seconds), starting at 0."""
    k_init, k_chain, k_emit = jax.random.split(key, 3)
    first = jax.random.categorical(k_init, model.log_initial)

    def move(state, k):
        nxt = jax.random.categorical(k, model.log_transition[state])
        return nxt, nxt

    _, rest = jax.lax.scan(move, first, jax.random.split(k_chain, length - 1))
    states = jnp.concatenate([first[None], rest])
    noise = jax.random.normal(k_emit, (length,))
    log_bw = jnp.clip(
        model.log_mean[states] + model.log_std[states] * noise,
        model.log_edges[states],
        model.log_edges[states + 1],
    )
    return Inputs(
        time_s=jnp.arange(length, dtype=jnp.float32) * model.sample_s,
        bandwidth_mbps=jnp.exp(log_bw).astype(jnp.float32),
        length=jnp.int32(length),
        start_s=jnp.float32(0.0),
    )
