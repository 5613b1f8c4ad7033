"""float32 stays accurate over long episodes: a 100,000-job load_balance episode against the
float64 event-driven reference, step by step (no drift from accumulating absolute times)."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import heuristics
from idb_jax.rollout import rollout
from tests.reference import load_balance as ref


def test_100k_job_episode_float32_matches_float64_reference_per_step():
    env = envs.make("load_balance", num_jobs=100_000)
    params = env.default_params
    z = env.sample_inputs(jax.random.key(0), params)
    policy = lambda k, obs, s: (heuristics.least_work_left(k, obs, s, params), jnp.zeros(()))
    traj = jax.jit(lambda z: rollout(env, params, policy, z, jax.random.key(1)))(z)
    rewards = np.asarray(traj.reward, np.float64)
    actions = np.asarray(traj.action).tolist()

    steps = iter(actions)
    want, _, _ = ref.rollout(
        np.asarray(params.service_rates, np.float64).tolist(),
        np.asarray(z.arrival_time, np.float64).tolist(),
        np.asarray(z.job_size, np.float64).tolist(),
        lambda sim: next(steps),
    )
    want = np.asarray(want)
    assert float(np.asarray(z.arrival_time)[-1]) > 5e6  # absolute times far beyond 2^22
    scale = np.abs(want) + 1e-3 * np.mean(np.abs(want))  # relative, floored near zero reward
    err = np.abs(rewards - want) / scale
    assert err.max() < 1e-3, (err.max(), int(err.argmax()))
    assert abs(rewards.sum() - want.sum()) / abs(want.sum()) < 1e-5
