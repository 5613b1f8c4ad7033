"""The JAX ``load_balance`` env against the plain-Python event-driven reference.

Both are driven with the same inputs and the same actions, and must agree step by step on the
observation, the number of jobs per server, the reward, the job's completion time and ``done``;
the JAX heuristics must pick the same server as their Python versions at every step. Hand-made
inputs use small dyadic numbers and rates (0.5, 1, 2), on which float32 and float64 are both
exact: there everything, ties included, must agree exactly. Sampled inputs (float32 on the JAX
side) agree to ~1e-5 relative, and a heuristic may then differ only where its two choices cost
the same up to that precision (but not exactly the same: exact ties must be broken alike).
Also vmap over inputs and params, and the validation of parameters and inputs; the bounded
state (a calendar ring and far bookings) is ``test_load_balance_ring``'s.

Compiles are few: one jitted (reset, step) pair per (num_servers, num_jobs) shape, built once
per module, with ``params`` passed as an argument.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from envs import heuristics
from envs.load_balance import Inputs
from tests.load_balance_helpers import (
    EDGE_JOBS,
    EDGE_RATES,
    HEURISTIC_NAMES,
    KEY,
    NUM_JOBS,
    by_heuristic,
    fixed,
    make_harness,
    run_both,
    sampled,
)
from tests.reference import load_balance as ref_lb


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
