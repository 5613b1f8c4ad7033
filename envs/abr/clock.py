"""The trace clock: where in the trace a download ends, exactly and cheaply.

A ``TracePosition`` (sample, seconds into it, whole periods) moves by two searches a step over
per-period sample starts and running totals of the bytes, kept as two-float sums so that
float32 stays precise however long the session. Each search first reads the ``WINDOW`` samples
from the position's own sample, a cursor that only moves forward within a period, and only when
the answer is not there falls back to O(log trace length) binary searches. The derivation:
docs/DESIGN.md, "``envs/abr/clock.py``".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.abr.traces import BYTES_PER_MBIT, Inputs

_BLOCK = 32  # entries per block of the two-stage search over a trace's samples (``_search``)
# entries from the cursor that ``_search_from`` reads before it searches (0: search only)
WINDOW = 16


@struct.dataclass
class Link:
    """What the link can deliver over one period of the trace (docs/DESIGN.md, the trace clock).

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


def _search_from(
    table: jax.Array, coarse: jax.Array, size: int, accept_of, args, cursor: jax.Array
) -> jax.Array:
    """``_search(table, coarse, size, accept_of(*args))``, looked for first after ``cursor``.

    The trace clock's cursor, the sample it is in, only moves forward within a period, and a
    step moves it by a few samples, so the answer is usually among the ``WINDOW`` entries from
    the cursor (or, past the period's end, from the table's start): they are read at once, and
    when ``accept`` holds at the first and fails at one of them, the answer is the last
    accepted one, with no dependent lookups. Otherwise ``_search`` finds it, inside a
    ``while_loop`` that runs its body at most once: under ``vmap`` the loop runs only in the
    steps where some env of the batch needs it (a ``cond`` would become a ``select``, and
    search in every step). The search builds its ``accept`` from ``args`` again, so that only
    the window's answer is carried into the loop, and is tied to the loop's carry, so that XLA
    does not hoist it out. For an ``accept`` that is true up to an index and false after it,
    both answers are the same index.
    """
    n = table.shape[0]
    width = min(WINDOW, n)
    if width == 0:
        return _search(table, coarse, size, accept_of(*args))
    first = jnp.clip(cursor, 0, n - width)
    j = first + jnp.arange(width)
    accepted = accept_of(*args)(jax.lax.dynamic_slice(table, (first,), (width,))) & (j < size)
    count = jnp.sum(accepted.astype(jnp.int32))
    # ``accept`` holds at the window's first entry if anywhere in it (count > 0): the count is
    # the window's one use, so that XLA fuses the window's read into it
    found = ((count > 0) | (first == 0)) & ((count < width) | (first + width >= size))

    def search(carry):
        _, table_, coarse_, args_ = jax.lax.optimization_barrier((carry, table, coarse, args))
        answer = _search(table_, coarse_, size, accept_of(*args_))
        return answer.astype(carry[0].dtype), jnp.bool_(True)

    start = (first + jnp.maximum(count - 1, 0), found)
    return jax.lax.while_loop(lambda carry: ~carry[1], search, start)[0]


def make_link(inputs: Inputs, payload_portion: jax.Array) -> Link:
    """The ``Link`` of a trace whose payload is ``payload_portion`` of its bandwidth."""
    n = inputs.time_s.shape[-1]
    real = jnp.arange(n) < inputs.length
    relative = inputs.time_s - inputs.time_s[0]
    period = relative[inputs.length - 1] + 1.0
    seg_start = jnp.append(jnp.where(real, relative, period), period)
    rate = jnp.where(real, inputs.bandwidth_mbps, 0.0) * (BYTES_PER_MBIT * payload_portion)
    seg_bytes = jnp.append(0.0, rate * jnp.diff(seg_start))
    cum_hi, cum_lo = jax.lax.associative_scan(_add2, (seg_bytes, jnp.zeros_like(seg_bytes)))
    cum_bytes = jax.lax.complex(cum_hi, cum_lo)
    return Link(seg_start, rate, cum_bytes, period, seg_start[:n:_BLOCK], cum_bytes[:n:_BLOCK])


