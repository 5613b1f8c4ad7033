"""What the ``load_balance`` tests share (``test_load_balance``, ``test_load_balance_ring``):
an env with jitted ``reset`` / ``step`` that also return the heuristics' next choices
(``make_harness``), and one episode of it and of the plain-Python event-driven reference
(``tests/reference/load_balance.py``) in lockstep (``run_both``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import heuristics
from envs.load_balance import Inputs
from tests.reference import load_balance as ref_lb

HEURISTIC_NAMES = list(ref_lb.HEURISTICS)  # the deterministic ones, in a fixed order


KEY = jax.random.key(0)


NUM_JOBS = 200  # sampled episodes


EDGE_RATES = (0.5, 1.0, 2.0)


EDGE_JOBS = 8


# --- harness ---------------------------------------------------------------------------------
@dataclasses.dataclass
class Harness:
    """An env and params with jitted ``reset`` / ``step``, each also returning what the
    heuristics would choose next."""

    env: envs.InputDrivenEnv
    params: object
    reset: Callable
    step: Callable


def _heuristic_actions(obs, state, params):
    policies = heuristics.for_env("load_balance")
    return jnp.stack([policies[n](KEY, obs, state, params) for n in HEURISTIC_NAMES])


def make_harness(name: str, **overrides) -> Harness:
    env = envs.make(name, **overrides)

    @jax.jit
    def reset(inputs, params):
        obs, state = env.reset(KEY, params, inputs)
        return obs, state, state.queue_length, _heuristic_actions(obs, state, params)

    @jax.jit
    def step(state, action, params):
        obs, state, reward, done, info = env.step(KEY, state, action, params)
        return (
            obs,
            state,
            reward,
            done,
            info,
            state.queue_length,
            _heuristic_actions(obs, state, params),
        )

    return Harness(env, env.default_params, reset, step)


# --- one episode, both simulators in lockstep ------------------------------------------------
def run_both(h: Harness, arrival, size, choose, *, exact: bool, params=None) -> dict:
    """Drive the JAX env and the reference with the same inputs and actions; assert that they
    agree at every step. ``choose(t, sim) -> action`` picks the action from the reference.

    ``exact``: inputs on which float32 is exact; then heuristics must agree exactly and
    numbers to 1e-9. Otherwise numbers agree to 1e-5 relative (of their own size plus a
    typical scale) and a heuristic may differ only at a near-tie of its cost.
    """
    params = h.params if params is None else params
    inputs = Inputs.create(arrival, size)
    h.env.validate_inputs(inputs, params)
    rates = np.asarray(params.service_rates, np.float64)
    arrival64 = np.asarray(inputs.arrival_time, np.float64)  # the float32 values, exactly
    size64 = np.asarray(inputs.job_size, np.float64)
    num_jobs = len(arrival64)
    sim = ref_lb.LoadBalanceReference(rates, arrival64, size64)

    rtol = 1e-9 if exact else 1e-5
    reward_scale = h.env.reward_scale(params)
    size_scale = float(params.job_size_scale)
    time_scale = float(params.mean_interarrival) * num_jobs

    def close(x, y, scale, what):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * scale, err_msg=what)

    out = jax.device_get(h.reset(inputs, params))
    obs, state, queue, hacts = out
    rewards, completions, near_ties = [], [], 0
    for t in range(num_jobs):
        where = f"job {t}"
        close(obs, sim.observation(), size_scale, f"observation at {where}")
        assert queue.tolist() == sim.queue_lengths(), f"queue lengths at {where}"
        for i, name in enumerate(HEURISTIC_NAMES):
            want, got = ref_lb.HEURISTICS[name](sim), int(hacts[i])
            if got == want:
                continue
            cost_fn = ref_lb.HEURISTIC_COSTS[name]
            assert not exact and cost_fn is not None, f"{name} at {where}: {got} != {want}"
            cost = cost_fn(sim)
            # A near-tie, not a tie: exact ties must be broken the same way.
            gap = abs(cost[got] - cost[want])
            assert 0 < gap <= 1e-5 * (abs(cost[want]) + 1.0), f"{name} at {where}: {got} != {want}"
            near_ties += 1

        action = int(choose(t, sim))
        obs, state, reward, done, info, queue, hacts = jax.device_get(
            h.step(state, jnp.int32(action), params)
        )
        r_ref, done_ref, info_ref = sim.step(action)
        close(reward, r_ref, reward_scale, f"reward at {where}")
        close(info["completion_time"], info_ref["completion_time"], time_scale, where)
        assert bool(done) == done_ref == (t == num_jobs - 1), f"done at {where}"
        assert int(info["job"]) == t and int(info["server"]) == action
        rewards.append((float(reward), r_ref))
        completions.append((float(info["completion_time"]), info_ref["completion_time"]))

    # The drained system: no work, no jobs, the last job's size.
    close(obs, sim.observation(), size_scale, "observation after the episode")
    assert queue.tolist() == sim.queue_lengths() == [0] * len(rates)
    assert np.all(obs[1:] == 0.0)

    # The reference's completion events happened when its Lindley recursion said they would.
    assert sim.completion_times() == [c for _, c in completions]

    # Return == -sum(completion - arrival), for both.
    r_jax, r_ref = (np.array(x, np.float64) for x in zip(*rewards, strict=True))
    c_jax, c_ref = (np.array(x, np.float64) for x in zip(*completions, strict=True))
    np.testing.assert_allclose(r_ref.sum(), -np.sum(c_ref - arrival64), rtol=1e-9, atol=1e-9)
    total_scale = reward_scale * num_jobs
    close(r_jax.sum(), -np.sum(c_jax - arrival64), total_scale, "JAX return")
    close(r_jax.sum(), r_ref.sum(), total_scale, "return")

    # step after done: done, reward 0, nothing changes.
    obs_ref = sim.observation()
    for action in (0, len(rates) - 1):
        obs2, state2, reward2, done2, info2, queue2, _ = jax.device_get(
            h.step(state, jnp.int32(action), params)
        )
        assert bool(done2) and float(reward2) == 0.0
        np.testing.assert_array_equal(obs2, obs)
        np.testing.assert_array_equal(queue2, queue)
        assert float(info2["completion_time"]) == 0.0
        assert sim.step(action)[:2] == (0.0, True)
        assert sim.observation() == obs_ref and sim.queue_lengths() == [0] * len(rates)
    return {"return": float(r_ref.sum()), "near_ties": near_ties}


def fixed(actions) -> Callable:
    return lambda t, sim: actions[t]


def by_heuristic(name: str) -> Callable:
    return lambda t, sim: ref_lb.HEURISTICS[name](sim)


def sampled(h: Harness, seed: int) -> tuple[np.ndarray, np.ndarray]:
    z = h.env.sample_inputs(jax.random.key(seed), h.params)
    return np.asarray(z.arrival_time), np.asarray(z.job_size)
