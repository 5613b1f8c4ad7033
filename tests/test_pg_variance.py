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
