"""The synthetic input source (``input_source="synthetic"``): unlimited training traces.

``fit_synthetic`` fits a Markov-modulated bandwidth model to the training traces, once, on the
host; ``sample_synthetic`` draws a fresh trace of ``max_trace_len`` samples of ``sample_s``
(1 s) each from it, in JAX, starting at 0. ``sample_randomized`` changes each drawn trace by a
random scale, volatility and outage rate (``Randomization``), for training on networks unlike
the fitted ones (docs/ABR_TRACES.md, "Mixing networks").
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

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
        np.log(np.maximum(window_means(t, bw, sample_s), _MIN_SYNTHETIC_MBPS)) for t, bw in traces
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


# --- randomized synthetic traces (the mixing recipe of docs/ABR_TRACES.md) -------------------
# A draw of the fitted model, then scaled, made more or less volatile and cut by outages, each
# with its own random strength per trace, so that training sees networks faster, slower, calmer
# or rougher than the ones the model was fitted to.


@dataclasses.dataclass(frozen=True)
class Randomization:
    """The ranges a synthetic trace's changes are drawn from, once per trace (``(low, high)``
    pairs; ``(1, 1)``, ``(1, 1)`` and ``(0, 0)`` change nothing).

    * ``scale``: the bandwidth is multiplied by a factor log-uniform in the range.
    * ``volatility``: the log-bandwidth's deviations from the trace's mean log-bandwidth are
      multiplied by a factor uniform in the range (0: a constant trace at the geometric mean).
    * ``outage_rate``: outages per minute, uniform in the range; each sample starts one with
      probability ``rate * sample_s / 60``, and the bandwidth is then ``outage_mbps`` for
      ``outage_s`` seconds (rounded up to whole samples; outages that overlap merge).
    """

    scale: tuple[float, float] = (1.0, 1.0)
    volatility: tuple[float, float] = (1.0, 1.0)
    outage_rate: tuple[float, float] = (0.0, 0.0)
    outage_s: float = 4.0
    outage_mbps: float = 0.05
    sample_s: float = 1.0  # the model's sample, on the host

    @property
    def changes_nothing(self) -> bool:
        return (
            self.scale == (1.0, 1.0) and self.volatility == (1.0, 1.0) and not any(self.outage_rate)
        )


def check_randomization(
    scale: Any, volatility: Any, outage_rate: Any, outage_s: Any, outage_mbps: Any, sample_s: float
) -> Randomization:
    """``Randomization`` from the env's parameters, or a ``ValueError`` naming the bad one."""

    def pair(name: str, value: Any, low: float, strict: bool) -> tuple[float, float]:
        ok = isinstance(value, list | tuple) and len(value) == 2
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        ok = ok and all(math.isfinite(v) and (v > low if strict else v >= low) for v in value)
        if not ok or value[0] > value[1]:
            raise ValueError(
                f"abr parameter {name} must be a pair (low, high) of finite numbers "
                f"{'>' if strict else '>='} {low} with low <= high, got {value!r}"
            )
        return float(value[0]), float(value[1])

    for name, value in (("synthetic_outage_s", outage_s), ("synthetic_outage_mbps", outage_mbps)):
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise ValueError(f"abr parameter {name} must be a number > 0, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"abr parameter {name} must be finite, got {value!r}")
    return Randomization(
        scale=pair("synthetic_scale", scale, 0.0, True),
        volatility=pair("synthetic_volatility", volatility, 0.0, False),
        outage_rate=pair("synthetic_outage_rate", outage_rate, 0.0, False),
        outage_s=float(outage_s),
        outage_mbps=float(outage_mbps),
        sample_s=float(sample_s),
    )


class Draws(NamedTuple):
    """One trace's random changes: its factors and the samples where an outage starts."""

    scale: jax.Array  # f32
    volatility: jax.Array  # f32
    outage_starts: jax.Array  # bool[length]


def draw_randomization(key: jax.Array, r: Randomization, length: int) -> Draws:
    """The changes of one trace of ``length`` samples (of ``r.sample_s`` seconds)."""
    k_scale, k_vol, k_rate, k_starts = jax.random.split(key, 4)
    log_lo, log_hi = math.log(r.scale[0]), math.log(r.scale[1])
    scale = jnp.exp(jax.random.uniform(k_scale, minval=log_lo, maxval=log_hi))
    volatility = jax.random.uniform(k_vol, minval=r.volatility[0], maxval=r.volatility[1])
    rate = jax.random.uniform(k_rate, minval=r.outage_rate[0], maxval=r.outage_rate[1])
    starts = jax.random.uniform(k_starts, (length,)) < rate * r.sample_s / 60.0
    return Draws(scale, volatility, starts)


def outage_samples(r: Randomization) -> int:
    """How many samples one outage covers: ``outage_s`` rounded up to whole samples."""
    return max(1, math.ceil(r.outage_s / r.sample_s - 1e-9))


def apply_randomization(bandwidth_mbps: jax.Array, d: Draws, r: Randomization) -> jax.Array:
    """The bandwidth of a synthetic trace with the changes ``d``: scaled and made more or less
    volatile in log space around its mean log-bandwidth, then cut to ``r.outage_mbps`` for
    ``outage_samples(r)`` samples from each outage start on."""
    samples = outage_samples(r)
    log_bw = jnp.log(bandwidth_mbps)
    mean = jnp.mean(log_bw)
    changed = jnp.exp(mean + d.volatility * (log_bw - mean)) * d.scale
    started = jnp.cumsum(d.outage_starts.astype(jnp.int32))
    before = jnp.concatenate([jnp.zeros(samples, jnp.int32), started[:-samples]])[: len(started)]
    in_outage = started - before > 0  # an outage started within the last `samples` samples
    return jnp.where(in_outage, jnp.float32(r.outage_mbps), changed).astype(jnp.float32)


def sample_randomized(key: jax.Array, model: SyntheticModel, length: int, r: Randomization):
    """``sample_synthetic`` with the changes of ``r``, drawn afresh for each trace. The base
    trace is the one ``sample_synthetic(key, ...)`` gives, so ``Randomization()`` changes
    nothing at all."""
    trace = sample_synthetic(key, model, length)
    if r.changes_nothing:
        return trace
    d = draw_randomization(jax.random.fold_in(key, 1), r, length)
    return trace.replace(bandwidth_mbps=apply_randomization(trace.bandwidth_mbps, d, r))
