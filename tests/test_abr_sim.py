"""The JAX ``abr`` env against the plain-Python, float64 reference (``tests/reference/abr.py``).

Both are driven with the same traces and the same actions and must agree chunk by chunk on the
reward, buffer, rebuffering, download time, throughput, wait and wall time: on real bundled
traces at random offsets, on hand-made traces with zero-bandwidth samples that wrap around
within a chunk, on a slow trace that wraps tens of thousands of times (float32 trace time) and
far into a long fast one (float32 byte totals). Run in float64 (under ``jax.enable_x64``) the
env matches the reference to ~1e-10, which separates semantics from float32 rounding (see
``tests.abr_helpers.F32``). Also the bundled data, the observation and input features, and
batching. The other ``abr`` tests: ``test_abr_inputs``, ``test_abr_heuristics``,
``test_abr_trace_sets``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import abr, heuristics
from envs.abr import Inputs
from envs.abr.clock import make_link
from tests.abr_helpers import (
    ENV,
    F64,
    HAND_MADE,
    PARAMS,
    STEPS,
    N,
    _rollout,
    as_float64,
    check_against_reference,
    random_actions,
    rollout,
)
from tests.reference import abr as ref


# --- bundled data -------------------------------------------------------------------------------
def test_bundled_data_and_split():
    traces = abr.load_trace_dir(abr.NORWAY_TRACE_DIR)
    assert len(traces) == 80
    size = sum(p.stat().st_size for p in abr.DATA_DIR.rglob("*") if p.is_file())
    assert size < 2_000_000
    assert len(PARAMS.train_names) == 64 and len(PARAMS.test_names) == 16
    assert not set(PARAMS.train_names) & set(PARAMS.test_names)
    assert sorted(traces)[4::5] == list(PARAMS.test_names)
    assert PARAMS.chunk_bytes.shape == (6, 490) and PARAMS.max_trace_len == abr.MAX_TRACE_LEN
    t, bw = traces["norway_bus_1"]
    i = PARAMS.train_names.index("norway_bus_1")
    n = int(PARAMS.train_traces.length[i])
    assert n == len(t)
    np.testing.assert_allclose(PARAMS.train_traces.time_s[i, :n], t - t[0], rtol=1e-6)
    np.testing.assert_allclose(PARAMS.train_traces.bandwidth_mbps[i, :n], bw, rtol=1e-6)
    assert np.all(PARAMS.train_traces.bandwidth_mbps[i, n:] == 0)


def test_registry_and_sizes():
    assert isinstance(ENV, abr.ABR) and ENV.name == "abr"
    assert set(heuristics.for_env("abr")) == {
        "buffer_based", "bola", "rate_based", "fast_mpc", "robust_mpc", "oracle_mpc"
    }  # fmt: skip
    assert heuristics.oracles("abr") == {"oracle_mpc"}
    assert not heuristics.oracles("load_balance")
    assert ENV.num_actions(PARAMS) == 6 and ENV.episode_length(PARAMS) == 490
    assert ENV.observation_size(PARAMS) == 25
    assert ENV.input_feature_size(PARAMS) == 1
    assert ENV.reward_scale(PARAMS) == pytest.approx(4.3)


# --- the simulator against the reference --------------------------------------------------------
@pytest.mark.parametrize(("source", "seed"), [("train", 1), ("train", 2), ("test", 3), ("test", 4)])
def test_matches_reference_on_real_traces(source, seed):
    inputs = ENV.sample_inputs(jax.random.key(seed), PARAMS.replace(input_source=source))
    info = check_against_reference(PARAMS, inputs, random_actions(seed))
    assert np.any(info["rebuffer_s"] > 0.1)
    full = info["sleep_s"] > 0
    np.testing.assert_allclose(info["buffer_s"][full], 40.0, atol=1e-4)  # waits until the cap


def test_matches_reference_bare_model():
    params = PARAMS.replace(link_rtt_s=jnp.float32(0.0), packet_payload_portion=jnp.float32(1.0))
    inputs = ENV.sample_inputs(jax.random.key(5), params)
    check_against_reference(params, inputs, random_actions(5))


PENSIEVE_TICKS = PARAMS.replace(drain_quantum_s=jnp.float32(0.5))


def test_float64_matches_reference_to_rounding():
    """In float64 the env agrees with the reference to ~1e-10: the float32 differences of the
    other tests are rounding, not semantics. Pensieve's 0.5 s ticks, whose ``ceil`` float32
    rounding could flip, are checked on real traces here."""
    slow = Inputs.from_trace([0.0, 1.0, 2.0], [0.05, 0.0, 0.1], start=2.5)
    with jax.enable_x64(True):
        for params, inputs, seed in (
            (PARAMS, ENV.sample_inputs(jax.random.key(1), PARAMS), 1),
            (PENSIEVE_TICKS, ENV.sample_inputs(jax.random.key(2), PARAMS), 2),
            (
                PENSIEVE_TICKS,
                ENV.sample_inputs(jax.random.key(3), PARAMS.replace(input_source="test")),
                3,
            ),
            (PARAMS, slow, 4),
        ):
            params, inputs = as_float64(params), as_float64(inputs)
            info = check_against_reference(params, inputs, random_actions(seed), F64)
            assert info["buffer_s"].dtype == np.float64
            if float(params.drain_quantum_s) > 0:
                full = info["sleep_s"] > 0
                assert np.any(full)
                np.testing.assert_allclose(info["sleep_s"][full] % 0.5, 0.0, atol=1e-9)


@pytest.mark.parametrize("name", list(HAND_MADE))
@pytest.mark.parametrize("ticks", [False, True])
def test_matches_reference_on_hand_made_traces(name, ticks):
    time_s, bw, start = HAND_MADE[name]
    inputs = Inputs.from_trace(time_s, bw, start=start)
    info = check_against_reference(PENSIEVE_TICKS if ticks else PARAMS, inputs, random_actions(7))
    if name == "outages_fast":
        assert np.any(info["sleep_s"] > 0)


def test_download_by_hand():
    """One chunk over a trace with an outage, computed by hand (bare model: no RTT, payload 1).

    1 Mbps = 125,000 B/s for 2 s, nothing for 3 s, 2 Mbps for 1 s (period 6 s, 500,000 B);
    from t = 1 s the 300 kbps chunk 0 (181,801 B) gets 125,000 B by t = 2 s, waits out the
    outage to t = 5 s, and gets the remaining 56,801 B at 250,000 B/s.
    """
    params = PARAMS.replace(link_rtt_s=jnp.float32(0.0), packet_payload_portion=jnp.float32(1.0))
    inputs = Inputs.from_trace([0.0, 2.0, 5.0], [1.0, 0.0, 2.0], start=1.0)
    actions = np.zeros(STEPS, np.int32)
    _, (_, reward, _, info) = rollout(params, inputs, jnp.asarray(actions))
    download = 1.0 + 3.0 + (181_801 - 125_000) / 250_000
    assert float(info["download_time_s"][0]) == pytest.approx(download, rel=1e-6)
    assert float(info["rebuffer_s"][0]) == pytest.approx(download, rel=1e-6)
    assert float(info["buffer_s"][0]) == pytest.approx(4.0)
    assert float(reward[0]) == pytest.approx(0.3 - 4.3 * download, rel=1e-6)


def test_long_session_float32():
    """A slow 3 s trace: chunks take minutes, the trace wraps ~10^4 times, trace time ~10^5 s."""
    inputs = Inputs.from_trace([0.0, 1.0, 2.0], [0.05, 0.0, 0.1], start=2.5)
    info = check_against_reference(PARAMS, inputs, random_actions(8))
    assert info["wall_time_s"][-1] > 3e4


def test_far_into_a_long_fast_trace_float32():
    """Downloads that end in slow samples far into a trace of ~6e8 bytes a period.

    The env counts bytes from the period's start, where float32 alone would leave ~64 bytes of
    rounding, 27 ms at 0.02 Mbps; its two-float running totals keep the remainder as precise
    as counting from the current sample. 256 pairs of (20 Mbps for 1 s, 0.02 Mbps for 50 s),
    starting 90% of the way in.
    """
    time_s = 51.0 * np.arange(256)[:, None] + np.array([0.0, 1.0])
    bw = np.tile([20.0, 0.02], 256)
    inputs = Inputs.from_trace(time_s.ravel(), bw, start=0.9 * 51.0 * 256)
    link = make_link(inputs, PARAMS.packet_payload_portion)
    seg_bytes = np.asarray(link.rate, np.float64) * np.diff(np.asarray(link.seg_start, np.float64))
    cum = np.asarray(link.cum_bytes)
    total = cum.real.astype(np.float64) + cum.imag
    np.testing.assert_allclose(total, np.append(0.0, np.cumsum(seg_bytes)), rtol=1e-12)
    assert np.spacing(np.float32(total[-1])) >= 64
    info = check_against_reference(PARAMS, inputs, random_actions(14))
    assert np.sum(info["download_time_s"] > 10.0) > 20  # many chunks end in a slow sample


# --- observation and input features -------------------------------------------------------------
def test_observation_layout():
    inputs = ENV.sample_inputs(jax.random.key(9), PARAMS)
    actions = random_actions(9)
    obs0, (obs, _, _, info) = rollout(PARAMS, inputs, jnp.asarray(actions))
    obs, info = np.asarray(obs), {k: np.asarray(v) for k, v in info.items()}
    assert obs0.shape == (25,) and obs0.dtype == jnp.float32
    np.testing.assert_array_equal(obs0[:17], 0.0)  # no history, empty buffer
    assert obs0[17] == 1.0 and obs0[18] == 0.0  # all chunks left, no last bitrate
    chunk_mb = np.asarray(PARAMS.chunk_bytes) / 1e6
    np.testing.assert_allclose(obs0[19:], chunk_mb[:, 0], rtol=1e-6)
    t = 20  # the observation after chunk t
    np.testing.assert_allclose(obs[t, :8] * 8, info["throughput_mbps"][t - 7 : t + 1], rtol=1e-5)
    np.testing.assert_allclose(obs[t, 8:16] * 10, info["download_time_s"][t - 7 : t + 1], rtol=1e-5)
    assert obs[t, 16] * 10 == pytest.approx(info["buffer_s"][t], rel=1e-5)
    assert obs[t, 17] == pytest.approx((N - t - 1) / N)
    assert obs[t, 18] == pytest.approx(abr.BITRATES_KBPS[actions[t]] / 4300)
    np.testing.assert_allclose(obs[t, 19:], chunk_mb[:, t + 1], rtol=1e-6)
    np.testing.assert_array_equal(obs[N - 1, 19:], 0.0)


def test_input_features():
    features = jax.jit(ENV.input_features)
    for inputs in (
        Inputs.from_trace(*HAND_MADE["outages_fast"][:2], start=HAND_MADE["outages_fast"][2]),
        ENV.sample_inputs(jax.random.key(10), PARAMS),
    ):
        f = np.asarray(features(inputs, PARAMS))
        assert f.shape == (N, 1)
        n = int(inputs.length)
        t, bw = np.asarray(inputs.time_s)[:n], np.asarray(inputs.bandwidth_mbps)[:n]
        for row in (0, 1, 17, N - 1):
            start = float(inputs.start_s) + 4.0 * row
            expected = ref.mean_bandwidth(t, bw, start, 4.0)
            assert f[row, 0] == pytest.approx(expected, rel=1e-4, abs=1e-4)


# --- batching -------------------------------------------------------------------------------------
def test_jit_vmap_over_inputs():
    inputs = jax.tree.map(
        lambda *x: jnp.stack(x),
        ENV.sample_inputs(jax.random.key(12), PARAMS),
        ENV.sample_inputs(jax.random.key(13), PARAMS.replace(input_source="synthetic")),
        Inputs.from_trace(*HAND_MADE["outages_slow"][:2], start=1.0),
        jax.tree.map(lambda x: x[3], ENV.test_traces(PARAMS)),
    )
    actions = jnp.asarray(np.stack([random_actions(s) for s in range(4)]))
    batched = jax.jit(jax.vmap(_rollout, in_axes=(None, 0, 0)))
    obs0, (obs, reward, done, info) = batched(PARAMS, inputs, actions)
    assert obs.shape == (4, STEPS, 25) and reward.shape == (4, STEPS)
    assert bool(jnp.all(done[:, N - 1 :])) and not bool(jnp.any(done[:, : N - 1]))
    for i in (0, 2):
        one = jax.tree.map(lambda x, i=i: x[i], inputs)
        _, (_, reward_i, _, info_i) = rollout(PARAMS, one, actions[i])
        np.testing.assert_allclose(reward[i], reward_i, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(info["wall_time_s"][i], info_i["wall_time_s"], rtol=1e-5)
    assert math.isfinite(float(jnp.sum(reward)))
