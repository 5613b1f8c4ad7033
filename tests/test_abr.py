"""The JAX ``abr`` env against the plain-Python, float64 reference (``tests/reference/abr.py``).

Both are driven with the same traces and the same actions and must agree chunk by chunk on the
reward, buffer, rebuffering, download time, throughput, wait and wall time: on real bundled
traces at random offsets, on hand-made traces with zero-bandwidth samples that wrap around
within a chunk, on a slow trace that wraps tens of thousands of times (float32 trace time) and
far into a long fast one (float32 byte totals). The heuristics are checked on hand-made states
and, along whole episodes, against their Python versions (robustMPC and fastMPC against a
brute-force enumeration of the plans, BOLA against dash.js's rule written out, the oracle MPC
against every plan replayed in a copy of the reference simulator). Run in float64 (under
``jax.enable_x64``) the env matches the reference to ~1e-10, which separates semantics from
float32 rounding (see ``F32``).

Compiles are few: every trace is padded to the same length and every episode has the same
number of steps, so one jitted rollout (``params`` an argument) serves all the comparisons.
"""

from __future__ import annotations

import math
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import abr, heuristics
from envs.abr import Inputs
from envs.abr.clock import elapsed, make_link
from envs.abr.heuristics import bitrate_plans
from tests.conftest import no_compilation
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


HAND_MADE = {
    # 2 Mbps, a 2 s outage, 0.5 Mbps, a 1 s outage; starting 0.3 s before the end
    "outages_slow": ([0.0, 1.0, 3.0, 3.5], [2.0, 0.0, 0.5, 0.0], 4.2),
    # fast enough to fill the buffer; the trace starts and ends with outages
    "outages_fast": ([10.0, 11.0, 12.0, 12.5, 16.0], [0.0, 6.0, 0.0, 3.0, 4.0], 5.9),
    # one sample: a constant link of period 1 s
    "constant": ([0.0], [1.5], 0.25),
}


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


# --- inputs -------------------------------------------------------------------------------------
def test_sample_inputs_sources():
    for source, bank in (("train", PARAMS.train_traces), ("test", PARAMS.test_traces)):
        params = PARAMS.replace(input_source=source)
        for seed in range(3):
            z = ENV.sample_inputs(jax.random.key(seed), params)
            ENV.validate_inputs(z, params)
            assert z.time_s.shape == (PARAMS.max_trace_len,)
            rows = np.flatnonzero(np.all(np.asarray(bank.bandwidth_mbps) == z.bandwidth_mbps, 1))
            assert rows.size >= 1
            n = int(z.length)
            assert 0 <= float(z.start_s) < float(z.time_s[n - 1]) + 1.0
    batch = ENV.test_traces(PARAMS)
    assert batch.time_s.shape == (16, PARAMS.max_trace_len) and np.all(batch.start_s == 0)
    drawn = ENV.test_inputs(jax.random.key(0), PARAMS, 5)
    assert drawn.time_s.shape == (5, PARAMS.max_trace_len)
    with pytest.raises(ValueError, match="num must be >= 1"):
        ENV.test_inputs(jax.random.key(0), PARAMS, 0)


def test_synthetic_inputs():
    params = PARAMS.replace(input_source="synthetic")
    z = jax.jit(jax.vmap(ENV.sample_inputs, in_axes=(0, None)))(
        jax.random.split(jax.random.key(11), 32), params
    )
    assert z.time_s.shape == (32, PARAMS.max_trace_len)
    one = jax.tree.map(lambda x: x[0], z)
    ENV.validate_inputs(one, params)
    traces = abr.load_trace_dir(abr.NORWAY_TRACE_DIR)
    windows = np.concatenate([abr.window_means(*traces[n], 1.0) for n in PARAMS.train_names])
    bw = np.asarray(z.bandwidth_mbps)
    assert bw.mean() == pytest.approx(windows.mean(), rel=0.15)
    log_bw = np.log(bw)
    lag1 = np.mean([np.corrcoef(x[:-1], x[1:])[0, 1] for x in log_bw])
    assert lag1 > 0.7  # bandwidth persists from one second to the next, as in the real traces
    check_against_reference(PARAMS, one, random_actions(11))


