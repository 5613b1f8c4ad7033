"""The JAX ``load_balance`` env's bounded state, a calendar ring and far bookings, against the
plain-Python event-driven reference and against the whole-episode calendar: short episodes
through every path of the ring, long ones near and above load 1, an overflow that gives NaN
(never a wrong reward), and a state whose size does not grow with the episode
(``test_load_balance`` has the env's other tests).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.load_balance import Inputs
from tests.load_balance_helpers import KEY, by_heuristic, fixed, make_harness, run_both, sampled
from tests.reference import load_balance as ref_lb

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
