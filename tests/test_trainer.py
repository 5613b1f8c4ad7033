"""The compiled training loop: compiles once, is deterministic, vmaps seeds, learns."""

import io
import re
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from idb_jax import TrainConfig, Trainer, evaluate, train
from idb_jax.config import BASELINES
from idb_jax.evaluate import Scores
from idb_jax.normalization import Identity
from tests.conftest import TINY_ENVS, tiny_config, trainer_batch


def test_the_training_chunk_compiles_once():
    cfg = tiny_config(num_iterations=8, eval_every=2)
    trainer = Trainer(cfg)
    result = train(cfg, trainer=trainer)
    assert trainer.traces == 1  # 4 chunks, one trace: no retracing per iteration
    assert result.metrics["train_return"].shape == (8,)
    assert result.evaluations["iteration"].tolist() == [0, 2, 4, 6, 8]


def test_a_partial_last_chunk_stops_at_num_iterations():
    cfg = tiny_config(num_iterations=5, eval_every=2)
    result = train(cfg)
    assert result.metrics["train_return"].shape == (5,)
    assert int(result.state.iteration[0]) == 5
    assert result.evaluations["iteration"].tolist() == [0, 2, 4, 5]


def test_same_config_and_seed_give_identical_metrics():
    cfg = tiny_config(baseline="meta")
    a, b = train(cfg), train(cfg)
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k], err_msg=k)
    np.testing.assert_array_equal(a.evaluations["test_return"], b.evaluations["test_return"])


def test_many_seeds_in_one_program():
    cfg = tiny_config(num_seeds=3)
    result = train(cfg)
    assert result.metrics["train_return"].shape == (3, 4)
    assert result.evaluations["test_return"].shape == (3, 3, 4)
    assert len(np.unique(result.metrics["train_return"][:, 0])) == 3  # seeds differ


# Every baseline trains on ABR (the richest inputs: a trace and the chunk sizes), and the LSTM
# and future, the baselines that read the input features, on every discrete env, future with one
# rollout per input (what it is for). The other pairs differ only in shapes;
# test_baselines_theorem.py takes gradients of every baseline on every env.
# In the default run: meta_head on ABR (it runs Algorithm 1's inner loop too), the LSTM and
# future on load_balance_2; the other pairs are `slow`.
DEFAULT_CASES = {("abr", "meta_head"), ("load_balance_2", "lstm"), ("load_balance_2", "future")}
TRAINING_CASES = [
    pytest.param(env, baseline, marks=() if (env, baseline) in DEFAULT_CASES else pytest.mark.slow)
    for env, baseline in [("abr", b) for b in BASELINES]
    + [(env, b) for env in sorted(TINY_ENVS) if env != "abr" for b in ("lstm", "future")]
]


@pytest.mark.parametrize(("env", "baseline"), TRAINING_CASES)
def test_baselines_train_on_the_discrete_envs_without_nan(env, baseline):
    """From each env's preset (idb_jax.presets), at small shapes."""
    k = {"rollouts_per_input": 1} if baseline == "future" else {}
    if env == "abr":  # the oracle MPC: tested by test_abr_heuristics.py, ~15 s a case here
        k["heuristics"] = "deployable"
    result = train(tiny_config(preset=env, baseline=baseline, num_iterations=2, eval_every=2, **k))
    for name, values in result.metrics.items():
        assert np.all(np.isfinite(values)), name
    assert np.all(np.isfinite(result.evaluations["test_return"]))
    if env == "abr":
        assert "robust_mpc" in result.heuristics and "oracle_mpc" not in result.heuristics


def test_heuristics_field_selects_all_the_deployable_ones_or_none():
    from idb_jax.evaluate import selected_heuristics

    every = set(selected_heuristics(tiny_config(preset="abr")))
    assert {"robust_mpc", "bola", "oracle_mpc"} <= every
    deployable = selected_heuristics(tiny_config(preset="abr", heuristics="deployable"))
    assert set(deployable) == every - {"oracle_mpc"}
    assert selected_heuristics(tiny_config(preset="abr", heuristics="none")) == {}
    lb = tiny_config("load_balance_2", heuristics="deployable")  # no oracle there: all of them
    assert set(selected_heuristics(lb)) == set(selected_heuristics(lb.replace(heuristics="all")))


def test_evaluate_scores_policy_and_heuristics_on_the_same_test_inputs():
    cfg = tiny_config("load_balance")
    result = train(cfg)
    scores = evaluate(cfg, result.params, num_inputs=5)
    assert set(scores) >= {"policy", "earliest_finish", "uniform_random"}
    assert all(len(s["returns"]) == 5 for s in scores.values())
    assert scores["earliest_finish"]["mean"] > scores["uniform_random"]["mean"]
    table = repr(scores)  # prints as a table, best first, gaps to the best heuristic
    assert table.startswith("test reward on 5 unseen inputs") and "vs best heuristic" in table
    best = max(v["mean"] for k, v in scores.items() if k != "policy")
    gap = 100 * (scores["uniform_random"]["mean"] - best) / abs(best)
    assert f"{gap:+.1f}%" in table