def test_from_trace_validation():
    with pytest.raises(ValueError, match="no positive"):
        Inputs.from_trace([0.0, 1.0, 2.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="strictly increasing"):
        Inputs.from_trace([0.0, 1.0, 1.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"bandwidth_mbps\[1\].*negative"):
        Inputs.from_trace([0.0, 1.0], [1.0, -1.0])
    with pytest.raises(ValueError, match="same length"):
        Inputs.from_trace([0.0, 1.0], [1.0])
    with pytest.raises(ValueError, match="max_len"):
        Inputs.from_trace(np.arange(10.0), np.ones(10), max_len=8)
    with pytest.raises(ValueError, match="finite"):
        Inputs.from_trace([0.0, np.nan], [1.0, 1.0])
    z = Inputs.from_trace([5.0, 6.0], [1.0, 0.0], start=7.5)  # start wraps: period 2 s
    assert float(z.start_s) == pytest.approx(1.5) and float(z.time_s[0]) == 0.0
    ENV.validate_inputs(z, PARAMS)
    with pytest.raises(ValueError, match="no positive"):
        ENV.validate_inputs(z.replace(bandwidth_mbps=jnp.zeros_like(z.bandwidth_mbps)), PARAMS)
    with pytest.raises(ValueError, match="start_s"):
        ENV.validate_inputs(z.replace(start_s=jnp.float32(3.0)), PARAMS)


def test_trace_files(tmp_path):
    good = tmp_path / "traces"
    good.mkdir()
    (good / "a").write_text("0.0\t1.5\n0.5  2.0\n\n1.25 0\n")
    (good / "b").write_text("0 3\n1 4\n")
    (good / ".hidden").write_text("not a trace")
    t, bw = abr.load_trace(good / "a")
    np.testing.assert_array_equal(t, [0.0, 0.5, 1.25])
    np.testing.assert_array_equal(bw, [1.5, 2.0, 0.0])
    t, bw = abr.load_trace(abr.NORWAY_TRACE_DIR / "norway_ferry_2")
    np.testing.assert_array_equal(
        np.stack([t, bw], 1), np.loadtxt(abr.NORWAY_TRACE_DIR / "norway_ferry_2")
    )

    env = envs.make("abr", trace_dir=good)
    p = env.default_params
    assert p.train_names == ("a", "b") == p.test_names  # fewer than 5: no trace held out
    ENV.validate_inputs(env.sample_inputs(jax.random.key(0), p), p)

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x").write_text("0.0 1.0\n1.0 2.0\n2.0 abc\n")
    with pytest.raises(ValueError, match=r"x, line 3: .*'2.0 abc'"):
        abr.load_trace(bad / "x")
    (bad / "x").write_text("0.0 1.0\n1.0 2.0 3.0\n")
    with pytest.raises(ValueError, match="line 2"):
        envs.make("abr", trace_dir=bad)
    (bad / "x").write_text("0.0 0.0\n1.0 0.0\n")
    with pytest.raises(ValueError, match="x: trace: bandwidth_mbps has no positive sample"):
        abr.load_trace(bad / "x")
    with pytest.raises(ValueError, match="nowhere"):
        envs.make("abr", trace_dir=tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no trace files"):
        envs.make("abr", trace_dir=empty)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("input_source", "fcc"),
        ("num_chunks", 0),
        ("num_chunks", 491),
        ("buffer_cap_s", 0.0),
        ("packet_payload_portion", 1.5),
        ("link_rtt_s", -0.1),
        ("drain_quantum_s", 50.0),
        ("max_trace_len", 100),
        ("test_sessions", "each"),
    ],
)
def test_params_validation(field, value):
    with pytest.raises(ValueError, match=field):
        envs.make("abr", **{field: value})


# --- heuristics ---------------------------------------------------------------------------------
def hand_state(buffer_s=0.0, chunk=0, throughputs=(), last_bitrate=0):
    """A state with the given buffer, chunk index, throughput history (oldest first) and last
    bitrate; the trace is irrelevant to the heuristics."""
    _, state = ENV.reset(KEY, PARAMS, Inputs.from_trace([0.0], [1.0]))
    history = np.zeros(abr.THROUGHPUT_MEMORY, np.float32)
    recent = np.asarray(throughputs, np.float32)[-abr.THROUGHPUT_MEMORY :]
    if recent.size:
        history[-recent.size :] = recent
    return state.replace(
        buffer_s=jnp.float32(buffer_s),
        chunk=jnp.int32(chunk),
        throughput_mbps=jnp.asarray(history),
        last_bitrate=jnp.int32(last_bitrate),
    )


def decide(policy, states):
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    obs = jnp.zeros((len(states), ENV.observation_size(PARAMS)))
    run = jax.vmap(policy, in_axes=(None, 0, 0, None))
    return np.asarray(jax.jit(run)(KEY, obs, batch, PARAMS)).tolist()


def test_buffer_based_by_hand():
    buffers = [0.0, 4.9, 5.0, 7.5, 14.9, 15.0, 30.0, 40.0]
    got = decide(
        abr.buffer_based, [hand_state(buffer_s=b, chunk=3, throughputs=[1.0]) for b in buffers]
    )
    assert got == [0, 0, 0, 1, 4, 5, 5, 5]


def test_rate_based_by_hand():
    cases = [
        ((), 0),  # no chunk yet: the lowest
        ((1.0, 2.0, 4.0, 4.0, 4.0), 3),  # harmonic mean 5 / 2.25 = 2.22: 1850 kbps
        ((9.0, 9.0, 1.0, 2.0, 4.0, 4.0, 4.0), 3),  # only the last 5 count
        ((1.0, 1.0), 1),  # 1 Mbps: 750 kbps
        ((0.1,), 0),  # below the lowest bitrate: the lowest
        ((10.0,) * 5, 5),
    ]
    states = [hand_state(chunk=len(t), throughputs=t) for t, _ in cases]
    assert decide(abr.rate_based, states) == [e for _, e in cases]


MPC_PREDICTIONS = {
    "robust_mpc": abr.robust_mpc_throughput,
    "fast_mpc": abr.harmonic_mean_throughput,
}
mpc_details = jax.jit(
    lambda state, params, name: (
        MPC_PREDICTIONS[name](state),
        abr.mpc_plan_values(state, params, MPC_PREDICTIONS[name](state)),
        abr.HEURISTICS[name](KEY, None, state, params),
    ),
    static_argnums=2,
)


def check_mpc_decision(action: int, sim: ref.ReferenceABR, heuristic=ref.robust_mpc, tol=1e-4):
    """The JAX choice is the brute-force one, or starts a plan worth the same up to ``tol``
    (relative)."""
    expected, values = heuristic(sim)
    if action != expected:
        best = max(values.values())
        mine = max(v for plan, v in values.items() if plan[0] == action)
        assert mine >= best - tol * (1 + abs(best)), (action, expected, mine, best)


@pytest.mark.parametrize("name", ["robust_mpc", "fast_mpc"])
@pytest.mark.parametrize(
    ("buffer_s", "chunk", "throughputs", "last"),
    [
        (6.0, 3, (2.0, 1.0, 3.0), 2),
        (2.0, 1, (1.5,), 0),
        (20.0, 12, (0.7, 4.1, 3.3, 2.2, 1.1, 0.9, 2.7, 3.8, 1.6, 2.4, 0.8, 2.0), 4),
        (39.0, 40, (4.0, 5.0, 6.0, 5.5, 4.5, 5.0, 6.5, 7.0, 5.0, 6.0), 3),
        (10.0, N - 2, (3.0, 2.5, 1.0, 0.5, 2.0, 1.5, 1.2, 2.2, 1.8, 1.1), 1),  # horizon 2
    ],
)
def test_mpc_brute_force(name, buffer_s, chunk, throughputs, last):
    state = hand_state(buffer_s, chunk, throughputs, last)
    prediction, values, action = mpc_details(state, PARAMS, name)
    sim = reference_for(Inputs.from_trace([0.0], [1.0]), PARAMS)
    sim.buffer, sim.chunk, sim.last_bitrate = buffer_s, chunk, last
    sim.throughputs = [float(np.float32(x)) for x in throughputs]
    if name == "robust_mpc":
        expected_prediction = ref.robust_mpc_throughput(sim.throughputs)
    else:
        expected_prediction = ref.harmonic_mean(sim.throughputs[-5:])
    assert float(prediction) == pytest.approx(expected_prediction, rel=1e-5)
    expected = ref.mpc_plan_values(sim, float(prediction))
    steps = len(next(iter(expected)))
    plans = bitrate_plans(6, abr.MPC_HORIZON)
    np.testing.assert_allclose(
        np.asarray(values), [expected[tuple(p[:steps])] for p in plans], rtol=1e-5, atol=1e-4
    )
    check_mpc_decision(int(action), sim, getattr(ref, name))


def test_fast_mpc_is_robust_mpc_without_the_discount():
    """Steady throughputs: no past error, so the two predict alike and decide alike; after a
    jump the robust one predicts less and never picks a higher bitrate."""
    steady = hand_state(8.0, 12, (2.0,) * 10, 2)
    jumpy = hand_state(8.0, 12, (2.0, 0.5, 3.0, 0.8, 2.5, 4.0, 0.6, 3.5, 1.0, 3.0), 2)
    for state, same in ((steady, True), (jumpy, False)):
        fast, _, fast_action = mpc_details(state, PARAMS, "fast_mpc")
        robust, _, robust_action = mpc_details(state, PARAMS, "robust_mpc")
        assert (float(fast) == pytest.approx(float(robust), rel=1e-6)) == same
        assert int(robust_action) <= int(fast_action)
    assert float(robust) < 0.6 * float(fast)  # the jumpy history: a max error near 100 %


def test_mpc_first_chunk():
    for policy in (abr.robust_mpc, abr.fast_mpc):
        assert decide(policy, [hand_state(buffer_s=0.0, chunk=0)]) == [0]


def test_bola_by_hand():
    """dash.js's parameters for the env's ladder (u_M = ln(4300 / 300) + 1 = 3.6626) and a
    36 s target: gamma_p = 2.6626 / 2.6 = 1.0241, V = 10 / gamma_p = 9.765; the lowest bitrate
    up to 13.8 s of buffer, the highest from 33.9 s (where its score first beats 2,850 kbps's:
    (V (u + gamma_p) - Q) / S equal at Q = 33.85 s)."""
    u, v, gamma_p = (float(x) if np.ndim(x) == 0 else np.asarray(x)
                     for x in abr.bola_parameters(PARAMS))  # fmt: skip
    assert u[0] == pytest.approx(1.0) and u[-1] == pytest.approx(math.log(4300 / 300) + 1)
    assert gamma_p == pytest.approx((math.log(4300 / 300)) / 2.6, rel=1e-6)
    assert v * gamma_p == pytest.approx(10.0, rel=1e-6)
    assert v * (u[-1] - 1 + gamma_p) == pytest.approx(36.0, rel=1e-6)
    s = np.asarray(abr.BITRATES_KBPS)
    top = v * (s[5] * (u[4] + gamma_p) - s[4] * (u[5] + gamma_p)) / (s[5] - s[4])
    assert top == pytest.approx(33.85, abs=0.01)
    got = decide_buffers(abr.bola, [0.0, 13.7, 13.9, 33.8, 33.9, 40.0])
    assert got[0] == 0 and got[1] == 0 and got[2] == 1 and got[3] == 4 and got[4:] == [5, 5]


def decide_buffers(policy, buffers) -> list[int]:
    """``policy``'s choices in one state at each of ``buffers`` (seconds), in one vmapped call."""
    base = hand_state(chunk=5, throughputs=[1.0])
    n = len(buffers)
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), base)
    batch = batch.replace(buffer_s=jnp.asarray(buffers, jnp.float32))
    run = jax.vmap(policy, in_axes=(None, None, 0, None))
    return np.asarray(jax.jit(run)(KEY, None, batch, PARAMS)).tolist()


