"""PPO and TRPO: the trust region holds, the solvers are right, both learn tiny bandits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from idb_jax import train
from idb_jax.algos import REGISTRY, PolicyBatch
from idb_jax.algos.ppo import minibatches
from idb_jax.algos.trpo import TRPO, conjugate_gradient
from idb_jax.networks import Categorical, CategoricalPolicy, DiagonalGaussian, GaussianPolicy
from idb_jax.ops import masked_mean
from tests.conftest import tiny_config

SHAPE = (2, 4, 8)  # [n inputs, k rollouts, T steps]
TARGETS = jnp.array([1.0, -1.0])  # continuous bandit: the best action of each context


def bandit(continuous: bool):
    """Two contexts (one-hot observations); the discrete bandit pays 1 for the action equal to
    the context out of 3, the continuous one pays -(a - target[context])^2."""
    if continuous:
        return GaussianPolicy((8,), 1), DiagonalGaussian()
    return CategoricalPolicy((8,), 3), Categorical()


def bandit_batch(key, net, dist, params, continuous: bool) -> PolicyBatch:
    k_context, k_action = jax.random.split(key)
    context = jax.random.bernoulli(k_context, 0.5, SHAPE).astype(jnp.int32)
    obs = jax.nn.one_hot(context, 2)
    out = net.apply(params, obs)
    action = dist.sample(k_action, out)
    if continuous:
        reward = -((action[..., 0] - TARGETS[context]) ** 2)
    else:
        reward = (action == context).astype(jnp.float32)
    # The last two steps of every rollout are masked, with advantages that would teach the
    # opposite: they must carry zero weight.
    mask = jnp.broadcast_to(jnp.arange(SHAPE[-1]) < SHAPE[-1] - 2, SHAPE).astype(jnp.float32)
    centred = reward - masked_mean(reward, mask)
    advantage = jnp.where(mask > 0, centred, -10.0 * centred)
    return PolicyBatch(obs, action, dist.log_prob(out, action), advantage, mask)


def bandit_score(net, dist, params, continuous: bool) -> float:
    """Probability of the paying action (discrete) or minus the distance of the mean action to
    the target (continuous), averaged over the two contexts."""
    out = net.apply(params, jnp.eye(2))
    if continuous:
        return -float(jnp.mean(jnp.abs(dist.mode(out)[:, 0] - TARGETS)))
    return float(jnp.mean(jax.nn.softmax(out)[jnp.arange(2), jnp.arange(2)]))


@pytest.mark.parametrize("continuous", [False, True], ids=["categorical", "gaussian"])
@pytest.mark.parametrize("algo", ["ppo", "trpo"])
def test_algorithm_learns_a_tiny_bandit(algo, continuous):
    cfg = tiny_config(
        algo=algo, learning_rate=1e-2, entropy_start=0.0, entropy_end=0.0, trpo_max_kl=0.02
    )
    net, dist = bandit(continuous)
    algorithm = REGISTRY[algo](net, dist, cfg)
    params = net.init(jax.random.key(0), jnp.zeros(2))
    state = algorithm.init(params)

    @jax.jit
    def step(params, state, key, iteration):
        batch = bandit_batch(key, net, dist, params, continuous)
        return algorithm.update(params, state, batch, iteration)

    before = bandit_score(net, dist, params, continuous)
    for i, key in enumerate(jax.random.split(jax.random.key(1), 30)):
        params, state, metrics = step(params, state, key, jnp.int32(i))
        assert all(np.isfinite(v) for v in jax.device_get(metrics).values())
    after = bandit_score(net, dist, params, continuous)
    if continuous:  # the mean action starts about 1 away from the targets
        assert after > 0.5 * before, (before, after)
    else:  # from about 1/3
        assert after > 0.6 and after > before + 0.25, (before, after)


@pytest.mark.parametrize("continuous", [False, True], ids=["categorical", "gaussian"])
def test_trpo_step_stays_inside_the_trust_region(continuous):
    max_kl = 0.01
    net, dist = bandit(continuous)
    trpo = TRPO(net, dist, tiny_config(algo="trpo", trpo_max_kl=max_kl))
    params = net.init(jax.random.key(0), jnp.zeros(2))
    batch = bandit_batch(jax.random.key(2), net, dist, params, continuous)
    # Large advantages: the surrogate alone would move the policy far.
    batch = batch._replace(advantage=100.0 * batch.advantage)
    new_params, _, metrics = jax.jit(trpo.update)(params, None, batch, jnp.int32(0))

    out_old, out_new = net.apply(params, batch.obs), net.apply(new_params, batch.obs)
    kl = float(masked_mean(dist.kl(out_old, out_new), batch.mask))
    assert float(metrics["step_accepted"]) == 1.0
    assert 0.1 * max_kl < kl <= max_kl * (1 + 1e-4), kl
    assert kl == pytest.approx(float(metrics["kl"]), rel=1e-3)
    assert float(metrics["surrogate_improvement"]) > 0


def test_trpo_takes_no_step_without_a_gradient():
    net, dist = bandit(False)
    trpo = TRPO(net, dist, tiny_config(algo="trpo"))
    params = net.init(jax.random.key(0), jnp.zeros(2))
    batch = bandit_batch(jax.random.key(2), net, dist, params, False)
    batch = batch._replace(advantage=jnp.zeros(SHAPE))
    new_params, _, metrics = jax.jit(trpo.update)(params, None, batch, jnp.int32(0))
    assert float(metrics["step_accepted"]) == 0.0
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(new_params), strict=True):
        np.testing.assert_array_equal(a, b)


def test_conjugate_gradient_solves_a_small_spd_system():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 6))
    a = (m @ m.T + 0.5 * np.eye(6)).astype(np.float32)
    b = rng.normal(size=6).astype(np.float32)
    x = conjugate_gradient(lambda v: jnp.asarray(a) @ v, jnp.asarray(b), 20)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-3, atol=1e-4)
    zero = conjugate_gradient(lambda v: jnp.asarray(a) @ v, jnp.zeros(6), 10)
    np.testing.assert_array_equal(zero, np.zeros(6))


def test_fisher_vector_product_matches_the_explicit_fisher():
    """For a categorical policy, the Hessian of the mean KL at the old parameters is the Fisher
    information ``mean_s sum_a pi(a|s) grad log pi(a|s) grad log pi(a|s)^T``."""
    damping = 0.1
    net, dist = CategoricalPolicy((3,), 3), Categorical()
    trpo = TRPO(net, dist, tiny_config(algo="trpo", trpo_cg_damping=damping))
    params = net.init(jax.random.key(3), jnp.zeros(2))
    obs = jax.random.normal(jax.random.key(4), (5, 2))
    mask = jnp.array([1.0, 1.0, 0.0, 1.0, 1.0])  # the masked state must not count
    batch = PolicyBatch(obs, jnp.zeros(5, jnp.int32), jnp.zeros(5), jnp.zeros(5), mask)

    flat, unravel = ravel_pytree(params)
    log_probs = lambda f: jax.nn.log_softmax(net.apply(unravel(f), obs))  # [state, action]
    scores = jax.jacobian(log_probs)(flat)  # [state, action, parameter]
    probs = jnp.exp(log_probs(flat))
    per_state = jnp.einsum("sa,sai,saj->sij", probs, scores, scores)
    fisher = jnp.einsum("s,sij->ij", mask, per_state) / jnp.sum(mask)

    fvp = trpo.fisher_vector_product(params, batch)
    explicit = fisher + damping * jnp.eye(flat.size)
    np.testing.assert_allclose(jax.vmap(fvp)(jnp.eye(flat.size)), explicit, atol=1e-5)


def test_fisher_steps_keep_every_valid_step_that_fits_else_spread_evenly():
    """``trpo_fisher_every = 4`` on 64 step slots: 16 slots for the Fisher-vector products.
    With 10 valid steps all of them are there (so the products are the full batch's, exactly);
    with 40, 16 of them, spread over the batch in order."""
    net, dist = CategoricalPolicy((3,), 3), Categorical()
    trpo = TRPO(net, dist, tiny_config(algo="trpo", trpo_fisher_every=4))
    steps = jnp.arange(64, dtype=jnp.float32).reshape(4, 16)
    params = net.init(jax.random.key(3), jnp.zeros(2))
    obs = jax.random.normal(jax.random.key(4), (4, 16, 2))
    for valid in (10, 40):
        mask = jnp.zeros(64).at[jax.random.permutation(jax.random.key(valid), 64)[:valid]].set(1.0)
        mask = mask.reshape(4, 16)
        batch = PolicyBatch(obs, jnp.zeros((4, 16), jnp.int32), steps, steps, mask)
        subset = trpo.fisher_steps(batch)
        assert subset.mask.shape == (16,)
        chosen = np.asarray(subset.log_prob)[np.asarray(subset.mask) > 0]
        kept = np.asarray(steps)[np.asarray(mask) > 0]
        assert len(chosen) == min(valid, 16) and set(chosen) <= set(kept)
        assert np.all(np.diff(chosen) > 0)  # in order, no step twice
        if valid == 10:
            v = jax.random.normal(jax.random.key(5), (ravel_pytree(params)[0].size,))
            full = trpo.fisher_vector_product(params, batch)(v)
            np.testing.assert_allclose(
                trpo.fisher_vector_product(params, subset)(v), full, rtol=1e-5
            )
        else:
            assert chosen[0] == kept[0] and chosen[-1] >= kept[-3]  # spread over the batch


@pytest.mark.parametrize("chunk_steps", [7, 64])
def test_trpo_over_valid_chunks_is_the_padded_update(chunk_steps):
    """The update that visits only the valid steps, in chunks (a chunk size that divides
    nothing, and one larger than the batch), moves the policy as the single padded pass does,
    with the same metrics, on a Gaussian policy and a batch that is 3/4 padding."""
    net, dist = GaussianPolicy((8,), 2), DiagonalGaussian()
    params = net.init(jax.random.key(0), jnp.zeros(3))
    keys = jax.random.split(jax.random.key(1), 4)
    shape = (4, 12)
    obs = jax.random.normal(keys[0], (*shape, 3))
    action = jax.random.normal(keys[1], (*shape, 2))
    mask = (jnp.arange(12) < jnp.array([[2], [5], [1], [4]])).astype(jnp.float32)
    out = net.apply(params, obs)
    batch = PolicyBatch(
        obs, action, dist.log_prob(out, action), jax.random.normal(keys[2], shape) * mask, mask
    )
    results = {}
    for chunks in (None, chunk_steps):
        trpo = TRPO(net, dist, tiny_config(algo="trpo", trpo_chunk_steps=chunks))
        results[chunks] = jax.jit(trpo.update)(params, None, batch, 0)
    (new_padded, _, m_padded), (new_chunked, _, m_chunked) = results.values()
    assert m_padded["step_accepted"] == 1  # the step moved the policy
    np.testing.assert_allclose(
        ravel_pytree(new_chunked)[0], ravel_pytree(new_padded)[0], rtol=1e-4, atol=1e-6
    )
    for name in m_padded:
        np.testing.assert_allclose(m_chunked[name], m_padded[name], rtol=1e-4, atol=1e-6)


def test_minibatches_share_the_valid_steps_evenly_and_use_each_once():
    steps = jnp.arange(np.prod(SHAPE), dtype=jnp.float32).reshape(SHAPE)
    mask = (jax.random.uniform(jax.random.key(5), SHAPE) < 0.3).astype(jnp.float32)
    batch = PolicyBatch(steps[..., None], steps, steps, steps, mask)
    mb = minibatches(jax.random.key(6), batch, 5)
    assert mb.obs.shape == (5, 13, 1)  # 64 steps padded to 65
    counts = np.asarray(mb.mask.sum(axis=1))
    assert counts.max() - counts.min() <= 1 and counts.sum() == mask.sum()
    valid = np.sort(np.asarray(mb.action)[np.asarray(mb.mask) > 0])
    np.testing.assert_array_equal(valid, np.asarray(steps)[np.asarray(mask) > 0])


@pytest.mark.parametrize(
    "algo, baseline, gae_lambda",
    [("ppo", "state", 1.0), ("ppo", "meta", 0.95), ("trpo", "state", 0.95), ("trpo", "meta", 1.0)],
)
def test_train_with_ppo_and_trpo_runs_without_nan(algo, baseline, gae_lambda):
    cfg = tiny_config(
        "grid_world_1d", algo=algo, baseline=baseline, gae_lambda=gae_lambda, num_iterations=2
    )
    result = train(cfg)
    for name, values in result.metrics.items():
        assert np.all(np.isfinite(values)), name
    assert np.all(np.isfinite(result.evaluations["test_return"]))


@pytest.mark.parametrize("max_grad_norm", [0.05, None], ids=["clipped", "unclipped"])
def test_max_grad_norm_clips_the_policy_gradient(max_grad_norm):
    """The step Adam takes sees the policy gradient clipped to max_grad_norm (its first moment
    after one step is (1 - beta1) times that gradient), and the raw norm is the grad_norm
    metric; None leaves it as it is."""
    import optax

    net, dist = bandit(continuous=False)
    cfg = tiny_config(max_grad_norm=max_grad_norm)
    algo = REGISTRY["a2c"](net, dist, cfg)
    params = net.init(jax.random.key(0), jnp.zeros(2))
    batch = bandit_batch(jax.random.key(1), net, dist, params, False)
    batch = batch._replace(advantage=100.0 * batch.advantage)  # a large gradient
    update = jax.jit(algo.update)  # one compile instead of op by op
    _, opt_state, metrics = update(params, algo.init(params), batch, jnp.int32(0))
    raw = float(metrics["grad_norm"])
    assert raw > 0.5
    seen = float(optax.tree.norm(optax.tree.get(opt_state, "mu"))) / 0.1  # 1 - beta1
    expected = raw if max_grad_norm is None else max_grad_norm
    np.testing.assert_allclose(seen, expected, rtol=1e-4)
