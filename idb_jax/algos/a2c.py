"""A2C (Mnih et al. 2016) in its synchronous form: one policy-gradient step per batch.

Loss: ``-mean_t[log pi(a_t | s_t) * A_t] - beta_i * mean_t[H(pi(. | s_t))]`` over the valid
steps, where ``A_t = G_t - b_t`` with any baseline ``b`` (Lemma 2 / equation 2 of the paper)
and ``beta_i`` decays linearly over the iterations (appendix K). Adam.
"""

from __future__ import annotations

from typing import Any

import jax
import optax

from idb_jax.algos.base import Algorithm, PolicyBatch
from idb_jax.ops import apply_gradients, masked_mean


def make_optimizer(
    learning_rate: float, max_grad_norm: float | None
) -> optax.GradientTransformation:
    adam = optax.adam(learning_rate)
    return (
        adam
        if max_grad_norm is None
        else optax.chain(optax.clip_by_global_norm(max_grad_norm), adam)
    )


class A2C(Algorithm):
    name = "a2c"

    def __init__(self, policy_net: Any, dist: Any, cfg: Any):
        self.policy_net, self.dist = policy_net, dist
        self.optimizer = make_optimizer(cfg.learning_rate, cfg.max_grad_norm)
        self.entropy_weight = optax.linear_schedule(
            cfg.entropy_start, cfg.entropy_end, cfg.entropy_decay_iterations
        )

    def init(self, policy_params: Any) -> optax.OptState:
        return self.optimizer.init(policy_params)

    def loss(self, params: Any, batch: PolicyBatch, beta: jax.Array):
        out = self.policy_net.apply(params, batch.obs)
        log_prob = self.dist.log_prob(out, batch.action)
        entropy = masked_mean(self.dist.entropy(out), batch.mask)
        pg = -masked_mean(log_prob * batch.advantage, batch.mask)
        return pg - beta * entropy, {"policy_loss": pg, "entropy": entropy}

    def update(self, policy_params, algo_state, batch: PolicyBatch, iteration):
        beta = self.entropy_weight(iteration)
        grads, metrics = jax.grad(self.loss, has_aux=True)(policy_params, batch, beta)
        policy_params, algo_state = apply_gradients(
            self.optimizer, policy_params, algo_state, grads
        )
        metrics = {**metrics, "entropy_weight": beta, "grad_norm": optax.tree.norm(grads)}
        return policy_params, algo_state, metrics
