"""The baselines: shapes and masks, the leave-one-out mean, what meta and lstm may look at,
multi's one network per input, meta's adaptation, and Theorem 1 (no baseline biases the
policy gradient; a baseline that reads the rollout's own return does).

Compiling dominates the cost, so the batches of ``Trainer.collect`` are drawn once (fixture
``collected``) and each baseline's step is compiled once (fixture ``steps``) and shared by
every test whose batch has that shape.
"""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from idb_jax import Trainer
from idb_jax.baselines import BaselineBatch, EnvSpec, make_baseline
from idb_jax.baselines.group import leave_one_out_mean
from idb_jax.baselines.meta import MetaBaseline
from idb_jax.baselines.state import StateBaseline, ValueState, value_loss
from idb_jax.returns import discounted_returns
from tests.conftest import tiny_config

BASELINES = ["state", "group", "multi", "meta", "lstm"]
LEARNING = ["state", "multi", "meta", "lstm"]

# Theorem 1 test (section 7): batches of n=2 inputs x k=4 rollouts of tiny grid_world_1d
# (horizon 12); see there for how NUM_SAMPLES was chosen.
NUM_SAMPLES, NUM_FIT, NUM_RANDOM_DIRECTIONS, MAX_Z = 512, 30, 3, 4.0
N, K, T = 2, 4, 12

assert_same = np.testing.assert_array_equal


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert_same(np.asarray(x), np.asarray(y))


def tree_index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def is_key(x):
    return jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def first_kernel(params):
    return np.asarray(params["params"]["MLP_0"]["Dense_0"]["kernel"])


def config(name):
    """The tiny grid_world_1d config of every test that runs a baseline on collected data."""
    return tiny_config(
        "grid_world_1d",
        baseline=name,
        rollouts_per_input=K,
        value_learning_rate=1e-2,
        meta_learning_rate=1e-2,
    )


def random_batch(seed, n=N, k=K, num_steps=T, obs_size=2, feature_size=1, index=(0, 0)):
    return _random_batch(jax.random.key(seed), n, k, num_steps, obs_size, feature_size, index)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6))
def _random_batch(key, n, k, num_steps, obs_size, feature_size, index):
    k_obs, k_ret, k_feat, k_base = jax.random.split(key, 4)
    return BaselineBatch(
        obs=jax.random.normal(k_obs, (n, k, num_steps, obs_size)),
        returns=jax.random.normal(k_ret, (n, k, num_steps)),
        mask=jnp.ones((n, k, num_steps)),
        input_features=jax.random.normal(k_feat, (n, num_steps, feature_size)),
        input_index=jnp.asarray(index, jnp.int32),
        key=k_base,
    )


def both_values(baseline):
    """``values`` and the trainer's ``values_and_update`` in one compiled function."""

    def run(state, batch):
        values = baseline.values(state, batch)
        update_values, new_state, metrics = baseline.values_and_update(state, batch)
        return values, update_values, new_state, metrics

    return jax.jit(run)


@functools.cache
def _jitted_init(baseline):
    return jax.jit(baseline.init, static_argnums=1)


def compiled_init(baseline, seed, spec):
    """``baseline.init`` compiled once per baseline (eagerly it runs many tiny compiles)."""
    return _jitted_init(baseline)(jax.random.key(seed), spec)


@pytest.fixture(scope="module")
def steps():
    """name -> (baseline of ``config(name)``, its compiled ``both_values``)."""
    cache = {}

    def get(name):
        if name not in cache:
            baseline = make_baseline(config(name))
            cache[name] = baseline, both_values(baseline)
        return cache[name]

    return get


# --- the collected data ------------------------------------------------------------------------
def policy_directions(key, params, num_hidden):
    """``[D, ...]`` per leaf: the logit gap of the last layer, then Gaussian directions."""
    leaves, treedef = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    random = [
        jax.random.normal(k, (NUM_RANDOM_DIRECTIONS, *x.shape))
        for k, x in zip(keys, leaves, strict=True)
    ]
    gap = jax.tree.map(jnp.zeros_like, params)
    gap["params"]["MLP_0"][f"Dense_{num_hidden}"]["bias"] = jnp.array([-1.0, 1.0])
    gap = jax.tree.leaves(gap)
    return jax.tree.unflatten(
        treedef, [jnp.concatenate([g[None], r]) for g, r in zip(gap, random, strict=True)]
    )


