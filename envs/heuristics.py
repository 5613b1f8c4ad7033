"""Hand-written policies, in pure JAX, usable wherever a learned policy is.

A heuristic here is a ``HeuristicPolicy``, a function ``policy(key, obs, state, params) ->
action``: the learned policy's arguments plus the environment's parameters, and the action
alone, so heuristics vmap, jit and replay inputs exactly like agents do (a trainer wraps one
into the rollout's ``(key, obs, state) -> (action, log_prob)``). They may read the environment
state (join-shortest-queue needs the number of jobs per server, which the observation does not
carry).

``for_env(name)`` returns ``{heuristic_name: policy}`` for a registered environment.

An *oracle* reads what no deployable policy could, the future of the input sequence (``abr``'s
``oracle_mpc`` plans with the true trace): an upper reference, not a baseline to beat. It is
marked (``policy.oracle = True``; ``is_oracle``, ``oracles(name)``), and the result tables
(``idb_jax.evaluate.Scores``, ``train.py``'s) label it and leave it out of "the best
heuristic" that the learned policies' gaps are measured against.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

HeuristicPolicy = Callable[[jax.Array, jax.Array, Any, Any], jax.Array]


def _argmin_prefer_fast(cost: jax.Array, rates: jax.Array) -> jax.Array:
    """Argmin of ``cost``, ties going to the faster server (then the lower index)."""
    best = jnp.min(cost)
    return jnp.argmax(jnp.where(cost == best, rates, -jnp.inf)).astype(jnp.int32)


# --- load balancing ---------------------------------------------------------------------------
def join_shortest_queue(key, obs, state, params) -> jax.Array:
    """Fewest jobs at the server (queued plus in service)."""
    return _argmin_prefer_fast(state.queue_length, params.service_rates)


def least_work_left(key, obs, state, params) -> jax.Array:
    """Least queued work, in size units."""
    return _argmin_prefer_fast(state.work_left, params.service_rates)


def earliest_finish(key, obs, state, params) -> jax.Array:
    """The server that would finish the incoming job first: least (work left + its size) /
    rate.

    It weighs each server's backlog by its speed and counts the job's own service time, so
    that an idle slow server does not beat a fast one that is about to be free. (Earlier
    versions called it shortest_expected_processing_time, SEPT; it is the same rule.)
    """
    size = state.inputs.job_size[state.job]
    return _argmin_prefer_fast(
        (state.work_left + size) / params.service_rates, params.service_rates
    )


shortest_expected_processing_time = earliest_finish  # its former name


def round_robin(key, obs, state, params) -> jax.Array:
    return (state.job % params.num_servers).astype(jnp.int32)


def uniform_random(key, obs, state, params) -> jax.Array:
    return jax.random.randint(key, (), 0, params.num_servers, dtype=jnp.int32)


LOAD_BALANCE: dict[str, HeuristicPolicy] = {
    "earliest_finish": earliest_finish,
    "least_work_left": least_work_left,
    "join_shortest_queue": join_shortest_queue,
    "round_robin": round_robin,
    "uniform_random": uniform_random,
}


# --- 1D grid world ----------------------------------------------------------------------------
def always_forward(key, obs, state, params) -> jax.Array:
    """The optimal policy of appendix A: always a = +1 (action index 1)."""
    return jnp.int32(1)


def coin_flip(key, obs, state, params) -> jax.Array:
    """pi(a = +1) = 1/2: the policy at theta = 0 that appendix A analyses."""
    return jax.random.bernoulli(key).astype(jnp.int32)


GRID_WORLD: dict[str, HeuristicPolicy] = {"always_forward": always_forward, "coin_flip": coin_flip}


def is_oracle(policy: HeuristicPolicy) -> bool:
    """Whether ``policy`` is an oracle (it reads the future of the inputs; module docstring)."""
    return bool(getattr(policy, "oracle", False))


def oracles(name: str) -> set[str]:
    """The names of the oracles among ``for_env(name)``'s heuristics."""
    return {n for n, policy in for_env(name).items() if is_oracle(policy)}


def for_env(name: str) -> dict[str, HeuristicPolicy]:
    """The heuristics defined for a registered environment (empty if none)."""
    if name.startswith("load_balance"):
        return dict(LOAD_BALANCE)
    if name == "grid_world_1d":
        return dict(GRID_WORLD)
    if name == "abr":
        from envs import abr

        return dict(abr.HEURISTICS)
    return {}
