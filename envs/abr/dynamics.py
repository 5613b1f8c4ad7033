"""One step of the ``abr`` environment: downloading a chunk, and its reward.

For a chunk of ``b`` bytes at bitrate ``r`` (Pensieve's simulator, with the choices below):

1. The request waits ``link_rtt_s`` (80 ms, Pensieve's ``LINK_RTT``) of trace time, during which
   no payload flows; then the ``b`` bytes flow at ``bandwidth * packet_payload_portion`` (0.95,
   Pensieve's ``PACKET_PAYLOAD_PORTION``). ``download_time = link_rtt_s + transfer time``.
   Pensieve adds the RTT to the delay without moving its trace clock; here the trace clock is
   the wall clock, so the RTT's time passes on the trace. Set ``link_rtt_s=0`` and
   ``packet_payload_portion=1`` for the bare model, in which a chunk's download takes its
   bytes over the bandwidth and nothing more.
2. ``rebuffer = max(download_time - buffer, 0)``; ``buffer = max(buffer - download_time, 0) +
   chunk_duration_s``.
3. A buffer above ``buffer_cap_s`` (40 s) makes the client wait before its next request until
   the buffer is back at the cap: ``sleep = buffer - buffer_cap_s``. The video plays on while
   the client waits (``buffer -= sleep``, no rebuffering) and the trace clock advances by
   ``sleep``: the bandwidth of that time goes unused. Pensieve waits in ticks of 0.5 s
   (``DRAIN_BUFFER_SLEEP_TIME``), ``sleep = ceil(excess / 0.5) * 0.5``, leaving the buffer up to
   0.5 s below the cap: ``drain_quantum_s=0.5`` does that. The default, 0, keeps the episode a
   continuous function of the trace, so float32 rounding cannot flip a whole tick.
4. Reward (linear QoE, Pensieve section 5.1): ``r_mbps - rebuffer_penalty * rebuffer -
   smoothness_penalty * |r_mbps - previous r_mbps|``, with penalties 4.3 and 1 and no change
   penalty on the first chunk.

There is no multiplicative delay noise (Pensieve's training simulator draws one per chunk): the
episode is a deterministic function of the input sequence and the actions, which is what input
repeatability means. Where in the trace each download ends is ``envs.abr.clock``'s business.
``ABR.step`` steps through ``transition``, and so does the oracle MPC (``heuristics.py``).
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
    """One step's dynamics and reward (the module docstring, steps 1 to 4), from the trace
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
