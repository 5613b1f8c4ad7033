"""The JAX ``load_balance`` env against the plain-Python event-driven reference.

Both are driven with the same inputs and the same actions, and must agree step by step on the
observation, the number of jobs per server, the reward, the job's completion time and ``done``;
the JAX heuristics must pick the same server as their Python versions at every step. Hand-made
inputs use small dyadic numbers and rates (0.5, 1, 2), on which float32 and float64 are both
exact: there everything, ties included, must agree exactly. Sampled inputs (float32 on the JAX
side) agree to ~1e-5 relative, and a heuristic may then differ only where its two choices cost
the same up to that precision (but not exactly the same: exact ties must be broken alike).

Compiles are few: one jitted (reset, step) pair per (num_servers, num_jobs) shape, built once
per module, with ``params`` passed as an argument.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from envs import heuristics
from envs.load_balance import Inputs
from tests.reference import load_balance as ref_lb

HEURISTIC_NAMES = list(ref_lb.HEURISTICS)  # the deterministic ones, in a fixed order
KEY = jax.random.key(0)
NUM_JOBS = 200  # sampled episodes
EDGE_RATES = (0.5, 1.0, 2.0)
EDGE_JOBS = 8


# --- harness ---------------------------------------------------------------------------------
@dataclasses.dataclass
class Harness:
    """An env and params with jitted ``reset`` / ``step``, each also returning what the
    heuristics would choose next."""

    env: envs.InputDrivenEnv
    params: object
    reset: Callable
    step: Callable


def _heuristic_actions(obs, state, params):
    policies = heuristics.for_env("load_balance")
    return jnp.stack([policies[n](KEY, obs, state, params) for n in HEURISTIC_NAMES])


def make_harness(name: str, **overrides) -> Harness:
    env = envs.make(name, **overrides)

    @jax.jit
    def reset(inputs, params):
        obs, state = env.reset(KEY, params, inputs)
        return obs, state, state.queue_length, _heuristic_actions(obs, state, params)

    @jax.jit
    def step(state, action, params):
        obs, state, reward, done, info = env.step(KEY, state, action, params)
        return (
            obs,
            state,
            reward,
            done,
            info,
            state.queue_length,
            _heuristic_actions(obs, state, params),
        )

    return Harness(env, env.default_params, reset, step)


@pytest.fixture(scope="module")
def lb10():
    return make_harness("load_balance", num_jobs=NUM_JOBS)


@pytest.fixture(scope="module")
def lb2():
    return make_harness("load_balance_2", num_jobs=NUM_JOBS)


@pytest.fixture(scope="module")
def edge3():
    return make_harness("load_balance", num_servers=3, service_rates=EDGE_RATES, num_jobs=EDGE_JOBS)


@pytest.fixture(scope="module")
def edge2():
    return make_harness("load_balance_2", num_jobs=EDGE_JOBS)


@pytest.fixture(scope="module")
def edge1():
    return make_harness("load_balance", num_servers=1, service_rates=(0.5,), num_jobs=EDGE_JOBS)


# --- one episode, both simulators in lockstep ------------------------------------------------
def run_both(h: Harness, arrival, size, choose, *, exact: bool, params=None) -> dict:
    """Drive the JAX env and the reference with the same inputs and actions; assert that they
    agree at every step. ``choose(t, sim) -> action`` picks the action from the reference.

    ``exact``: inputs on which float32 is exact; then heuristics must agree exactly and
    numbers to 1e-9. Otherwise numbers agree to 1e-5 relative (of their own size plus a
    typical scale) and a heuristic may differ only at a near-tie of its cost.
    """
    params = h.params if params is None else params
    inputs = Inputs.create(arrival, size)
    h.env.validate_inputs(inputs, params)
    rates = np.asarray(params.service_rates, np.float64)
    arrival64 = np.asarray(inputs.arrival_time, np.float64)  # the float32 values, exactly
    size64 = np.asarray(inputs.job_size, np.float64)
    num_jobs = len(arrival64)
    sim = ref_lb.LoadBalanceReference(rates, arrival64, size64)

    rtol = 1e-9 if exact else 1e-5
    reward_scale = h.env.reward_scale(params)
    size_scale = float(params.job_size_scale)
    time_scale = float(params.mean_interarrival) * num_jobs

    def close(x, y, scale, what):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * scale, err_msg=what)

    out = jax.device_get(h.reset(inputs, params))
    obs, state, queue, hacts = out
    rewards, completions, near_ties = [], [], 0
    for t in range(num_jobs):
        where = f"job {t}"
        close(obs, sim.observation(), size_scale, f"observation at {where}")
        assert queue.tolist() == sim.queue_lengths(), f"queue lengths at {where}"
        for i, name in enumerate(HEURISTIC_NAMES):
            want, got = ref_lb.HEURISTICS[name](sim), int(hacts[i])
            if got == want:
                continue
            cost_fn = ref_lb.HEURISTIC_COSTS[name]
            assert not exact and cost_fn is not None, f"{name} at {where}: {got} != {want}"
            cost = cost_fn(sim)
            # A near-tie, not a tie: exact ties must be broken the same way.
            gap = abs(cost[got] - cost[want])
            assert 0 < gap <= 1e-5 * (abs(cost[want]) + 1.0), f"{name} at {where}: {got} != {want}"
            near_ties += 1

        action = int(choose(t, sim))
        obs, state, reward, done, info, queue, hacts = jax.device_get(
            h.step(state, jnp.int32(action), params)
        )
        r_ref, done_ref, info_ref = sim.step(action)
        close(reward, r_ref, reward_scale, f"reward at {where}")
        close(info["completion_time"], info_ref["completion_time"], time_scale, where)
        assert bool(done) == done_ref == (t == num_jobs - 1), f"done at {where}"
        assert int(info["job"]) == t and int(info["server"]) == action
        rewards.append((float(reward), r_ref))
        completions.append((float(info["completion_time"]), info_ref["completion_time"]))

    # The drained system: no work, no jobs, the last job's size.
    close(obs, sim.observation(), size_scale, "observation after the episode")
    assert queue.tolist() == sim.queue_lengths() == [0] * len(rates)
    assert np.all(obs[1:] == 0.0)

    # The reference's completion events happened when its Lindley recursion said they would.
    assert sim.completion_times() == [c for _, c in completions]

    # Return == -sum(completion - arrival), for both.
    r_jax, r_ref = (np.array(x, np.float64) for x in zip(*rewards, strict=True))
    c_jax, c_ref = (np.array(x, np.float64) for x in zip(*completions, strict=True))
    np.testing.assert_allclose(r_ref.sum(), -np.sum(c_ref - arrival64), rtol=1e-9, atol=1e-9)
    total_scale = reward_scale * num_jobs
    close(r_jax.sum(), -np.sum(c_jax - arrival64), total_scale, "JAX return")
    close(r_jax.sum(), r_ref.sum(), total_scale, "return")

    # step after done: done, reward 0, nothing changes.
    obs_ref = sim.observation()
    for action in (0, len(rates) - 1):
        obs2, state2, reward2, done2, info2, queue2, _ = jax.device_get(
            h.step(state, jnp.int32(action), params)
        )
        assert bool(done2) and float(reward2) == 0.0
        np.testing.assert_array_equal(obs2, obs)
        np.testing.assert_array_equal(queue2, queue)
        assert float(info2["completion_time"]) == 0.0
        assert sim.step(action)[:2] == (0.0, True)
        assert sim.observation() == obs_ref and sim.queue_lengths() == [0] * len(rates)
    return {"return": float(r_ref.sum()), "near_ties": near_ties}


def fixed(actions) -> Callable:
    return lambda t, sim: actions[t]


def by_heuristic(name: str) -> Callable:
    return lambda t, sim: ref_lb.HEURISTICS[name](sim)


def sampled(h: Harness, seed: int) -> tuple[np.ndarray, np.ndarray]:
    z = h.env.sample_inputs(jax.random.key(seed), h.params)
    return np.asarray(z.arrival_time), np.asarray(z.job_size)


# --- the reference alone, against numbers worked out by hand ---------------------------------
def test_reference_by_hand():
    # Rate 1 and rate 2. Job 0 (size 4) to the slow server: done at 4. Job 1 arrives at 1
    # (size 2) to the fast server: done at 2. Job 2 arrives at 4 exactly when job 0 finishes
    # (completions first: the slow server is empty when it arrives), size 6 to the slow
    # server, behind nobody: done at 10. Job 3 arrives at 5, size 2, to the slow server: it
    # waits until 10, done at 12.
    sim = ref_lb.LoadBalanceReference([1.0, 2.0], [0.0, 1.0, 4.0, 5.0], [4.0, 2.0, 6.0, 2.0])
    assert sim.observation() == [4.0, 0.0, 0.0]
    assert sim.step(0) == (-1.0, False, {"job": 0, "completion_time": 4.0})  # 1 job for 1
    assert sim.observation() == [2.0, 3.0, 0.0]
    assert sim.step(1) == (-4.0, False, {"job": 1, "completion_time": 2.0})  # 2*1 + 1*2
    assert sim.queue_lengths() == [0, 0] and sim.observation() == [6.0, 0.0, 0.0]
    assert sim.step(0)[0] == -1.0
    assert sim.observation() == [2.0, 5.0, 0.0] and sim.queue_lengths() == [1, 0]
    reward, done, info = sim.step(0)
    assert (reward, done, info["completion_time"]) == (-(2 * 5 + 2), True, 12.0)
    assert sim.completion_times() == [4.0, 2.0, 10.0, 12.0]
    assert sim.step(1) == (0.0, True, {"job": 3, "completion_time": 0.0})
    with pytest.raises(ValueError, match="action"):
        ref_lb.LoadBalanceReference([1.0], [0.0], [1.0]).step(1)
    with pytest.raises(ValueError, match="non-decreasing"):
        ref_lb.LoadBalanceReference([1.0], [1.0, 0.0], [1.0, 1.0])


def test_reference_heuristic_ties():
    rates = [1.0, 2.0, 2.0, 1.0]
    assert ref_lb.argmin_prefer_fast([3, 1, 1, 1], rates) == 1
    assert ref_lb.argmin_prefer_fast([0, 5, 5, 0], rates) == 0
    assert ref_lb.argmin_prefer_fast([7, 7, 7, 7], [1.0, 1.0, 1.0, 1.0]) == 0


def test_heuristics_cover_env():
    assert set(heuristics.for_env("load_balance")) == {*HEURISTIC_NAMES, "uniform_random"}


# --- sampled inputs --------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["lb10", "lb2"])
@pytest.mark.parametrize("seed", [0, 1])
def test_sampled_inputs(which, seed, request):
    h = request.getfixturevalue(which)
    arrival, size = sampled(h, seed)
    k = h.params.num_servers
    actions = np.random.default_rng(seed).integers(0, k, NUM_JOBS)
    results = {"uniform_random": run_both(h, arrival, size, fixed(actions), exact=False)}
    for name in HEURISTIC_NAMES:
        results[name] = run_both(h, arrival, size, by_heuristic(name), exact=False)
    assert sum(r["near_ties"] for r in results.values()) <= 2, results
    # A sanity check of the setting: the informed heuristics beat random assignment.
    if which == "lb10":
        best = results["earliest_finish"]["return"]
        assert best > results["uniform_random"]["return"]


# --- hand-made edge cases --------------------------------------------------------------------
EDGE_CASES = {
    "simultaneous": ([0.0] * 8, [1, 2, 3, 4, 5, 6, 7, 8]),
    "groups": ([0, 0, 0, 5, 5, 5, 5, 20], [4, 0, 2, 8, 1, 0, 3, 2]),
    "zero_sizes": ([0, 1, 1, 2, 3, 3, 3, 4], [0, 0, 4, 0, 0, 2, 0, 0]),
    "all_zero": ([0.0] * 8, [0.0] * 8),
    "late_start_zero_sizes": ([7, 7, 7, 9, 9, 9, 9, 9], [0.0] * 8),
    "long_idle_gap": ([0, 1, 2, 3, 1e6, 1e6 + 1, 1e6 + 2, 1e6 + 2], [10, 20, 30, 40] * 2),
    "completion_at_arrival": ([0, 4, 8, 12, 16, 16, 20, 24], [4, 4, 8, 2, 4, 8, 4, 2]),
    "backlog": (list(range(8)), [100.0] * 8),
}


def _edge_action_lists(k: int) -> list[list[int]]:
    rng = np.random.default_rng(123)
    return [
        [0] * EDGE_JOBS,
        [k - 1] * EDGE_JOBS,
        [t % k for t in range(EDGE_JOBS)],
        *(rng.integers(0, k, EDGE_JOBS).tolist() for _ in range(3)),
    ]


@pytest.mark.parametrize("which", ["edge3", "edge2", "edge1"])
def test_edge_cases(which, request):
    h = request.getfixturevalue(which)
    k = h.params.num_servers
    for case, (arrival, size) in EDGE_CASES.items():
        for actions in _edge_action_lists(k):
            try:
                run_both(h, arrival, size, fixed(actions), exact=True)
            except AssertionError as e:
                raise AssertionError(f"{case}, actions {actions}: {e}") from e
        for name in HEURISTIC_NAMES:
            try:
                run_both(h, arrival, size, by_heuristic(name), exact=True)
            except AssertionError as e:
                raise AssertionError(f"{case}, {name}: {e}") from e


def test_completion_exactly_at_next_arrival(edge1):
    # Rate 0.5: job 0 (size 5) takes 10 and leaves exactly when job 1 arrives.
    arrival, size = [0, 10, 10, 10, 30, 30, 40, 50], [5, 0, 2, 1, 0, 5, 0, 0]
    obs, state, queue, _ = edge1.reset(Inputs.create(arrival, size), edge1.params)
    obs, state, reward, *_, queue, _ = edge1.step(state, jnp.int32(0), edge1.params)
    assert float(reward) == -10.0 and queue.tolist() == [0]
    assert obs.tolist() == [0.0, 0.0]
    run_both(edge1, arrival, size, fixed([0] * EDGE_JOBS), exact=True)


def test_one_job():
    h = make_harness("load_balance", num_servers=3, service_rates=EDGE_RATES, num_jobs=1)
    for action in range(3):
        out = run_both(h, [5.0], [3.0], fixed([action]), exact=True)
        assert out["return"] == -3.0 / EDGE_RATES[action]
    for name in HEURISTIC_NAMES:
        run_both(h, [5.0], [3.0], by_heuristic(name), exact=True)


def test_other_rates_same_compile(edge3):
    # Different service rates run through the same compiled step (params is an argument).
    params = edge3.env.make_params(
        num_servers=3, service_rates=(4.0, 0.25, 1.0), num_jobs=EDGE_JOBS
    )
    arrival, size = EDGE_CASES["groups"]
    for name in HEURISTIC_NAMES:
        run_both(edge3, arrival, size, by_heuristic(name), exact=True, params=params)


_gaps = st.sampled_from([0.0, 0.0, 0.5, 1.0, 2.0, 4.0, 16.0, 1000.0])
_sizes = st.sampled_from([0.0, 0.5, 1.0, 2.0, 3.0, 8.0, 64.0])


@settings(max_examples=25, deadline=None)
@given(
    gaps=st.lists(_gaps, min_size=EDGE_JOBS, max_size=EDGE_JOBS),
    sizes=st.lists(_sizes, min_size=EDGE_JOBS, max_size=EDGE_JOBS),
    actions=st.lists(st.integers(0, 2), min_size=EDGE_JOBS, max_size=EDGE_JOBS),
)
def test_random_dyadic_inputs(edge3, gaps, sizes, actions):
    arrival = np.cumsum(gaps) + 3.0
    run_both(edge3, arrival, sizes, fixed(actions), exact=True)
    run_both(edge3, arrival, sizes, by_heuristic("earliest_finish"), exact=True)


# --- vmap and jit ----------------------------------------------------------------------------
def _episode(env):
    def episode(params, inputs, actions):
        _, state = env.reset(KEY, params, inputs)

        def body(state, action):
            _, state, reward, _, info = env.step(KEY, state, action, params)
            return state, (reward, info["completion_time"])

        _, (rewards, completion) = jax.lax.scan(body, state, actions)
        return rewards, completion

    return episode


def test_vmap_over_inputs_and_params():
    env = envs.make("load_balance", num_jobs=50)
    params = env.default_params
    n = 3
    keys = jax.random.split(jax.random.key(7), n)
    inputs = jax.vmap(env.sample_inputs, in_axes=(0, None))(keys, params)
    actions = jnp.asarray(np.random.default_rng(0).integers(0, 10, (n, 50)), jnp.int32)
    episode = _episode(env)

    # A batch of inputs, the same params.
    rewards, completion = jax.jit(jax.vmap(episode, in_axes=(None, 0, 0)))(params, inputs, actions)
    # Two service-rate vectors (a batch of params), each with its own inputs and actions.
    rates = jnp.stack([params.service_rates, params.service_rates[::-1] * 0.5 + 0.3])
    batched = params.replace(service_rates=rates)
    axes = jax.tree.map(lambda _: None, params).replace(service_rates=0)
    rewards_p, completion_p = jax.jit(jax.vmap(episode, in_axes=(axes, 0, 0)))(
        batched, jax.tree.map(lambda x: x[:2], inputs), actions[:2]
    )
    runs = [(params.service_rates, b, rewards[b], completion[b]) for b in range(n)]
    runs += [(rates[b], b, rewards_p[b], completion_p[b]) for b in range(2)]
    for rate_vec, b, r_jax, c_jax in runs:
        arrival = np.asarray(inputs.arrival_time[b], np.float64)
        size = np.asarray(inputs.job_size[b], np.float64)
        acts = np.asarray(actions[b])
        r_ref, _, sim = ref_lb.rollout(
            np.asarray(rate_vec, np.float64), arrival, size, lambda sim, a=acts: a[sim.job_index]
        )
        scale = env.reward_scale(params)
        np.testing.assert_allclose(r_jax, r_ref, rtol=1e-5, atol=1e-5 * scale)
        np.testing.assert_allclose(c_jax, sim.completion_times(), rtol=1e-5)
    # The two rate vectors really give different episodes.
    assert not np.allclose(rewards_p[0], rewards_p[1])


# --- the bounded state: a calendar ring and far bookings -----------------------------------
# A window far smaller than the episode sends many jobs to the far rings (a job finishing 8
# or more arrivals ahead), so these cases go through every path of the ring: bookings that
# wrap around the calendar, far jobs leaving their ring, several in one interval, the drain.
RING_WINDOW = 8
RING_RATES = {1: (0.75,), 3: (0.5, 1.0, 2.0), 10: tuple(np.linspace(0.15, 1.05, 10))}


def _at_load(num_servers: int, load: float, **overrides) -> dict:
    """Overrides of an env of ``num_servers`` servers at offered ``load``."""
    rates = RING_RATES[num_servers]
    mean_size = 100.0 * 1.5 / 0.5  # Pareto(scale 100, shape 1.5)
    gap = mean_size / (load * float(np.sum(rates)))
    return dict(num_servers=num_servers, service_rates=rates, mean_interarrival=gap, **overrides)


@pytest.mark.parametrize("num_servers, load", [(1, 0.9), (3, 1.0), (10, 1.2)])
def test_ring_against_reference(num_servers, load):
    """Step by step against the reference (observations, queues, rewards, completion times,
    the heuristics' choices, the frozen state after done) with bookings on the ring."""
    overrides = _at_load(num_servers, load, num_jobs=300, window=RING_WINDOW, max_queue=300)
    h = make_harness("load_balance", **overrides)
    assert h.params.window == RING_WINDOW and h.params.max_queue == 300
    arrival, size = sampled(h, seed=num_servers)
    actions = np.random.default_rng(num_servers).integers(0, num_servers, 300)
    run_both(h, arrival, size, fixed(actions), exact=False)
    run_both(h, arrival, size, by_heuristic("earliest_finish"), exact=False)
    # The far rings were used, jobs shared an entry, and more than one far job left the rings
    # in some interval.
    _, state = h.env.reset(KEY, h.params, Inputs.create(arrival, size))
    most, shared, left_together = 0, 0, 0
    for action in actions:
        before = _far_jobs(state)
        _, state, _, _, _ = h.step(state, jnp.int32(action), h.params)[:5]
        most = max(most, _far_jobs(state))
        shared = max(shared, int(np.asarray(state.far_last)[:, 1].max()))
        left_together = max(left_together, before - _far_jobs(state))
    assert most >= 3 and shared >= 2 and left_together >= 2, (most, shared, left_together)
    assert _far_jobs(state) == 0  # the last step took every far job


def _far_jobs(state) -> int:
    """Jobs in the far rings of one env's state (an entry holds one or more)."""
    far, head, count = (np.asarray(x) for x in (state.far, state.far_head, state.far_count))
    capacity = far.shape[1]
    return sum(
        int(far[k, (head[k] + i) % capacity, 1]) for k in range(len(count)) for i in range(count[k])
    )


def _episodes(env, params, inputs, actions):
    """Rewards, completion times, observations, queues and overflow flags of each episode."""

    def episode(inputs, actions):
        _, state = env.reset(KEY, params, inputs)

        def body(state, action):
            obs, state, reward, _, info = env.step(KEY, state, action, params)
            out = (reward, info["completion_time"], obs, state.queue_length)
            return state, (*out, info["queue_overflow"])

        return jax.lax.scan(body, state, actions)[1]

    return jax.device_get(jax.jit(jax.vmap(episode))(inputs, actions))


@pytest.mark.parametrize("num_servers, load", [(3, 0.9), (10, 1.1)])
def test_ring_long_episodes_match_reference_and_whole_calendar(num_servers, load):
    """Long episodes near and above load 1: the ring's rewards and completion times equal the
    reference's (to the tolerance of the sampled tests) and, observations and queues exactly,
    the whole-episode calendar's."""
    num_jobs, n = 3000, 3
    default = envs.make("load_balance", num_jobs=num_jobs).default_params
    assert (default.window, default.max_queue) == (num_jobs, 0)  # the whole episode: no rings
    bounded = envs.make("load_balance", num_jobs=num_jobs, window=512).default_params
    assert (bounded.window, bounded.max_queue) == (512, 256)
    # room for every far job: the slow servers' queues grow without bound at these loads
    ring = envs.make(
        "load_balance",
        **_at_load(num_servers, load, num_jobs=num_jobs, window=16, max_queue=num_jobs),
    )
    whole = envs.make(
        "load_balance", **_at_load(num_servers, load, num_jobs=num_jobs, window=num_jobs)
    )
    assert whole.default_params.max_queue == 0  # no far bookings: no rings
    keys = jax.random.split(jax.random.key(num_servers), n)
    inputs = jax.vmap(ring.sample_inputs, in_axes=(0, None))(keys, ring.default_params)
    actions = jnp.asarray(np.random.default_rng(1).integers(0, num_servers, (n, num_jobs)))
    r_ring, c_ring, o_ring, q_ring, flag = _episodes(ring, ring.default_params, inputs, actions)
    r_whole, c_whole, o_whole, q_whole, _ = _episodes(whole, whole.default_params, inputs, actions)
    assert not flag.any()
    np.testing.assert_array_equal(o_ring, o_whole)
    np.testing.assert_array_equal(q_ring, q_whole)
    np.testing.assert_array_equal(c_ring, c_whole)
    scale = ring.reward_scale(ring.default_params)
    np.testing.assert_allclose(r_ring, r_whole, rtol=1e-6, atol=1e-6 * scale)
    rates = np.asarray(ring.default_params.service_rates, np.float64)
    for b in range(n):
        acts = np.asarray(actions[b])
        r_ref, _, sim = ref_lb.rollout(
            rates,
            np.asarray(inputs.arrival_time[b], np.float64),
            np.asarray(inputs.job_size[b], np.float64),
            lambda sim, a=acts: a[sim.job_index],
        )
        np.testing.assert_allclose(r_ring[b], r_ref, rtol=1e-5, atol=1e-5 * scale)
        np.testing.assert_allclose(c_ring[b], sim.completion_times(), rtol=1e-5)
    # the queues at load >= 1 grew long: many jobs waited far ahead
    assert q_ring.max() > 16


def test_ring_overflow_gives_nan_never_a_wrong_reward():
    """A server with more far bookings than max_queue: from that step on every reward is NaN
    and info says so; before it the rewards are the reference's."""
    num_jobs = 40
    env = envs.make("load_balance", **_at_load(3, 1.0, num_jobs=num_jobs, window=4, max_queue=5))
    params = env.default_params
    inputs = env.sample_inputs(jax.random.key(3), params)
    actions = jnp.zeros((1, num_jobs), jnp.int32)  # every job to the slowest server
    rewards, _, _, _, flag = _episodes(
        env, params, jax.tree.map(lambda x: x[None], inputs), actions
    )
    rewards, flag = rewards[0], flag[0]
    first = int(np.argmax(flag))
    assert flag[first] and np.all(flag[first:]) and not np.any(flag[:first])
    assert np.all(np.isnan(rewards[first:])) and not np.any(np.isnan(rewards[:first]))
    r_ref, _, _ = ref_lb.rollout(
        np.asarray(params.service_rates, np.float64),
        np.asarray(inputs.arrival_time, np.float64),
        np.asarray(inputs.job_size, np.float64),
        lambda sim: 0,
    )
    scale = env.reward_scale(params)
    np.testing.assert_allclose(rewards[:first], r_ref[:first], rtol=1e-5, atol=1e-5 * scale)
    # With room for them, the same episode is exact to the end.
    roomy = envs.make("load_balance", **_at_load(3, 1.0, num_jobs=num_jobs, window=4))
    rewards, _, _, _, flag = _episodes(
        roomy, roomy.default_params, jax.tree.map(lambda x: x[None], inputs), actions
    )
    assert not flag.any()
    np.testing.assert_allclose(rewards[0], r_ref, rtol=1e-5, atol=1e-5 * scale)


def test_state_size_does_not_grow_with_the_episode():
    """With a window (bounded state, opt-in); the default whole-episode calendar grows."""

    def state_bytes(num_jobs, **window):
        env = envs.make("load_balance", num_jobs=num_jobs, **window)
        z = jax.eval_shape(env.sample_inputs, KEY, env.default_params)
        _, state = jax.eval_shape(env.reset, KEY, env.default_params, z)
        return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state.replace(inputs=())))

    bounded = {"window": 512}
    assert state_bytes(1_000, **bounded) == state_bytes(10_000, **bounded) < 50_000
    assert state_bytes(100_000, **bounded) == state_bytes(1_000_000, **bounded) < 70_000
    assert state_bytes(500, **bounded) < state_bytes(1_000, **bounded)  # 500 rows: no rings
    assert state_bytes(10_000) > 5 * state_bytes(10_000, **bounded)  # the default: the episode