@pytest.mark.parametrize("target", [None, 12.0, 30.0])
def test_bola_matches_reference(target):
    """Every 0.05 s of buffer from 0 to 40 s against dash.js's rule written out (``ref.bola``),
    with the default target (the cap less a chunk), dash.js's default stable buffer (12 s: the
    target is then 10 + 2 * 6 = 22 s) and 30 s."""
    buffers = np.arange(0.0, 40.0, 0.05)
    policy = abr.make_bola() if target is None else abr.make_bola(buffer_target_s=target)
    got = decide_buffers(policy, buffers)
    sim = reference_for(Inputs.from_trace([0.0], [1.0]), PARAMS)
    expected = []
    for b in buffers:
        sim.buffer = float(np.float32(b))
        expected.append(ref.bola(sim, target))
    assert len(set(expected)) == 6  # every bitrate is chosen somewhere in [0, 40)
    mismatches = [(b, g, e) for b, g, e in zip(buffers, got, expected, strict=True) if g != e]
    assert not mismatches
    assert got == sorted(got)  # the bitrate never falls as the buffer grows


@pytest.fixture(scope="module")
def heuristic_runs():
    """Every heuristic but the oracle (``test_oracle_mpc_*``) over the 16 test traces, vmapped:
    one program for all, the heuristic chosen by ``lax.switch`` (one compile, not five)."""
    inputs = ENV.test_traces(PARAMS)
    names = [n for n, policy in abr.HEURISTICS.items() if not heuristics.is_oracle(policy)]
    policies = [abr.HEURISTICS[n] for n in names]

    def run(params, inputs, index):
        policy = lambda key, obs, state, params: jax.lax.switch(
            index, policies, key, obs, state, params
        )
        return jax.vmap(_policy_rollout, in_axes=(None, 0, None))(params, inputs, policy)

    run = jax.jit(run)
    return inputs, {name: run(PARAMS, inputs, i) for i, name in enumerate(names)}


def test_heuristics_vmapped(heuristic_runs):
    _, runs = heuristic_runs
    returns = {}
    for name, (actions, rewards, _) in runs.items():
        assert actions.shape == (16, N) and rewards.shape == (16, N)
        assert np.all((np.asarray(actions) >= 0) & (np.asarray(actions) < 6))
        returns[name] = float(np.mean(np.sum(rewards, axis=1)))
    assert returns["robust_mpc"] > max(returns["buffer_based"], returns["rate_based"]), returns
    assert returns["bola"] > max(returns["buffer_based"], returns["rate_based"]), returns


def _bola_clear(sim: ref.ReferenceABR, margin: float = 1e-3) -> bool:
    """Whether BOLA's choice stays the same within ``margin`` seconds of the buffer (float32
    rounding may flip it right at a switch point)."""
    buffer = sim.buffer
    sim.buffer = buffer - margin
    low = ref.bola(sim)
    sim.buffer = buffer + margin
    high = ref.bola(sim)
    sim.buffer = buffer
    return low == high


