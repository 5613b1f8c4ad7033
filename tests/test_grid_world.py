"""The 1D grid world (appendix A): dynamics, and the closed-form policy-gradient variances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from benchmarks.pg_variance import monte_carlo_pg_variance
from envs import grid_world
from tests.reference import grid_world as ref


def test_steps_match_reference():
    env = envs.make("grid_world_1d", horizon=12)
    params = env.default_params
    z = env.sample_inputs(jax.random.key(0), params)
    actions = np.random.default_rng(0).integers(0, 2, 12)
    obs, state = env.reset(jax.random.key(1), params, z)
    positions, rewards = ref.rollout(list(np.asarray(z.z)), list(2 * actions - 1))
    for t, a in enumerate(actions):
        obs, state, r, done, _ = env.step(jax.random.key(2), state, jnp.int32(a), params)
        assert float(r) == rewards[t] and float(obs[0]) == positions[t]
        assert bool(done) == (t == 11)
    obs, state, r, done, _ = env.step(jax.random.key(2), state, jnp.int32(1), params)
    assert float(r) == 0.0 and bool(done)


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError, match="-1 or \\+1"):
        grid_world.Inputs.create([1.0, 0.5])
    with pytest.raises(ValueError, match="horizon"):
        envs.make("grid_world_1d", horizon=0)


def test_closed_form_reaches_the_papers_infinite_horizon_limit():
    gamma = 0.8
    diff = grid_world.pg_variance(400, gamma, discount="paper")["difference"]
    assert diff == pytest.approx(1.0 / (4 * (1 - gamma**2) ** 2), rel=1e-9)


@pytest.mark.parametrize("horizon,gamma", [(8, 0.9), (20, 0.7)])
def test_monte_carlo_variance_matches_closed_form(horizon, gamma):
    """Var of g = sum_t (a_t / 2)(G_t - b_t) at theta = 0, under b = V(s) = 0 and under the
    input-dependent b = E[G_t | z], estimated from rollouts of the env with idb_jax's returns,
    against pg_variance's finite sums (appendix A)."""
    num = 40_000
    samples = monte_carlo_pg_variance(jax.random.key(7), horizon, gamma, num)
    want = grid_world.pg_variance(horizon, gamma)
    for key, sample in samples.items():
        var = sample.var()
        # standard error of a sample variance: sqrt((m4 - var^2) / n)
        se = np.sqrt((np.mean((sample - sample.mean()) ** 4) - var**2) / num)
        assert abs(var - want[key]) < 4 * se, (key, var, want[key], se)
    assert want["state"] > want["input"]


def test_input_dependent_baseline_closed_form_is_the_conditional_return():
    z = np.array([1.0, -1.0, -1.0, 1.0])
    b = grid_world.input_dependent_baseline(z, 0.5)
    assert b[-1] == 1.0 and b[0] == pytest.approx(1 - 0.5 - 0.25 + 0.125)
    assert grid_world.value_function(0, 4, 0.5) == 0.0
