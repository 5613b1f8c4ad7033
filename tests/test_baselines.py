"""The baselines: shapes and masks, the leave-one-out mean, what meta, lstm and future may look at,
multi's one network per input, meta's adaptation, and Theorem 1 on every discrete env (no
baseline biases the policy gradient; a baseline that reads the rollout's own return does).

Compiling dominates the cost, so the trainer's batches (``conftest.trainer_batch``) are drawn
once per env (fixture ``collected``), each baseline's step on grid_world_1d's shapes is compiled
once (fixture ``steps``) and shared by every test whose batch has that shape, and the Theorem-1
test runs every env's batches, padded to one common shape (``PAD``), through one compiled
scan per baseline (``theorem_scan``).
"""

import dataclasses
import functools
import inspect
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from idb_jax import Trainer
from idb_jax.baselines import REGISTRY, BaselineBatch, EnvSpec, make_baseline
from idb_jax.baselines.features import window_means
from idb_jax.baselines.group import leave_one_out_mean
from idb_jax.baselines.group_residual import GroupResidualBaseline
from idb_jax.baselines.meta import MetaBaseline, MetaHeadBaseline
from idb_jax.baselines.state import StateBaseline, ValueState, value_loss
from idb_jax.config import BASELINES as ALL_BASELINES
from idb_jax.config import TrainConfig
from idb_jax.returns import discounted_returns
from tests.conftest import TINY_ENVS, tiny_config, trainer_batch

BASELINES = list(ALL_BASELINES)
LEARNING = [b for b in BASELINES if b != "group"]

# Batches of n=2 inputs x k=4 rollouts; T: tiny grid_world_1d's horizon, which sections 1-6 use.
N, K, T = 2, 4, 12
# Theorem 1 test (section 7), on each discrete env and on one MJX env (slow): how many batches
# it averages over (see there for how they were chosen), after NUM_FIT batches that only fit
# the baseline. Each batch is projected on the policy gradient estimated on NUM_PILOT batches of
# its own and on NUM_RANDOM_DIRECTIONS Gaussian directions; |z| < MAX_Z on each one passes.
THEOREM_SAMPLES = {
    "grid_world_1d": 512,
    "load_balance": 1024,
    "load_balance_2": 4096,
    "abr": 512,
    "walker2d_wind": 256,
}
SLOW_THEOREM_ENVS = {"walker2d_wind"}  # about a minute of MJX compiling on a CPU
# Out of the default run for time (`pytest -m slow` runs it): the ten-server env is the
# two-server one's code with more servers, whose inputs load_balance_2 covers
SLOW_MARKED_THEOREM_ENVS = {"load_balance"}
MJX_KWARGS = {"episode_length": 24}  # of the MJX env: as long as the discrete envs' episodes
NUM_FIT, NUM_PILOT, NUM_RANDOM_DIRECTIONS, MAX_Z = 32, 64, 3, 4.0
POLICY_SCALE = 30.0

assert_same = np.testing.assert_array_equal
# The meta baselines of sections 3-4: hidden sizes, meta and inner learning rates, inner steps.
META = dict(hidden_sizes=(16, 8), meta_learning_rate=1e-2, inner_learning_rate=0.05, inner_steps=5)


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert_same(np.asarray(x), np.asarray(y))


def tree_index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def is_key(x):
    return jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def first_kernel(params):
    params = params.get("net", params)  # meta's network, beside its per-step head
    return np.asarray(params["params"]["MLP_0"]["Dense_0"]["kernel"])


