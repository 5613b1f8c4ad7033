"""One step of the ``abr`` environment: downloading a chunk, and its reward.

``transition`` is the env's step (an RTT, the download, the wait while the buffer is full,
the linear-QoE reward), shared by ``ABR.step`` and the oracle MPC; it adds no delay noise, so
an episode replays exactly. The four steps, and where they depart from Pensieve's simulator:
docs/ENVS.md, "``abr``", "One step".
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.abr import clock
from envs.abr.clock import Link, TracePosition
from envs.abr.params import ABRParams
from envs.abr.traces import BYTES_PER_MBIT


class Transition(NamedTuple):
    """What downloading one chunk does (``transition``)."""

    position: TracePosition  # the trace clock where the download ended
    sleep_s: jax.Array  # the wait before the next request (the buffer above the cap)
    buffer_s: jax.Array  # after the download and the wait
    rebuffer_s: jax.Array
    download_time_s: jax.Array  # RTT included
    throughput_mbps: jax.Array  # chunk bytes over the download time
    reward: jax.Array


def transition(
    link: Link,
    params: ABRParams,
    position: TracePosition,
    idle_s: jax.Array,
    buffer_s: jax.Array,
    chunk: jax.Array,
    last_bitrate: jax.Array,
    bitrate: jax.Array,
) -> Transition:
    """One step's dynamics and reward (steps 1 to 4 of docs/ENVS.md, "One step"), from the trace
    clock at the end of the last download, the wait still due (``idle_s``), the buffer, the
    chunk index and the last bitrate. ``ABR.step`` steps through it, and so does the oracle MPC
    (``heuristics.py``, which plans with the true future of the trace), in its two halves."""
    start = request_start(link, params, position, idle_s)
    return deliver(link, params, start, buffer_s, chunk, last_bitrate, bitrate)


def request_start(
    link: Link, params: ABRParams, position: TracePosition, idle_s: jax.Array
) -> TracePosition:
    """Where the chunk's payload starts to flow: the last step's wait and this request's RTT
    are one stretch of idle trace time. It does not depend on the bitrate."""
    return clock.idle(link, position, idle_s + params.link_rtt_s)


def deliver(
    link: Link,
    params: ABRParams,
    start: TracePosition,
    buffer_s: jax.Array,
    chunk: jax.Array,
    last_bitrate: jax.Array,
    bitrate: jax.Array,
) -> Transition:
    """The rest of ``transition`` from where ``request_start`` left the trace clock."""
    nbytes = params.chunk_bytes[bitrate, jnp.minimum(chunk, params.num_chunks - 1)]
    position, transfer = clock.download(link, start, nbytes)
    download = params.link_rtt_s + transfer
    rebuffer = jnp.maximum(download - buffer_s, 0.0)
    buffer = jnp.maximum(buffer_s - download, 0.0) + params.chunk_duration_s
    excess = jnp.maximum(buffer - params.buffer_cap_s, 0.0)
    quantum = params.drain_quantum_s
    sleep = jnp.where(
        quantum > 0, jnp.ceil(excess / jnp.where(quantum > 0, quantum, 1.0)) * quantum, excess
    )
    mbps = params.bitrates_mbps
    change = jnp.where(chunk > 0, jnp.abs(mbps[bitrate] - mbps[last_bitrate]), 0.0)
    reward = mbps[bitrate] - params.rebuffer_penalty * rebuffer - params.smoothness_penalty * change
    throughput = nbytes / BYTES_PER_MBIT / jnp.maximum(download, 1e-12)
    return Transition(position, sleep, buffer - sleep, rebuffer, download, throughput, reward)
