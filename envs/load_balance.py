"""Load balancing over heterogeneous servers (paper section 3 and appendix J).

Each job arrival is one decision: send it to one of ``num_servers`` FIFO servers. The input
sequence is the job list, ``Inputs(arrival_time, job_size)``, so recorded job lists replay
exactly; a step's reward is minus the jobs-in-system integral up to the next arrival.
Dynamics, observation and the registered settings: docs/ENVS.md; the exact O(K + log N) step
(calendar, far-booking rings, float32): docs/DESIGN.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.base import InputDrivenEnv
from envs.load_balance_ops import fast_two_sum, finishing_interval, two_sum, wrap


@struct.dataclass
class Inputs:
    """One exogenous input sequence: the jobs, in arrival order.

    ``arrival_time`` is absolute and non-decreasing, ``job_size`` non-negative, both of length
    ``num_jobs``. Build from your own arrays with ``Inputs.create`` (which validates).
    """

    arrival_time: jax.Array  # f32[num_jobs]
    job_size: jax.Array  # f32[num_jobs]

    @classmethod
    def create(cls, arrival_time: Any, job_size: Any) -> Inputs:
        arrival_time = np.asarray(arrival_time, dtype=np.float64)
        job_size = np.asarray(job_size, dtype=np.float64)
        _check_inputs(arrival_time, job_size)
        return cls(jnp.asarray(arrival_time, jnp.float32), jnp.asarray(job_size, jnp.float32))

    @property
    def num_jobs(self) -> int:
        return int(self.arrival_time.shape[-1])


def _check_inputs(arrival_time: np.ndarray, job_size: np.ndarray) -> None:
    if arrival_time.ndim != 1 or job_size.ndim != 1:
        raise ValueError(
            f"Inputs: arrival_time and job_size must be 1-D, got shapes {arrival_time.shape} "
            f"and {job_size.shape}"
        )
    if arrival_time.shape != job_size.shape:
        raise ValueError(
            f"Inputs: arrival_time and job_size must have the same length, got "
            f"{arrival_time.shape[0]} and {job_size.shape[0]}"
        )
    if arrival_time.shape[0] < 1:
        raise ValueError("Inputs: need at least one job")
    for name, x in (("arrival_time", arrival_time), ("job_size", job_size)):
        if not np.all(np.isfinite(x)):
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            raise ValueError(f"Inputs: {name}[{i}] is {x[i]}; values must be finite")
    if np.any(np.diff(arrival_time) < 0):
        i = int(np.flatnonzero(np.diff(arrival_time) < 0)[0]) + 1
        raise ValueError(
            f"Inputs: arrival_time must be non-decreasing, but arrival_time[{i}] = "
            f"{arrival_time[i]} < arrival_time[{i - 1}] = {arrival_time[i - 1]}"
        )
    if np.any(job_size < 0):
        i = int(np.flatnonzero(job_size < 0)[0])
        raise ValueError(f"Inputs: job_size[{i}] = {job_size[i]} is negative; sizes must be >= 0")


@struct.dataclass
class LoadBalanceParams:
    service_rates: jax.Array  # f32[num_servers], work units per time unit
    mean_interarrival: jax.Array  # mean gap of the Poisson arrival process
    job_size_scale: jax.Array  # Pareto scale x_m (the smallest size)
    job_size_shape: jax.Array  # Pareto shape alpha (> 1 for a finite mean)
    num_servers: int = struct.field(pytree_node=False, default=10)
    num_jobs: int = struct.field(pytree_node=False, default=500)
    # the calendar's intervals and each server's ring of far bookings (docs/DESIGN.md);
    # make_params caps both at num_jobs, and max_queue is 0 when window == num_jobs
    window: int = struct.field(pytree_node=False, default=500)
    max_queue: int = struct.field(pytree_node=False, default=0)

    @property
    def mean_job_size(self) -> jax.Array:
        a = self.job_size_shape
        return self.job_size_scale * a / (a - 1.0)

    @property
    def load(self) -> jax.Array:
        """Offered load: arriving work per unit time over the total service rate."""
        return self.mean_job_size / self.mean_interarrival / jnp.sum(self.service_rates)


@struct.dataclass
class LoadBalanceState:
    """One episode's state. Its size does not grow with the episode: besides the input
    sequence (read only; ``job`` is the cursor into it) it holds a few numbers per server, a
    calendar of ``window`` intervals and, per server, a ring of ``max_queue`` far bookings
    (docs/DESIGN.md)."""

    inputs: Inputs
    job: jax.Array  # i32: index of the job arriving now, the decision at hand
    work_left: jax.Array  # f32[K]: work queued at each server at arrival_time[job]
    work_error: jax.Array  # f32[K]: the rounding error of work_left (compensated summation)
    queue_length: jax.Array  # i32[K]: jobs at each server at arrival_time[job]
    # The calendar: row m % window for the intervals m in [job, job + window).
    completions: jax.Array  # int[window, K]: jobs of server k finishing in interval m
    partial: jax.Array  # f32[window]: sum of (completion - arrival_time[m]) over interval m
    # Far bookings, per server a FIFO ring: far[k, (far_head[k] + i) % max_queue] for
    # i < far_count[k], each entry (interval m, jobs, the float32 bits of their summed
    # completion - arrival_time[m]), m strictly increasing; far_first[k] and far_last[k] are
    # copies of the oldest and the newest entry.
    far: jax.Array  # i32[K, max_queue, 3]
    far_head: jax.Array  # i32[K]
    far_count: jax.Array  # i32[K]: entries (each of one or more jobs)
    far_first: jax.Array  # i32[K, 3]
    far_last: jax.Array  # i32[K, 3]
    overflow: jax.Array  # bool: a ring outgrew max_queue; every reward from then on is NaN
    done: jax.Array  # bool


BOUNDED_WINDOW = 512
"""A ``window`` that bounds the state (not the default, which is ``num_jobs``): a state of about
``BOUNDED_WINDOW * (2 * K + 4) + 12 * K * max_queue`` bytes whatever the episode's length."""