def _unpack(packed: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A two-float sum stored as ``hi + i lo`` (``Link.cum_bytes``), as ``(hi, lo)``."""
    return jnp.real(packed), jnp.imag(packed)


def _query(link: Link, segment: jax.Array, seconds: jax.Array):
    """``_place``'s query: whether it wraps, the whole periods past the first, and the time
    ``query`` from ``base`` that the sample start must not pass."""
    to_end = link.period_s - link.seg_start[segment]
    wraps = seconds >= to_end
    beyond = jnp.maximum(seconds - to_end, 0.0)
    whole = jnp.floor(beyond / link.period_s)
    beyond = beyond - whole * link.period_s
    over = beyond >= link.period_s  # rounding
    beyond = jnp.maximum(jnp.where(over, beyond - link.period_s, beyond), 0.0)
    base = jnp.where(wraps, 0.0, link.seg_start[segment])
    query = jnp.where(wraps, beyond, seconds)
    return wraps, whole, over, base, query


def _place(link: Link, segment: jax.Array, seconds: jax.Array) -> TracePosition:
    """The position ``seconds`` (>= 0) after the start of ``segment``, in periods from there.

    Within the period the sample is found by a search over the sample starts taken relative to
    ``segment``'s (so that the offset found is a difference of nearby times); past the period's
    end, whole periods are counted off and the rest is found from the period's start.
    """
    wraps, whole, over, base, query = _query(link, segment, seconds)

    def accept_of(link, segment, seconds):
        _, _, _, base, query = _query(link, segment, seconds)
        return lambda t: t - base <= query

    cursor = jnp.where(wraps, 0, segment)
    i = _search_from(
        link.seg_start,
        link.seg_start_coarse,
        link.rate.shape[0],
        accept_of,
        (link, segment, seconds),
        cursor,
    )
    periods = jnp.where(wraps, 1 + whole.astype(jnp.int32) + over.astype(jnp.int32), 0)
    offset = jnp.maximum(query - (link.seg_start[i] - base), 0.0)
    return TracePosition(i, offset, periods)


def idle(link: Link, at: TracePosition, seconds: jax.Array) -> TracePosition:
    """Let ``seconds`` of trace time pass."""
    new = _place(link, at.segment, at.offset_s + seconds)
    return new.replace(periods=at.periods + new.periods)


def elapsed(link: Link, start: TracePosition, end: TracePosition) -> jax.Array:
    """Seconds of trace time from ``start`` to ``end``."""
    same_period = link.seg_start[end.segment] - link.seg_start[start.segment]
    return ((end.periods - start.periods) * link.period_s + same_period) + (
        end.offset_s - start.offset_s
    )


def _target(link: Link, at: TracePosition, nbytes: jax.Array):
    """``download``'s target, the bytes from the start of its period, and the whole periods."""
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
    return target, whole


def download(link: Link, at: TracePosition, nbytes: jax.Array) -> tuple[TracePosition, jax.Array]:
    """Download ``nbytes`` from ``at``; returns where it ends and the seconds it took.

    The download ends when the link has delivered ``target = (bytes from the start of at's
    period to at) + nbytes``: after the whole periods below ``target``, in the first sample
    whose end has delivered the rest, i.e. the last sample whose start has delivered less,
    which therefore has a positive rate. A search over the running total ``cum`` finds it, from
    ``at``'s sample (or the period's start, after whole periods).
    ``target`` and ``cum`` are two-float sums, so the remainder left for that sample is as
    precise as the bytes of this download, wherever in the period it happens.
    """
    size = link.rate.shape[0]
    cum = lambda i: _unpack(link.cum_bytes[i])
    target, whole = _target(link, at, nbytes)

    def accept_of(link, at, nbytes):
        target, _ = _target(link, at, nbytes)
        return lambda packed: _less2(_unpack(packed), target)

    cursor = jnp.where(whole > 0, 0, at.segment)
    segment = _search_from(
        link.cum_bytes, link.cum_bytes_coarse, size, accept_of, (link, at, nbytes), cursor
    )
    start_hi, start_lo = cum(segment)
    rest = (target[0] - start_hi) + (target[1] - start_lo)
    rate = link.rate[segment]
    duration = link.seg_start[segment + 1] - link.seg_start[segment]
    offset = jnp.where(rate > 0, rest / jnp.where(rate > 0, rate, 1.0), 0.0)
    end = TracePosition(
        segment, jnp.clip(offset, 0.0, duration), at.periods + whole.astype(jnp.int32)
    )
    return end, elapsed(link, at, end)


def start_position(inputs: Inputs, link: Link) -> TracePosition:
    start = jnp.mod(inputs.start_s, link.period_s)
    start = jnp.where(start >= link.period_s, 0.0, start)
    return _place(link, jnp.int32(0), start).replace(periods=jnp.int32(0))