@pytest.fixture(scope="module")
def collected():
    """For fresh inputs (pooled=False) and for the multi baseline's fixed pool (True): the
    spec, NUM_FIT + NUM_SAMPLES batches of ``Trainer.collect`` at one fixed random policy,
    each batch's per-step directional scores ``d/de log pi(a_t | s_t; theta + e v)`` for the
    directions v (0 at masked steps, ``[S, D, n, k, T]``), the scaled rewards, and gamma."""
    out = {}
    for pooled in (False, True):
        cfg = config("multi" if pooled else "state")
        trainer = Trainer(cfg)

        def sample(key, trainer=trainer, cfg=cfg):
            k_init, k_dirs, k_batches = jax.random.split(key, 3)
            state = trainer.init(k_init)
            params = state.policy_params
            directions = policy_directions(k_dirs, params, len(cfg.hidden_sizes))

            def one(key):
                traj, batch = trainer.collect(state, key)

                def log_prob(p):
                    out = trainer.policy_net.apply(p, batch.obs)
                    return trainer.dist.log_prob(out, traj.action) * traj.mask

                scores = jax.vmap(lambda v: jax.jvp(log_prob, (params,), (v,))[1])(directions)
                recomputed = jnp.max(jnp.abs(log_prob(params) - traj.log_prob * traj.mask))
                return batch, scores, traj.reward / trainer.reward_scale, recomputed

            keys = jax.random.split(k_batches, NUM_FIT + NUM_SAMPLES)
            return jax.lax.map(one, keys)

        batches, scores, rewards, recomputed = jax.jit(sample)(jax.random.key(20 + int(pooled)))
        assert float(jnp.max(recomputed)) < 1e-5  # the scores are those of the acting policy
        assert batches.obs.shape[1:] == (N, K, T, trainer.spec.obs_size)
        # host copies, for cheap slicing; this also drops grid_world's weak-typed input
        # features (z is built from Python floats), which would recompile every step below
        batches = jax.tree.map(lambda x: x if is_key(x) else np.asarray(x), batches)
        out[pooled] = (trainer.spec, batches, np.asarray(scores), np.asarray(rewards), cfg.gamma)
    return out


# --- 1. shapes and masks -----------------------------------------------------------------------
# (That values() is finite and [n, k, T] on every collected batch, and equal to the trainer's
# values_and_update, is checked on its 512 batches in section 7.) grid_world_1d's episodes
# always last the horizon, so episodes that end early are made by hand: a collected batch
# with a mask that is 0 from a per-rollout end step on, and returns recomputed from its
# rewards as the trainer does (``discounted_returns`` zeroes them there).
ENDS = np.array([[12, 5, 1, 9], [3, 12, 7, 10]])  # steps taken before each episode ended


@pytest.fixture(scope="module")
def ended(collected):
    """pooled -> (spec, the first collected batch with the episode ends of ENDS, its scaled
    rewards, gamma)."""
    out = {}
    for pooled, (spec, batches, _, rewards, gamma) in collected.items():
        batch, rewards = tree_index(batches, 0), rewards[0]
        assert np.all(batch.mask == 1.0)  # no early ends of its own
        mask = (np.arange(T) < ENDS[..., None]).astype(np.float32)
        returns = jax.vmap(jax.vmap(discounted_returns, (0, 0, None)), (0, 0, None))(
            rewards, mask, gamma
        )
        batch = batch._replace(mask=mask, returns=np.asarray(returns))
        out[pooled] = spec, batch, rewards, gamma
    return out


@pytest.mark.parametrize("name", BASELINES)
def test_values_are_finite_n_k_t_with_episodes_that_end_early(ended, steps, name):
    spec, batch, _, _ = ended[name == "multi"]
    baseline, step = steps(name)
    values, update_values, _, metrics = step(compiled_init(baseline, 1, spec), batch)
    assert values.shape == (N, K, T) and np.all(np.isfinite(values))
    np.testing.assert_allclose(update_values, values, rtol=1e-5, atol=1e-6)
    for key, metric in metrics.items():
        assert np.isfinite(metric), key


