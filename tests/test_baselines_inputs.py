"""The baselines that read the inputs: multi's one network per input index (its values and
its update), and what lstm and future may look at (inputs from t on, never the rollout's own
returns or other steps' observations), future's fixed summaries and its config's checks.
Each baseline's step is the session's (fixture ``steps``, ``tests/conftest.py``).
"""

import dataclasses

import jax
import numpy as np
import pytest

from idb_jax.baselines import make_baseline
from idb_jax.baselines.features import window_means
from idb_jax.baselines.state import StateBaseline, ValueState
from tests.baselines_helpers import (
    assert_same,
    assert_trees_equal,
    compiled_init,
    config,
    first_kernel,
    random_batch,
    spec_of,
    tree_index,
)
from tests.conftest import tiny_config


# --- 5. multi -------------------------------------------------------------------------------------
def test_multi_values_come_from_the_network_of_the_input_index(steps):
    multi, step = steps("multi")
    state = compiled_init(multi, 13, spec_of("grid_world_1d"))
    batch = random_batch(14, index=(1, 0))
    v = np.asarray(step(state, batch)[0])
    for row, net in enumerate((1, 0)):
        np.testing.assert_allclose(
            v[row],
            jax.jit(multi.apply)(tree_index(state.params, net), batch.obs[row]),
            rtol=1e-6,
        )
    # change network 1 only: row 0 (index 1) moves, row 1 (index 0) does not
    shifted = jax.tree.map(lambda x: x.at[1].add(0.5), state.params)
    v_shifted = np.asarray(step(state.replace(params=shifted), batch)[0])
    assert np.all(np.abs(v_shifted[0] - v[0]) > 1e-3)
    assert_same(v_shifted[1], v[1])


def test_multi_update_touches_only_the_networks_of_the_batch(steps):
    multi, step = steps("multi")
    state = compiled_init(multi, 15, spec_of("grid_world_1d"))
    batch = random_batch(16, index=(2, 0))
    new = step(state, batch)[2]
    # network 1 was not in the batch: params and its whole Adam state are bit-identical
    assert_trees_equal(tree_index(new.params, 1), tree_index(state.params, 1))
    assert_trees_equal(tree_index(new.opt_state, 1), tree_index(state.opt_state, 1))
    # networks 2 and 0 took one Adam step each, on the rollouts of their own input sequence
    cfg = config("multi")
    single = StateBaseline.from_config(cfg)
    for row, net in enumerate((2, 0)):
        own = ValueState(tree_index(state.params, net), tree_index(state.opt_state, net))
        rows = batch._replace(
            obs=batch.obs[row : row + 1],
            returns=batch.returns[row : row + 1],
            mask=batch.mask[row : row + 1],
        )
        _, expected, _ = jax.jit(single.fit)(own, rows)
        got = ValueState(tree_index(new.params, net), tree_index(new.opt_state, net))
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        assert not np.array_equal(first_kernel(got.params), first_kernel(own.params))


def values_ignore_the_past(step, state, batch, t0: int) -> np.ndarray:
    """The values of ``batch``, after checking that the inputs before ``t0`` move no value
    from ``t0`` on and do move the value at ``t0 - 1``."""
    v = np.asarray(step(state, batch)[0])
    past = batch._replace(input_features=batch.input_features.at[:, :t0].add(1.0))
    v_past = np.asarray(step(state, past)[0])
    assert_same(v_past[..., t0:], v[..., t0:])  # z_{<t0} is in no value at t >= t0
    assert np.all(np.abs(v_past[..., t0 - 1] - v[..., t0 - 1]) > 1e-6)  # but it is at t0 - 1
    return v


# --- 6. lstm --------------------------------------------------------------------------------------
def test_lstm_value_at_t_reads_only_inputs_from_t_on(steps):
    lstm, step = steps("lstm")
    state = compiled_init(lstm, 17, spec_of("grid_world_1d"))
    batch = random_batch(18)
    t0 = 6
    v = values_ignore_the_past(step, state, batch, t0)
    future = batch._replace(input_features=batch.input_features.at[:, t0].add(1.0))
    v_future = np.asarray(step(state, future)[0])
    assert_same(v_future[..., t0 + 1 :], v[..., t0 + 1 :])
    moved = np.abs(v_future[..., : t0 + 1] - v[..., : t0 + 1])
    assert np.all(moved[..., t0] > 1e-6) and np.all(moved.max(-1) > 1e-3)  # z_t0: t <= t0


