"""The baselines: each built from the config fields of its keywords, shapes and masks with
episodes that end early (every baseline), and the group baselines (the leave-one-out mean,
group_residual). The other baseline tests: ``test_baselines_meta`` (meta's adaptation and what
it may look at), ``test_baselines_inputs`` (multi's one network per input, what lstm and future
may look at) and ``test_baselines_theorem`` (Theorem 1 on every discrete env).

Compiling dominates the cost, so the trainer's batches (``conftest.trainer_batch``) are drawn
once per env (fixture ``collected``), and each baseline's step on grid_world_1d's shapes is
compiled once (fixture ``steps``) and shared by every test whose batch has that shape: both
fixtures are session-scoped in ``tests/conftest.py``, over ``tests/baselines_helpers.py``.
"""

import dataclasses
import inspect
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from idb_jax.baselines import REGISTRY, make_baseline
from idb_jax.baselines.group import leave_one_out_mean
from idb_jax.baselines.group_residual import GroupResidualBaseline
from idb_jax.baselines.state import StateBaseline, value_loss
from idb_jax.config import TrainConfig
from idb_jax.returns import discounted_returns
from tests.baselines_helpers import (
    BASELINES,
    K,
    N,
    T,
    assert_same,
    assert_trees_equal,
    compiled_init,
    config,
    first_kernel,
    tree_index,
)

LEARNING = [b for b in BASELINES if b != "group"]


# --- 0. built from the config -------------------------------------------------------------------
@pytest.mark.parametrize("name", BASELINES)
def test_each_keyword_of_a_baseline_is_the_config_field_of_that_name(name):
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    assert set(inspect.signature(REGISTRY[name]).parameters) <= fields
    assert REGISTRY[name].name == name


def test_meta_head_is_meta_with_the_step_head():
    cfg = config("meta_head").replace(meta_head_strength=0.25, value_huber_delta=None)
    head, plain = make_baseline(cfg), make_baseline(cfg.replace(baseline="meta"))
    assert head.step_head and not plain.step_head
    assert head.head_strength == plain.head_strength == 0.25 and head.huber_delta is None


# --- 1. shapes and masks -----------------------------------------------------------------------
# (That ``fit`` gives finite values on every collected batch of every
# env of section 7 is checked there.) grid_world_1d's episodes always last the horizon, so
# episodes that end early are made by hand: a collected batch with a mask that is 0 from a
# per-rollout end step on, and returns recomputed from its rewards as the trainer does
# (``discounted_returns`` zeroes them there).
ENDS = np.array([[12, 5, 1, 9], [3, 12, 7, 10]])  # steps taken before each episode ended


@pytest.fixture(scope="module")
def ended(collected):
    """(spec, grid_world_1d's first collected batch with the episode ends of ENDS, its scaled
    rewards, gamma)."""
    spec, batches, _, rewards, gamma = collected("grid_world_1d")
    batch, rewards = tree_index(batches, 0), rewards[0]
    assert np.all(batch.mask == 1.0)  # no early ends of its own
    mask = (np.arange(T) < ENDS[..., None]).astype(np.float32)
    returns = jax.vmap(jax.vmap(discounted_returns, (0, 0, None)), (0, 0, None))(
        rewards, mask, gamma
    )
    return spec, batch._replace(mask=mask, returns=np.asarray(returns)), rewards, gamma


@pytest.mark.parametrize("name", BASELINES)
def test_values_are_finite_n_k_t_with_episodes_that_end_early(ended, steps, name):
    spec, batch, _, _ = ended
    baseline, step = steps(name)
    values, update_values, _, metrics = step(compiled_init(baseline, 1, spec), batch)
    assert values.shape == (N, K, T) and np.all(np.isfinite(values))
    np.testing.assert_allclose(update_values, values, rtol=1e-5, atol=1e-6)
    for key, metric in metrics.items():
        assert np.isfinite(metric), key