def test_group_counts_an_ended_rollout_with_return_to_go_zero(ended, steps):
    _, batch, rewards, gamma = ended[False]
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
    spec, batch, _, _ = ended[name == "multi"]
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
        loss = jax.jit(lambda b: value_loss(baseline.net, state.params, b.obs, b.returns, b.mask))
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


# --- 3. meta: a rollout's baseline never uses that rollout's own rewards --------------------------
@pytest.mark.parametrize(("first_order", "inner_sample_steps"), [(False, None), (True, 3)])
def test_meta_baseline_of_a_rollout_ignores_its_own_returns_and_later_obs(
    first_order, inner_sample_steps
):
    meta = MetaBaseline((16, 8), 1e-2, 0.05, 5, first_order, inner_sample_steps)
    batch = random_batch(8, n=2, k=4, num_steps=6, obs_size=3, feature_size=2)
    state = compiled_init(meta, 9, EnvSpec(3, 2, 6))
    step = both_values(meta)
    i, j, t0 = 0, 1, 2  # rollout (0, 1) is in the first half {0, 1}; the other half is {2, 3}
    cases = {
        "returns": batch._replace(returns=batch.returns.at[i, j].add(3.0)),
        # every observation of the rollout but step t0's, which its value at t0 may use
        "obs": batch._replace(
            obs=batch.obs.at[i, j].add(jnp.where(jnp.arange(6) == t0, 0, 1.0)[:, None])
        ),
    }
    base_values, base_update_values, _, _ = step(state, batch)
    for case, perturbed in cases.items():
        values, update_values, _, _ = step(state, perturbed)
        for before, after in ((base_values, values), (base_update_values, update_values)):
            before, after = np.asarray(before), np.asarray(after)
            kept = (i, j) if case == "returns" else (i, j, t0)  # rollout (i, j)'s own value(s)
            assert_same(after[kept], before[kept])
            assert_same(after[i, 0], before[i, 0])  # the same half: adapted on {2, 3} only
            assert_same(after[1 - i], before[1 - i])  # the other input sequence
            moved = np.max(np.abs(after[i, 2:] - before[i, 2:]), axis=-1)
            assert np.all(moved > 1e-4), (case, moved)  # the other half adapted on (i, j)


# --- 4. meta: adaptation fits the input's offset --------------------------------------------------
def offset_regression(key, n=4, k=4, num_steps=8):
    """returns = f(obs) + c_i with a large offset c_i per input sequence (std 3): an
    unadapted network cannot know c_i, an adapted one learns it from the other half."""
    k_obs, k_offset, k_base = jax.random.split(key, 3)
    obs = jax.random.uniform(k_obs, (n, k, num_steps, 2), minval=-1.0, maxval=1.0)
    offset = 3.0 * jax.random.normal(k_offset, (n, 1, 1))
    returns = jnp.sin(3.0 * obs[..., 0]) + obs[..., 1] + offset
    mask = jnp.ones((n, k, num_steps))
    return BaselineBatch(
        obs, returns, mask, jnp.zeros((n, num_steps, 1)), jnp.zeros(n, jnp.int32), k_base
    )


