"""The rollout loop: ``early_exit`` (a while loop that stops once every episode has ended) gives
the same valid steps as the full-length scan, on a toy env whose episodes end at times the
input sequence sets."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs.base import InputDrivenEnv, where_done
from idb_jax.rollout import (
    episode_returns,
    rollout,
    rollout_batch,
    rollout_inputs,
    rollout_test_inputs,
)

T = 12


@struct.dataclass
class ToyInputs:
    value: jax.Array  # f32[T]
    end: jax.Array  # i32: the episode ends after this many steps


@struct.dataclass
class ToyState:
    inputs: ToyInputs
    t: jax.Array
    total: jax.Array
    done: jax.Array


class EndsWhenToldEnv(InputDrivenEnv):
    name = "ends_when_told"
    discrete = True
    may_end_early = True

    def make_params(self, **overrides: Any) -> None:
        return None

    def sample_inputs(self, key, params):
        k_value, k_end = jax.random.split(key)
        return ToyInputs(
            value=jax.random.normal(k_value, (T,)),
            end=jax.random.randint(k_end, (), 1, T + 1),
        )

    def reset(self, key, params, inputs):
        total = jax.random.normal(key)
        state = ToyState(inputs, jnp.int32(0), total, jnp.bool_(False))
        return self._obs(state), state

    def step(self, key, state, action, params):
        noise = jax.random.normal(key)
        total = state.total + state.inputs.value[state.t] * (action - 1.0) + noise
        t = state.t + 1
        new = ToyState(state.inputs, jnp.minimum(t, T - 1), total, t >= state.inputs.end)
        new = where_done(state.done, state, new)
        reward = jnp.where(state.done, 0.0, total)
        return self._obs(new), new, reward, new.done, {}

    def _obs(self, state):
        return jnp.stack([state.t.astype(jnp.float32), state.total])

    def observation_size(self, params):
        return 2

    def num_actions(self, params):
        return 3

    def episode_length(self, params):
        return T

    def input_features(self, inputs, params):
        return inputs.value[:, None]


def random_policy(key, obs, env_state):
    logits = obs[1] * jnp.array([0.0, 0.5, 1.0])
    action = jax.random.categorical(key, logits)
    return action, jax.nn.log_softmax(logits)[action]


@pytest.fixture(scope="module")
def toy():
    env = EndsWhenToldEnv()
    inputs = jax.vmap(lambda k: env.sample_inputs(k, None))(jax.random.split(jax.random.key(0), 5))

    @functools.partial(jax.jit, static_argnums=(2, 3))
    def run(z, key, early, every=4):
        return rollout_inputs(
            env, None, random_policy, z, key, 3, early_exit=early, exit_check_every=every
        )

    return env, inputs, run


# Checks every step, every 4 (T = 12: three whole chunks), every 5 (the last chunk runs past T),
# and once (one chunk, the whole episode).
@pytest.mark.parametrize("every", [1, 4, 5, T])
def test_early_exit_gives_the_scans_valid_steps(toy, every):
    env, inputs, run = toy
    key = jax.random.key(1)
    full, early = run(inputs, key, False), run(inputs, key, True, every)
    ends = np.asarray(inputs.end)
    assert len(set(ends.tolist())) > 1 and ends.min() < T  # some episodes end early
    mask = np.asarray(full.mask)
    np.testing.assert_array_equal(np.asarray(early.mask), mask)
    np.testing.assert_array_equal(mask.sum(-1), np.repeat(ends[:, None], 3, axis=1))
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(early), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)).astype(bool)
        # Equal valid steps, zero masked ones. Bit for bit at XLA's default optimization level;
        # the tests compile at level 0 (conftest), where the scan and the chunked loop may
        # round a float32 differently in the last place.
        np.testing.assert_allclose(np.where(m, a, 0), b, rtol=1e-6, atol=1e-6)


def test_the_loop_stops_once_every_episode_has_ended(toy):
    """Counted through the policy: with every episode over by step 5 and checks every 2 steps,
    the loop takes 6 steps, not T."""
    env, inputs, _ = toy
    inputs = inputs.replace(end=jnp.array([2, 5, 3, 1, 4], jnp.int32))
    calls = []

    def counting_policy(key, obs, env_state):
        jax.debug.callback(lambda: calls.append(1))
        return random_policy(key, obs, env_state)

    keys = jax.random.split(jax.random.key(3), 5)
    traj = rollout_batch(env, None, counting_policy, inputs, keys, early_exit=True,
                         exit_check_every=2)  # fmt: skip
    jax.effects_barrier()
    np.testing.assert_array_equal(np.asarray(traj.mask).sum(-1), [2, 5, 3, 1, 4])
    assert traj.mask.shape == (5, T) and len(calls) == 6


def test_early_exit_of_one_episode_stops_at_its_end(toy):
    env, inputs, _ = toy
    z = jax.tree.map(lambda x: x[0], inputs)
    z = z.replace(end=jnp.int32(4))
    traj = jax.jit(lambda key: rollout(env, None, random_policy, z, key, early_exit=True))(
        jax.random.key(2)
    )
    np.testing.assert_array_equal(np.asarray(traj.mask), [1.0] * 4 + [0.0] * (T - 4))
    np.testing.assert_array_equal(np.asarray(traj.obs)[4:], 0.0)


def test_test_rollouts_need_only_the_env_the_policy_and_a_key(toy):
    """One rollout per test input, its key split from the one given: two policies tested with
    the same key meet the same keys (paired scores), and so does the same policy twice."""
    env, inputs, _ = toy
    key = jax.random.key(4)
    run = jax.jit(lambda z: rollout_test_inputs(env, None, random_policy, z, key))
    traj = run(inputs)
    expected = rollout_batch(env, None, random_policy, inputs, jax.random.split(key, 5))
    assert traj.mask.shape == (5, T)
    for a, b in zip(jax.tree.leaves(traj), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    early = rollout_test_inputs(env, None, random_policy, inputs, key, early_exit=True)
    np.testing.assert_array_equal(np.asarray(early.mask), np.asarray(traj.mask))
    np.testing.assert_allclose(episode_returns(early), episode_returns(traj), rtol=1e-6)


def test_trainer_rollouts_and_tests_are_the_same_with_and_without_early_exit():
    """Plumbing through the trainer (its rollouts and its test): on an env whose episodes all
    run their full length the while loop takes every step, so both give the same numbers."""
    from idb_jax import Trainer
    from tests.conftest import tiny_config, trainer_batch

    cfg = tiny_config("load_balance_2")
    assert not Trainer(cfg).early_exit  # auto: off for an env whose episodes never end early
    out = []
    for flag in (False, True):
        trainer = Trainer(cfg.replace(early_exit=flag))
        assert trainer.early_exit == flag
        state = jax.jit(trainer.init)(jax.random.key(0))
        traj, batch = jax.jit(functools.partial(trainer_batch, trainer))(state, jax.random.key(1))
        tested = jax.jit(trainer.test_returns)(state, trainer.test_inputs())
        out.append((traj.reward, traj.mask, batch.returns, tested))
    for a, b in zip(*out, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


@pytest.mark.manual
def test_walker_trains_the_same_with_and_without_early_exit():
    """The walker falls: with early exit the rollouts stop, and the valid steps are unchanged
    (about 3 minutes on a 2-core CPU: two MJX compiles)."""
    from idb_jax import TrainConfig, Trainer, train

    cfg = TrainConfig(
        env="walker2d_wind",
        env_kwargs={"episode_length": 60},
        algo="ppo",
        num_iterations=2,
        eval_every=2,
        num_inputs=2,
        rollouts_per_input=2,
        num_test_inputs=2,
        hidden_sizes=(8,),
    )
    assert Trainer(cfg).early_exit
    runs = [train(cfg.replace(early_exit=flag)) for flag in (False, True)]
    steps = runs[0].metrics["env_steps"]
    assert steps.max() < 2 * 2 * 60  # some walkers fell
    for name in ("env_steps", "train_return", "advantage_rms"):
        np.testing.assert_allclose(runs[0].metrics[name], runs[1].metrics[name], rtol=1e-5)
