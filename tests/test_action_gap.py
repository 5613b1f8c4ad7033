"""benchmarks/action_gap.py: the splice of two job lists and the paired return-to-go."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks import action_gap
from envs import heuristics


def test_splice_keeps_the_prefix_and_the_suffix_gaps():
    env = envs.make("load_balance_2", num_jobs=12)
    a, b = (env.sample_inputs(jax.random.key(i), env.default_params) for i in (0, 1))
    s = action_gap.splice(a, b, 4)
    np.testing.assert_array_equal(s.job_size[:5], a.job_size[:5])
    np.testing.assert_array_equal(s.job_size[5:], b.job_size[5:])
    np.testing.assert_array_equal(s.arrival_time[:5], a.arrival_time[:5])
    np.testing.assert_allclose(np.diff(s.arrival_time[4:]), np.diff(b.arrival_time[4:]), rtol=1e-5)


def test_return_from_is_the_discounted_return_to_go_of_a_plain_rollout():
    env = envs.make("load_balance_2", num_jobs=30)
    params = env.default_params
    inputs = env.sample_inputs(jax.random.key(3), params)
    policy, t, gamma, scale = heuristics.least_work_left, 7, 0.9, 10.0
    # a plain Python loop over the env, the action at t chosen by the policy itself
    key = jax.random.key(5)
    obs, state = env.reset(key, params, inputs)
    rewards, action_t = [], None
    for j in range(params.num_jobs):
        a = policy(None, obs, state, params)
        action_t = a if j == t else action_t
        obs, state, r, _, _ = env.step(jax.random.fold_in(key, j), state, a, params)
        rewards.append(float(r))
    expected = sum(gamma ** (j - t) * r / scale for j, r in enumerate(rewards) if j >= t)
    g, seen = action_gap.return_from(
        env, params, policy, inputs, jnp.int32(t), action_t, key, gamma, scale
    )
    np.testing.assert_allclose(float(g), expected, rtol=1e-5)
    assert seen.shape == (3,)


def test_measure_reports_the_entropy_limit_and_no_within_spread_for_a_deterministic_policy():
    out = action_gap.measure("least_work_left", 3, 2, 0, 0.99, (2, 8), num_jobs=10)
    assert out["return_std_within_input_median"] is None
    assert set(out["entropy_limited"]) == {str(b) for b in action_gap.BETAS}
    rand = action_gap.measure("uniform_random", 3, 2, 0, 0.99, (2, 8), num_jobs=10)
    assert rand["return_std_within_input_median"] > 0