def test_meta_adaptation_lowers_the_held_out_value_loss():
    meta = MetaBaseline((16, 8), 1e-2, 0.05, 5)
    state = compiled_init(meta, 10, EnvSpec(2, 1, 8))

    def train_step(state, key):
        _, state, metrics = meta.values_and_update(state, offset_regression(key))
        return state, metrics["value_loss"]

    def errors(state, key):
        batch = offset_regression(key)
        adapted = meta.values(state, batch)  # each half from parameters adapted on the other
        plain = meta.net.apply(state.params, batch.obs)
        return jnp.mean((adapted - batch.returns) ** 2), jnp.mean((plain - batch.returns) ** 2)

    @jax.jit
    def run(state):
        test_keys = jax.random.split(jax.random.key(11), 16)  # fresh data, never trained on
        before = jax.vmap(errors, (None, 0))(state, test_keys)
        state, losses = jax.lax.scan(train_step, state, jax.random.split(jax.random.key(12), 300))
        after = jax.vmap(errors, (None, 0))(state, test_keys)
        return before, after, losses

    (adapted_0, _), (adapted, plain), losses = jax.tree.map(
        lambda x: float(jnp.mean(x)), run(state)
    )
    assert np.isfinite(losses)
    # the unadapted meta network cannot do better than the offsets' variance (9)
    assert plain > 5.0, plain
    assert adapted < 0.1 * plain, (adapted, plain)
    assert adapted < 0.5 * adapted_0, (adapted, adapted_0)  # meta-training improved adaptation


# --- 5. multi -------------------------------------------------------------------------------------
def test_multi_values_come_from_the_network_of_the_input_index(collected, steps):
    multi, step = steps("multi")
    state = compiled_init(multi, 13, collected[True][0])
    batch = random_batch(14, index=(1, 0))
    v = np.asarray(step(state, batch)[0])
    for row, net in enumerate((1, 0)):
        np.testing.assert_allclose(
            v[row],
            jax.jit(multi.net.apply)(tree_index(state.params, net), batch.obs[row]),
            rtol=1e-6,
        )
    # change network 1 only: row 0 (index 1) moves, row 1 (index 0) does not
    shifted = jax.tree.map(lambda x: x.at[1].add(0.5), state.params)
    v_shifted = np.asarray(step(state.replace(params=shifted), batch)[0])
    assert np.all(np.abs(v_shifted[0] - v[0]) > 1e-3)
    assert_same(v_shifted[1], v[1])


def test_multi_update_touches_only_the_networks_of_the_batch(collected, steps):
    multi, step = steps("multi")
    state = compiled_init(multi, 15, collected[True][0])
    batch = random_batch(16, index=(2, 0))
    new = step(state, batch)[2]
    # network 1 was not in the batch: params and its whole Adam state are bit-identical
    assert_trees_equal(tree_index(new.params, 1), tree_index(state.params, 1))
    assert_trees_equal(tree_index(new.opt_state, 1), tree_index(state.opt_state, 1))
    # networks 2 and 0 took one Adam step each, on the rollouts of their own input sequence
    cfg = config("multi")
    single = StateBaseline(cfg.hidden_sizes, cfg.value_learning_rate)
    for row, net in enumerate((2, 0)):
        own = ValueState(tree_index(state.params, net), tree_index(state.opt_state, net))
        rows = batch._replace(
            obs=batch.obs[row : row + 1],
            returns=batch.returns[row : row + 1],
            mask=batch.mask[row : row + 1],
        )
        expected, _ = jax.jit(single.update)(own, rows)
        got = ValueState(tree_index(new.params, net), tree_index(new.opt_state, net))
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        assert not np.array_equal(first_kernel(got.params), first_kernel(own.params))


# --- 6. lstm --------------------------------------------------------------------------------------
def test_lstm_value_at_t_reads_only_inputs_from_t_on(collected, steps):
    lstm, step = steps("lstm")
    state = compiled_init(lstm, 17, collected[False][0])
    batch = random_batch(18)
    t0 = 6
    v = np.asarray(step(state, batch)[0])
    past = batch._replace(input_features=batch.input_features.at[:, :t0].add(1.0))
    v_past = np.asarray(step(state, past)[0])
    assert_same(v_past[..., t0:], v[..., t0:])  # z_{<t0} is in no value at t >= t0
    assert np.all(np.abs(v_past[..., t0 - 1] - v[..., t0 - 1]) > 1e-6)  # but it is at t0 - 1
    future = batch._replace(input_features=batch.input_features.at[:, t0].add(1.0))
    v_future = np.asarray(step(state, future)[0])
    assert_same(v_future[..., t0 + 1 :], v[..., t0 + 1 :])
    moved = np.abs(v_future[..., : t0 + 1] - v[..., : t0 + 1])
    assert np.all(moved[..., t0] > 1e-6) and np.all(moved.max(-1) > 1e-3)  # z_t0: t <= t0


