"""The ``load_balance`` step's arithmetic: float32 sums with their rounding error kept, and the
search for the interval between arrivals in which a job finishes (docs/DESIGN.md)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def wrap(i: jax.Array, capacity: int) -> jax.Array:
    """``i % capacity`` for ``-capacity <= i < 2 * capacity``, without a division."""
    i = jnp.where(i >= capacity, i - capacity, i)
    return jnp.where(i < 0, i + capacity, i)


def two_sum(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``a + b`` and its exact rounding error (Knuth's TwoSum)."""
    total = a + b
    b_part = total - a
    return total, (a - (total - b_part)) + (b - b_part)


def fast_two_sum(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Renormalize ``a + b`` (|a| >= |b|) into a leading part and a small remainder."""
    total = a + b
    return total, b - (total - a)


def finishing_interval(
    arrival: jax.Array, job: jax.Array, sojourn: jax.Array, last_job: int
) -> jax.Array:
    """The first ``m >= job`` with ``arrival[m + 1] - arrival[job] >= sojourn``, else last_job.

    Two static searches (no data-dependent loop), picked by the backend at trace time: the
    k-ary search is the faster on a CPU, the binary search on a GPU (docs/DESIGN.md says why).
    Arrival times are compared as differences, which keeps the decision exact in float32.
    """
    if jax.default_backend() == "cpu":
        return kary_search(arrival, job, sojourn, last_job)
    return binary_search(arrival, job, sojourn, last_job)


def binary_search(arrival, job, sojourn, last_job):
    now = arrival[job]
    lo, hi = job, jnp.int32(last_job)
    for _ in range(max(1, math.ceil(math.log2(last_job + 1)))):
        mid = (lo + hi) // 2
        ends_by_then = arrival[jnp.minimum(mid + 1, last_job)] - now >= sojourn
        ends_by_then = ends_by_then | (mid == last_job)
        searching = lo < hi
        hi = jnp.where(searching & ends_by_then, mid, hi)
        lo = jnp.where(searching & ~ends_by_then, mid + 1, lo)
    return lo


def kary_search(arrival, job, sojourn, last_job):
    """``levels`` rounds of ``fanout`` comparisons, ``fanout ** levels >= num_jobs``: 2 rounds
    of at most 23 for 500 jobs, 4 for 100,000."""
    n = last_job + 1
    levels = max(1, math.ceil(math.log(n, 32)))
    fanout = max(2, math.ceil(n ** (1.0 / levels)))
    while fanout**levels < n:
        fanout += 1
    now = arrival[job]
    # ``start``: every arrival before it ends before the job does (or start == 0); the first
    # arrival at or after the job's completion lies in [start, start + fanout ** (level + 1)].
    start = jnp.int32(0)
    for level in reversed(range(levels)):
        stride = fanout**level
        if level == levels - 1:  # the top round starts at 0: a static strided slice
            index = stride * jnp.arange(fanout, dtype=jnp.int32)
            times = arrival[jnp.minimum(index, last_job)]
        elif level == 0 and fanout <= n:  # the last round: one contiguous window
            first = jnp.minimum(start, n - fanout)
            index = first + jnp.arange(fanout, dtype=jnp.int32)
            times = jax.lax.dynamic_slice(arrival, (first,), (fanout,))
        else:
            index = start + stride * jnp.arange(fanout, dtype=jnp.int32)
            times = arrival[jnp.minimum(index, last_job)]
        before = (index >= start) & (index < n) & (times - now < sojourn)
        below = jnp.sum(before, dtype=jnp.int32)
        step = below if level == 0 else jnp.maximum(below - 1, 0)
        start = start + stride * step
    # ``start`` is now the first arrival the job does not finish before (n if none); the
    # interval it finishes in ends there. Arrivals up to the job's own never count.
    return jnp.clip(jnp.maximum(start, job + 1) - 1, job, last_job)
