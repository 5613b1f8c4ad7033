"""Rollouts of n input sequences x k rollouts each, all in one vmapped ``lax.scan``.

Input repeatability (paper section 5): the ``k`` rollouts of an input sequence replay the same
``z`` and differ only through the policy's and the environment's own randomness; the result is
``[n, k, T, ...]``. ``rollout_test_inputs`` rolls out one episode per test input. Ended
episodes get ``mask = 0``; ``early_exit`` stops the whole batch once all have ended, with the
same valid steps (how, and why over the batch in blocks: docs/DESIGN.md, "``idb_jax/rollout.py``").
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

# What a rollout steps with: policy(key, obs, env_state) -> (action, log_prob of the action
# under the behaviour policy). ``Trainer.policy`` gives the learned policy as one, and
# ``Trainer.heuristic_policy`` a heuristic of ``envs.heuristics`` (a ``HeuristicPolicy``).
RolloutPolicy = Callable[[jax.Array, jax.Array, Any], tuple[jax.Array, jax.Array]]

EXIT_CHECK_EVERY = 20
"""Default steps between two checks of whether every episode of an early-exit batch ended."""


class Trajectory(NamedTuple):
    obs: jax.Array  # [..., T, obs_size], raw (unnormalized) observations
    action: jax.Array  # [..., T] discrete, [..., T, action_size] continuous
    log_prob: jax.Array  # [..., T]
    reward: jax.Array  # [..., T], the environment's own reward
    mask: jax.Array  # [..., T] float: 1 where the step was taken before the episode ended


def _one_step(env, env_params, policy, carry, step_key):
    """One step of one episode: (obs, state, done) -> the next, and what the step records."""
    obs, state, done = carry
    act_key, env_key = jax.random.split(step_key)
    action, log_prob = policy(act_key, obs, state)
    next_obs, state, reward, next_done, _ = env.step(env_key, state, action, env_params)
    out = Trajectory(obs, action, log_prob, reward, (~done).astype(jnp.float32))
    return (next_obs, state, next_done), out


def _start(env, env_params, inputs, key, num_steps):
    """Reset one episode; its first observation and state, and the key of each of its steps."""
    reset_key, key = jax.random.split(key)
    obs, state = env.reset(reset_key, env_params, inputs)
    return obs, state, jax.random.split(key, num_steps)


def _vmap_leading(f: Callable, ndim: int) -> Callable:
    for _ in range(ndim):
        f = jax.vmap(f)
    return f


def _steps_until_all_ended(step, obs, state, step_keys, batch_ndim, unroll, check_every):
    """Step a batch of episodes (leading axes ``batch_ndim``; ``step_keys`` ``[*batch, T]``)
    in blocks of ``check_every`` steps until every one has ended; ``Trajectory [*batch, T]``."""
    num_steps = step_keys.shape[batch_ndim]
    size = max(1, min(check_every, num_steps))
    num_blocks = -(-num_steps // size)
    keys = jnp.moveaxis(step_keys, batch_ndim, 0)  # time-major: [T, *batch]
    pad = num_blocks * size - num_steps  # steps past T: taken, then cut off below
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)]) if pad else keys
    keys = keys.reshape(num_blocks, size, *keys.shape[1:])
    step_all = _vmap_leading(step, batch_ndim)
    carry = (obs, state, jnp.zeros(step_keys.shape[:batch_ndim], bool))
    shapes = jax.eval_shape(lambda: step_all(carry, keys[0, 0])[1])
    buffers = jax.tree.map(lambda s: jnp.zeros((num_blocks, size, *s.shape), s.dtype), shapes)

    def running(loop):
        c, (_, _, done), _ = loop
        return (c < num_blocks) & ~jnp.all(done)

    def advance(loop):
        c, carry, buffers = loop
        carry, out = jax.lax.scan(step_all, carry, keys[c], unroll=unroll)
        valid = out.mask.astype(bool)  # [size, *batch]

        def zero_masked(x):
            return jnp.where(valid.reshape(valid.shape + (1,) * (x.ndim - valid.ndim)), x, 0)

        buffers = jax.tree.map(lambda b, o: b.at[c].set(zero_masked(o)), buffers, out)
        return c + 1, carry, buffers

    _, _, buffers = jax.lax.while_loop(running, advance, (jnp.int32(0), carry, buffers))
    traj = jax.tree.map(lambda b: b.reshape(-1, *b.shape[2:])[:num_steps], buffers)
    return jax.tree.map(lambda x: jnp.moveaxis(x, 0, batch_ndim), traj)


def rollout(
    env: Any,
    env_params: Any,
    policy: RolloutPolicy,
    inputs: Any,
    key: jax.Array,
    num_steps: int | None = None,
    unroll: int = 1,
    early_exit: bool = False,
    exit_check_every: int = EXIT_CHECK_EVERY,
) -> Trajectory:
    """One episode driven by ``inputs``; ``num_steps`` defaults to the env's episode length.

    ``early_exit`` stops stepping once the episode has ended, checked every
    ``exit_check_every`` steps (docs/DESIGN.md, "``idb_jax/rollout.py``"). For many episodes, use
    ``rollout_batch`` or ``rollout_inputs``, whose loop stops when all of them have ended.
    """
    if early_exit:
        batch = jax.tree.map(lambda x: x[None], inputs)
        traj = rollout_batch(
            env, env_params, policy, batch, key[None], num_steps, unroll, True, exit_check_every
        )
        return jax.tree.map(lambda x: x[0], traj)
    num_steps = env.episode_length(env_params) if num_steps is None else num_steps
    obs, state, keys = _start(env, env_params, inputs, key, num_steps)
    step = functools.partial(_one_step, env, env_params, policy)
    _, traj = jax.lax.scan(step, (obs, state, jnp.bool_(False)), keys, unroll=unroll)
    return traj


def rollout_batch(
    env: Any,
    env_params: Any,
    policy: RolloutPolicy,
    inputs: Any,
    keys: jax.Array,
    num_steps: int | None = None,
    unroll: int = 1,
    early_exit: bool = False,
    exit_check_every: int = EXIT_CHECK_EVERY,
) -> Trajectory:
    """One episode per row of ``inputs`` (leading axis ``B``), with the matching row of
    ``keys``; ``Trajectory [B, T, ...]``, each row the ``rollout`` of its input and key."""
    return _rollouts(
        env, env_params, policy, inputs, keys, jax.vmap, 1, num_steps, unroll, early_exit,
        exit_check_every,
    )  # fmt: skip


def rollout_inputs(
    env: Any,
    env_params: Any,
    policy: RolloutPolicy,
    inputs: Any,
    key: jax.Array,
    rollouts_per_input: int,
    num_steps: int | None = None,
    unroll: int = 1,
    early_exit: bool = False,
    exit_check_every: int = EXIT_CHECK_EVERY,
) -> Trajectory:
    """``k = rollouts_per_input`` rollouts of each of the ``n`` input sequences in ``inputs``.

    ``inputs`` has a leading axis ``n``; the result has leading axes ``[n, k]``.
    """
    n = jax.tree.leaves(inputs)[0].shape[0]
    keys = jax.random.split(key, (n, rollouts_per_input))

    def over_inputs_and_rollouts(f):  # the same z for each of the k rollouts of an input
        return jax.vmap(jax.vmap(f, in_axes=(None, 0)), in_axes=(0, 0))

    return _rollouts(
        env, env_params, policy, inputs, keys, over_inputs_and_rollouts, 2, num_steps,
        unroll, early_exit, exit_check_every,
    )  # fmt: skip


def _rollouts(
    env, env_params, policy, inputs, keys, over_batch, batch_ndim, num_steps, unroll,
    early_exit, every,
) -> Trajectory:  # fmt: skip
    """Episodes for a batch of ``keys`` (``batch_ndim`` leading axes); ``over_batch(f)`` maps a
    function of one episode's ``(inputs, key)`` over the batch."""
    num_steps = env.episode_length(env_params) if num_steps is None else num_steps
    if not early_exit:
        one = functools.partial(
            rollout, env, env_params, policy, num_steps=num_steps, unroll=unroll
        )
        return over_batch(one)(inputs, keys)
    start = functools.partial(_start, env, env_params, num_steps=num_steps)
    obs, state, step_keys = over_batch(start)(inputs, keys)
    step = functools.partial(_one_step, env, env_params, policy)
    return _steps_until_all_ended(step, obs, state, step_keys, batch_ndim, unroll, every)


def rollout_test_inputs(
    env: Any,
    env_params: Any,
    policy: RolloutPolicy,
    test_inputs: Any,
    key: jax.Array,
    unroll: int = 1,
    early_exit: bool = False,
) -> Trajectory:
    """One rollout of ``policy`` per test input (leading axis ``B``), ``Trajectory [B, T]``.

    The rollouts' keys are split from ``key`` alone, so every policy tested with the same key
    meets the same randomness on the same inputs: the scores are paired.
    """
    num = jax.tree.leaves(test_inputs)[0].shape[0]
    keys = jax.random.split(key, num)
    return rollout_batch(
        env, env_params, policy, test_inputs, keys, unroll=unroll, early_exit=early_exit
    )


def episode_returns(traj: Trajectory) -> jax.Array:
    """Undiscounted return of each episode, ``[...]``."""
    return jnp.sum(traj.reward * traj.mask, axis=-1)
