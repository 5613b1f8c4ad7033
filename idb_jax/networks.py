"""Policy and value networks (flax.linen); their parameters are plain pytrees.

Appendix K: 2 hidden layers of 64 and 32 units with ReLU for the discrete environments, 128
and 64 for the MuJoCo ones. A policy network outputs the parameters of its action
distribution; the distribution's maths lives in ``Categorical`` and ``DiagonalGaussian``,
which algorithms use without knowing which one they got.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    hidden_sizes: Sequence[int]
    out_size: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size)(x))
        init = nn.initializers.variance_scaling(self.out_scale**2, "fan_in", "truncated_normal")
        return nn.Dense(self.out_size, kernel_init=init)(x)


class ValueNetwork(nn.Module):
    """V(observation) -> scalar; also the meta value network and each of the N multi-values."""

    hidden_sizes: Sequence[int] = (64, 32)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden_sizes, 1)(obs)[..., 0]


class CategoricalPolicy(nn.Module):
    hidden_sizes: Sequence[int]
    num_actions: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        # A small last layer starts the policy near uniform, whatever the observation scale.
        return MLP(self.hidden_sizes, self.num_actions, out_scale=0.01)(obs)


class PensievePolicy(nn.Module):
    """Pensieve's actor network (Mao et al., SIGCOMM 2017) on ``abr``'s observation layout.

    1-D convolutions (``filters`` of width ``kernel``, ReLU) over the throughput history, the
    download-time history and the next chunk's sizes, a dense layer of ``hidden`` units on each
    of the three scalars (buffer, chunks left, last bitrate), one more on all of them, then the
    logits. Pensieve reads its 8-chunk histories this way, where an MLP sees 8 unrelated
    numbers; ``policy_network="pensieve"`` picks it (docs/CONFIG.md).
    """

    num_actions: int
    history_len: int = 8
    filters: int = 128
    kernel: int = 4
    hidden: int = 128

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        h = self.history_len
        series = (obs[..., :h], obs[..., h : 2 * h], obs[..., 2 * h + 3 :])
        scalars = obs[..., 2 * h : 2 * h + 3]

        def conv(x: jax.Array) -> jax.Array:  # [..., L] -> [..., (L - kernel + 1) * filters]
            y = nn.relu(nn.Conv(self.filters, (self.kernel,), padding="VALID")(x[..., None]))
            return y.reshape(*y.shape[:-2], -1)

        parts = [conv(x) for x in series]
        parts += [nn.relu(nn.Dense(self.hidden)(scalars[..., i : i + 1])) for i in range(3)]
        x = nn.relu(nn.Dense(self.hidden)(jnp.concatenate(parts, axis=-1)))
        init = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")
        return nn.Dense(self.num_actions, kernel_init=init)(x)  # small: starts near uniform


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian with a state-independent log standard deviation (as in TRPO)."""

    hidden_sizes: Sequence[int]
    action_size: int
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        mean = MLP(self.hidden_sizes, self.action_size, out_scale=0.01)(obs)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.init_log_std), (self.action_size,)
        )
        return jnp.concatenate([mean, jnp.broadcast_to(log_std, mean.shape)], axis=-1)


class Categorical(NamedTuple):
    """Distribution maths on logits ``f32[..., num_actions]``."""

    def sample(self, key: jax.Array, logits: jax.Array) -> jax.Array:
        return jax.random.categorical(key, logits).astype(jnp.int32)

    def mode(self, logits: jax.Array) -> jax.Array:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)

    def log_prob(self, logits: jax.Array, action: jax.Array) -> jax.Array:
        logp = jax.nn.log_softmax(logits)
        return jnp.take_along_axis(logp, action[..., None].astype(jnp.int32), axis=-1)[..., 0]

    def entropy(self, logits: jax.Array) -> jax.Array:
        logp = jax.nn.log_softmax(logits)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)

    def kl(self, logits_p: jax.Array, logits_q: jax.Array) -> jax.Array:
        """KL(p || q)."""
        logp, logq = jax.nn.log_softmax(logits_p), jax.nn.log_softmax(logits_q)
        return jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)


class DiagonalGaussian(NamedTuple):
    """Distribution maths on ``concat(mean, log_std)``, ``f32[..., 2 * action_size]``."""

    def _split(self, out: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, log_std

    def sample(self, key: jax.Array, out: jax.Array) -> jax.Array:
        mean, log_std = self._split(out)
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)

    def mode(self, out: jax.Array) -> jax.Array:
        return self._split(out)[0]

    def log_prob(self, out: jax.Array, action: jax.Array) -> jax.Array:
        mean, log_std = self._split(out)
        z = (action - mean) * jnp.exp(-log_std)
        return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)

    def entropy(self, out: jax.Array) -> jax.Array:
        _, log_std = self._split(out)
        return jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e), axis=-1)

    def kl(self, out_p: jax.Array, out_q: jax.Array) -> jax.Array:
        mp, lp = self._split(out_p)
        mq, lq = self._split(out_q)
        return jnp.sum(
            lq - lp + (jnp.exp(2 * lp) + (mp - mq) ** 2) / (2 * jnp.exp(2 * lq)) - 0.5, axis=-1
        )


def make_policy_network(
    env: Any, env_params: Any, hidden_sizes: Sequence[int], network: str = "mlp"
):
    """The policy network and its distribution for an environment's action space (the
    trainer turns them into a rollout policy, ``Trainer.policy``): an MLP of
    ``hidden_sizes``, or with ``network="pensieve"`` (``abr`` only) ``PensievePolicy``."""
    if network == "pensieve":
        if env.name != "abr":
            raise ValueError(f"policy_network='pensieve' reads abr's observation, not {env.name}'s")
        # abr's observation: two histories, three scalars, one size per bitrate
        actions = env.num_actions(env_params)
        history, odd = divmod(env.observation_size(env_params) - 3 - actions, 2)
        assert history >= 1 and not odd, "abr's observation layout changed"
        return PensievePolicy(actions, history), Categorical()
    if env.discrete:
        return CategoricalPolicy(tuple(hidden_sizes), env.num_actions(env_params)), Categorical()
    return GaussianPolicy(tuple(hidden_sizes), env.action_size(env_params)), DiagonalGaussian()