def config(name, env="grid_world_1d"):
    """The tiny config of every test that runs a baseline on collected data."""
    return tiny_config(
        env,
        env_kwargs=MJX_KWARGS if env in SLOW_THEOREM_ENVS else TINY_ENVS[env],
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
    """``values`` and the trainer's ``fit`` in one compiled function."""

    def run(state, batch):
        values = baseline.values(state, batch)
        fit_values, new_state, metrics = baseline.fit(state, batch)
        return values, fit_values, new_state, metrics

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
class Collected(NamedTuple):
    spec: EnvSpec
    batches: BaselineBatch  # NUM_FIT + THEOREM_SAMPLES[env] batches, host arrays (keys on device)
    scores: np.ndarray  # [S, D, n, k, T]: d/de log pi(a_t | s_t; theta + e v), 0 at masked steps
    rewards: np.ndarray  # [S, n, k, T], scaled as the returns are
    gamma: float


@functools.cache
def spec_of(env):
    return Trainer(config("state", env)).spec


def fixed_random_policy(trainer, state):
    """The trainer's initial policy with its output layer scaled by POLICY_SCALE.

    The output layer starts at 0.01 times the usual scale: a near-uniform policy whose gradient
    nearly vanishes on load_balance_2 (two identical servers: by symmetry, no preference for
    either server changes the return). Scaled, the policy clearly depends on the state, and the
    leaking control of section 7 has a gradient to leak."""
    params = jax.tree.map(lambda x: x, state.policy_params)  # a copy of the nested dicts
    mlp = params["params"]["MLP_0"]
    last = f"Dense_{len(trainer.cfg.hidden_sizes)}"
    mlp[last] = jax.tree.map(lambda x: POLICY_SCALE * x, mlp[last])
    return state.replace(policy_params=params)


def log_probs(trainer, params, traj, batch):
    """``log pi(a_t | s_t)`` of the collected actions under ``params``, 0 at masked steps."""
    out = trainer.policy_net.apply(params, batch.obs)
    return trainer.dist.log_prob(out, traj.action) * traj.mask


def policy_directions(key, trainer, state, gaussian):
    """``[D, ...]`` per leaf: the policy gradient, estimated on NUM_PILOT batches of its own
    with the group baseline's advantages (the direction along which a leak of the rollout's
    own return shows most: that leak's mean is the policy gradient), then ``gaussian``."""

    def pilot(key):
        traj, batch = trainer_batch(trainer, state, key)
        advantage = batch.returns - leave_one_out_mean(batch.returns)
        log_prob = lambda p: jnp.sum(log_probs(trainer, p, traj, batch) * advantage)
        return jax.grad(log_prob)(state.policy_params)

    gradient = jax.lax.map(pilot, jax.random.split(key, NUM_PILOT))
    return jax.tree.map(lambda g, r: jnp.concatenate([g.mean(0)[None], r]), gradient, gaussian)


def gaussian_directions(trainer, seed):
    """NUM_RANDOM_DIRECTIONS Gaussian directions of the policy parameters, drawn on the host:
    drawn inside the compiled program, they would cost seconds of XLA compile per env."""
    obs = jnp.zeros(trainer.spec.obs_size)
    shapes = jax.eval_shape(trainer.policy_net.init, jax.random.key(0), obs)
    rng = np.random.default_rng(seed)
    draw = lambda x: rng.standard_normal((NUM_RANDOM_DIRECTIONS, *x.shape)).astype(np.float32)
    return jax.tree.map(draw, shapes)


def collect(env):
    """NUM_FIT + THEOREM_SAMPLES[env] batches of the trainer at one fixed random policy,
    with inputs drawn from the multi baseline's fixed pool: Theorem 1 holds given each input
    sequence, so these batches serve every baseline (and one compile per env serves them all)."""
    cfg = config("multi", env)
    trainer = Trainer(cfg)

    def sample(key, gaussian):
        k_init, k_pilot, k_batches = jax.random.split(key, 3)
        state = fixed_random_policy(trainer, trainer.init(k_init))
        params = state.policy_params
        directions = policy_directions(k_pilot, trainer, state, gaussian)

        def one(key):
            traj, batch = trainer_batch(trainer, state, key)
            log_prob = lambda p: log_probs(trainer, p, traj, batch)
            scores = jax.vmap(lambda v: jax.jvp(log_prob, (params,), (v,))[1])(directions)
            recomputed = jnp.max(jnp.abs(log_prob(params) - traj.log_prob * traj.mask))
            return batch, scores, traj.reward / trainer.reward_scale, recomputed

        keys = jax.random.split(k_batches, NUM_FIT + THEOREM_SAMPLES[env])
        return jax.lax.map(one, keys)

    gaussian = gaussian_directions(trainer, 21)
    batches, scores, rewards, recomputed = jax.jit(sample)(jax.random.key(21), gaussian)
    assert float(jnp.max(recomputed)) < 1e-5  # the scores are those of the acting policy
    assert batches.obs.shape[1:] == (N, K, trainer.spec.episode_length, trainer.spec.obs_size)
    # host copies, for cheap slicing; this also drops grid_world's weak-typed input
    # features (z is built from Python floats), which would recompile every step below
    batches = jax.tree.map(lambda x: x if is_key(x) else np.asarray(x), batches)
    return Collected(trainer.spec, batches, np.asarray(scores), np.asarray(rewards), cfg.gamma)


@pytest.fixture(scope="module")
def collected():
    """env -> its ``Collected``, drawn on first use."""
    cache = {}

    def get(env):
        if env not in cache:
            cache[env] = collect(env)
        return cache[env]

    return get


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


# --- 3. meta: a rollout's baseline never uses that rollout's own rewards --------------------------
@pytest.mark.parametrize(
    ("first_order", "inner_sample_steps", "step_head"),
    [(False, None, False), (True, 3, False), (False, 3, True)],
)
def test_meta_baseline_of_a_rollout_ignores_its_own_returns_and_later_obs(
    first_order, inner_sample_steps, step_head
):
    meta = (MetaHeadBaseline if step_head else MetaBaseline)(
        **META, first_order=first_order, inner_sample_steps=inner_sample_steps,
        value_time_frequencies=3 if step_head else 0,
    )  # fmt: skip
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


def profile_regression(key, n=4, k=4, num_steps=8):
    """returns = f(obs) + c_i[t]: a random profile over the steps per input sequence (std 3),
    which the per-step head of the inner loop can fit from the other half, and SGD steps on a
    network of the observation hardly can."""
    batch = offset_regression(key, n, k, num_steps)
    profile = 3.0 * jax.random.normal(jax.random.fold_in(key, 1), (n, 1, num_steps))
    offset = batch.returns - (jnp.sin(3.0 * batch.obs[..., 0]) + batch.obs[..., 1])
    return batch._replace(returns=batch.returns - offset + profile)


def meta_errors(meta, data, seed):
    """Held-out squared errors before and after 300 meta updates on ``data(key)`` batches:
    ``(adapted before, adapted after, unadapted after)``."""
    state = compiled_init(meta, seed, EnvSpec(2, 1, 8))

    def train_step(state, key):
        _, state, metrics = meta.fit(state, data(key))
        return state, metrics["value_loss"]

    def errors(state, key):
        batch = data(key)
        adapted = meta.values(state, batch)  # each half from parameters adapted on the other
        plain = meta.unadapted(state.params, batch.obs)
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
    return adapted_0, adapted, plain


def test_meta_step_head_fits_each_inputs_profile_over_the_steps():
    with_head = MetaHeadBaseline(**META)
    without = MetaBaseline(**META)
    _, adapted, plain = meta_errors(with_head, profile_regression, 10)
    _, adapted_sgd, _ = meta_errors(without, profile_regression, 10)
    assert plain > 5.0, plain  # no profile common to the inputs: the prior cannot know c_i
    assert adapted < 0.1 * plain, (adapted, plain)  # the head read it off the other half
    assert adapted < 0.2 * adapted_sgd, (adapted, adapted_sgd)  # which SGD steps do not


def test_meta_adaptation_lowers_the_held_out_value_loss():
    meta = MetaBaseline(**META)
    adapted_0, adapted, plain = meta_errors(meta, offset_regression, 10)
    # the unadapted meta network cannot do better than the offsets' variance (9)
    assert plain > 5.0, plain
    assert adapted < 0.1 * plain, (adapted, plain)
    assert adapted < 0.5 * adapted_0, (adapted, adapted_0)  # meta-training improved adaptation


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


# --- 6. lstm --------------------------------------------------------------------------------------
def test_lstm_value_at_t_reads_only_inputs_from_t_on(steps):
    lstm, step = steps("lstm")
    state = compiled_init(lstm, 17, spec_of("grid_world_1d"))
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
    v = np.asarray(step(state, batch)[0])
    past = batch._replace(input_features=batch.input_features.at[:, :t0].add(1.0))
    v_past = np.asarray(step(state, past)[0])
    assert_same(v_past[..., t0:], v[..., t0:])  # z_{<t0} is in no value at t >= t0
    assert np.all(np.abs(v_past[..., t0 - 1] - v[..., t0 - 1]) > 1e-6)  # but it is at t0 - 1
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


# --- 7. Theorem 1: E[sum_t grad log pi(a_t | s_t) b_t] = 0, on every discrete env -------------
# The setting. On each discrete env (tiny sizes, n=2 inputs x k=4 rollouts) and on walker2d_wind
# (24-step episodes, Gaussian policy; slow), one fixed random policy (``fixed_random_policy``); each
# sample is one batch of the trainer (``trainer_batch``), reduced to its projections sum_t (d/de log
# pi(a_t | s_t; theta + e v)) b_t on 4 fixed directions v of the policy parameters: the policy
# gradient (estimated on pilot batches of its own) and 3 Gaussian ones. The baseline learns as in
# training: the values of batch s come from ``fit`` with the state fitted on batches < s, which are
# independent of batch s's actions given its inputs, so each term has conditional mean 0 (a
# martingale difference sequence) and the usual standard error of the mean applies. The first
# NUM_FIT batches only fit the baseline, so that it is not trivial.
# One compile per baseline. Every env's batches are zero-padded to PAD, the largest of these
# shapes (abr's 25 observations, load balancing's 2 input features, 24 steps): padded steps
# have mask 0 and padded observation and feature columns are always 0, so they change what a
# baseline computes at the real steps only by the input sizes of its networks.
# How many samples. The z-score of a fixed bias grows as sqrt(samples). Measured with these
# keys, the leaking control b_t = G_t (the rollout's own return-to-go, whose mean projection
# is the policy gradient itself) lands, on the gradient direction, 53 standard errors from 0
# on grid_world_1d at 512 batches, 15 on load_balance at 1024, 27 on abr at 512 and 12 on
# load_balance_2 at 4096 (two identical servers and Pareto job sizes of infinite variance
# make its return mostly input noise and its gradient small: it needs the most batches,
# which are cheap, compiling being the cost), and about 35 on walker2d_wind at 256; every
# count detects the control by a margin of 2 MAX_Z or more. The group baseline plus a quarter
# of G_t lands 12 away on grid_world_1d (checked), 4 to 6 on the others. An unbiased baseline
# crosses 4 standard errors on one of the 4 projections with probability about 2.5e-4 (the
# legitimate ones stay within 1.7 here, 2.3 on walker2d_wind); the keys are fixed, so the
# outcome is deterministic.
# The other MJX envs are left out for their compile cost (the walker itself is a manual test,
# outside CI): the continuous code path they would add (Gaussian policy, early ends in masks)
# is walker's.
THEOREM_ENVS = list(THEOREM_SAMPLES)
PAD = EnvSpec(obs_size=25, input_feature_size=2, episode_length=24)
CHUNK = 32  # batches per call of the compiled scan; divides NUM_FIT and every sample count


def z_scores(samples):
    samples = np.asarray(samples, np.float64)
    return samples.mean(0) / (samples.std(0, ddof=1) / np.sqrt(len(samples)))


def projections(scores, values):
    """``sum_t score_t b_t`` per batch and direction, ``[S, D]``."""
    return np.sum(np.asarray(scores) * np.asarray(values)[:, None], axis=(2, 3, 4))


def padded(batches: BaselineBatch, spec: EnvSpec) -> BaselineBatch:
    """Batches ``[C, n, k, T, ...]`` of an env zero-padded to PAD (mask 0 at padded steps)."""
    steps = PAD.episode_length - spec.episode_length

    def pad(x, time_axis, columns=0):
        widths = [(0, 0)] * x.ndim
        widths[time_axis] = (0, steps)
        if columns:
            widths[-1] = (0, columns)
        return np.pad(x, widths)

    return batches._replace(
        obs=pad(batches.obs, 3, PAD.obs_size - spec.obs_size),
        returns=pad(batches.returns, 3),
        mask=pad(batches.mask, 3),
        input_features=pad(
            batches.input_features, 2, PAD.input_feature_size - spec.input_feature_size
        ),
    )


@functools.cache
def theorem_scan(name):
    """``config(name)``'s baseline and ``fit`` scanned over CHUNK batches,
    compiled once (at PAD) for every env."""
    baseline = make_baseline(config(name))

    def run(state, batches):
        def body(state, batch):
            values, state, _ = baseline.fit(state, batch)
            return state, values

        return jax.lax.scan(body, state, batches)

    return baseline, jax.jit(run)


def trainer_values(name, data: Collected) -> np.ndarray:
    """The values the trainer's sequence of ``fit`` gives every batch of
    ``data``, ``[S, n, k, T]``."""
    baseline, run = theorem_scan(name)
    state = compiled_init(baseline, 21, PAD)
    num = len(data.scores)
    values = []
    for start in range(0, num, CHUNK):
        chunk = jax.tree.map(lambda x, s=start: x[s : s + CHUNK], data.batches)
        state, v = run(state, padded(chunk, data.spec))
        values.append(np.asarray(v))
    return np.concatenate(values)[..., : data.spec.episode_length]


@pytest.mark.parametrize(
    "env",
    [
        pytest.param(
            e,
            marks=pytest.mark.manual
            if e in SLOW_THEOREM_ENVS
            else pytest.mark.slow
            if e in SLOW_MARKED_THEOREM_ENVS
            else (),
        )
        for e in THEOREM_ENVS
    ],
)
def test_no_baseline_biases_the_policy_gradient(collected, env):
    """Theorem 1 on ``env``: for every baseline, over the batches, the mean of
    sum_t score_t b_t is within MAX_Z standard errors of 0 on every direction, for the values
    the trainer would use; while the negative control, b_t = G_t (the rollout's own
    return-to-go, which depends on its own actions from t on; its mean projection is the
    policy gradient), lands far outside, so the check has the power to fail here.

    One test per env, not per (env, baseline): under pytest-xdist each env's batches are then
    collected (and compiled) by one worker only."""
    data = collected(env)
    scores = data.scores[NUM_FIT:]
    returns, mask = data.batches.returns[NUM_FIT:], data.batches.mask[NUM_FIT:]
    z = z_scores(projections(scores, returns))
    assert abs(z[0]) > 2 * MAX_Z, z  # with a margin, on the policy-gradient direction
    if env == "grid_world_1d":
        # a legitimate baseline (group) plus a quarter of the rollout's own G_t is detected too
        partial = jax.vmap(leave_one_out_mean)(returns) + 0.25 * returns
        z_partial = z_scores(projections(scores, partial))
        assert np.any(np.abs(z_partial) > MAX_Z), z_partial

    failures = []
    for name in BASELINES:
        values = trainer_values(name, data)[NUM_FIT:]
        assert (
            values.shape == returns.shape == (THEOREM_SAMPLES[env], N, K, data.spec.episode_length)
        )
        if not np.all(np.isfinite(values)):
            failures.append(f"{name}: non-finite values")
            continue
        z = z_scores(projections(scores, values))
        if not np.all(np.abs(z) < MAX_Z):
            failures.append(f"{name}: biased, z = {z}")
        if name != "state" and env not in SLOW_THEOREM_ENVS:
            # not trivial: an input-dependent baseline explains a good part of the return (the
            # state baseline need not: on grid_world_1d, E[G_t | s_t] hardly depends on s_t;
            # nor need any on walker2d_wind, whose return 24 steps of wind hardly move)
            mean = np.sum(mask * returns) / np.sum(mask)
            explained = 1.0 - np.sum(mask * (returns - values) ** 2) / np.sum(
                mask * (returns - mean) ** 2
            )
            if explained <= 0.1:
                failures.append(f"{name}: trivial, explains {explained:.3f} of the variance")
    assert not failures, failures