# --- 7. Theorem 1: E[sum_t grad log pi(a_t | s_t) b_t] = 0 ----------------------------------------
# The setting. One fixed random policy on tiny grid_world_1d (n=2 inputs x k=4 rollouts,
# horizon 12); each sample is one batch of Trainer.collect, reduced to its projections
# sum_t (d/de log pi(a_t | s_t; theta + e v)) b_t on 4 fixed directions v of the policy
# parameters: the last layer's logit gap (along which the policy gradient is largest: raising
# P(+1) raises every reward) and 3 Gaussian ones. The baseline learns as in training: the
# values of batch s come from ``values_and_update`` with the state fitted on batches < s,
# which are independent of batch s, so each term has conditional mean 0 (a martingale
# difference sequence) and the usual standard error of the mean applies. The first NUM_FIT
# batches only fit the baseline, so that it is not trivial.
# How many samples. The z-score of a fixed bias grows as sqrt(samples). Measured with these
# keys at 512 batches, the leaking control b_t = G_t lands 66 standard errors from 0 on the
# logit-gap direction (8 to 37 on the random ones), and a legitimate baseline (group) plus a
# quarter of G_t still lands 15 away: 512 detects the control with a wide margin (by the
# sqrt rule 64 batches would still give about 23), while the whole test stays cheap
# (compiling, not sampling, is its cost). An unbiased baseline crosses 4 standard errors on
# one of the 4 projections with probability about 2.5e-4; the keys are fixed, so the outcome
# is deterministic.
def z_scores(samples):
    samples = np.asarray(samples, np.float64)
    return samples.mean(0) / (samples.std(0, ddof=1) / np.sqrt(len(samples)))


def projections(scores, values):
    """``sum_t score_t b_t`` per batch and direction, ``[S, D]``."""
    return np.sum(np.asarray(scores) * np.asarray(values)[:, None], axis=(2, 3, 4))


@pytest.mark.parametrize("name", BASELINES)
def test_no_baseline_biases_the_policy_gradient(collected, steps, name):
    spec, batches, scores, _, _ = collected[name == "multi"]
    baseline, step = steps(name)
    state = compiled_init(baseline, 21, spec)
    values, update_values = [], []
    for s in range(NUM_FIT + NUM_SAMPLES):  # the trainer's sequence of values_and_update
        v, uv, state, _ = step(state, tree_index(batches, s))
        values.append(np.asarray(v))
        update_values.append(np.asarray(uv))
    values, update_values = np.stack(values)[NUM_FIT:], np.stack(update_values)[NUM_FIT:]
    returns = batches.returns[NUM_FIT:]
    assert values.shape == returns.shape == (NUM_SAMPLES, N, K, T)
    assert np.all(np.isfinite(values))
    np.testing.assert_allclose(update_values, values, rtol=1e-5, atol=1e-6)
    if name != "state":
        # not trivial: an input-dependent baseline explains a good part of the return (the
        # state baseline cannot here: E[G_t | s_t] is about 0 for every state, appendix A)
        explained = 1.0 - np.mean((returns - values) ** 2) / np.var(returns)
        assert explained > 0.1, explained
    z = z_scores(projections(scores[NUM_FIT:], update_values))
    assert np.all(np.abs(z) < MAX_Z), z


def test_the_unbiasedness_check_detects_a_baseline_that_reads_its_own_return(collected):
    _, batches, scores, _, _ = collected[False]
    returns, scores = batches.returns[NUM_FIT:], scores[NUM_FIT:]
    z = z_scores(projections(scores, returns))  # b_t = G_t of the rollout itself
    assert np.any(np.abs(z) > MAX_Z), z
    assert abs(z[0]) > 10 * MAX_Z, z  # with a wide margin on the logit-gap direction
    # a legitimate baseline (group) plus a quarter of the rollout's own G_t is detected too
    z_partial = z_scores(projections(scores, leave_one_out_mean(returns) + 0.25 * returns))
    assert np.any(np.abs(z_partial) > MAX_Z), z_partial