def test_scores_of_several_policies_gap_to_the_best_heuristic_only():
    """Two policies' rows merged into one table: the gaps are to the best heuristic, never to
    the other policy (a row named otherwise than "policy" was taken for a heuristic)."""
    row = lambda mean, heuristic: {
        "mean": mean,
        "std": 0.0,
        "returns": [mean],
        "heuristic": heuristic,
    }
    scores = Scores(meta=row(-90.0, False), state=row(-95.0, False), sept=row(-100.0, True))
    table = repr(scores)
    assert "+10.0%" in table and "+5.0%" in table and "+0.0%" in table
    legacy = Scores(policy={"mean": -90.0, "std": 0.0, "returns": [-90.0]}, sept=row(-100.0, True))
    assert "+10.0%" in repr(legacy)


def test_test_inputs_come_from_a_stream_training_never_uses():
    cfg = tiny_config("load_balance", seed=12345, test_seed=12345)
    trainer = Trainer(cfg)
    test = trainer.test_inputs()
    state = jax.jit(trainer.init)(jax.random.key(0))
    train_inputs, _ = trainer.training_inputs(state, jax.random.split(state.key)[0])
    assert not np.isin(np.asarray(train_inputs.job_size), np.asarray(test.job_size)).any()


def test_the_baseline_tests_batches_are_the_ones_the_trainer_fits():
    """``conftest.trainer_batch``, the batches the baseline tests draw, is the batch that
    ``Trainer.iteration`` gives its baseline to fit (multi: the input index matters too)."""
    trainer = Trainer(tiny_config(baseline="multi"))
    seen = {}
    fit = trainer.baseline.fit

    def spy(baseline_state, batch):
        seen["batch"] = batch
        return fit(baseline_state, batch)

    trainer.baseline.fit = spy

    @jax.jit
    def run(state):
        trainer.iteration(state)
        return seen["batch"], trainer_batch(trainer, state, jax.random.split(state.key)[1])[1]

    fitted, drawn = run(jax.jit(trainer.init)(jax.random.key(4)))
    as_data = lambda x: (
        jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    )
    for a, b in zip(jax.tree.leaves(fitted), jax.tree.leaves(drawn), strict=True):
        np.testing.assert_array_equal(np.asarray(as_data(a)), np.asarray(as_data(b)))


def test_learning_smoke_a2c_beats_uniform_random_on_load_balance_2():
    """Fails when learning is broken: about 15 s on a 2-core CPU. With the group baseline,
    which needs no fitting, 300 iterations reliably halve the gap to the best policy (with
    ``state`` how fast it starts to learn depends on the seed)."""
    cfg = TrainConfig(
        env="load_balance_2",
        baseline="group",
        env_kwargs={"num_jobs": 100},
        num_iterations=300,
        eval_every=150,
        num_test_inputs=50,
        entropy_decay_iterations=300,
        # On two equal servers the most likely action of a briefly trained policy already
        # follows the shorter queue, while its samples are still close to coin flips.
        eval_mode="greedy",
    )
    result = train(cfg)
    learned = result.evaluations["test_return"][-1].mean()
    untrained = result.evaluations["test_return"][0].mean()
    random = result.heuristics["uniform_random"].mean()
    # returns are negative total completion times: 20 % less waiting than random is "clearly"
    assert learned > 0.8 * random and learned > 0.8 * untrained, (learned, random, untrained)
    assert not result.metrics["policy_stalled"].any()  # learning is not a collapse


@pytest.fixture(scope="module")
def collapsing():
    """A run on raw observations (normalize_observations=False) with a learning rate of 1e3,
    which saturates the softmax within a few iterations: entropy and the policy gradient are
    then exactly 0. One program for two tests: compiles are the cost on CI."""
    from idb_jax.progress import Progress

    cfg = tiny_config(
        "grid_world_1d", normalize_observations=False, learning_rate=1e3, num_iterations=12,
        eval_every=4,
    )  # fmt: skip
    lines, infos = io.StringIO(), []

    class Recorded(Progress):
        def __call__(self, iteration, info):
            infos.append(dict(info, at=time.perf_counter()))
            super().__call__(iteration, info)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        started = time.perf_counter()
        result = train(cfg, progress_fn=Recorded(cfg.num_iterations, "lines", lines))
    return cfg, result, lines.getvalue(), caught, (started, infos)


def test_training_without_observation_normalization(collapsing):
    """normalize_observations=False: the state holds no statistics (the policy and the
    baselines see the raw observations), and training runs without NaN."""
    cfg, result, _, _, _ = collapsing
    stats = result.state.obs_stats  # what the policy and the baselines normalize with
    assert isinstance(stats, Identity) and not jax.tree.leaves(stats)
    assert isinstance(result.params[1], Identity)
    assert not cfg.normalize_observations
    for name, values in result.metrics.items():
        assert np.all(np.isfinite(values)), name
    assert np.all(np.isfinite(result.evaluations["test_return"]))


