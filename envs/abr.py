"""Adaptive bitrate (ABR) video streaming (paper appendix J, after Pensieve, Mao et al. 2017).

A client streams a video of ``num_chunks`` chunks (the 490 four-second chunks of Envivio-Dash3),
each encoded at 6 bitrates (300, 750, 1200, 1850, 2850, 4300 kbps). Each step is one decision:
the bitrate of the next chunk. The exogenous input sequence is the network bandwidth, a trace
``Inputs(time_s, bandwidth_mbps, length, start_s)``: piecewise constant, sample ``i`` holding
for ``time_s[i + 1] - time_s[i]`` seconds (the last one for 1 s), the episode starting
``start_s`` seconds into the trace and wrapping around at its end (its period is
``time_s[length - 1] - time_s[0] + 1``). Zero-bandwidth samples are allowed (time passes, no
byte flows); a trace with no positive sample is rejected.

One step, for a chunk of ``b`` bytes at bitrate ``r`` (Pensieve's simulator, with the choices
below):

1. The request waits ``link_rtt_s`` (80 ms, Pensieve's ``LINK_RTT``) of trace time, during which
   no payload flows; then the ``b`` bytes flow at ``bandwidth * packet_payload_portion`` (0.95,
   Pensieve's ``PACKET_PAYLOAD_PORTION``). ``download_time = link_rtt_s + transfer time``.
   Pensieve adds the RTT to the delay without moving its trace clock; here the trace clock is
   the wall clock, so the RTT's time passes on the trace. Set ``link_rtt_s=0`` and
   ``packet_payload_portion=1`` for the bare model of ``shared/API.md``.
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
repeatability means. The episode ends after the last chunk (``episode_length = num_chunks``).

Observation, ``f32[25]`` (Pensieve's state, flattened; entries before the first chunk are 0):

==========  =================================================================================
``[0:8]``   measured throughput of the last 8 chunks, oldest first, in MB/s (Mbps / 8), each
            measured as chunk bytes over its whole download time (RTT included), as Pensieve
``[8:16]``  download time of the last 8 chunks, in units of 10 s
``[16]``    buffer level, in units of 10 s
``[17]``    chunks left / ``num_chunks``
``[18]``    the last chunk's bitrate / the top bitrate (0 before the first chunk)
``[19:25]`` the next chunk's size at each bitrate, in MB (0 after the last chunk)
==========  =================================================================================

``info``: ``chunk``, ``bitrate_kbps``, ``rebuffer_s``, ``buffer_s`` (after the step),
``download_time_s``, ``throughput_mbps``, ``sleep_s`` and ``wall_time_s`` (since the episode's
start, the end of this step's wait); all 0 for a step after ``done``.

Traces. ``trace_dir`` (default: the 80 bundled Norway HSDPA traces, ``envs/data/abr``) is a
folder of traces in Pensieve's text format, one ``time_seconds throughput_mbps`` line per
sample, every non-hidden file one trace. In file-name order, every fifth trace (indices 4, 9,
14, ...) is the test set and the others the training set: 64 and 16 for the Norway traces (a
folder of fewer than 5 traces serves all of them as both). ``input_source`` says what
``sample_inputs`` draws: ``"train"`` (a training trace, uniformly, from a uniform offset),
``"test"`` (the same from the test set) or ``"synthetic"`` (a fresh trace of ``max_trace_len``
one-second samples from a Markov-modulated model fit to the training traces; see
``fit_synthetic``), for unlimited training inputs. ``test_traces(params)`` gives the test set,
``test_inputs(key, params, num)`` draws from it.

Trace banks live in ``params`` (``train_traces`` and ``test_traces``, batched ``Inputs`` padded
to ``max_trace_len``, 512 by default, about 0.3 MB for the Norway set): ``sample_inputs`` stays
a pure function of ``(key, params)``, a jitted program takes the bank as an argument rather
than baking it in as a constant, and ``envs.make("abr", trace_dir=...)`` changes the data with
no change to the env object. Every ``Inputs`` of one env has the same padded length, so inputs
of any source batch and vmap together.

How downloads stay exact and cheap. The trace clock is a ``TracePosition``: a sample index, the
seconds already spent in that sample and a count of whole periods. At reset, once per input
sequence, the env sums the payload bytes over one period (``Link.cum_bytes``: the running total
before each sample, beside the sample start times). A download of ``b`` bytes ends where the
running total reaches the bytes delivered from the period's start to the current position plus
``b``: whole periods are counted off arithmetically, a binary search over the running total
finds the sample in which the rest completes (necessarily one of positive rate: outages are
stepped over), and the time into that sample is what is left over its rate. Idle time (the
RTT, the wait while the buffer is full) is placed the same way by a search over the sample
starts; a chunk's wait and the next request's RTT are one stretch of idle time. A step thus
costs two O(log trace length) searches, however slow the link and however many times the trace
wraps. Offsets within a sample are small, idle time is searched relative to the current
sample's start, and the running totals are two-float sums (``hi + lo``, added with ``TwoSum``),
so what is left for the final sample is as precise as the download's own bytes wherever in the
period it happens: each step rounds trace time by only ~1e-6 s in float32, however long the
session (time is never one growing float). Over a 490-chunk episode a float64 simulation of the
same trace and actions agrees to ~1e-4 s, ~1e-3 s where a jump in bandwidth amplifies the
rounding (``tests/test_abr.py``).
"""

