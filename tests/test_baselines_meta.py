"""The meta baselines: a rollout's baseline never uses that rollout's own returns or later
observations, and adaptation fits each input's offset (meta) and profile over the steps
(meta_head's per-step head).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from idb_jax.baselines import BaselineBatch, EnvSpec
from idb_jax.baselines.meta import MetaBaseline, MetaHeadBaseline
from tests.baselines_helpers import assert_same, both_values, compiled_init, random_batch

# The meta baselines of sections 3-4: hidden sizes, meta and inner learning rates, inner steps.
META = dict(hidden_sizes=(16, 8), meta_learning_rate=1e-2, inner_learning_rate=0.05, inner_steps=5)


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
