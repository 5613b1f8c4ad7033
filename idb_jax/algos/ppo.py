"""PPO with the clipped surrogate (Schulman et al. 2017, equation 7), the paper's PPO appendix.

Loss per minibatch: ``-mean_t[min(r_t A_t, clip(r_t, 1 - eps, 1 + eps) A_t)] - beta_i *
mean_t[H(pi(. | s_t))]`` over its valid steps, with ``r_t = pi_theta(a_t | s_t) / pi_old(a_t |
s_t)``, any baseline in ``A_t = G_t - b_t``, and ``beta_i`` the A2C entropy schedule. Several
epochs over shuffled minibatches of the batch's steps, Adam with gradient clipping; the Adam
state carries over from one batch to the next.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from idb_jax.algos.a2c import A2C
from idb_jax.algos.base import PolicyBatch
from idb_jax.ops import apply_gradients, masked_mean


def minibatches(key: jax.Array, batch: PolicyBatch, num: int) -> PolicyBatch:
    """The batch's steps as ``num`` minibatches, ``[num, size, ...]``.

    The valid steps in a random order are dealt round-robin, so every minibatch holds the same
    number of them (within one) however many steps early terminations masked out; masked steps
    and the padding up to ``num * size`` fill the rest with zero weight.
    """
    lead = batch.mask.ndim
    steps = batch.mask.size
    size = -(-steps // num)

    def flatten(x):
        x = x.reshape(steps, *x.shape[lead:])
        return jnp.pad(x, [(0, num * size - steps)] + [(0, 0)] * (x.ndim - 1))

    flat = jax.tree.map(flatten, batch)
    # Valid steps draw keys in [-1, 0), the others in [0, 1): sorting puts the valid ones first.
    order = jnp.argsort(jax.random.uniform(key, flat.mask.shape) - flat.mask.astype(jnp.float32))
    index = order.reshape(size, num).T
    return jax.tree.map(lambda x: x[index], flat)


class PPO(A2C):
    """A2C's optimizer and entropy schedule, PPO's clipped loss and epochs of minibatches."""

    name = "ppo"

    def __init__(self, policy_net: Any, dist: Any, cfg: Any):
        super().__init__(policy_net, dist, cfg)
        self.clip = cfg.ppo_clip
        self.epochs, self.num_minibatches = cfg.ppo_epochs, cfg.ppo_minibatches
        # The shuffle depends on (seed, iteration) only, never on the data, so it adds no bias
        # and keeps runs reproducible without a key in the algorithm interface.
        self.seed = cfg.seed

    def loss(self, params: Any, batch: PolicyBatch, beta: jax.Array):
        out = self.policy_net.apply(params, batch.obs)
        log_ratio = self.dist.log_prob(out, batch.action) - batch.log_prob
        ratio = jnp.exp(log_ratio)
        clipped = jnp.clip(ratio, 1.0 - self.clip, 1.0 + self.clip)
        pg = -masked_mean(
            jnp.minimum(ratio * batch.advantage, clipped * batch.advantage), batch.mask
        )
        entropy = masked_mean(self.dist.entropy(out), batch.mask)
        metrics = {
            "policy_loss": pg,
            "entropy": entropy,
            # the k3 estimator of KL(pi_old || pi_theta): unbiased and never negative
            "approx_kl": masked_mean(ratio - 1.0 - log_ratio, batch.mask),
            "clip_fraction": masked_mean(jnp.abs(ratio - 1.0) > self.clip, batch.mask),
        }
        return pg - beta * entropy, metrics

    def update(self, policy_params, algo_state, batch: PolicyBatch, iteration):
        beta = self.entropy_weight(iteration)

        def minibatch_step(carry, minibatch):
            params, opt_state = carry
            grads, metrics = jax.grad(self.loss, has_aux=True)(params, minibatch, beta)
            new = apply_gradients(self.optimizer, params, opt_state, grads)
            # An all-masked minibatch has a zero gradient, on which Adam's momentum would still
            # move the parameters.
            has_steps = jnp.sum(minibatch.mask) > 0
            carry = jax.tree.map(lambda a, b: jnp.where(has_steps, a, b), new, carry)
            return carry, {**metrics, "grad_norm": optax.tree.norm(grads)}

        def epoch(carry, key):
            return jax.lax.scan(
                minibatch_step, carry, minibatches(key, batch, self.num_minibatches)
            )

        key = jax.random.fold_in(jax.random.key(self.seed), iteration)
        (policy_params, algo_state), metrics = jax.lax.scan(
            epoch, (policy_params, algo_state), jax.random.split(key, self.epochs)
        )
        metrics = {**jax.tree.map(jnp.mean, metrics), "entropy_weight": beta}
        return policy_params, algo_state, metrics