def test_first_line_after_compile(collapsing):
    """The wait before the first progress line says what it waits for: each program compiled
    and run before the first iteration is announced as it starts, and the first line says how
    long each took. Steps per second leave all of it out (the first figure was env steps over
    the whole wait, the compile included, and looked like a collapse)."""
    _, _, lines, _, (started, infos) = collapsing
    announced = lines.splitlines()[:6]
    assert announced[:4] == [
        "compiling and running the initial state...",  # (raw observations: no statistics)
        "compiling and running the heuristics' tests (one program each)...",
        "compiling and running the untrained policy's test...",
        "compiling the training step...",
    ]
    assert re.fullmatch(
        r"compiled the training step in \d+\.\d s, after \d+\.\d s of set-up \(initial state "
        r"\d+\.\d s, heuristics' tests \d+\.\d s, untrained policy's test \d+\.\d s\); "
        r"steps/s leaves both out",
        announced[4],
    ), announced[4]
    assert re.fullmatch(r"iteration  4/12  train \S+  test \S+  \S+ steps/s  \d+ s", announced[5])
    first = infos[0]
    assert set(first["setup_seconds"]) == {"initial state", "heuristics' tests",
                                           "untrained policy's test"}  # fmt: skip
    # The chunk's own run: its steps over the time since the compile ended, which is at most
    # the time since train() started less the compile and the set-up.
    wait = first["compile_seconds"] + sum(first["setup_seconds"].values())
    assert first["steps_per_second"] >= first["env_steps"] / (first["at"] - started - wait)
    assert first["steps_per_second"] > 3 * first["env_steps"] / first["seconds"]
    assert all("steps_per_second" in info for info in infos)


def test_collapsed_policy(collapsing):
    """The metric policy_stalled is 1 in every iteration whose policy gradient is exactly 0;
    once that has lasted STALL_ITERATIONS, the progress line says so, and a
    PolicyStalledWarning (once)."""
    from idb_jax.guards import STALL_ITERATIONS, PolicyStalledWarning

    _, result, lines, caught, _ = collapsing
    stalled, grad_norm = result.metrics["policy_stalled"], result.metrics["grad_norm"]
    np.testing.assert_array_equal(stalled, grad_norm == 0)
    assert stalled[-STALL_ITERATIONS:].all()
    assert result.metrics["entropy"][-1] == 0
    last = lines.splitlines()[-1]
    pattern = r"WARNING: policy collapsed \(entropy 0\): the policy gradient has been exactly 0 "
    assert re.search(pattern + r"for the last \d+ iterations \(seed 0\)", last), last
    warned = [w for w in caught if issubclass(w.category, PolicyStalledWarning)]
    assert len(warned) == 1 and "policy collapsed" in str(warned[0].message)


def test_pensieve_policy_network_on_abr():
    """Pensieve's network reads abr's layout: convolutions over the two 8-chunk histories and the
    next sizes, dense layers on the three scalars; it starts near uniform, and each part of the
    observation moves its logits."""
    import jax.numpy as jnp

    from idb_jax.networks import PensievePolicy

    trainer = Trainer(tiny_config(preset="abr", policy_network="pensieve"))
    assert isinstance(trainer.policy_net, PensievePolicy) and trainer.policy_net.history_len == 8
    obs = jax.random.uniform(
        jax.random.key(0), (4, trainer.env.observation_size(trainer.env_params))
    )
    params = trainer.policy_net.init(jax.random.key(1), obs)
    kernels = {k: v["kernel"].shape for k, v in params["params"].items()}
    assert [kernels[f"Conv_{i}"] for i in range(3)] == [(4, 1, 128)] * 3
    assert kernels["Dense_3"] == ((5 + 5 + 3) * 128 + 3 * 128, 128)  # 8-4+1, 8-4+1, 6-4+1
    logits = trainer.policy_net.apply(params, obs)
    assert logits.shape == (4, 6) and float(jnp.max(jnp.abs(logits))) < 0.1
    for part in (
        slice(0, 8),
        slice(8, 16),
        slice(16, 17),
        slice(17, 18),
        slice(18, 19),
        slice(19, 25),
    ):
        moved = trainer.policy_net.apply(params, obs.at[:, part].add(1.0))
        assert not np.allclose(moved, logits, atol=0, rtol=1e-7), part


@pytest.mark.slow
def test_pensieve_policy_trains_on_abr():
    cfg = tiny_config(preset="abr", policy_network="pensieve", heuristics="none", num_iterations=2)
    result = train(cfg)
    assert all(np.all(np.isfinite(v)) for v in result.metrics.values())
    assert result.heuristics == {}