def test_group_counts_an_ended_rollout_with_return_to_go_zero(ended, steps):
    _, batch, rewards, gamma = ended
    # reference: the return-to-go over the steps actually taken, 0 once the episode has ended
    returns = np.zeros((N, K, T))
    for i, j in itertools.product(range(N), range(K)):
        for t in range(ENDS[i, j]):
            returns[i, j, t] = sum(
                gamma ** (u - t) * rewards[i, j, u] for u in range(t, ENDS[i, j])
            )
    np.testing.assert_allclose(batch.returns, returns, rtol=1e-5, atol=1e-6)
    expected = np.zeros_like(returns)
    for i, j, t in itertools.product(range(N), range(K), range(T)):
        others = [returns[i, o, t] for o in range(K) if o != j]
        expected[i, j, t] = sum(others) / (K - 1)  # ended rollouts count, with 0
    values = np.asarray(steps("group")[1](None, batch)[0])
    np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-6)
    # e.g. rollout (0, 0) at step 2: rollout (0, 2) ended after step 0 and counts as 0
    assert ENDS[0, 2] <= 2 < min(ENDS[0, 1], ENDS[0, 3])
    np.testing.assert_allclose(values[0, 0, 2], (returns[0, 1, 2] + returns[0, 3, 2]) / 3, 1e-5)


@pytest.mark.parametrize("name", LEARNING)
def test_masked_steps_do_not_enter_the_value_loss_or_the_update(ended, steps, name):
    """Returns and observations at masked steps change neither the loss, nor the update, nor
    the values of the valid steps."""
    spec, batch, _, _ = ended
    off = 1.0 - batch.mask
    perturbed = batch._replace(
        returns=batch.returns + 100.0 * off, obs=batch.obs + 50.0 * off[..., None]
    )
    baseline, step = steps(name)
    state = compiled_init(baseline, 6, spec)
    values, _, new, metrics = step(state, batch)
    values_p, _, new_p, metrics_p = step(state, perturbed)
    assert_trees_equal(new, new_p)
    assert_trees_equal(metrics, metrics_p)
    valid = batch.mask > 0
    assert_same(np.asarray(values)[valid], np.asarray(values_p)[valid])
    assert not np.array_equal(first_kernel(new.params), first_kernel(state.params))
    if name == "state":
        loss = jax.jit(
            lambda b: value_loss(
                baseline.net, state.params, baseline.inputs(b.obs), b.returns, b.mask
            )
        )
        assert_same(loss(batch), loss(perturbed))
        np.testing.assert_allclose(loss(batch), metrics["value_loss"], rtol=1e-6)


# --- 2. group ------------------------------------------------------------------------------------
def test_leave_one_out_mean_matches_a_python_loop():
    returns = np.asarray(jax.random.normal(jax.random.key(7), (3, 5, 4)))
    expected = np.zeros_like(returns)
    for i, j, t in itertools.product(*map(range, returns.shape)):
        expected[i, j, t] = np.mean([returns[i, o, t] for o in range(5) if o != j])
    np.testing.assert_allclose(
        leave_one_out_mean(jnp.asarray(returns)), expected, rtol=1e-5, atol=1e-6
    )


def test_group_residual_is_v_plus_the_other_running_rollouts_mean_residual(ended):
    """``group_residual`` against a Python loop: V(s_jt) plus the mean of G - V(s) at step t
    over the other rollouts of the input still running at t (ended rollouts do not count)."""
    spec, batch, _, _ = ended
    baseline = GroupResidualBaseline(
        hidden_sizes=(8,), value_learning_rate=1e-3, value_time_frequencies=2
    )
    state = compiled_init(baseline, 3, spec)
    v = np.asarray(StateBaseline.values(baseline, state, batch))
    values = np.asarray(jax.jit(baseline.values)(state, batch))
    returns, mask = np.asarray(batch.returns), np.asarray(batch.mask)
    expected = np.array(v)
    for i, j, t in itertools.product(range(N), range(K), range(T)):
        others = [returns[i, o, t] - v[i, o, t] for o in range(K) if o != j and mask[i, o, t]]
        expected[i, j, t] += sum(others) / len(others) if others else 0.0
    np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-5)
    assert np.any(mask == 0)  # the batch has ended rollouts, so the count matters