# --- validation ------------------------------------------------------------------------------
def test_make_unknown_name():
    with pytest.raises(ValueError, match="unknown env") as e:
        envs.make("load_balance_3")
    for name in ("load_balance", "load_balance_2", "grid_world_1d"):
        assert name in str(e.value)


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"num_servers": 0}, "num_servers"),
        ({"num_servers": 2, "service_rates": (1.0, 0.0)}, "service_rates"),
        ({"num_servers": 2, "service_rates": (1.0, -2.0)}, "service_rates"),
        ({"num_servers": 2, "service_rates": (1.0, math.nan)}, "service_rates"),
        ({"num_servers": 3, "service_rates": (1.0, 1.0)}, "service_rates"),
        ({"num_jobs": 0}, "num_jobs"),
        ({"window": 0}, "window"),
        ({"max_queue": 0}, "max_queue"),
        ({"max_queue": True}, "max_queue"),
    ],
)
def test_make_params_rejects(overrides, field):
    with pytest.raises(ValueError, match=field):
        envs.make("load_balance", **overrides)


@pytest.mark.parametrize(
    "arrival, size, field",
    [
        ([0.0, 2.0, 1.0], [1.0, 1.0, 1.0], "arrival_time"),
        ([0.0, 1.0, 2.0], [1.0, -1.0, 1.0], "job_size"),
        ([0.0, math.nan, 2.0], [1.0, 1.0, 1.0], "arrival_time"),
        ([0.0, 1.0, 2.0], [1.0, math.nan, 1.0], "job_size"),
        ([0.0, 1.0, 2.0], [1.0, 1.0], "same length"),
    ],
)
def test_inputs_create_rejects(arrival, size, field):
    with pytest.raises(ValueError, match=field):
        Inputs.create(arrival, size)


def test_validate_inputs_wrong_length(edge3):
    with pytest.raises(ValueError, match="num_jobs"):
        edge3.env.validate_inputs(Inputs.create([0.0, 1.0], [1.0, 1.0]), edge3.params)


@pytest.mark.parametrize("num_jobs", [1, 2, 7, 33, 500, 1025])
def test_binary_and_kary_finishing_interval_searches_agree(num_jobs):
    from envs.load_balance_ops import binary_search, kary_search

    rng = np.random.default_rng(num_jobs)
    arrival = jnp.asarray(np.cumsum(rng.exponential(1.0, num_jobs)) // 0.5 * 0.5, jnp.float32)
    jobs = jnp.asarray(rng.integers(0, num_jobs, 64), jnp.int32)
    sojourn = jnp.asarray(rng.choice([0.0, 0.5, 1.0, 3.0, 20.0, 1e4], 64), jnp.float32)
    search = lambda f: jax.vmap(lambda j, s: f(arrival, j, s, num_jobs - 1))(jobs, sojourn)
    np.testing.assert_array_equal(search(binary_search), search(kary_search))