DEFAULT_MAX_QUEUE = 256
"""``max_queue`` when ``make_params`` is not given one (at most ``num_jobs``)."""


# The offered loads at which ``LoadBalance.reward_scale`` is still a scale of the rewards
# (``reward_scale_problem``).
LOAD_RANGE = (1e-6, 1e6)


def _count_dtype(num_jobs: int) -> jnp.dtype:
    return jnp.int16 if num_jobs < 2**15 else jnp.int32


class LoadBalance(InputDrivenEnv):
    """``load_balance`` and ``load_balance_2``; docs/ENVS.md has its dynamics."""

    discrete = True
    name = "load_balance"
    reward_description = (
        "total reward = minus the jobs' time in the system (completion - arrival) summed "
        "over jobs, in time units (higher is better)"
    )

    def make_params(
        self,
        num_servers: int = 10,
        service_rates: Sequence[float] | None = None,
        num_jobs: int = 500,
        mean_interarrival: float = 55.0,
        job_size_scale: float = 100.0,
        job_size_shape: float = 1.5,
        window: int | None = None,
        max_queue: int | None = None,
    ) -> LoadBalanceParams:
        if not isinstance(num_servers, int | np.integer) or num_servers < 1:
            raise ValueError(f"num_servers must be an integer >= 1, got {num_servers!r}")
        if not isinstance(num_jobs, int | np.integer) or num_jobs < 1:
            raise ValueError(f"num_jobs must be an integer >= 1, got {num_jobs!r}")
        for name, v in (("window", window), ("max_queue", max_queue)):
            if v is not None and (not isinstance(v, int | np.integer) or v < 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        window = int(num_jobs) if window is None else min(int(window), int(num_jobs))
        max_queue = min(int(DEFAULT_MAX_QUEUE if max_queue is None else max_queue), int(num_jobs))
        if window == num_jobs:  # the calendar holds the whole episode: nothing is ever far
            max_queue = 0
        if service_rates is None:
            service_rates = np.linspace(0.15, 1.05, num_servers)
        rates = np.asarray(service_rates, dtype=np.float64)
        if rates.shape != (num_servers,):
            raise ValueError(
                f"service_rates must have one rate per server ({num_servers}), got shape "
                f"{rates.shape}"
            )
        if not np.all(np.isfinite(rates)) or np.any(rates <= 0):
            raise ValueError(f"service_rates must all be finite and > 0, got {rates.tolist()}")
        for name, v, low in (
            ("mean_interarrival", mean_interarrival, 0.0),
            ("job_size_scale", job_size_scale, 0.0),
            ("job_size_shape", job_size_shape, 1.0),
        ):
            if not math.isfinite(float(v)) or float(v) <= low:
                raise ValueError(f"{name} must be finite and > {low}, got {v!r}")
        return LoadBalanceParams(
            service_rates=jnp.asarray(rates, jnp.float32),
            mean_interarrival=jnp.float32(mean_interarrival),
            job_size_scale=jnp.float32(job_size_scale),
            job_size_shape=jnp.float32(job_size_shape),
            num_servers=int(num_servers),
            num_jobs=int(num_jobs),
            window=window,
            max_queue=max_queue,
        )

    def sample_inputs(self, key: jax.Array, params: LoadBalanceParams) -> Inputs:
        """Poisson arrivals (exponential gaps) and Pareto(scale, shape) job sizes."""
        k_gap, k_size = jax.random.split(key)
        gaps = jax.random.exponential(k_gap, (params.num_jobs,)) * params.mean_interarrival
        sizes = jax.random.pareto(k_size, params.job_size_shape, (params.num_jobs,))
        # XLA's parallel prefix sum can round a later partial sum below an earlier one in
        # long float32 sequences; cummax restores the non-decreasing order the env promises.
        arrival = jax.lax.cummax(jnp.cumsum(gaps))
        return Inputs(arrival, sizes * params.job_size_scale)

    def validate_inputs(self, inputs: Inputs, params: LoadBalanceParams) -> None:
        arrival, size = np.asarray(inputs.arrival_time), np.asarray(inputs.job_size)
        _check_inputs(arrival, size)
        if arrival.shape[0] != params.num_jobs:
            raise ValueError(
                f"Inputs hold {arrival.shape[0]} jobs but params.num_jobs is {params.num_jobs}; "
                f"make the env with num_jobs={arrival.shape[0]}"
            )

    def reset(
        self, key: jax.Array, params: LoadBalanceParams, inputs: Inputs
    ) -> tuple[jax.Array, LoadBalanceState]:
        chex.assert_shape([inputs.arrival_time, inputs.job_size], (params.num_jobs,))
        k, w = params.num_servers, params.window
        state = LoadBalanceState(
            inputs=inputs,
            job=jnp.int32(0),
            work_left=jnp.zeros(k, jnp.float32),
            work_error=jnp.zeros(k, jnp.float32),
            queue_length=jnp.zeros(k, jnp.int32),
            completions=jnp.zeros((w, k), _count_dtype(params.num_jobs)),
            partial=jnp.zeros(w, jnp.float32),
            far=jnp.zeros((k, params.max_queue, 3), jnp.int32),
            far_head=jnp.zeros(k, jnp.int32),
            far_count=jnp.zeros(k, jnp.int32),
            far_first=jnp.zeros((k, 3), jnp.int32),
            far_last=jnp.zeros((k, 3), jnp.int32),
            overflow=jnp.bool_(False),
            done=jnp.bool_(False),
        )
        return self._observation(state), state

    def step(
        self,
        key: jax.Array,
        state: LoadBalanceState,
        action: jax.Array,
        params: LoadBalanceParams,
    ) -> tuple[jax.Array, LoadBalanceState, jax.Array, jax.Array, dict[str, jax.Array]]:
        arrival, size = state.inputs.arrival_time, state.inputs.job_size
        k, w, last_job = params.num_servers, params.window, params.num_jobs - 1
        j = state.job
        live = ~state.done
        server = jnp.clip(action.astype(jnp.int32), 0, k - 1)
        is_last = j == last_job
        now = arrival[j]
        next_arrival = arrival[jnp.minimum(j + 1, last_job)]
        gap = jnp.where(is_last, 0.0, next_arrival - now)

        chosen = jnp.arange(k) == server  # one-hot: no scatter on [K] arrays
        # Work left is a running sum over the whole busy period of a server (tens of thousands
        # of steps behind a huge Pareto job); compensated (two-sum) updates keep its float32
        # rounding from accumulating.
        work, error = two_sum(state.work_left, jnp.where(chosen, size[j], 0.0))
        error = state.work_error + error
        sojourn = jnp.sum(jnp.where(chosen, (work + error) / params.service_rates, 0.0))
        m = finishing_interval(arrival, j, sojourn, last_job)
        excess = sojourn - (arrival[m] - now)  # completion - arrival[m]

        if w == params.num_jobs:  # the calendar holds the whole episode
            completions = state.completions.at[m, server].add(live.astype(state.completions.dtype))
            partial = state.partial.at[m].add(jnp.where(live, excess, 0.0))
            finishing = completions[j].astype(jnp.int32)
            partial_j = partial[j]
            far_state = (
                state.far,
                state.far_head,
                state.far_count,
                state.far_first,
                state.far_last,
            )
            overflow = state.overflow
        else:
            completions, partial, finishing, partial_j, far_state, overflow = self._ring_step(
                state, params, server, chosen, sojourn, m, excess
            )

        queue = state.queue_length + chosen
        running_through = jnp.sum(queue) - jnp.sum(finishing)  # 0 on the last step
        reward = jnp.where(overflow, jnp.nan, -(running_through * gap + partial_j))

        work, served_error = two_sum(work, -params.service_rates * gap)
        idle = work + (error + served_error) <= 0.0
        work, error = fast_two_sum(work, error + served_error)
        work, error = jnp.where(idle, 0.0, work), jnp.where(idle, 0.0, error)
        far, far_head, far_count, far_first, far_last = far_state
        new = LoadBalanceState(
            inputs=state.inputs,
            job=jnp.where(live, jnp.minimum(j + 1, last_job), j),
            work_left=jnp.where(live, jnp.where(is_last, 0.0, work), state.work_left),
            work_error=jnp.where(live, jnp.where(is_last, 0.0, error), state.work_error),
            queue_length=jnp.where(live, queue - finishing, state.queue_length),
            completions=completions,
            partial=partial,
            far=far,
            far_head=far_head,
            far_count=far_count,
            far_first=far_first,
            far_last=far_last,
            overflow=overflow,
            done=state.done | is_last,
        )
        info = {
            "job": j,
            "server": server,
            "sojourn_time": jnp.where(live, sojourn, 0.0),
            "completion_time": jnp.where(live, now + sojourn, 0.0),
            "jobs_in_system": jnp.where(live, jnp.sum(queue), 0),
            "queue_overflow": overflow,
        }
        return self._observation(new), new, jnp.where(live, reward, 0.0), new.done, info

    def _ring_step(self, state, params, server, chosen, sojourn, m, excess):
        """``step``'s bookkeeping when the calendar is a ring of ``window`` < ``num_jobs``
        intervals: (completions, partial, jobs of each server finishing in interval j,
        their time in it, the far rings, overflow)."""
        k, w, capacity = params.num_servers, params.window, params.max_queue
        j, live = state.job, ~state.done
        servers = jnp.arange(k)
        # The row read in the last step (interval j - 1) is cleared for interval j - 1 + w,
        # before this step books anything. Its reads came in the last step and its writes
        # come now, in that order, so XLA updates the calendar in place.
        row_j = jax.lax.rem(j, w)
        row_before = jnp.where(row_j == 0, w - 1, row_j - 1)
        completions = state.completions.at[row_before].set(0)
        partial = state.partial.at[row_before].set(0.0)
        near = m - j < w
        row = wrap(row_j + (m - j), w)
        completions = completions.at[jnp.where(near, row, w), server].add(
            live.astype(completions.dtype), mode="drop"
        )
        partial = partial.at[jnp.where(near, row, w)].add(jnp.where(live, excess, 0.0), mode="drop")

        # Far bookings, merged by finishing interval: each server's ring holds entries
        # (interval m, jobs, bits of their summed excess), m strictly increasing from the
        # head, so at most one entry a server finishes in interval j: its head.
        count = state.far_count
        first_m, first_n = state.far_first[:, 0], state.far_first[:, 1]
        first_x = jax.lax.bitcast_convert_type(state.far_first[:, 2], jnp.float32)
        due = (count > 0) & (first_m == j) & live
        late_jobs = jnp.where(due, first_n, 0)
        late_time = jnp.sum(jnp.where(due, first_x, 0.0))
        head = wrap(state.far_head + due, capacity)
        count = count - due
        far_first = state.far_first

        # A far job joins its server's ring: into its last entry if that finishes in the
        # same interval, else as a new entry (written past the end, and dropped, if not far).
        push = live & ~near
        count_s = jnp.sum(jnp.where(chosen, count, 0))
        last = jnp.sum(jnp.where(chosen[:, None], state.far_last, 0), axis=0)
        merge = (count_s > 0) & (last[0] == m)
        full = (count_s == capacity) & ~merge
        at = wrap(jnp.sum(jnp.where(chosen, head, 0)) + count_s - merge, capacity)
        last_x = jax.lax.bitcast_convert_type(last[2], jnp.float32)
        x = jnp.where(merge, last_x + excess, excess)
        entry = jnp.stack(
            [m, jnp.where(merge, last[1] + 1, 1), jax.lax.bitcast_convert_type(x, jnp.int32)]
        )
        far = state.far.at[server, jnp.where(push & ~full, at, capacity)].set(entry, mode="drop")
        joined = chosen & push & ~full
        far_last = jnp.where(joined[:, None], entry, state.far_last)
        far_first = jnp.where(
            (joined & ((count == 0) | (merge & (count == 1))))[:, None], entry, far_first
        )
        far_count = count + (joined & ~merge)
        # The new heads of the rings that lost theirs, read after the write (in place).
        far_first = jnp.where(
            due[:, None], far[servers, jnp.minimum(head, capacity - 1)], far_first
        )
        overflow = state.overflow | (push & full)

        finishing = completions[row_j].astype(jnp.int32) + late_jobs
        partial_j = partial[row_j] + late_time
        return (
            completions,
            partial,
            finishing,
            partial_j,
            (far, head, far_count, far_first, far_last),
            overflow,
        )

    def _observation(self, state: LoadBalanceState) -> jax.Array:
        size = state.inputs.job_size[state.job]
        return jnp.concatenate([size[None], state.work_left]).astype(jnp.float32)

    def observation_size(self, params: LoadBalanceParams) -> int:
        return params.num_servers + 1

    def num_actions(self, params: LoadBalanceParams) -> int:
        return params.num_servers

    def episode_length(self, params: LoadBalanceParams) -> int:
        return params.num_jobs

    def input_features(self, inputs: Inputs, params: LoadBalanceParams) -> jax.Array:
        """Row t: (size of job t, gap to job t+1), each over its mean; the last gap is 0."""
        gaps = jnp.diff(inputs.arrival_time, append=inputs.arrival_time[-1:])
        return jnp.stack(
            [inputs.job_size / params.mean_job_size, gaps / params.mean_interarrival], axis=-1
        )

    def reward_scale(self, params: LoadBalanceParams) -> float:
        """About one gap times the number of servers: the order of one step's reward at an
        offered load near 1 (``reward_scale_problem``: off by about the load)."""
        return float(params.mean_interarrival) * params.num_servers

    def reward_scale_problem(self, params: LoadBalanceParams) -> str | None:
        """A step's reward is about the load times ``reward_scale`` (a job's time in the system
        over the gap between jobs), so past ``LOAD_RANGE``, a factor of 1e6 either way, the
        hint is no scale at all: at high loads the baselines cannot fit the scaled returns
        (explained variance 0 at a load of 1e6) and from about 1e16 their squares overflow
        float32 (mean_interarrival=1e-30 diverged at iteration 1, blamed on the learning rate);
        at low loads the gradients sink toward Adam's epsilon."""
        # on the host, in float64: no compiled work, and a load past float32 is still a number
        shape, scale = float(params.job_size_shape), float(params.job_size_scale)
        size, gap = scale * shape / (shape - 1.0), float(params.mean_interarrival)
        rates = float(np.sum(np.asarray(params.service_rates, np.float64)))
        load, unit = size / gap / rates, size / rates  # unit: the mean_interarrival of load 1
        low, high = LOAD_RANGE
        if low <= load <= high:
            return None
        return (
            f"the offered load is {load:.3g} (mean job size {size:.4g} / mean_interarrival "
            f"{gap:.4g} / sum(service_rates) {rates:.4g}), where a step's reward is about "
            f"{load:.3g} times the hint; the load "
            f"must be from {low:g} to {high:g} (mean_interarrival from {unit / high:.3g} to "
            f"{unit / low:.3g} here, {unit:.4g} for a load of 1)"
        )

    def nan_reward_cause(self, params: LoadBalanceParams) -> str | None:
        if params.max_queue == 0:  # the calendar holds the whole episode: nothing is far
            return None
        return (
            f"{self.name} returns NaN rewards once a server holds more than max_queue="
            f"{params.max_queue} far bookings (jobs that finish window={params.window} or more "
            f"arrivals ahead, one booking per interval they finish in; info['queue_overflow']); "
            f"make it with a larger max_queue, or without window (the default: the whole "
            f"episode's calendar, which never overflows) (env_kwargs)"
        )
