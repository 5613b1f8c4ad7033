"""Rollouts of n input sequences x k rollouts each, all in one vmapped ``lax.scan``.

Input repeatability (paper section 5): every one of the ``k`` rollouts of an input sequence
replays the same ``z``; they differ only through the policy's and the environment's own
randomness. The result is ``[n, k, T, ...]``, the shape the group and meta baselines need.
Episodes that end before ``T`` steps get ``mask = 0`` from then on. With ``early_exit`` the
loop over steps is a ``lax.while_loop`` that stops once the episode has ended (under vmap: once
every episode of the batch has), and the masked steps hold zeros; without it, a ``lax.scan``
runs all ``T`` steps and an ended episode keeps stepping (reward 0). Step ``t`` draws from the
same key either way, so the valid steps are the same.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

# policy(key, obs, env_state) -> (action, log_prob of the action under the behaviour policy)
Policy = Callable[[jax.Array, jax.Array, Any], tuple[jax.Array, jax.Array]]


class Trajectory(NamedTuple):
    obs: jax.Array  # [..., T, obs_size], raw (unnormalized) observations
    action: jax.Array  # [..., T] discrete, [..., T, action_size] continuous
    log_prob: jax.Array  # [..., T]
    reward: jax.Array  # [..., T], the environment's own reward
    mask: jax.Array  # [..., T] float: 1 where the step was taken before the episode ended


def rollout(
    env: Any,
    env_params: Any,
    policy: Policy,
    inputs: Any,
    key: jax.Array,
    num_steps: int | None = None,
    unroll: int = 1,
    early_exit: bool = False,
) -> Trajectory:
    """One episode driven by ``inputs``; ``num_steps`` defaults to the env's episode length.

    ``early_exit`` stops stepping once the episode has ended (see the module's docstring); it
    pays where episodes often end early (a walker that falls) and costs a little where they
    never do, since a batched while loop carries its output buffers through every step.
    """
    num_steps = env.episode_length(env_params) if num_steps is None else num_steps
    reset_key, key = jax.random.split(key)
    obs, state = env.reset(reset_key, env_params, inputs)

    def body(carry, step_key):
        obs, state, done = carry
        act_key, env_key = jax.random.split(step_key)
        action, log_prob = policy(act_key, obs, state)
        next_obs, state, reward, next_done, _ = env.step(env_key, state, action, env_params)
        out = Trajectory(obs, action, log_prob, reward, (~done).astype(jnp.float32))
        return (next_obs, state, next_done), out

    carry = (obs, state, jnp.bool_(False))
    keys = jax.random.split(key, num_steps)
    if not early_exit:
        _, traj = jax.lax.scan(body, carry, keys, unroll=unroll)
        return traj

    shapes = jax.eval_shape(lambda: body(carry, keys[0])[1])
    buffers = jax.tree.map(lambda s: jnp.zeros((num_steps, *s.shape), s.dtype), shapes)

    def running(loop):
        t, (_, _, done), _ = loop
        return (t < num_steps) & ~done

    def step(loop):
        t, carry, buffers = loop
        carry, out = body(carry, keys[t])
        buffers = jax.tree.map(lambda b, o: b.at[t].set(o), buffers, out)
        return t + 1, carry, buffers

    _, _, traj = jax.lax.while_loop(running, step, (jnp.int32(0), carry, buffers))
    return traj


def rollout_inputs(
    env: Any,
    env_params: Any,
    policy: Policy,
    inputs: Any,
    key: jax.Array,
    rollouts_per_input: int,
    num_steps: int | None = None,
    unroll: int = 1,
    early_exit: bool = False,
) -> Trajectory:
    """``k = rollouts_per_input`` rollouts of each of the ``n`` input sequences in ``inputs``.

    ``inputs`` has a leading axis ``n``; the result has leading axes ``[n, k]``.
    """
    n = jax.tree.leaves(inputs)[0].shape[0]
    keys = jax.random.split(key, (n, rollouts_per_input))

    def one(z, k):
        return rollout(env, env_params, policy, z, k, num_steps, unroll, early_exit)

    replay = jax.vmap(one, in_axes=(None, 0))  # the same z for each of the k rollouts
    return jax.vmap(replay, in_axes=(0, 0))(inputs, keys)


def episode_returns(traj: Trajectory) -> jax.Array:
    """Undiscounted return of each episode, ``[...]``."""
    return jnp.sum(traj.reward * traj.mask, axis=-1)