@pytest.mark.parametrize("trace", [0, 7])
def test_heuristics_match_reference_along_episodes(heuristic_runs, trace):
    inputs, runs = heuristic_runs
    one = jax.tree.map(lambda x: x[trace], inputs)
    boundaries = 5.0 + 10.0 * np.arange(6) / 5
    ladder = np.asarray(abr.BITRATES_KBPS) / 1000
    checked = dict.fromkeys(runs, 0)
    for name, (actions, rewards, _) in runs.items():
        actions, rewards = np.asarray(actions[trace]), np.asarray(rewards[trace])
        sim = reference_for(one, PARAMS)
        mpc_checks = set(range(0, N, 37)) | {1, 2, 3, N - 3, N - 1}
        for t, a in enumerate(actions.tolist()):
            if name == "buffer_based":
                if np.min(np.abs(sim.buffer - boundaries)) > 1e-3:
                    assert a == ref.buffer_based(sim), (t, sim.buffer)
                    checked[name] += 1
            elif name == "bola":
                if _bola_clear(sim):
                    assert a == ref.bola(sim), (t, sim.buffer)
                    checked[name] += 1
            elif name == "rate_based":
                estimate = ref.harmonic_mean(sim.throughputs[-5:]) if sim.throughputs else 0.0
                if np.min(np.abs(estimate - ladder)) > 1e-4 * estimate:
                    assert a == ref.rate_based(sim), (t, estimate)
                    checked[name] += 1
            elif t in mpc_checks:
                check_mpc_decision(a, sim, getattr(ref, name))
                checked[name] += 1
            out = sim.step(a)
            assert rewards[t] == pytest.approx(out["reward"], rel=F32["rtol"], abs=F32["atol"])
    assert min(checked.values()) >= 15, checked
    for name in ("buffer_based", "bola", "rate_based"):
        assert checked[name] > 0.95 * N, checked  # the rounding margins skip few decisions


# --- the oracle MPC ------------------------------------------------------------------------------
SHORT = envs.make("abr", num_chunks=30).default_params


short_rollout = jax.jit(lambda p, z, policy: _policy_rollout(p, z, policy)[:2], static_argnums=2)
ORACLE_3 = abr.make_oracle_mpc(horizon=3)


@pytest.mark.parametrize(
    ("params", "inputs"),
    [
        (SHORT, ENV.sample_inputs(jax.random.key(21), PARAMS.replace(input_source="test"))),
        (
            SHORT.replace(drain_quantum_s=jnp.float32(0.5)),  # Pensieve's ticks, outages, wraps
            Inputs.from_trace(*HAND_MADE["outages_fast"][:2], start=HAND_MADE["outages_fast"][2]),
        ),
    ],  # fmt: skip
    ids=["test-trace", "outages-ticks"],
)
def test_oracle_mpc_matches_reference_along_episodes(params, inputs):
    """A 3-chunk-horizon oracle along a 30-chunk session: at every decision its choice is the
    brute force's over copies of the reference simulator (or worth the same up to float32
    rounding), and the session's rewards agree step by step."""
    actions, rewards = map(np.asarray, short_rollout(params, inputs, ORACLE_3))
    sim = reference_for(inputs, params)
    for t, a in enumerate(actions.tolist()):
        check_mpc_decision(a, sim, lambda s: ref.oracle_mpc(s, horizon=3), tol=1e-3)
        out = sim.step(a)
        assert rewards[t] == pytest.approx(out["reward"], rel=F32["rtol"], abs=F32["atol"])
    assert len(set(actions.tolist())) >= 2  # it adapts


oracle_values = jax.jit(abr.oracle_plan_values)
oracle_choice = jax.jit(abr.oracle_mpc)


@pytest.mark.parametrize("seed", [0, 1])
def test_oracle_plan_values_match_reference(seed):
    """Every one of the 6 ** 5 plans of the full-horizon oracle, valued in the JAX tree and by
    replaying it in a copy of the reference, somewhere in a real session (after random
    choices), and near the end of the video where the horizon is cut short."""
    inputs = ENV.sample_inputs(jax.random.key(30 + seed), PARAMS.replace(input_source="test"))
    stop = (40, N - 3)[seed]
    _, state = jax.jit(ENV.reset)(KEY, PARAMS, inputs)
    sim = reference_for(inputs, PARAMS)
    step = jax.jit(ENV.step)
    for a in random_actions(30 + seed)[:stop].tolist():
        _, state, *_ = step(KEY, state, a, PARAMS)
        sim.step(a)
    values = np.asarray(oracle_values(state, PARAMS))
    expected = ref.oracle_plan_values(sim)
    steps = len(next(iter(expected)))
    assert steps == min(5, N - stop)
    plans = bitrate_plans(6, abr.MPC_HORIZON)
    want = np.array([expected[tuple(p[:steps])] for p in plans])
    np.testing.assert_allclose(values, want, rtol=1e-4, atol=5e-3)
    assert want.max() - want.min() > 1.0  # the plans do differ
    action = int(oracle_choice(KEY, None, state, PARAMS))
    check_mpc_decision(action, sim, ref.oracle_mpc, tol=1e-3)


def test_oracle_mpc_sees_the_outage_coming():
    """10 Mbps, collapsing to 0.2 Mbps for minutes just as the 7th chunk is requested. After 6
    chunks at the top bitrate (some 13 s of buffer) the throughput history says 10 Mbps, so
    fastMPC picks a high bitrate; the oracle knows the link is about to collapse, where a top
    chunk would take 90 s, and picks the lowest."""
    step, reset = jax.jit(ENV.step), jax.jit(ENV.reset)

    def after_six_top_chunks(collapse_s):
        inputs = Inputs.from_trace([0.0, collapse_s, 300.0], [10.0, 0.2, 0.2], start=0.0)
        _, state = reset(KEY, PARAMS, inputs)
        for _ in range(6):
            _, state, *_ = step(KEY, state, 5, PARAMS)
        return state

    six_s = float(_elapsed_s(after_six_top_chunks(100.0)))  # how long the 6 chunks take
    state = after_six_top_chunks(six_s + 0.05)  # the same 6 chunks; the 7th meets the collapse
    assert float(_elapsed_s(state)) == pytest.approx(six_s, abs=1e-4)
    assert float(state.buffer_s) > 10.0
    fast = int(jax.jit(abr.fast_mpc)(KEY, None, state, PARAMS))
    oracle = int(oracle_choice(KEY, None, state, PARAMS))
    assert fast >= 4 and oracle == 0, (fast, oracle)


def _elapsed_s(state):
    return elapsed(state.link, state.start, state.position)


