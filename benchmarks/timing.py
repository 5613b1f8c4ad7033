"""Timing a jitted function: the first call compiles (and runs once), the later calls are
timed to ``block_until_ready``."""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax


class Timing(NamedTuple):
    compile_s: float  # the first call: compiling, plus one run
    times: list[float]  # seconds of each timed call
    first: Any  # what the first call returned

    @property
    def best(self) -> float:
        return min(self.times)

    @property
    def median(self) -> float:
        return statistics.median(self.times)


def compile_then_time(
    fn: Callable,
    *args: Any,
    repeats: int,
    max_seconds: float = math.inf,
    carry: Callable[[Any], tuple] | None = None,
) -> Timing:
    """Call ``fn(*args)`` once to compile it, then time ``repeats`` more calls (fewer once
    their total passes ``max_seconds``). ``carry(output)``, if given, makes each call's
    arguments from the previous call's output (a training state that moves on); by default
    every call gets ``args``."""
    t0 = time.perf_counter()
    out = first = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    times: list[float] = []
    for _ in range(repeats):
        if carry is not None:
            args = carry(out)
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        if sum(times) > max_seconds:
            break
    return Timing(compile_s, times, first)