from __future__ import annotations

import functools
import itertools
import math
from pathlib import Path
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.base import InputDrivenEnv, where_done

DATA_DIR = Path(__file__).parent / "data" / "abr"
NORWAY_TRACE_DIR = DATA_DIR / "traces" / "norway_hsdpa"
VIDEO_CHUNK_BYTES = DATA_DIR / "video" / "envivio_dash3_chunk_bytes.csv"

BITRATES_KBPS = (300.0, 750.0, 1200.0, 1850.0, 2850.0, 4300.0)
NUM_CHUNKS = 490
MIN_DRAIN_QUANTUM_S = 1e-6  # smaller ticks overflow ceil(excess / tick) in float32
MAX_TRACE_LEN = 512  # default padded length of a trace; the longest Norway trace has 267 samples
HISTORY_LEN = 8  # chunks of throughput / download-time history in the observation
TEST_EVERY = 5  # every fifth trace (in file-name order) is held out for testing
# robustMPC's estimate at decision t uses chunks t-5..t-1 and its error bound the errors of the
# last 5 estimates, so the state keeps the last 10 throughputs (the observation shows 8).
MPC_HORIZON = 5
MPC_WINDOW = 5
THROUGHPUT_MEMORY = 2 * MPC_WINDOW

_BYTES_PER_MBIT = 125_000.0
_MIN_SYNTHETIC_MBPS = 1e-3  # floor before taking logs when fitting the synthetic model
_BLOCK = 32  # entries per block of the two-stage search over a trace's samples (``_search``)


# --- inputs ------------------------------------------------------------------------------------
@struct.dataclass
class Inputs:
    """One exogenous input sequence: a bandwidth trace and where the episode starts in it.

    ``time_s`` and ``bandwidth_mbps`` hold ``length`` samples then padding (times at the end of
    the period, bandwidth 0), so that inputs of different traces batch. ``from_trace`` builds
    one from arrays (validating them, and shifting times so the first sample is at 0, which
    keeps float32 precision for traces recorded at large absolute times).
    """

    time_s: jax.Array  # f32[max_len], sample start times (increasing), then the period end
    bandwidth_mbps: jax.Array  # f32[max_len], >= 0, 0 in the padding
    length: jax.Array  # i32, the number of real samples
    start_s: jax.Array  # f32, offset of the episode's start into the trace, in [0, period)

    @classmethod
    def from_trace(
        cls,
        time_s: Any,
        bandwidth_mbps: Any,
        start: float = 0.0,
        max_len: int = MAX_TRACE_LEN,
    ) -> Inputs:
        """A trace from arrays; ``start`` (seconds into the trace) is taken modulo its period.

        To batch with the env's own inputs, ``max_len`` must be its ``params.max_trace_len``
        (``MAX_TRACE_LEN`` unless a ``trace_dir`` holds longer traces).
        """
        time, bw, length, start_s = _pad_trace(
            np.asarray(time_s, np.float64), np.asarray(bandwidth_mbps, np.float64), start, max_len
        )
        return cls(
            jnp.asarray(time, jnp.float32),
            jnp.asarray(bw, jnp.float32),
            jnp.int32(length),
            jnp.float32(start_s),
        )

    @property
    def max_len(self) -> int:
        return int(self.time_s.shape[-1])


def _check_trace(time_s: np.ndarray, bandwidth_mbps: np.ndarray) -> None:
    if time_s.ndim != 1 or bandwidth_mbps.ndim != 1:
        raise ValueError(
            f"trace: time_s and bandwidth_mbps must be 1-D, got shapes {time_s.shape} and "
            f"{bandwidth_mbps.shape}"
        )
    if time_s.shape != bandwidth_mbps.shape:
        raise ValueError(
            f"trace: time_s and bandwidth_mbps must have the same length, got {time_s.shape[0]} "
            f"and {bandwidth_mbps.shape[0]}"
        )
    if time_s.shape[0] < 1:
        raise ValueError("trace: need at least one sample")
    for name, x in (("time_s", time_s), ("bandwidth_mbps", bandwidth_mbps)):
        if not np.all(np.isfinite(x)):
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            raise ValueError(f"trace: {name}[{i}] is {x[i]}; values must be finite")
    if np.any(np.diff(time_s) <= 0):
        i = int(np.flatnonzero(np.diff(time_s) <= 0)[0]) + 1
        raise ValueError(
            f"trace: time_s must be strictly increasing, but time_s[{i}] = {time_s[i]} <= "
            f"time_s[{i - 1}] = {time_s[i - 1]}"
        )
    if np.any(bandwidth_mbps < 0):
        i = int(np.flatnonzero(bandwidth_mbps < 0)[0])
        raise ValueError(f"trace: bandwidth_mbps[{i}] = {bandwidth_mbps[i]} is negative")
    if not np.any(bandwidth_mbps > 0):
        raise ValueError(
            "trace: bandwidth_mbps has no positive sample, so no chunk would ever download"
        )