def test_the_oracle_is_labelled_and_never_the_best_heuristic():
    """In ``Scores`` and in train.py's final table the oracle's row says "(oracle)" and the
    gaps are to the best other heuristic (robustMPC here), the oracle's own gap included."""
    from types import SimpleNamespace

    import train as cli
    from idb_jax import TrainConfig
    from idb_jax.evaluate import Scores

    row = lambda mean, heuristic: {"mean": mean, "std": 0.0, "returns": [mean],
                                   "heuristic": heuristic}  # fmt: skip
    scores = Scores(policy=row(500.0, False), robust_mpc=row(400.0, True),
                    oracle_mpc={**row(600.0, True), "oracle": True})  # fmt: skip
    table = repr(scores)
    assert "oracle_mpc (oracle)" in table and "+25.0%" in table and "+50.0%" in table

    returns = lambda mean: np.full(3, mean)
    heuristic_returns = {"robust_mpc": returns(400.0), "oracle_mpc": returns(600.0),
                         "bola": returns(380.0)}  # fmt: skip
    result = SimpleNamespace(
        evaluations={"test_return": np.stack([returns(300.0), returns(500.0)])},
        heuristics=heuristic_returns,
    )
    text = cli.report(TrainConfig(env="abr"), {"state": result})
    lines = {line.split()[0]: line for line in text.splitlines()[1:] if line.strip()}
    assert "oracle_mpc (oracle)" in lines["oracle_mpc"] and lines["oracle_mpc"].endswith("+50.0%")
    assert lines["policy"].endswith("+25.0%") and lines["robust_mpc"].endswith("+0.0%")
    assert "upper reference" in text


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


# --- per-session statistics and other test trace sets ---------------------------------------------
def test_session_stats_match_the_steps_info():
    """``session_stats`` reads rebuffering back from the reward; the step's own info agrees."""
    from envs.abr.sessions import session_stats, session_table

    inputs = ENV.test_traces(PARAMS)
    inputs = jax.tree.map(lambda x: x[:3], inputs)
    actions = np.stack([random_actions(seed)[:N] for seed in range(3)])
    mask = np.ones((3, N), np.float32)
    mask[2, N - 5 :] = 0  # a session cut short counts only its valid chunks
    rewards, infos = [], []
    for i in range(3):
        _, (_, reward, _, info) = rollout(
            PARAMS, jax.tree.map(lambda x, i=i: x[i], inputs), jnp.asarray(actions[i])
        )
        rewards.append(np.asarray(reward))
        infos.append({k: np.asarray(v) for k, v in info.items()})
    stats = session_stats(PARAMS, actions, np.stack(rewards) * mask, mask)
    for i in range(3):
        valid = mask[i] > 0
        np.testing.assert_allclose(stats["rebuffer_s"][i], infos[i]["rebuffer_s"][valid].sum(),
                                   rtol=1e-4, atol=1e-3)  # fmt: skip
        np.testing.assert_allclose(
            stats["bitrate_kbps"][i], infos[i]["bitrate_kbps"][valid].mean(), rtol=1e-6
        )
        a = actions[i][valid]
        assert stats["switches"][i] == np.sum(a[1:] != a[:-1])
        np.testing.assert_allclose(stats["qoe"][i], rewards[i][valid].sum(), rtol=1e-6)
        np.testing.assert_allclose(
            stats["bitrate_share"][i], np.bincount(a, minlength=6) / valid.sum(), rtol=1e-6
        )
    assert stats["rebuffer_s"].max() > 1.0  # the random actions do rebuffer: the check bites
    table = session_table({"random": stats}, "title")
    assert table.splitlines()[0] == "title" and "| random |" in table


def test_a_test_trace_dir_replaces_the_test_set_and_may_hold_longer_traces(tmp_path):
    folder = tmp_path / "public"
    folder.mkdir()
    long = np.stack([np.arange(700) * 0.5, 1.0 + np.arange(700) % 3], 1)  # 700 > 512 samples
    np.savetxt(folder / "long_trace", long)
    (folder / "short").write_text("0 2.5\n1 0.5\n2 3.0\n")
    env = envs.make("abr", test_trace_dir=folder, num_chunks=8)
    p = env.default_params
    assert p.test_names == ("long_trace", "short")
    assert p.train_names == PARAMS.train_names  # training keeps the Norway training traces
    assert p.max_trace_len == 700 and p.train_traces.time_s.shape[1] == 700
    assert p.test_sessions == "per_trace"  # the default with a test_trace_dir
    test = env.test_inputs(jax.random.key(1), p, 6)
    assert np.asarray(test.length).tolist() == [700, 3]  # one session per trace, in name order
    assert np.all(np.asarray(test.start_s) == 0)  # each from its start
    for i in range(2):
        env.validate_inputs(jax.tree.map(lambda x, i=i: x[i], test), p)
    assert env.describe_test_set(p, 2) == (
        f"one session from the start of each of the 2 traces of {folder.resolve()}"
    )
    actions, reward, _ = policy_rollout(p, test, heuristics.for_env("abr")["robust_mpc"])
    assert np.all(np.isfinite(np.asarray(reward)))
    sampled = envs.make("abr", test_trace_dir=folder, num_chunks=8, test_sessions="sample")
    q = sampled.default_params
    test = sampled.test_inputs(jax.random.key(1), q, 6)  # the behaviour before per_trace
    assert test.length.shape == (6,) and set(np.asarray(test.length).tolist()) == {700, 3}
    assert np.any(np.asarray(test.start_s) > 0)
    assert sampled.describe_test_set(q, 6).startswith("6 draws (trace, random offset) of the 2")
    with pytest.raises(ValueError, match="max_trace_len = 512 is shorter.*public.*700 samples"):
        envs.make("abr", test_trace_dir=folder, max_trace_len=512)


def test_norway_test_sessions():
    """The held-out Norway traces: sampled by default (as always); per_trace on request."""
    assert PARAMS.test_sessions == "sample"
    assert ENV.describe_test_set(PARAMS, 100) == (
        "100 draws (trace, random offset) of the 16 traces held out of bundled: norway_hsdpa"
    )
    p = PARAMS.replace(test_sessions="per_trace")
    test = ENV.test_inputs(jax.random.key(0), p, 100)
    assert test.length.shape == (16,) and np.all(np.asarray(test.start_s) == 0)
    np.testing.assert_array_equal(test.bandwidth_mbps, PARAMS.test_traces.bandwidth_mbps)


def test_train_py_test_trace_dir_sets_the_env_parameter(tmp_path):
    import train as cli

    cfg, _ = cli.parse(["--preset", "abr", "--test-trace-dir", str(tmp_path)])
    assert cfg.env_kwargs == {"test_trace_dir": str(tmp_path), "test_sessions": "per_trace"}
    argv = ["--preset", "abr", "--test-trace-dir", str(tmp_path), "--test-trace-sample"]
    cfg, _ = cli.parse(argv)
    assert cfg.env_kwargs == {"test_trace_dir": str(tmp_path), "test_sessions": "sample"}
    with pytest.raises(ValueError, match="--test-trace-sample applies to --test-trace-dir"):
        cli.parse(["--preset", "abr", "--test-trace-sample"])
    with pytest.raises(ValueError, match="--test-trace-dir is for --env abr"):
        cli.parse(["--env", "load_balance", "--test-trace-dir", str(tmp_path)])
    with pytest.raises(ValueError, match="no such folder"):
        cli.parse(["--preset", "abr", "--test-trace-dir", str(tmp_path / "nowhere")])


