"""What the ``test_baselines*`` tests share: the sizes, the tiny config of every test that runs
a baseline on collected data, random batches, compiled ``values``/``fit`` and ``init``, and the
trainer's batches at one fixed random policy (``collect``) with their scores along fixed
directions of the policy parameters. The fixtures over them, ``steps`` (each baseline's step
compiled once) and ``collected`` (each env's batches drawn once), are session-scoped in
``tests/conftest.py``, so that the test modules share their compiles.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from idb_jax import Trainer
from idb_jax.baselines import BaselineBatch, EnvSpec
from idb_jax.baselines.group import leave_one_out_mean
from idb_jax.config import BASELINES as ALL_BASELINES
from tests.conftest import TINY_ENVS, tiny_config, trainer_batch

BASELINES = list(ALL_BASELINES)


# Batches of n=2 inputs x k=4 rollouts; T: tiny grid_world_1d's horizon, which sections 1-6 use.
N, K, T = 2, 4, 12


# Theorem 1 test (section 7), on each discrete env and on one MJX env (slow): how many batches
# it averages over (see there for how they were chosen), after NUM_FIT batches that only fit
# the baseline. Each batch is projected on the policy gradient estimated on NUM_PILOT batches of
# its own and on NUM_RANDOM_DIRECTIONS Gaussian directions; |z| < MAX_Z on each one passes.
THEOREM_SAMPLES = {
    "grid_world_1d": 512,
    "load_balance": 1024,
    "load_balance_2": 4096,
    "abr": 512,
    "walker2d_wind": 256,
}


SLOW_THEOREM_ENVS = {"walker2d_wind"}  # about a minute of MJX compiling on a CPU


# Out of the default run for time (`pytest -m slow` runs it): the ten-server env is the
# two-server one's code with more servers, whose inputs load_balance_2 covers
SLOW_MARKED_THEOREM_ENVS = {"load_balance"}


MJX_KWARGS = {"episode_length": 24}  # of the MJX env: as long as the discrete envs' episodes


NUM_FIT, NUM_PILOT, NUM_RANDOM_DIRECTIONS, MAX_Z = 32, 64, 3, 4.0


POLICY_SCALE = 30.0


assert_same = np.testing.assert_array_equal


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert_same(np.asarray(x), np.asarray(y))


def tree_index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def is_key(x):
    return jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def first_kernel(params):
    params = params.get("net", params)  # meta's network, beside its per-step head
    return np.asarray(params["params"]["MLP_0"]["Dense_0"]["kernel"])


def config(name, env="grid_world_1d"):
    """The tiny config of every test that runs a baseline on collected data."""
    return tiny_config(
        env,
        env_kwargs=MJX_KWARGS if env in SLOW_THEOREM_ENVS else TINY_ENVS[env],
        baseline=name,
        rollouts_per_input=K,
        value_learning_rate=1e-2,
        meta_learning_rate=1e-2,
    )


def random_batch(seed, n=N, k=K, num_steps=T, obs_size=2, feature_size=1, index=(0, 0)):
    return _random_batch(jax.random.key(seed), n, k, num_steps, obs_size, feature_size, index)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6))
def _random_batch(key, n, k, num_steps, obs_size, feature_size, index):
    k_obs, k_ret, k_feat, k_base = jax.random.split(key, 4)
    return BaselineBatch(
        obs=jax.random.normal(k_obs, (n, k, num_steps, obs_size)),
        returns=jax.random.normal(k_ret, (n, k, num_steps)),
        mask=jnp.ones((n, k, num_steps)),
        input_features=jax.random.normal(k_feat, (n, num_steps, feature_size)),
        input_index=jnp.asarray(index, jnp.int32),
        key=k_base,
    )


def both_values(baseline):
    """``values`` and the trainer's ``fit`` in one compiled function."""

    def run(state, batch):
        values = baseline.values(state, batch)
        fit_values, new_state, metrics = baseline.fit(state, batch)
        return values, fit_values, new_state, metrics

    return jax.jit(run)


@functools.cache
def _jitted_init(baseline):
    return jax.jit(baseline.init, static_argnums=1)


def compiled_init(baseline, seed, spec):
    """``baseline.init`` compiled once per baseline (eagerly it runs many tiny compiles)."""
    return _jitted_init(baseline)(jax.random.key(seed), spec)


# --- the collected data ------------------------------------------------------------------------
class Collected(NamedTuple):
    spec: EnvSpec
    batches: BaselineBatch  # NUM_FIT + THEOREM_SAMPLES[env] batches, host arrays (keys on device)
    scores: np.ndarray  # [S, D, n, k, T]: d/de log pi(a_t | s_t; theta + e v), 0 at masked steps
    rewards: np.ndarray  # [S, n, k, T], scaled as the returns are
    gamma: float


