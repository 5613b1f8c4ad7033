"""What the value networks read besides the observation (``idb_jax.baselines.features``) and
the explained-variance diagnostics every learned baseline logs (``baselines.base``), against
plain numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from idb_jax.baselines.base import (
    explained_variance,
    input_explained_variance,
    within_input_explained_variance,
)
from idb_jax.baselines.features import future_summaries, time_features, with_features
from idb_jax.baselines.group import leave_one_out_mean


def test_time_features_are_the_step_fraction_and_sinusoids_up_to_half_the_steps():
    T, F = 40, 5
    x = np.asarray(time_features(T, F))
    assert x.shape == (T, 1 + 2 * F)
    t = np.arange(T) / T
    np.testing.assert_allclose(x[:, 0], t, rtol=1e-6)
    f = np.geomspace(1.0, T / 2, F)
    np.testing.assert_allclose(x[:, 1 : 1 + F], np.sin(np.pi * t[:, None] * f), atol=1e-6)
    np.testing.assert_allclose(x[:, 1 + F :], np.cos(np.pi * t[:, None] * f), atol=1e-6)
    # every step has a feature vector of its own, far from its neighbours'
    gaps = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(T) * 1e9
    assert gaps.min() > 0.1, gaps.min()
    assert time_features(T, 0).shape == (T, 0)


def test_with_features_broadcasts_per_step_features_over_the_rollouts():
    obs = jnp.arange(2 * 3 * 4 * 2, dtype=jnp.float32).reshape(2, 3, 4, 2)
    feats = jnp.arange(4 * 3, dtype=jnp.float32).reshape(4, 3) + 100
    out = np.asarray(with_features(obs, feats))
    assert out.shape == (2, 3, 4, 5)
    np.testing.assert_array_equal(out[..., :2], obs)
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(out[i, j, :, 2:], feats)
    assert with_features(obs, jnp.zeros((4, 0))) is obs


def test_future_summaries_are_discounted_means_of_the_inputs_from_t_on():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(9, 2)).astype(np.float32)
    decays = (0.0, 0.5, 0.9)
    got = np.asarray(future_summaries(jnp.asarray(x), decays))
    assert got.shape == (9, 2 * len(decays))
    for i, d in enumerate(decays):
        for t in range(9):
            want = sum((1 - d) * d ** (u - t) * x[u] for u in range(t, 9))
            np.testing.assert_allclose(got[t, 2 * i : 2 * i + 2], want, rtol=1e-5, atol=1e-6)


def _returns(seed, n=5, k=4, T=7):
    k1, k2 = jax.random.split(jax.random.key(seed))
    # an input-driven part (per input and step) much larger than the rollouts' own spread
    return 3.0 * jax.random.normal(k1, (n, 1, T)) + jax.random.normal(k2, (n, k, T))


def test_explained_variances_of_known_baselines():
    G = _returns(0)
    mask = jnp.ones_like(G)
    k = G.shape[1]
    evs = (explained_variance, input_explained_variance, within_input_explained_variance)
    # a perfect prediction explains everything; predicting zero for zero-mean data nothing
    for ev in evs:
        np.testing.assert_allclose(ev(G, G, mask), 1.0)
    centred = G - jnp.mean(G)
    np.testing.assert_allclose(explained_variance(centred, 0 * G, mask), 0.0, atol=1e-6)
    # group: knows each input's mean exactly, none of a rollout's own deviation (which it
    # scales by k / (k - 1))
    group = leave_one_out_mean(G)
    np.testing.assert_allclose(input_explained_variance(G, group, mask), 1.0, atol=1e-5)
    np.testing.assert_allclose(
        within_input_explained_variance(G, group, mask), 1 - (k / (k - 1)) ** 2, rtol=1e-5
    )
    # the same numbers as numpy's, by their definitions
    r = np.asarray(G - group)
    g = np.asarray(G)
    within = lambda x: np.sum((x - x.mean(1, keepdims=True)) ** 2)
    between = lambda x: np.sum(k * (x.mean(1) - x.mean()) ** 2)
    np.testing.assert_allclose(
        within_input_explained_variance(G, group, mask), 1 - within(r) / within(g), rtol=1e-5
    )
    np.testing.assert_allclose(
        input_explained_variance(G, group, mask), 1 - between(r) / between(g), atol=1e-5
    )
    np.testing.assert_allclose(explained_variance(G, group, mask), 1 - r.var() / g.var(), rtol=1e-5)


@pytest.mark.parametrize(
    "ev", [explained_variance, input_explained_variance, within_input_explained_variance]
)
def test_explained_variances_ignore_masked_steps(ev):
    G = _returns(1)
    values = 0.5 * G + 0.3
    mask = jnp.ones_like(G).at[0, 1, 3:].set(0.0).at[2, :, 5:].set(0.0)
    base = float(ev(G, values, mask))
    noisy = jnp.where(mask > 0, 0.0, 1e6)
    assert float(ev(G + noisy, values - noisy, mask)) == pytest.approx(base, rel=1e-5)
    # no step with two valid rollouts of one input: 0, not NaN
    one = jnp.zeros_like(G).at[:, 0].set(1.0)
    assert np.isfinite(float(ev(G, values, one)))
