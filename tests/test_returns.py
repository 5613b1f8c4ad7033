import jax.numpy as jnp
import numpy as np
import pytest

from idb_jax.returns import discounted_returns, gae
from tests.reference import returns as ref


@pytest.mark.parametrize("end", [7, 4, 1])
def test_discounted_returns_match_reference_with_early_end(end):
    rng = np.random.default_rng(end)
    rewards = rng.normal(size=7)
    mask = (np.arange(7) < end).astype(np.float64)
    got = discounted_returns(jnp.asarray(rewards * mask), jnp.asarray(mask), 0.9)
    np.testing.assert_allclose(
        got, ref.discounted_returns(list(rewards), list(mask), 0.9), rtol=1e-5
    )
    assert np.all(np.asarray(got)[end:] == 0)


@pytest.mark.parametrize("lam", [0.0, 0.95, 1.0])
def test_gae_matches_reference_and_lambda_one_is_returns_minus_values(lam):
    rng = np.random.default_rng(1)
    rewards, values = rng.normal(size=9), rng.normal(size=9)
    mask = (np.arange(9) < 6).astype(np.float64)
    got = gae(jnp.asarray(rewards * mask), jnp.asarray(values), jnp.asarray(mask), 0.99, lam)
    want = ref.gae(list(rewards * mask), list(values), list(mask), 0.99, lam)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    if lam == 1.0:
        g = discounted_returns(jnp.asarray(rewards * mask), jnp.asarray(mask), 0.99)
        np.testing.assert_allclose(got, (g - values) * mask, rtol=1e-5, atol=1e-5)