@functools.cache
def spec_of(env):
    return Trainer(config("state", env)).spec


def fixed_random_policy(trainer, state):
    """The trainer's initial policy with its output layer scaled by POLICY_SCALE.

    The output layer starts at 0.01 times the usual scale: a near-uniform policy whose gradient
    nearly vanishes on load_balance_2 (two identical servers: by symmetry, no preference for
    either server changes the return). Scaled, the policy clearly depends on the state, and the
    leaking control of section 7 has a gradient to leak."""
    params = jax.tree.map(lambda x: x, state.policy_params)  # a copy of the nested dicts
    mlp = params["params"]["MLP_0"]
    last = f"Dense_{len(trainer.cfg.hidden_sizes)}"
    mlp[last] = jax.tree.map(lambda x: POLICY_SCALE * x, mlp[last])
    return state.replace(policy_params=params)


def log_probs(trainer, params, traj, batch):
    """``log pi(a_t | s_t)`` of the collected actions under ``params``, 0 at masked steps."""
    out = trainer.policy_net.apply(params, batch.obs)
    return trainer.dist.log_prob(out, traj.action) * traj.mask


def policy_directions(key, trainer, state, gaussian):
    """``[D, ...]`` per leaf: the policy gradient, estimated on NUM_PILOT batches of its own
    with the group baseline's advantages (the direction along which a leak of the rollout's
    own return shows most: that leak's mean is the policy gradient), then ``gaussian``."""

    def pilot(key):
        traj, batch = trainer_batch(trainer, state, key)
        advantage = batch.returns - leave_one_out_mean(batch.returns)
        log_prob = lambda p: jnp.sum(log_probs(trainer, p, traj, batch) * advantage)
        return jax.grad(log_prob)(state.policy_params)

    gradient = jax.lax.map(pilot, jax.random.split(key, NUM_PILOT))
    return jax.tree.map(lambda g, r: jnp.concatenate([g.mean(0)[None], r]), gradient, gaussian)


def gaussian_directions(trainer, seed):
    """NUM_RANDOM_DIRECTIONS Gaussian directions of the policy parameters, drawn on the host:
    drawn inside the compiled program, they would cost seconds of XLA compile per env."""
    obs = jnp.zeros(trainer.spec.obs_size)
    shapes = jax.eval_shape(trainer.policy_net.init, jax.random.key(0), obs)
    rng = np.random.default_rng(seed)
    draw = lambda x: rng.standard_normal((NUM_RANDOM_DIRECTIONS, *x.shape)).astype(np.float32)
    return jax.tree.map(draw, shapes)


def collect(env):
    """NUM_FIT + THEOREM_SAMPLES[env] batches of the trainer at one fixed random policy,
    with inputs drawn from the multi baseline's fixed pool: Theorem 1 holds given each input
    sequence, so these batches serve every baseline (and one compile per env serves them all)."""
    cfg = config("multi", env)
    trainer = Trainer(cfg)

    def sample(key, gaussian):
        k_init, k_pilot, k_batches = jax.random.split(key, 3)
        state = fixed_random_policy(trainer, trainer.init(k_init))
        params = state.policy_params
        directions = policy_directions(k_pilot, trainer, state, gaussian)

        def one(key):
            traj, batch = trainer_batch(trainer, state, key)
            log_prob = lambda p: log_probs(trainer, p, traj, batch)
            scores = jax.vmap(lambda v: jax.jvp(log_prob, (params,), (v,))[1])(directions)
            recomputed = jnp.max(jnp.abs(log_prob(params) - traj.log_prob * traj.mask))
            return batch, scores, traj.reward / trainer.reward_scale, recomputed

        keys = jax.random.split(k_batches, NUM_FIT + THEOREM_SAMPLES[env])
        return jax.lax.map(one, keys)

    gaussian = gaussian_directions(trainer, 21)
    batches, scores, rewards, recomputed = jax.jit(sample)(jax.random.key(21), gaussian)
    assert float(jnp.max(recomputed)) < 1e-5  # the scores are those of the acting policy
    assert batches.obs.shape[1:] == (N, K, trainer.spec.episode_length, trainer.spec.obs_size)
    # host copies, for cheap slicing; this also drops grid_world's weak-typed input
    # features (z is built from Python floats), which would recompile every step below
    batches = jax.tree.map(lambda x: x if is_key(x) else np.asarray(x), batches)
    return Collected(trainer.spec, batches, np.asarray(scores), np.asarray(rewards), cfg.gamma)