def test_config_files_of_older_versions_keep_their_test_sessions(tmp_path):
    """A config of an abr run with a test_trace_dir written before test_sessions existed
    sampled num_test_inputs sessions: loaded, it still does (and a resume sees no change);
    a config built now says per_trace, and keeps it through a save and a load."""
    from idb_jax import TrainConfig
    from idb_jax.resume import config_changes
    from idb_jax.runs import save_config

    folder = str(tmp_path)
    old = {**TrainConfig(env="abr").to_dict(), "env_kwargs": {"test_trace_dir": folder}}
    loaded = TrainConfig.from_dict(old)
    assert loaded.env_kwargs == {"test_trace_dir": folder, "test_sessions": "sample"}
    assert config_changes(old, loaded) == {}
    per_trace = loaded.replace(env_kwargs={"test_trace_dir": folder})  # the new default
    assert per_trace.env_kwargs["test_sessions"] == "per_trace"
    assert "env_kwargs" in config_changes(old, per_trace)  # a resume would see the change
    new = TrainConfig(env="abr", env_kwargs={"test_trace_dir": folder})
    assert new.env_kwargs["test_sessions"] == "per_trace"
    assert TrainConfig.load(save_config(new, tmp_path / "c.json")) == new
    norway = TrainConfig.from_dict(TrainConfig(env="abr").to_dict())
    assert norway.env_kwargs == {}  # no test_trace_dir: nothing added


def test_sampling_is_hold_until_the_next_time_stamp(tmp_path):
    """Irregular and coarse sampling: a sample holds until the next time stamp, so a trace
    sampled every few seconds and the same bandwidth written out second by second are the same
    input, step for step. The coarse file ends on a sample that should hold 5 s, like the
    others: ``last_sample_s="interval"`` (its median interval) makes it so, where the default
    holds it 1 s (and the period is 4 s short)."""
    coarse_t, coarse_bw = [0.0, 5.0, 7.0, 12.0, 20.0], [3.0, 0.5, 0.0, 2.0, 1.5]
    fine_t = np.arange(25.0)
    fine_bw = np.asarray(coarse_bw)[np.searchsorted(coarse_t, fine_t, side="right") - 1]
    folder = tmp_path / "traces"
    folder.mkdir()
    np.savetxt(folder / "coarse", np.stack([coarse_t, coarse_bw], 1))
    np.savetxt(folder / "fine", np.stack([fine_t, fine_bw], 1))
    params = envs.make("abr", trace_dir=folder, last_sample_s="interval").default_params
    assert params.train_names == ("coarse", "fine")
    bank = params.train_traces
    periods = [float(bank.time_s[i, bank.length[i] - 1]) + 1.0 for i in range(2)]
    assert periods == [25.0, 25.0]
    runs = []
    for i in range(2):
        inputs = jax.tree.map(lambda x, i=i: x[i], bank).replace(start_s=jnp.float32(3.5))
        runs.append(check_against_reference(params, inputs, random_actions(40)))
    for key in COMPARED:
        np.testing.assert_allclose(runs[0][key], runs[1][key], err_msg=key, **F32)
    default = envs.make("abr", trace_dir=folder).default_params.train_traces
    assert float(default.time_s[0, default.length[0] - 1]) + 1.0 == 21.0  # the 1 s convention
    t, bw = abr.hold_last_sample(np.array([0.0, 5.0]), np.array([1.0, 2.0]), 3.0)
    np.testing.assert_array_equal(t, [0.0, 5.0, 7.0])
    np.testing.assert_array_equal(bw, [1.0, 2.0, 2.0])  # the last sample now holds 3 s
    t, _ = abr.hold_last_sample(np.array([0.0, 0.5, 1.0]), np.ones(3), "interval")
    assert t.tolist() == [0.0, 0.5, 1.0]  # sub-second sampling: the last still holds 1 s
    for bad in (0.5, "median", float("nan"), True):
        with pytest.raises(ValueError, match="last_sample_s"):
            envs.make("abr", trace_dir=folder, last_sample_s=bad)


def test_resample_trace_keeps_the_bytes_of_each_window():
    coarse_t, coarse_bw = np.array([0.0, 5.0, 7.0, 12.0, 20.0]), np.array([3.0, 0.5, 0, 2, 1.5])
    t, bw = abr.resample_trace(coarse_t, coarse_bw, 5.0, last_sample_s="interval")
    np.testing.assert_array_equal(t, [0.0, 5.0, 10.0, 15.0, 20.0])
    # [5, 10): 0.5 Mbps for 2 s, nothing for 3 s; [10, 15): nothing for 2 s, 2 Mbps for 3 s
    np.testing.assert_allclose(bw, [3.0, 0.2, 1.2, 2.0, 1.5])
    fine_t = np.arange(25.0) + 100.0
    fine_bw = np.arange(25.0) % 4
    t, bw = abr.resample_trace(fine_t, fine_bw, 1.0)
    np.testing.assert_array_equal(t, fine_t - 100.0)  # a 1 s trace on a 1 s grid: as it was
    np.testing.assert_array_equal(bw, fine_bw)
    dense_t, dense_bw = np.arange(10_000) * 1e-3, np.where(np.arange(10_000) < 5000, 2.0, 4.0)
    t, bw = abr.resample_trace(dense_t, dense_bw, 0.5, last_sample_s="interval")
    assert t.size == 20  # 10 s of 1 ms samples, the last one holding 1 ms: 20 of 0.5 s
    np.testing.assert_allclose(bw, np.repeat([2.0, 4.0], 10))
    assert abr.resample_trace(dense_t, dense_bw, 0.5)[0].size == 21  # the last holds 1 s
    for bad, match in ((0.0, "sample_s"), (60.0, "shorter than one window")):
        with pytest.raises(ValueError, match=match):
            abr.resample_trace(fine_t, fine_bw, bad)


def _folder(path, traces):
    path.mkdir()
    for name, mbps in traces.items():
        (path / name).write_text("".join(f"{t} {mbps}\n" for t in range(3)))
    return path


