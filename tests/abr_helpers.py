"""What the ``abr`` tests share (``test_abr_sim``, ``test_abr_inputs``, ``test_abr_heuristics``,
``test_abr_trace_sets``): the env, the jitted rollouts and the comparison with the plain-Python,
float64 reference (``tests/reference/abr.py``).

Compiles are few: every trace is padded to the same length and every episode has the same
number of steps, so one jitted rollout (``params`` an argument) serves all the comparisons;
it is defined here once, so that the test modules share its compiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.abr import Inputs
from tests.reference import abr as ref

ENV = envs.make("abr")
PARAMS = ENV.default_params
N = PARAMS.num_chunks
STEPS = N + 2  # two steps after done
KEY = jax.random.key(0)
COMPARED = (
    "rebuffer_s",
    "buffer_s",
    "download_time_s",
    "throughput_mbps",
    "sleep_s",
    "wall_time_s",
    "bitrate_kbps",
)
# mostly low bitrates, so that buffers fill up to the cap as well as run dry
ACTION_PROBS = (0.35, 0.25, 0.15, 0.1, 0.08, 0.07)


def _rollout(params, inputs, actions):
    obs0, state = ENV.reset(KEY, params, inputs)

    def body(state, action):
        obs, state, reward, done, info = ENV.step(KEY, state, action, params)
        return state, (obs, reward, done, info)

    return obs0, jax.lax.scan(body, state, actions)[1]


rollout = jax.jit(_rollout)


def _policy_rollout(params, inputs, policy):
    obs, state = ENV.reset(KEY, params, inputs)

    def body(carry, key):
        obs, state = carry
        action = policy(key, obs, state, params)
        obs, state, reward, done, info = ENV.step(key, state, action, params)
        return (obs, state), (action, reward, info)

    return jax.lax.scan(body, (obs, state), jax.random.split(KEY, params.num_chunks))[1]


policy_rollout = jax.jit(jax.vmap(_policy_rollout, in_axes=(None, 0, None)), static_argnums=2)


def reference_for(inputs: Inputs, params) -> ref.ReferenceABR:
    n = int(inputs.length)
    return ref.ReferenceABR(
        np.asarray(inputs.time_s, np.float64)[:n],
        np.asarray(inputs.bandwidth_mbps, np.float64)[:n],
        float(inputs.start_s),
        np.asarray(params.chunk_bytes, np.float64),
        np.asarray(params.bitrates_kbps, np.float64),
        chunk_duration_s=float(params.chunk_duration_s),
        buffer_cap_s=float(params.buffer_cap_s),
        drain_quantum_s=float(params.drain_quantum_s),
        link_rtt_s=float(params.link_rtt_s),
        packet_payload_portion=float(params.packet_payload_portion),
        rebuffer_penalty=float(params.rebuffer_penalty),
        smoothness_penalty=float(params.smoothness_penalty),
    )


def random_actions(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).choice(6, size=STEPS, p=ACTION_PROBS).astype(np.int32)


# float32 trace positions carry ~1e-6 s of rounding per step, which a jump in bandwidth during a
# download amplifies by the ratio of the rates (up to ~50 in the Norway traces): over an episode
# times drift apart by up to ~1e-3 s. In float64 the two agree to ~1e-10.
F32 = {"rtol": 1e-4, "atol": 5e-3}
F64 = {"rtol": 1e-9, "atol": 1e-8}


def check_against_reference(params, inputs: Inputs, actions: np.ndarray, tol=F32) -> dict:
    """Run both; assert agreement chunk by chunk; return the JAX info for coverage checks."""
    _, (obs, reward, done, info) = rollout(params, inputs, jnp.asarray(actions))
    sim = reference_for(inputs, params)
    expected = [sim.step(int(a)) for a in actions]
    np.testing.assert_array_equal(np.asarray(done), [e["done"] for e in expected])
    np.testing.assert_allclose(np.asarray(reward), [e["reward"] for e in expected], **tol)
    for key in COMPARED:
        np.testing.assert_allclose(
            np.asarray(info[key])[:N], [e[key] for e in expected[:N]], err_msg=key, **tol
        )
    assert np.all(np.asarray(reward)[N:] == 0) and np.all(np.asarray(done)[N - 1 :])
    np.testing.assert_array_equal(obs[N], obs[N - 1])  # nothing moves after done
    return {k: np.asarray(v)[:N] for k, v in info.items()}


def as_float64(tree):
    """Float leaves to float64 (under ``jax.enable_x64``); params too, so that no constant
    rounds to float32 (0.95 * 125000 differs from its float32 product by 1e-8)."""
    return jax.tree.map(
        lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x,
        tree,
    )


HAND_MADE = {
    # 2 Mbps, a 2 s outage, 0.5 Mbps, a 1 s outage; starting 0.3 s before the end
    "outages_slow": ([0.0, 1.0, 3.0, 3.5], [2.0, 0.0, 0.5, 0.0], 4.2),
    # fast enough to fill the buffer; the trace starts and ends with outages
    "outages_fast": ([10.0, 11.0, 12.0, 12.5, 16.0], [0.0, 6.0, 0.0, 3.0, 4.0], 5.9),
    # one sample: a constant link of period 1 s
    "constant": ([0.0], [1.5], 0.25),
}
