"""The ``abr`` env's inputs: sampling from the trace banks and the synthetic model, trace
files and their validation, the env's parameters, and randomized synthetic traces mixed into
the training draws (against the reference's ``randomized_bandwidth``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import abr
from envs.abr import Inputs
from tests.abr_helpers import (
    ENV,
    PARAMS,
    check_against_reference,
    random_actions,
)
from tests.reference import abr as ref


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
