"""Heuristic policies of ``abr``: buffer-based (BBA), rate-based (RB) and robustMPC.

Each has ``envs.heuristics``' signature, ``policy(key, obs, state, params) -> action``, and reads
the env state (buffer, throughput history), as Pensieve's baselines read their simulator's.
``HEURISTICS`` names them for ``envs.heuristics.for_env("abr")``.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from envs.abr.env import MPC_WINDOW, THROUGHPUT_MEMORY, ABRParams, ABRState
from envs.abr.traces import _BYTES_PER_MBIT

MPC_HORIZON = 5  # robustMPC plans this many chunks ahead


def _harmonic_mean(values: jax.Array, valid: jax.Array) -> jax.Array:
    """Harmonic mean over the last axis of the valid entries (0 where none is valid)."""
    count = jnp.sum(valid, axis=-1)
    inverse = jnp.sum(jnp.where(valid, 1.0 / jnp.where(valid, values, 1.0), 0.0), axis=-1)
    return jnp.where(count > 0, count / jnp.where(count > 0, inverse, 1.0), 0.0)


def _throughput_window(state: ABRState) -> tuple[jax.Array, jax.Array]:
    """The last ``THROUGHPUT_MEMORY`` throughputs and which of them were measured."""
    chunk_index = state.chunk - THROUGHPUT_MEMORY + jnp.arange(THROUGHPUT_MEMORY)
    return state.throughput_mbps, chunk_index >= 0


def harmonic_mean_throughput(state: ABRState) -> jax.Array:
    """Harmonic mean of the last ``MPC_WINDOW`` (5) measured throughputs, Mbps (0 before any)."""
    values, valid = _throughput_window(state)
    return _harmonic_mean(values[-MPC_WINDOW:], valid[-MPC_WINDOW:])


def make_buffer_based(reservoir_s: float = 5.0, cushion_s: float = 10.0):
    """Buffer-based (BBA, Huang et al. 2014) as in Pensieve's BB baseline.

    The lowest bitrate while the buffer is below ``reservoir_s``, the highest from
    ``reservoir_s + cushion_s`` on, and in between the bitrate index growing linearly with the
    buffer: ``floor((num_bitrates - 1) * (buffer - reservoir) / cushion)``.
    """

    def buffer_based(key, obs, state, params) -> jax.Array:
        top = params.num_bitrates - 1
        level = jnp.floor(top * (state.buffer_s - reservoir_s) / cushion_s)
        return jnp.clip(level, 0, top).astype(jnp.int32)

    return buffer_based


buffer_based = make_buffer_based()


def rate_based(key, obs, state, params) -> jax.Array:
    """The highest bitrate not above the harmonic mean of the last 5 throughputs (the lowest if
    none is, or before the first chunk)."""
    estimate = harmonic_mean_throughput(state)
    fits = jnp.sum(params.bitrates_mbps <= estimate) - 1
    return jnp.where(state.chunk > 0, jnp.maximum(fits, 0), 0).astype(jnp.int32)


@functools.lru_cache(maxsize=4)
def _plans(num_bitrates: int, horizon: int) -> np.ndarray:
    """Every bitrate plan over the horizon, ``[num_bitrates ** horizon, horizon]``, in
    lexicographic order (``itertools.product``)."""
    return np.array(list(itertools.product(range(num_bitrates), repeat=horizon)), np.int32)


def robust_mpc_throughput(state: ABRState) -> jax.Array:
    """robustMPC's throughput prediction (Yin et al. 2015, as in Pensieve's ``mpc.py``).

    The harmonic mean of the last 5 throughputs divided by ``1 + max error``, the largest
    relative error ``|estimate_{d-1} - throughput_{d-1}| / throughput_{d-1}`` of the last 5
    decisions ``d`` (each decision's estimate being the harmonic mean at that decision). All of
    it is a function of the last 10 throughputs, which the env state keeps, so the heuristic
    needs no state of its own. The first decision after a chunk has error 0 (no past estimate).
    """
    values, valid = _throughput_window(state)
    k = np.arange(MPC_WINDOW)
    windows = k[:, None] + np.arange(MPC_WINDOW)[None, :]  # chunks d-6..d-2 for d = chunk-4+k
    past_estimate = _harmonic_mean(values[windows], valid[windows])
    actual = values[MPC_WINDOW + k]  # chunk d-1
    decision = state.chunk - (MPC_WINDOW - 1) + k
    has_error = decision >= 2
    error = jnp.abs(past_estimate - actual) / jnp.where(has_error, actual, 1.0)
    max_error = jnp.max(jnp.where(has_error, error, 0.0))
    return harmonic_mean_throughput(state) / (1.0 + max_error)


def mpc_plan_values(state: ABRState, params: ABRParams, throughput_mbps: jax.Array) -> jax.Array:
    """QoE of every plan of ``_plans`` over the next ``MPC_HORIZON`` chunks, at a constant
    throughput, with the env's buffer model (rebuffering, the cap; no RTT or waiting, which a
    throughput measured over whole downloads already folds in). Chunks past the end of the
    video count nothing."""
    plans = jnp.asarray(_plans(params.num_bitrates, MPC_HORIZON))
    mbps = params.bitrates_mbps
    buffer = jnp.full(plans.shape[0], state.buffer_s)
    previous = jnp.full(plans.shape[0], mbps[state.last_bitrate])
    has_previous = state.chunk > 0
    value = jnp.zeros(plans.shape[0], jnp.float32)
    for j in range(MPC_HORIZON):
        chunk = state.chunk + j
        bitrate = plans[:, j]
        nbytes = params.chunk_bytes[bitrate, jnp.minimum(chunk, params.num_chunks - 1)]
        download = nbytes / _BYTES_PER_MBIT / throughput_mbps
        rebuffer = jnp.maximum(download - buffer, 0.0)
        change = jnp.where(has_previous, jnp.abs(mbps[bitrate] - previous), 0.0)
        reward = (
            mbps[bitrate] - params.rebuffer_penalty * rebuffer - params.smoothness_penalty * change
        )
        in_video = chunk < params.num_chunks
        value = value + jnp.where(in_video, reward, 0.0)
        after = jnp.minimum(
            jnp.maximum(buffer - download, 0.0) + params.chunk_duration_s, params.buffer_cap_s
        )
        buffer = jnp.where(in_video, after, buffer)
        previous, has_previous = mbps[bitrate], True
    return value


def robust_mpc(key, obs, state, params) -> jax.Array:
    """robustMPC (Yin et al. 2015): enumerate all ``6 ** 5`` plans over the next 5 chunks in one
    vectorized evaluation at the robust throughput prediction, and take the first bitrate of the
    best plan (the first in lexicographic order among equals, as Pensieve's loop does). The
    lowest bitrate before the first chunk, when there is no throughput to predict from."""
    throughput = robust_mpc_throughput(state)
    values = mpc_plan_values(state, params, jnp.where(state.chunk > 0, throughput, 1.0))
    best = jnp.asarray(_plans(params.num_bitrates, MPC_HORIZON))[jnp.argmax(values), 0]
    return jnp.where(state.chunk > 0, best, 0).astype(jnp.int32)


HEURISTICS = {"buffer_based": buffer_based, "rate_based": rate_based, "robust_mpc": robust_mpc}
