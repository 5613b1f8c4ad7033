"""``idb_jax.normalization``: the running statistics merged batch by batch equal numpy's mean
and variance over every valid row seen, and the observations are normalized and clipped."""

import jax
import numpy as np

from idb_jax.normalization import CLIP, Identity, RunningStats


@jax.jit
def _update(stats, x, mask):
    return stats.update(x, mask)


def test_running_stats_match_numpy_over_all_valid_rows():
    rng = np.random.default_rng(0)
    stats = RunningStats.create(3)
    seen = []
    # Batches of different shapes, scales far from 0 and 1 (as job sizes are), masked rows
    # that must not count, and a batch with no valid row at all.
    for shape, valid in (((4, 5), 0.7), ((2, 3, 5), 0.5), ((4, 5), 0.0), ((4, 5), 1.0)):
        x = rng.normal([100.0, -3.0, 0.0], [50.0, 0.1, 1.0], (*shape, 3)).astype(np.float32)
        mask = (rng.random(shape) < valid).astype(np.float32)
        stats = _update(stats, x, mask)
        seen.append(x[mask > 0])
        rows = np.concatenate(seen).astype(np.float64)
        assert float(stats.count) == len(rows)
        np.testing.assert_allclose(stats.mean, rows.mean(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(stats.var, rows.var(0), rtol=1e-4, atol=1e-6)

    obs = np.array([[100.0, -3.0, 0.5], [1e6, -3.1, -1e6]], np.float32)
    expected = (obs - rows.mean(0)) / np.sqrt(rows.var(0) + 1e-8)
    np.testing.assert_allclose(
        stats.normalize(obs), np.clip(expected, -CLIP, CLIP), rtol=1e-4, atol=1e-4
    )
    assert np.abs(np.asarray(stats.normalize(obs))).max() == CLIP  # outliers clipped


def test_empty_stats_leave_observations_as_they_are_and_identity_is_a_no_op():
    stats = RunningStats.create(2)  # mean 0, variance 1, nothing seen
    x = np.array([[0.5, -2.0]], np.float32)
    np.testing.assert_allclose(stats.normalize(x), x, rtol=1e-6)
    empty = _update(stats, np.ones((3, 2), np.float32), np.zeros(3, np.float32))
    np.testing.assert_array_equal(empty.mean, stats.mean)
    np.testing.assert_array_equal(empty.var, stats.var)
    assert Identity().update(x, np.ones(1)).normalize(x) is x