def test_training_on_several_trace_folders(tmp_path):
    """Every trace of each folder trains; a draw picks a folder by its weight, then a trace of
    it uniformly: about 1 in 4 draws from a (weight 1) and 3 in 4 from b (weight 3), and by
    default each trace alike (3 of 5 from a). The test set stays the Norway held-out traces."""
    a = _folder(tmp_path / "a", {"a1": 1.0, "a2": 1.5, "a3": 2.0})
    b = _folder(tmp_path / "b", {"b1": 7.0, "b2": 9.0})
    draw = jax.jit(jax.vmap(ENV.sample_inputs, in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(3), 4000)
    for weights, share_b in (([1.0, 3.0], 0.75), (None, 0.4)):
        env = envs.make("abr", train_trace_dirs=[str(a), str(b)], train_trace_weights=weights,
                        num_chunks=8)  # fmt: skip
        p = env.default_params
        assert p.train_names == ("a/a1", "a/a2", "a/a3", "b/b1", "b/b2")
        assert p.test_names == PARAMS.test_names
        first = np.asarray(draw(keys, p).bandwidth_mbps[:, 0])
        assert set(np.unique(first).tolist()) == {1.0, 1.5, 2.0, 7.0, 9.0}
        assert np.mean(first > 5) == pytest.approx(share_b, abs=0.03)
        within_b = first[first > 5]
        assert np.mean(within_b == 7.0) == pytest.approx(0.5, abs=0.04)  # uniform within b
        assert set(env.input_data(p)) == {"trace_dir", "train_trace_dirs[0]",
                                          "train_trace_dirs[1]"}  # fmt: skip
    norway = envs.make("abr", train_trace_dirs=[str(abr.NORWAY_TRACE_DIR), str(b)], num_chunks=8)
    names = norway.default_params.train_names
    assert len(names) == 64 + 2  # the Norway folder gives its training traces only
    assert not {n.split("/")[1] for n in names} & set(PARAMS.test_names)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"train_trace_dirs": "A"}, "train_trace_dirs must be a list"),
        ({"train_trace_dirs": []}, "at least one folder"),
        ({"train_trace_dirs": ["A", "nowhere"]}, r"train_trace_dirs\[1\].*nowhere.*not a folder"),
        ({"train_trace_dirs": ["A", "A"]}, "twice"),
        ({"train_trace_dirs": ["A"], "train_trace_weights": [1.0, 2.0]}, "list of 1 numbers"),
        ({"train_trace_dirs": ["A"], "train_trace_weights": [0.0]}, "finite numbers > 0"),
        ({"train_trace_weights": [1.0]}, "needs train_trace_dirs"),
        ({"train_trace_dirs": ["A"], "test_trace_dir": "A"}, "tested on the traces it trained"),
        ({"train_trace_dirs": ["bad"]}, r"bad.*line 2"),
    ],
)
def test_training_trace_folders_are_checked_up_front(tmp_path, kwargs, match):
    _folder(tmp_path / "A", {"t": 1.0})
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "t").write_text("0 1\n1 x\n")
    resolve = lambda v: str(tmp_path / v) if isinstance(v, str) else [str(tmp_path / x) for x in v]
    kwargs = {k: resolve(v) if "dir" in k else v for k, v in kwargs.items()}
    with no_compilation(), pytest.raises(ValueError, match=match):
        envs.make("abr", num_chunks=8, **kwargs)


def test_train_py_train_trace_dirs(tmp_path):
    import train as cli

    a, b = _folder(tmp_path / "a", {"t": 1.0}), _folder(tmp_path / "b", {"t": 2.0})
    argv = ["--preset", "abr", "--train-trace-dir", str(a), "--train-trace-dir", str(b)]
    cfg, _ = cli.parse([*argv, "--train-trace-weight", "1", "--train-trace-weight", "3"])
    assert cfg.env_kwargs == {"train_trace_dirs": [str(a), str(b)], "train_trace_weights": [1, 3]}
    cfg, _ = cli.parse(argv)
    assert cfg.env_kwargs == {"train_trace_dirs": [str(a), str(b)]}
    for extra, match in (
        (["--train-trace-weight", "1"], "one --train-trace-weight for each"),
        (["--train-trace-dir", str(tmp_path / "c")], "no such folder"),
    ):
        with pytest.raises(ValueError, match=match):
            cli.parse([*argv, *extra])
    with pytest.raises(ValueError, match="needs --train-trace-dir"):
        cli.parse(["--preset", "abr", "--train-trace-weight", "1"])


def test_trace_folder_changed(tmp_path):
    """Issue 30's case: a trace folder edited, or deleted, then envs.make again in the same
    process (before, the cache keyed on the path returned the old traces both times)."""
    folder = tmp_path / "traces"
    folder.mkdir()
    (folder / "a").write_text("0 1\n1 2\n")
    (folder / "b").write_text("0 3\n1 4\n")

    def bandwidths():
        params = envs.make("abr", trace_dir=folder, num_chunks=8).default_params
        bank = params.train_traces
        return {n: np.asarray(bank.bandwidth_mbps[i, :2]).tolist()
                for i, n in enumerate(params.train_names)}  # fmt: skip

    assert bandwidths() == {"a": [1.0, 2.0], "b": [3.0, 4.0]}
    (folder / "a").write_text("0 5\n1 6\n")
    assert bandwidths() == {"a": [5.0, 6.0], "b": [3.0, 4.0]}
    (folder / "c").write_text("0 7\n1 8\n")
    assert bandwidths() == {"a": [5.0, 6.0], "b": [3.0, 4.0], "c": [7.0, 8.0]}
    shutil.rmtree(folder)
    with pytest.raises(ValueError, match=r"trace_dir '.*traces' does not exist or is not a folder"):
        bandwidths()