def test_window_means_match_a_python_loop():
    x = np.asarray(jax.random.normal(jax.random.key(3), (10, 2)))
    got = np.asarray(jax.jit(window_means, static_argnums=1)(x, (1, 3, 16)))
    expected = np.concatenate(
        [np.stack([x[t : t + h].sum(0) / h for t in range(10)]) for h in (1, 3, 16)], axis=-1
    )  # steps past the end count 0
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_future_value_at_t_reads_only_its_obs_and_inputs_from_t_on(steps):
    """Theorem 1 for ``future``: the value of rollout (i, j) at t0 moves with z_{t0} and with
    inputs after t0, and with nothing else: not z_{<t0}, not its own returns, not its own
    observations at other steps."""
    future, step = steps("future")
    state = compiled_init(future, 19, spec_of("grid_world_1d"))
    batch = random_batch(20)
    t0 = 6
    v = values_ignore_the_past(step, state, batch, t0)
    for u in (t0, t0 + 3):  # an input at t0 or later moves the value at t0
        later = batch._replace(input_features=batch.input_features.at[:, u].add(1.0))
        v_later = np.asarray(step(state, later)[0])
        assert_same(v_later[..., u + 1 :], v[..., u + 1 :])
        assert np.all(np.abs(v_later[..., t0] - v[..., t0]) > 1e-6), u
    own = batch._replace(
        returns=batch.returns.at[0, 0].add(10.0),
        obs=batch.obs.at[0, 0, t0 + 1 :].add(5.0).at[0, 0, :t0].add(5.0),
    )
    v_own = np.asarray(step(state, own)[0])
    assert_same(v_own[..., t0], v[..., t0])  # own returns, own obs at other steps
    assert_same(v_own[1], v[1])
    assert_same(v_own[0, 1:], v[0, 1:])
    assert np.all(np.abs(v_own[0, 0, t0 + 1 :] - v[0, 0, t0 + 1 :]) > 1e-6)  # obs_t: its own t


def test_future_without_the_conv_sees_its_horizons():
    """With the fixed summaries alone, an input h or more steps ahead of t reaches the value at
    t only through the discounted means: with no decays and horizons (1, 4), not at all."""
    cfg = config("future")
    baseline = make_baseline(
        dataclasses.replace(cfg, future_horizons=(1, 4), future_decays=(), future_conv_channels=0)
    )
    state = compiled_init(baseline, 23, spec_of("grid_world_1d"))
    batch = random_batch(24)
    u = 8
    moved = batch._replace(input_features=batch.input_features.at[:, u].add(1.0))
    values = jax.jit(baseline.values)
    delta = np.abs(np.asarray(values(state, moved)) - np.asarray(values(state, batch)))
    assert np.all(delta[..., u - 3 : u + 1] > 1e-4)  # within 4 steps ahead
    assert np.all(delta[..., u + 1 :] == 0)  # z_u is in no value after u
    # further back only by rounding: a window is a difference of two reverse cumulative sums,
    # both of which z_u enters
    assert np.all(delta[..., : u - 3] < 1e-6)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"future_horizons": (4, 0)}, "future_horizons must each be an integer >= 1"),
        ({"future_decays": (1.0,)}, r"future_decays must each be in \[0, 1\)"),
        ({"future_conv_channels": -1}, "future_conv_channels must be an integer >= 0"),
        ({"future_conv_dilations": ()}, "future_conv_dilations must be non-empty"),
        (
            {"future_horizons": (), "future_decays": (), "future_conv_channels": 0},
            "reads nothing of the future inputs",
        ),
    ],
)
def test_future_config_is_validated(changes, message):
    tiny_config(baseline="future", rollouts_per_input=1)  # the defaults, with k = 1, are fine
    with pytest.raises(ValueError, match=message):
        tiny_config(baseline="future", **changes)