def _pad_trace(
    time_s: np.ndarray, bandwidth_mbps: np.ndarray, start: float, max_len: int
) -> tuple[np.ndarray, np.ndarray, int, float]:
    _check_trace(time_s, bandwidth_mbps)
    n = time_s.shape[0]
    if n > max_len:
        raise ValueError(
            f"trace: {n} samples exceed max_len = {max_len}; pass a larger max_len (or make the "
            f"env with max_trace_len >= {n})"
        )
    if not math.isfinite(float(start)):
        raise ValueError(f"trace: start must be finite, got {start!r}")
    relative = time_s - time_s[0]
    period = relative[-1] + 1.0
    time = np.concatenate([relative, np.full(max_len - n, period)])
    bw = np.concatenate([bandwidth_mbps, np.zeros(max_len - n)])
    return time, bw, n, float(start) % period


def load_trace(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a trace in Pensieve's text format: ``time_seconds throughput_mbps`` per line.

    Blank lines are skipped. Returns float64 ``(time_s, bandwidth_mbps)``; a malformed line or
    an invalid trace raises ``ValueError`` naming the file (and the line).
    """
    path = Path(path)
    times, bandwidths = [], []
    with path.open() as f:
        for lineno, line in enumerate(f, start=1):
            fields = line.split()
            if not fields:
                continue
            try:
                if len(fields) != 2:
                    raise ValueError
                t, bw = float(fields[0]), float(fields[1])
                if not (math.isfinite(t) and math.isfinite(bw)):
                    raise ValueError
            except ValueError:
                raise ValueError(
                    f"{path}, line {lineno}: expected 'time_seconds throughput_mbps' (two finite "
                    f"numbers), got {line.rstrip()!r}"
                ) from None
            times.append(t)
            bandwidths.append(bw)
    time_s, bandwidth_mbps = np.array(times), np.array(bandwidths)
    try:
        _check_trace(time_s, bandwidth_mbps)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return time_s, bandwidth_mbps


def load_trace_dir(trace_dir: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every non-hidden file of ``trace_dir`` as a trace, ``{file name: (time_s, bw)}``, sorted."""
    directory = Path(trace_dir)
    if not directory.is_dir():
        raise ValueError(f"trace_dir {str(directory)!r} does not exist or is not a folder")
    files = sorted(p for p in directory.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise ValueError(f"trace_dir {str(directory)!r} holds no trace files")
    return {p.name: load_trace(p) for p in files}


def split_train_test(names: list[str]) -> tuple[list[int], list[int]]:
    """Indices of the training and test traces: every fifth name in sorted order is held out."""
    order = sorted(range(len(names)), key=lambda i: names[i])
    test = [i for rank, i in enumerate(order) if rank % TEST_EVERY == TEST_EVERY - 1]
    train = [i for i in order if i not in test]
    return (train, train) if not test else (train, test)


def load_chunk_bytes(path: str | Path = VIDEO_CHUNK_BYTES) -> np.ndarray:
    """The video's chunk sizes, ``[num_bitrates, num_chunks]`` bytes ('#' lines are comments)."""
    rows = [
        [float(x) for x in line.split(",")]
        for line in Path(path).read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    return np.array(rows)


# --- the synthetic input process ---------------------------------------------------------------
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


def _window_means(time_s: np.ndarray, bandwidth_mbps: np.ndarray, window_s: float) -> np.ndarray:
    """Mean bandwidth over successive ``window_s`` windows of one period of a trace (float64)."""
    relative = time_s - time_s[0]
    period = relative[-1] + 1.0
    knots = np.append(relative, period)
    cum = np.concatenate([[0.0], np.cumsum(bandwidth_mbps * np.diff(knots))])
    edges = np.arange(int(period // window_s) + 1) * window_s
    return np.diff(np.interp(edges, knots, cum)) / window_s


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


# --- params and state --------------------------------------------------------------------------
@struct.dataclass
class ABRParams:
    bitrates_kbps: jax.Array  # f32[num_bitrates], increasing
    chunk_bytes: jax.Array  # f32[num_bitrates, num_chunks]
    chunk_duration_s: jax.Array  # seconds of video per chunk
    buffer_cap_s: jax.Array
    drain_quantum_s: jax.Array  # the client waits in ticks of this long (0: exactly)
    link_rtt_s: jax.Array
    packet_payload_portion: jax.Array  # payload share of the link's bandwidth
    rebuffer_penalty: jax.Array  # per second of rebuffering
    smoothness_penalty: jax.Array  # per Mbps of bitrate change
    train_traces: Inputs  # batched [num_train, max_trace_len], start 0
    test_traces: Inputs  # batched [num_test, max_trace_len], start 0
    synthetic: SyntheticModel
    num_chunks: int = struct.field(pytree_node=False, default=NUM_CHUNKS)
    num_bitrates: int = struct.field(pytree_node=False, default=len(BITRATES_KBPS))
    max_trace_len: int = struct.field(pytree_node=False, default=MAX_TRACE_LEN)
    input_source: str = struct.field(pytree_node=False, default="train")
    train_names: tuple[str, ...] = struct.field(pytree_node=False, default=())
    test_names: tuple[str, ...] = struct.field(pytree_node=False, default=())

    @property
    def bitrates_mbps(self) -> jax.Array:
        return self.bitrates_kbps / 1000.0


@struct.dataclass
class Link:
    """What the link can deliver over one period of the trace (see the module docstring).

    ``cum_bytes[i]`` is the payload delivered from the period's start to the start of sample
    ``i``, as an unevaluated sum of two floats ``hi + lo`` (``hi`` the sum rounded, ``lo`` what
    the rounding lost), so that bytes counted from anywhere in the period stay as precise as
    bytes counted from the current sample. The pair is stored as one complex number ``hi + i lo``
    only so that a single gather fetches both halves (half the gathers of the download's search).

    ``*_coarse`` hold every ``_BLOCK``-th entry, for the first stage of ``_search``.
    """

    seg_start: jax.Array  # f32[L + 1]: start of sample i within the period; then the period
    rate: jax.Array  # f32[L]: payload bytes per second during sample i (0 in the padding)
    cum_bytes: jax.Array  # complex[L + 1]: bytes before sample i (hi + i lo); [L]: the period's
    period_s: jax.Array  # f32
    seg_start_coarse: jax.Array  # f32[ceil(L / _BLOCK)]: seg_start[::_BLOCK] (of the first L)
    cum_bytes_coarse: jax.Array  # complex[ceil(L / _BLOCK)]: likewise


@struct.dataclass
class TracePosition:
    """A point of trace time: ``offset_s`` seconds into sample ``segment`` of period ``periods``.

    Offsets are small (at most a sample's duration), so float32 keeps them to ~1e-7 s however
    long the session; times between positions are differences of the trace's own sample times.
    """

    segment: jax.Array  # i32 in [0, length)
    offset_s: jax.Array  # f32 in [0, duration of the segment]
    periods: jax.Array  # i32


@struct.dataclass
class ABRState:
    inputs: Inputs
    link: Link
    start: TracePosition  # where the episode began
    position: TracePosition  # the trace clock at the end of the last download
    idle_s: jax.Array  # f32: trace time still to pass before the next request (the last wait)
    chunk: jax.Array  # i32: the next chunk to download (= chunks downloaded)
    buffer_s: jax.Array  # f32
    last_bitrate: jax.Array  # i32: the last chunk's bitrate index (0 before the first)
    throughput_mbps: jax.Array  # f32[THROUGHPUT_MEMORY]: the last chunks', most recent last
    download_time_s: jax.Array  # f32[HISTORY_LEN]: likewise
    done: jax.Array  # bool


# --- trace time --------------------------------------------------------------------------------
def _two_sum(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``a + b`` as its rounded value and the rounding error, exactly (Knuth's TwoSum)."""
    s = a + b
    b_part = s - a
    return s, (a - (s - b_part)) + (b - b_part)


def _add2(
    a: tuple[jax.Array, jax.Array], b: tuple[jax.Array, jax.Array]
) -> tuple[jax.Array, jax.Array]:
    """The sum of two unevaluated sums ``hi + lo``, renormalized (``|lo| <= ulp(hi) / 2``)."""
    s, e = _two_sum(a[0], b[0])
    e = e + (a[1] + b[1])
    hi = s + e
    return hi, e - (hi - s)


def _less2(a: tuple[jax.Array, jax.Array], b: tuple[jax.Array, jax.Array]) -> jax.Array:
    """``a < b`` for normalized unevaluated sums: their ``hi`` parts decide unless equal."""
    return (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))


def _last_index(pred, size: int) -> jax.Array:
    """The largest ``j < size`` with ``pred(j)``, for ``pred`` true up to an index and false
    after it (0 if it is false everywhere): a binary search of ``ceil(log2(size))`` probes.

    The probes run as a ``fori_loop`` rather than unrolled: unrolled, XLA fuses each probe's
    gather with the whole chain of index arithmetic before it, which on CPU made the step
    several times slower.
    """
    probes = max(size - 1, 1).bit_length()

    def probe(k, j):
        candidate = j + jnp.right_shift(1 << (probes - 1), k)
        inside = candidate < size
        return jnp.where(inside & pred(jnp.minimum(candidate, size - 1)), candidate, j)

    return jax.lax.fori_loop(0, probes, probe, jnp.int32(0))


def _search(table: jax.Array, coarse: jax.Array, size: int, accept) -> jax.Array:
    """The largest ``j < size`` whose entry ``table[j]`` is accepted, for ``accept`` true up to
    an index and false after it (0 if it is false everywhere).

    Two binary searches: over ``coarse = table[:size:_BLOCK]`` for the block, then within the
    block. ``accept`` computes its key from the gathered entry (an offset, a two-float
    comparison), so the keyed array is never built. The probes are as many as one search over
    the whole table, but the coarse table of every trace in a batch stays in cache, so fewer
    of them miss it.
    """
    block = _last_index(lambda m: accept(coarse[m]), coarse.shape[0]) * _BLOCK
    inside = lambda r: (block + r < size) & accept(table[jnp.minimum(block + r, size - 1)])
    return block + _last_index(inside, _BLOCK)


def _make_link(inputs: Inputs, params: ABRParams) -> Link:
    n = inputs.time_s.shape[-1]
    real = jnp.arange(n) < inputs.length
    relative = inputs.time_s - inputs.time_s[0]
    period = relative[inputs.length - 1] + 1.0
    seg_start = jnp.append(jnp.where(real, relative, period), period)
    rate = jnp.where(real, inputs.bandwidth_mbps, 0.0) * (
        _BYTES_PER_MBIT * params.packet_payload_portion
    )
    seg_bytes = jnp.append(0.0, rate * jnp.diff(seg_start))
    cum_hi, cum_lo = jax.lax.associative_scan(_add2, (seg_bytes, jnp.zeros_like(seg_bytes)))
    cum_bytes = jax.lax.complex(cum_hi, cum_lo)
    return Link(seg_start, rate, cum_bytes, period, seg_start[:n:_BLOCK], cum_bytes[:n:_BLOCK])


def _unpack(packed: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A two-float sum stored as ``hi + i lo`` (``Link.cum_bytes``), as ``(hi, lo)``."""
    return jnp.real(packed), jnp.imag(packed)


def _place(link: Link, segment: jax.Array, seconds: jax.Array) -> TracePosition:
    """The position ``seconds`` (>= 0) after the start of ``segment``, in periods from there.

    Within the period the sample is found by a search over the sample starts taken relative to
    ``segment``'s (so that the offset found is a difference of nearby times); past the period's
    end, whole periods are counted off and the rest is found from the period's start.
    """
    to_end = link.period_s - link.seg_start[segment]
    wraps = seconds >= to_end
    beyond = jnp.maximum(seconds - to_end, 0.0)
    whole = jnp.floor(beyond / link.period_s)
    beyond = beyond - whole * link.period_s
    over = beyond >= link.period_s  # rounding
    beyond = jnp.maximum(jnp.where(over, beyond - link.period_s, beyond), 0.0)
    base = jnp.where(wraps, 0.0, link.seg_start[segment])
    query = jnp.where(wraps, beyond, seconds)
    i = _search(
        link.seg_start, link.seg_start_coarse, link.rate.shape[0], lambda t: t - base <= query
    )
    periods = jnp.where(wraps, 1 + whole.astype(jnp.int32) + over.astype(jnp.int32), 0)
    offset = jnp.maximum(query - (link.seg_start[i] - base), 0.0)
    return TracePosition(i, offset, periods)


def _idle(link: Link, at: TracePosition, seconds: jax.Array) -> TracePosition:
    """Let ``seconds`` of trace time pass."""
    new = _place(link, at.segment, at.offset_s + seconds)
    return new.replace(periods=at.periods + new.periods)


def _elapsed(link: Link, start: TracePosition, end: TracePosition) -> jax.Array:
    """Seconds of trace time from ``start`` to ``end``."""
    same_period = link.seg_start[end.segment] - link.seg_start[start.segment]
    return ((end.periods - start.periods) * link.period_s + same_period) + (
        end.offset_s - start.offset_s
    )


def _download(link: Link, at: TracePosition, nbytes: jax.Array) -> tuple[TracePosition, jax.Array]:
    """Download ``nbytes`` from ``at``; returns where it ends and the seconds it took.

    The download ends when the link has delivered ``target = (bytes from the start of at's
    period to at) + nbytes``: after the whole periods below ``target``, in the first sample
    whose end has delivered the rest, i.e. the last sample whose start has delivered less,
    which therefore has a positive rate. A search over the running total ``cum`` finds it.
    ``target`` and ``cum`` are two-float sums, so the remainder left for that sample is as
    precise as the bytes of this download, wherever in the period it happens.
    """
    size = link.rate.shape[0]
    cum = lambda i: _unpack(link.cum_bytes[i])
    per_period = cum(size)
    target = _add2(cum(at.segment), (link.rate[at.segment] * at.offset_s + nbytes, 0.0))
    # Count off the whole periods, leaving target in (0, per_period]; the float estimate of
    # their number can be one off either way. whole * per_period is exact for one period, and
    # more than one means nbytes > per_period: it rounds no more than the download's bytes.
    whole = jnp.maximum(jnp.ceil(target[0] / per_period[0]) - 1.0, 0.0)
    target = _add2(target, (-whole * per_period[0], -whole * per_period[1]))
    under = (target[0] <= 0.0) & (whole > 0)
    over = _less2(per_period, target)
    shift = over.astype(whole.dtype) - under.astype(whole.dtype)
    whole = whole + shift
    target = _add2(target, (-shift * per_period[0], -shift * per_period[1]))

    below = lambda packed: _less2(_unpack(packed), target)
    segment = _search(link.cum_bytes, link.cum_bytes_coarse, size, below)
    start_hi, start_lo = cum(segment)
    rest = (target[0] - start_hi) + (target[1] - start_lo)
    rate = link.rate[segment]
    duration = link.seg_start[segment + 1] - link.seg_start[segment]
    offset = jnp.where(rate > 0, rest / jnp.where(rate > 0, rate, 1.0), 0.0)
    end = TracePosition(
        segment, jnp.clip(offset, 0.0, duration), at.periods + whole.astype(jnp.int32)
    )
    return end, _elapsed(link, at, end)


def _start_position(inputs: Inputs, link: Link) -> TracePosition:
    start = jnp.mod(inputs.start_s, link.period_s)
    start = jnp.where(start >= link.period_s, 0.0, start)
    return _place(link, jnp.int32(0), start).replace(periods=jnp.int32(0))


# --- the environment ---------------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _trace_sets(trace_dir: str, max_len: int | None, num_states: int) -> dict[str, Any]:
    """Load, split, pad and fit once per (folder, length, states): numpy arrays and names."""
    traces = load_trace_dir(trace_dir)
    names = list(traces)
    longest = max(len(t) for t, _ in traces.values())
    if max_len is None:
        max_len = max(MAX_TRACE_LEN, longest)
    elif longest > max_len:
        raise ValueError(
            f"max_trace_len = {max_len} is shorter than the longest trace in {trace_dir!r} "
            f"({longest} samples)"
        )
    train, test = split_train_test(names)

    def bank(indices):
        padded = [_pad_trace(*traces[names[i]], 0.0, max_len) for i in indices]
        return {
            "time_s": np.stack([p[0] for p in padded]),
            "bandwidth_mbps": np.stack([p[1] for p in padded]),
            "length": np.array([p[2] for p in padded]),
            "start_s": np.zeros(len(padded)),
        }

    return {
        "max_len": max_len,
        "train": bank(train),
        "test": bank(test),
        "train_names": tuple(names[i] for i in train),
        "test_names": tuple(names[i] for i in test),
        "synthetic": fit_synthetic([traces[names[i]] for i in train], num_states),
    }


def _as_inputs(bank: dict[str, np.ndarray]) -> Inputs:
    return Inputs(
        time_s=jnp.asarray(bank["time_s"], jnp.float32),
        bandwidth_mbps=jnp.asarray(bank["bandwidth_mbps"], jnp.float32),
        length=jnp.asarray(bank["length"], jnp.int32),
        start_s=jnp.asarray(bank["start_s"], jnp.float32),
    )


def _sample_from_bank(key: jax.Array, bank: Inputs) -> Inputs:
    """A uniformly drawn trace of the bank, from a uniform offset into it."""
    k_trace, k_start = jax.random.split(key)
    i = jax.random.randint(k_trace, (), 0, bank.length.shape[0])
    trace = jax.tree.map(lambda x: x[i], bank)
    period = trace.time_s[trace.length - 1] - trace.time_s[0] + 1.0
    return trace.replace(start_s=jax.random.uniform(k_start) * period)


INPUT_SOURCES = ("train", "test", "synthetic")


class ABR(InputDrivenEnv):
    """``abr``; see the module docstring."""

    discrete = True
    name = "abr"
    reward_description = "total QoE of a video session, linear QoE in Mbps (higher is better)"

    def make_params(
        self,
        trace_dir: str | Path | None = None,
        input_source: str = "train",
        num_chunks: int = NUM_CHUNKS,
        max_trace_len: int | None = None,
        chunk_duration_s: float = 4.0,
        buffer_cap_s: float = 40.0,
        drain_quantum_s: float = 0.0,
        link_rtt_s: float = 0.08,
        packet_payload_portion: float = 0.95,
        rebuffer_penalty: float = 4.3,
        smoothness_penalty: float = 1.0,
        synthetic_states: int = 8,
    ) -> ABRParams:
        if input_source not in INPUT_SOURCES:
            raise ValueError(f"input_source must be one of {INPUT_SOURCES}, got {input_source!r}")
        chunk_bytes = load_chunk_bytes()
        if not isinstance(num_chunks, int | np.integer) or not 1 <= num_chunks <= len(
            chunk_bytes[0]
        ):
            raise ValueError(
                f"num_chunks must be an integer in [1, {len(chunk_bytes[0])}] (the video's "
                f"length), got {num_chunks!r}"
            )
        if max_trace_len is not None and (
            not isinstance(max_trace_len, int | np.integer) or max_trace_len < 1
        ):
            raise ValueError(f"max_trace_len must be an integer >= 1, got {max_trace_len!r}")
        if not isinstance(synthetic_states, int | np.integer) or synthetic_states < 1:
            raise ValueError(f"synthetic_states must be an integer >= 1, got {synthetic_states!r}")
        for name, v, low, strict in (
            ("chunk_duration_s", chunk_duration_s, 0.0, True),
            ("buffer_cap_s", buffer_cap_s, 0.0, True),
            ("drain_quantum_s", drain_quantum_s, 0.0, False),
            ("link_rtt_s", link_rtt_s, 0.0, False),
            ("packet_payload_portion", packet_payload_portion, 0.0, True),
            ("rebuffer_penalty", rebuffer_penalty, 0.0, False),
            ("smoothness_penalty", smoothness_penalty, 0.0, False),
        ):
            v = float(v)
            if not math.isfinite(v) or v < low or (strict and v == low):
                raise ValueError(
                    f"{name} must be finite and {'>' if strict else '>='} {low}, got {v!r}"
                )
        if packet_payload_portion > 1.0:
            raise ValueError(
                f"packet_payload_portion must be at most 1, got {packet_payload_portion!r}"
            )
        if 0.0 < drain_quantum_s < MIN_DRAIN_QUANTUM_S:
            raise ValueError(
                f"drain_quantum_s must be 0 (exact waits) or at least {MIN_DRAIN_QUANTUM_S} s, "
                f"got {drain_quantum_s!r}: a tinier tick overflows the count of ticks in float32"
            )
        if drain_quantum_s > buffer_cap_s:
            raise ValueError(
                f"drain_quantum_s ({drain_quantum_s}) must not exceed buffer_cap_s "
                f"({buffer_cap_s}): a wait could then empty the buffer"
            )
        directory = NORWAY_TRACE_DIR if trace_dir is None else Path(trace_dir)
        sets = _trace_sets(str(directory.resolve()), max_trace_len, int(synthetic_states))
        f32 = jnp.float32
        return ABRParams(
            bitrates_kbps=jnp.asarray(BITRATES_KBPS, f32),
            chunk_bytes=jnp.asarray(chunk_bytes[:, :num_chunks], f32),
            chunk_duration_s=f32(chunk_duration_s),
            buffer_cap_s=f32(buffer_cap_s),
            drain_quantum_s=f32(drain_quantum_s),
            link_rtt_s=f32(link_rtt_s),
            packet_payload_portion=f32(packet_payload_portion),
            rebuffer_penalty=f32(rebuffer_penalty),
            smoothness_penalty=f32(smoothness_penalty),
            train_traces=_as_inputs(sets["train"]),
            test_traces=_as_inputs(sets["test"]),
            synthetic=SyntheticModel(
                **{k: jnp.asarray(v, f32) for k, v in sets["synthetic"].items()}
            ),
            num_chunks=int(num_chunks),
            num_bitrates=len(BITRATES_KBPS),
            max_trace_len=int(sets["max_len"]),
            input_source=input_source,
            train_names=sets["train_names"],
            test_names=sets["test_names"],
        )

    # --- inputs ---------------------------------------------------------------------------------
    def sample_inputs(self, key: jax.Array, params: ABRParams) -> Inputs:
        """A trace of ``params.input_source`` (see the module docstring)."""
        if params.input_source == "synthetic":
            return sample_synthetic(key, params.synthetic, params.max_trace_len)
        bank = params.test_traces if params.input_source == "test" else params.train_traces
        return _sample_from_bank(key, bank)

    def test_traces(self, params: ABRParams) -> Inputs:
        """The held-out traces, batched, each from its start."""
        return params.test_traces

    def test_inputs(self, key: jax.Array, params: ABRParams, num: int) -> Inputs:
        """``num`` random (held-out trace, offset) draws: the unseen test inputs."""
        if num < 1:
            raise ValueError(f"test_inputs: num must be >= 1, got {num!r}")
        keys = jax.random.split(key, num)
        return jax.vmap(_sample_from_bank, in_axes=(0, None))(keys, params.test_traces)

    def validate_inputs(self, inputs: Inputs, params: ABRParams) -> None:
        time, bw = (
            np.asarray(inputs.time_s, np.float64),
            np.asarray(inputs.bandwidth_mbps, np.float64),
        )
        length, start = np.asarray(inputs.length), np.asarray(inputs.start_s, np.float64)
        if time.ndim != 1 or length.ndim != 0 or start.ndim != 0:
            raise ValueError(
                f"Inputs: expected one trace (time_s 1-D, length and start_s scalars), got shapes "
                f"{time.shape}, {length.shape}, {start.shape}"
            )
        n = int(length)
        if not 1 <= n <= time.shape[0]:
            raise ValueError(
                f"Inputs: length = {n} must be in [1, {time.shape[0]}] (time_s's size)"
            )
        _check_trace(time[:n], bw[:n])
        period = time[n - 1] - time[0] + 1.0
        if not (np.isfinite(start) and 0.0 <= start < period + 1e-3):
            raise ValueError(f"Inputs: start_s = {float(start)} must be in [0, period = {period})")

    # --- dynamics -------------------------------------------------------------------------------
    def reset(
        self, key: jax.Array, params: ABRParams, inputs: Inputs
    ) -> tuple[jax.Array, ABRState]:
        chex.assert_rank([inputs.time_s, inputs.bandwidth_mbps], 1)
        link = _make_link(inputs, params)
        # float32 inputs (``from_trace``) run in float32; float64 ones, under jax.enable_x64,
        # in float64 (which the tests use to check the algorithm apart from rounding).
        dtype = link.seg_start.dtype
        start = _start_position(inputs, link)
        state = ABRState(
            inputs=inputs,
            link=link,
            start=start,
            position=start,
            idle_s=jnp.zeros((), dtype),
            chunk=jnp.int32(0),
            buffer_s=jnp.zeros((), dtype),
            last_bitrate=jnp.int32(0),
            throughput_mbps=jnp.zeros(THROUGHPUT_MEMORY, dtype),
            download_time_s=jnp.zeros(HISTORY_LEN, dtype),
            done=jnp.bool_(False),
        )
        return self._observation(state, params), state

    def step(
        self, key: jax.Array, state: ABRState, action: jax.Array, params: ABRParams
    ) -> tuple[jax.Array, ABRState, jax.Array, jax.Array, dict[str, jax.Array]]:
        link, live, chunk = state.link, ~state.done, state.chunk
        bitrate = jnp.clip(jnp.asarray(action).astype(jnp.int32), 0, params.num_bitrates - 1)
        nbytes = params.chunk_bytes[bitrate, jnp.minimum(chunk, params.num_chunks - 1)]

        # The last step's wait and this request's RTT are one stretch of idle trace time.
        position = _idle(link, state.position, state.idle_s + params.link_rtt_s)
        position, transfer = _download(link, position, nbytes)
        download = params.link_rtt_s + transfer
        rebuffer = jnp.maximum(download - state.buffer_s, 0.0)
        buffer = jnp.maximum(state.buffer_s - download, 0.0) + params.chunk_duration_s
        excess = jnp.maximum(buffer - params.buffer_cap_s, 0.0)
        quantum = params.drain_quantum_s
        sleep = jnp.where(
            quantum > 0, jnp.ceil(excess / jnp.where(quantum > 0, quantum, 1.0)) * quantum, excess
        )
        buffer = buffer - sleep

        mbps = params.bitrates_mbps
        change = jnp.where(chunk > 0, jnp.abs(mbps[bitrate] - mbps[state.last_bitrate]), 0.0)
        reward = (
            mbps[bitrate] - params.rebuffer_penalty * rebuffer - params.smoothness_penalty * change
        )
        throughput = nbytes / _BYTES_PER_MBIT / jnp.maximum(download, 1e-12)
        new = ABRState(
            inputs=state.inputs,
            link=link,
            start=state.start,
            position=position,
            idle_s=sleep,
            chunk=chunk + 1,
            buffer_s=buffer,
            last_bitrate=bitrate,
            throughput_mbps=jnp.append(state.throughput_mbps[1:], throughput),
            download_time_s=jnp.append(state.download_time_s[1:], download),
            done=chunk + 1 >= params.num_chunks,
        )
        new = where_done(state.done, state, new)
        wall = _elapsed(link, state.start, position) + sleep
        zero_if_done = lambda x: jnp.where(live, x, jnp.zeros_like(x))
        info = {
            "chunk": chunk,
            "bitrate_kbps": zero_if_done(params.bitrates_kbps[bitrate]),
            "rebuffer_s": zero_if_done(rebuffer),
            "buffer_s": zero_if_done(buffer),
            "download_time_s": zero_if_done(download),
            "throughput_mbps": zero_if_done(throughput),
            "sleep_s": zero_if_done(sleep),
            "wall_time_s": zero_if_done(wall),
        }
        return self._observation(new, params), new, zero_if_done(reward), new.done, info

    def _observation(self, state: ABRState, params: ABRParams) -> jax.Array:
        chunk = state.chunk
        mbps = params.bitrates_mbps
        last = jnp.where(chunk > 0, mbps[state.last_bitrate] / mbps[-1], 0.0)
        next_sizes = jnp.where(
            chunk < params.num_chunks,
            params.chunk_bytes[:, jnp.minimum(chunk, params.num_chunks - 1)] / 1e6,
            0.0,
        )
        return jnp.concatenate(
            [
                state.throughput_mbps[-HISTORY_LEN:] / 8.0,
                state.download_time_s / 10.0,
                jnp.stack(
                    [
                        state.buffer_s / 10.0,
                        (params.num_chunks - chunk) / params.num_chunks,
                        last,
                    ]
                ),
                next_sizes,
            ]
        ).astype(jnp.float32)

    # --- sizes ----------------------------------------------------------------------------------
    def observation_size(self, params: ABRParams) -> int:
        return 2 * HISTORY_LEN + 3 + params.num_bitrates

    def num_actions(self, params: ABRParams) -> int:
        return params.num_bitrates

    def episode_length(self, params: ABRParams) -> int:
        return params.num_chunks

    # --- what input-dependent baselines may see -------------------------------------------------
    def input_features(self, inputs: Inputs, params: ABRParams) -> jax.Array:
        """Row t: the trace's mean bandwidth (Mbps) over ``[start + 4t, start + 4(t + 1))``.

        Chunk ``t`` is requested about ``t`` chunk durations into the episode once the buffer is
        full (and earlier during start-up), so successive chunk-long windows from the offset are
        a fixed, action-independent summary of the bandwidth each decision meets. Shape
        ``f32[num_chunks, 1]``.
        """
        link = _make_link(inputs, params)
        cum_bytes = jnp.real(link.cum_bytes)
        t = jnp.mod(inputs.start_s, link.period_s) + params.chunk_duration_s * jnp.arange(
            params.num_chunks + 1, dtype=jnp.float32
        )
        whole = jnp.floor(t / link.period_s)
        within = t - whole * link.period_s
        last = link.rate.shape[0] - 1
        i = jnp.clip(jnp.searchsorted(link.seg_start, within, side="right") - 1, 0, last)
        delivered = (
            whole * cum_bytes[-1] + cum_bytes[i] + link.rate[i] * (within - link.seg_start[i])
        )
        scale = _BYTES_PER_MBIT * params.packet_payload_portion * params.chunk_duration_s
        return (jnp.diff(delivered) / scale)[:, None]

    def reward_scale(self, params: ABRParams) -> float:
        """The penalty of one second of rebuffering (4.3), which equals the top bitrate in Mbps:
        the size of a good chunk's reward and of a bad one's."""
        return float(params.rebuffer_penalty)


# --- heuristics (envs.heuristics signature: policy(key, obs, state, params) -> action) ---------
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