def test_relative_test_trace_dir(tmp_path, monkeypatch, capsys):
    """Issue 30's case: a relative --test-trace-dir (before, stored as given, so a resume from
    another working directory tested on that directory's traces). It is stored resolved, and
    each checkpoint records the traces' fingerprint: a resume after they changed is refused,
    naming the folder."""
    import train as cli

    for where, mbps in (("a", 1.0), ("b", 3.0)):
        (tmp_path / where / "traces").mkdir(parents=True)
        (tmp_path / where / "traces" / "t").write_text(f"0 {mbps}\n1 {mbps}\n")
    monkeypatch.chdir(tmp_path / "a")
    argv = ["--preset", "abr", "--env-kwargs", '{"num_chunks": 8}', "--test-trace-dir", "traces"]
    cfg, _ = cli.parse(argv)
    assert cfg.env_kwargs["test_trace_dir"] == str((tmp_path / "a" / "traces").resolve())
    from idb_jax.checkpoint import Checkpointer
    from idb_jax.resume import run_record
    from idb_jax.runs import save_config

    # the run folder of this config at its first checkpoint, as train() writes it
    run_dir = tmp_path / "run"
    save_config(cfg, run_dir / "config.json")
    env = cfg.make_env()
    checkpoints = Checkpointer(run_dir / "checkpoints")
    record = run_record(cfg, env.input_data(env.default_params))
    checkpoints.save(0, {"x": np.zeros(2)}, {"eval_iteration": np.arange(1)}, record)
    checkpoints.close()

    monkeypatch.chdir(tmp_path / "b")  # another working directory, with a traces/ of its own
    resumed, _ = cli.parse(["--resume", str(run_dir)])
    assert resumed.make_env().default_params.test_traces.bandwidth_mbps[0, 0] == 1.0  # a's
    (tmp_path / "a" / "traces" / "t").write_text("0 2\n1 2\n")  # edited since the run began
    assert cli.main(["--resume", str(run_dir)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot resume .*/run: it differs from what its checkpoint of "
        r"iteration 0 recorded in the files of test_trace_dir \(.*/a/traces, sha256 "
        r"[0-9a-f]{12}\.\.\.; now .*/a/traces, sha256 [0-9a-f]{12}\.\.\.\), on which the "
        r"earlier iterations trained or tested\. .* --allow-config-change .*\n",
        capsys.readouterr().err,
    )


# --- randomized synthetic traces, mixed into the training draws ----------------------------------
ROUGH = dict(
    synthetic_scale=[0.5, 2.0], synthetic_volatility=[0.5, 2.0], synthetic_outage_rate=[1.0, 6.0]
)


def test_randomized_synthetic_traces_match_the_reference():
    params = envs.make("abr", input_source="synthetic", **ROUGH).default_params
    r, length = params.randomization, params.max_trace_len
    keys = jax.random.split(jax.random.key(5), 6)
    drawn = jax.jit(jax.vmap(ENV.sample_inputs, in_axes=(0, None)))(keys, params)
    outages = 0
    for i, key in enumerate(keys):
        base = abr.sample_synthetic(key, params.synthetic, length)
        d = abr.synthetic.draw_randomization(jax.random.fold_in(key, 1), r, length)
        assert 0.5 <= float(d.scale) <= 2.0 and 0.5 <= float(d.volatility) <= 2.0
        expected = ref.randomized_bandwidth(
            np.asarray(base.bandwidth_mbps, np.float64).tolist(), float(d.scale),
            float(d.volatility), np.asarray(d.outage_starts).tolist(), r.outage_s, r.sample_s,
            r.outage_mbps,
        )  # fmt: skip
        np.testing.assert_allclose(drawn.bandwidth_mbps[i], expected, rtol=1e-4)
        np.testing.assert_array_equal(drawn.time_s[i], base.time_s)
        outages += int(np.sum(d.outage_starts))
    assert outages > 0  # the outage path was exercised
    one = jax.tree.map(lambda x: x[np.argmax(np.min(drawn.bandwidth_mbps, axis=1) < 0.06)], drawn)
    assert float(np.min(one.bandwidth_mbps)) == pytest.approx(r.outage_mbps)
    check_against_reference(params, one, random_actions(5))  # the env through an outage


def test_randomization_off_and_fraction_zero_change_nothing():
    keys = jax.random.split(jax.random.key(3), 4)
    draw = jax.vmap(ENV.sample_inputs, in_axes=(0, None))
    synthetic = PARAMS.replace(input_source="synthetic")
    plain = jax.vmap(abr.sample_synthetic, in_axes=(0, None, None))
    expected = plain(keys, synthetic.synthetic, synthetic.max_trace_len)
    for a, b in zip(jax.tree.leaves(draw(keys, synthetic)), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(a, b)
    rough = envs.make("abr", **ROUGH).default_params  # changes only synthetic draws: none here
    for a, b in zip(
        jax.tree.leaves(draw(keys, rough)), jax.tree.leaves(draw(keys, PARAMS)), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_synthetic_fraction_mixes_synthetic_draws_into_the_training_draws():
    params = envs.make("abr", synthetic_fraction=0.25, **ROUGH).default_params
    keys = jax.random.split(jax.random.key(8), 400)
    drawn = jax.jit(jax.vmap(ENV.sample_inputs, in_axes=(0, None)))(keys, params)
    parts = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    picked = np.asarray(jax.vmap(jax.random.uniform)(parts[:, 0])) < 0.25
    assert abs(picked.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 400)
    length = params.max_trace_len
    synthetic = jax.vmap(abr.sample_randomized, in_axes=(0, None, None, None))(
        parts[:, 1], params.synthetic, length, params.randomization
    )
    bank = jax.vmap(ENV.sample_inputs, in_axes=(0, None))(parts[:, 2], PARAMS)
    for got, syn, real in zip(*map(jax.tree.leaves, (drawn, synthetic, bank)), strict=True):
        want = np.where(picked.reshape((-1,) + (1,) * (np.ndim(got) - 1)), syn, real)
        np.testing.assert_allclose(got, want, rtol=1e-6)  # compiled apart: float rounding
    assert np.all(np.asarray(drawn.length)[picked] == length)  # synthetic: the whole bank length


def test_randomization_extremes():
    key = jax.random.key(2)
    base = ENV.sample_inputs(key, PARAMS.replace(input_source="synthetic")).bandwidth_mbps
    make = lambda **kw: envs.make("abr", input_source="synthetic", **kw).default_params
    doubled = ENV.sample_inputs(key, make(synthetic_scale=[2, 2])).bandwidth_mbps
    np.testing.assert_allclose(doubled, 2 * base, rtol=1e-5)
    flat = ENV.sample_inputs(key, make(synthetic_volatility=[0, 0])).bandwidth_mbps
    np.testing.assert_allclose(flat, np.exp(np.mean(np.log(base))), rtol=1e-5)
    down = ENV.sample_inputs(key, make(synthetic_outage_rate=[60, 60])).bandwidth_mbps
    np.testing.assert_allclose(down, 0.05)  # an outage starts at every 1 s sample


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"synthetic_fraction": 1.5}, r"synthetic_fraction must be a number in \[0, 1\]"),
        ({"synthetic_fraction": 0.5, "input_source": "synthetic"}, "needs input_source='train'"),
        ({"synthetic_scale": [2.0, 1.0]}, r"synthetic_scale must be a pair \(low, high\)"),
        ({"synthetic_scale": [0.0, 1.0]}, r"synthetic_scale .* finite numbers > 0"),
        ({"synthetic_volatility": 2.0}, r"synthetic_volatility must be a list of 2 finite"),
        ({"synthetic_outage_rate": [-1, 1]}, r"synthetic_outage_rate .* >= 0"),
        ({"synthetic_outage_s": 0}, r"synthetic_outage_s must be a number > 0"),
        ({"synthetic_outage_mbps": math.inf}, r"synthetic_outage_mbps must be a finite number"),
    ],
)
def test_randomization_refuses_bad_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        envs.make("abr", **kwargs)
