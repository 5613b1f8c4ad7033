"""``benchmarks/pg_variance.py``: every baseline measured on the same batches of one policy
(common random numbers), the robust statistics, and the frozen and training modes, on tiny
sizes (one compile for both modes' shapes would not be smaller)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from benchmarks import pg_variance
from tests.conftest import tiny_config

NAMES = ["none", "state", "group", "multi"]  # meta's compile is the costliest; its own tests


@pytest.fixture(scope="module")
def frozen():
    """Frozen-mode output: 2 seeds, 2 checkpoints of 2 iterations, 6 measured batches."""
    cfg = tiny_config("load_balance_2", rollouts_per_input=4)
    return pg_variance.run_probe(pg_variance.Probe(cfg, NAMES), [0, 1], 2, 4, 6, False)


@pytest.mark.slow  # the fixture: about 70 s on 2 cores (every baseline's probe compiles)
def test_every_baseline_is_measured_on_the_same_batches(frozen):
    for where in ("pool", "fresh"):
        out = frozen[where]
        assert out["deviation"].shape == (2, 2, 6, len(NAMES))  # seeds, checkpoints, batches
        assert out["return_variance"].shape == (2, 2, 6)  # one per batch: shared by all
    group = NAMES.index("group")
    # group knows each input's mean return at each step exactly: on common batches
    np.testing.assert_allclose(frozen["pool"]["input_explained_variance"][..., group], 1.0, 1e-5)
    # multi has networks only for the pool's inputs: left out of the fresh batches
    multi = NAMES.index("multi")
    assert np.all(np.isnan(frozen["fresh"]["deviation"][..., multi]))
    assert np.all(np.isfinite(frozen["pool"]["deviation"]))
    # the checkpoints measure different batches, and so do the seeds
    dev = frozen["pool"]["deviation"]
    assert not np.allclose(dev[:, 0], dev[:, 1]) and not np.allclose(dev[0], dev[1])


@pytest.mark.slow
def test_the_frozen_mode_never_moves_the_policy_and_the_training_mode_does():
    cfg = tiny_config("load_balance_2", rollouts_per_input=4)
    probe = pg_variance.Probe(cfg, ["state", "group"])
    ps = probe.init(jax.random.key(0))
    step = jax.jit(probe.fit, static_argnums=1)
    frozen, trained = step(ps, False), step(ps, True)
    same = lambda a, b: all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
    assert same(frozen.train.policy_params, ps.train.policy_params)
    assert same(frozen.train.obs_stats, ps.train.obs_stats)
    assert not same(trained.train.policy_params, ps.train.policy_params)
    # both fitted every baseline on the same batch: identical baseline states
    assert same(frozen.baselines, trained.baselines)
    assert not same(frozen.baselines["state"], ps.baselines["state"])


def test_summary_statistics_match_numpy():
    rng = np.random.default_rng(3)
    state = rng.lognormal(0.0, 1.0, (2, 1, 50))
    better = state / rng.uniform(4.0, 6.0, state.shape)  # 4-6x lower on every batch
    out = {
        "deviation": np.stack([state, better], axis=-1),
        "return_variance": rng.uniform(size=(2, 1, 50)),
        **{
            k: np.zeros((2, 1, 50, 2))
            for k in (
                "explained_variance",
                "input_explained_variance",
                "within_input_explained_variance",
            )
        },
    }
    s = pg_variance.summarize(out, ["state", "meta"], 0)["baselines"]
    ratio = state.reshape(-1) / better.reshape(-1)
    assert s["meta"]["median_ratio_to_state"] == pytest.approx(np.median(ratio))
    assert s["meta"]["trace_ratio_to_state"] == pytest.approx(state.mean() / better.mean())
    assert s["state"]["variance"] == pytest.approx(state.mean())
    lo, hi = s["meta"]["median_ratio_interval"]
    assert 4.0 <= lo <= np.median(ratio) <= hi <= 6.0


def test_trim_count_drops_the_top_percent_and_at_least_one_from_twenty_batches():
    counts = {b: pg_variance.trim_count(b) for b in (1, 19, 20, 99, 100, 101, 200, 600)}
    assert counts == {1: 0, 19: 0, 20: 1, 99: 1, 100: 1, 101: 2, 200: 2, 600: 6}


def _deviation_out(deviation):
    zeros = np.zeros_like(deviation)
    stats = ("explained_variance", "input_explained_variance", "within_input_explained_variance")
    return {
        "deviation": deviation,
        "return_variance": zeros[..., 0],
        **{k: zeros for k in stats},
    }


def test_the_trimmed_trace_drops_each_baselines_own_heaviest_batches():
    # 2 seeds x 100 batches pooled: B = 200, so the two heaviest batches of each baseline go.
    # state deviates by 1 on every batch but two of 1000; X by 0.5 but two of 100, elsewhere.
    state = np.ones((2, 1, 100))
    state[0, 0, 5] = state[1, 0, 50] = 1000.0
    x = np.full((2, 1, 100), 0.5)
    x[0, 0, 7] = x[1, 0, 3] = 100.0
    s = pg_variance.summarize(_deviation_out(np.stack([state, x], -1)), ["state", "X"], 0)
    s = s["baselines"]
    assert s["state"]["variance"] == pytest.approx((198 + 2000) / 200)  # the plain trace
    assert s["state"]["trimmed_variance"] == pytest.approx(1.0)
    assert s["X"]["trimmed_variance"] == pytest.approx(0.5)
    assert s["X"]["trimmed_batches"] == 2
    assert s["X"]["trimmed_trace_ratio_to_state"] == pytest.approx(2.0)
    assert s["X"]["trace_ratio_to_state"] == pytest.approx((198 + 2000) / (99 + 200))
    # one seed: B = 100, one batch dropped, each baseline's one heavy batch
    one = pg_variance.summarize(_deviation_out(np.stack([state, x], -1)[:1]), ["state", "X"], 0)
    assert one["baselines"]["state"]["trimmed_variance"] == pytest.approx(1.0)
    assert one["baselines"]["X"]["trimmed_variance"] == pytest.approx(0.5)
    # B = 100 with two heavy state batches: one is dropped, the other stays in the trace
    kept = np.stack([state, x], -1)[:, :, :50]
    kept[1, 0, 10, 0] = 1000.0
    t = pg_variance.summarize(_deviation_out(kept), ["state", "X"], 0)["baselines"]
    assert t["state"]["trimmed_variance"] == pytest.approx((98 + 1000) / 99)


def test_the_decomposition_recovers_between_and_within_variances():
    """A nested Gaussian: per-input means mu_i ~ N(0, sigma_b^2 I_P) and rollouts
    g_ij = mu_i + N(0, sigma_w^2 I_P); the traces are P sigma_b^2 and P sigma_w^2. Means over
    20,000 batches of 4 inputs are within 5 % for k = 2, 4, 8 (about 4 standard errors at k = 2,
    more at 4 and 8)."""
    rng = np.random.default_rng(0)
    p, n, batches, sigma_b, sigma_w = 3, 4, 20_000, 0.7, 1.5
    for k in (2, 4, 8):
        mu = rng.normal(0.0, sigma_b, (batches, n, 1, p))
        g = mu + rng.normal(0.0, sigma_w, (batches, n, k, p))
        between, within = (np.asarray(a) for a in pg_variance.decompose(jax.numpy.asarray(g)))
        assert between.shape == within.shape == (batches,)
        assert np.mean(within) == pytest.approx(p * sigma_w**2, rel=0.05)
        assert np.mean(between) == pytest.approx(p * sigma_b**2, rel=0.05)
        # their sum is the variance of one batch's mean gradient: (between + within / k) / n
        batch_mean = g.mean(axis=(1, 2))
        total = np.sum(np.var(batch_mean, axis=0, ddof=1))
        want = (np.mean(between) + np.mean(within) / k) / n
        assert total == pytest.approx(want, rel=0.05)
    one = pg_variance.decompose(jax.numpy.zeros((5, 4, 1, p)))
    assert np.all(np.isnan(np.asarray(one[0]))) and np.all(np.isnan(np.asarray(one[1])))


def test_the_decomposition_is_summarized_with_its_share():
    rng = np.random.default_rng(1)
    out = _deviation_out(rng.uniform(size=(1, 1, 50, 1)))
    out["between"] = np.full((1, 1, 50, 1), 2.0)
    out["within"] = np.full((1, 1, 50, 1), 8.0)
    row = pg_variance.summarize(out, ["state"], 0, shape=(4, 4))["baselines"]["state"]
    assert row["between"] == pytest.approx(2.0) and row["within"] == pytest.approx(8.0)
    assert row["between_share"] == pytest.approx((2.0 / 4) / (2.0 / 4 + 8.0 / 16))
