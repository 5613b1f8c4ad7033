"""``meta``: the MAML meta value network of Algorithm 1.

For each input sequence ``z`` and its ``k`` rollouts (vmapped over the ``n`` sequences):

* line 5: adapt the meta parameters on the first k/2 rollouts with ``inner_steps`` plain
  SGD steps, ``theta_1 = theta - alpha * grad L_{1:k/2}[V_theta]``;
* line 6: the baseline of rollouts k/2..k is ``V_{theta_1}``;
* lines 7-8: the same with the halves swapped, giving the baseline of the first half;
* line 10: ``theta <- theta - beta * grad(L_{k/2:k}[V_{theta_1}] + L_{1:k/2}[V_{theta_2}])``,
  the MAML gradient through the inner loop (full second order, or first order with
  ``first_order=True``), applied with Adam at the meta learning rate.

A rollout's baseline comes from parameters adapted on the *other* half only, so it never sees
that rollout's rewards or actions (Theorem 1 holds). The inner loss ``L_T[V]`` is the mean
squared error against the return-to-go over the valid steps; with ``inner_sample_steps`` it
uses that many randomly chosen steps per rollout instead of all of them (the outer loss and the
baseline values always use every step). The paper writes ``L_T`` as a sum and adapts at 1e-4;
we use the mean, whose step size does not depend on how many steps a rollout has, and a
default inner learning rate of 1e-2 (see ``TrainConfig.inner_learning_rate`` for why).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec, masked_mean
from idb_jax.baselines.state import ValueState, value_loss
from idb_jax.networks import ValueNetwork


class MetaBaseline(Baseline):
    name = "meta"

    def __init__(
        self,
        hidden_sizes: Sequence[int],
        meta_learning_rate: float,
        inner_learning_rate: float,
        inner_steps: int,
        first_order: bool = False,
        inner_sample_steps: int | None = None,
        inner_max_grad_norm: float | None = None,
    ):
        self.net = ValueNetwork(tuple(hidden_sizes))
        self.optimizer = optax.adam(meta_learning_rate)
        self.inner_learning_rate = inner_learning_rate
        self.inner_steps = inner_steps
        self.first_order = first_order
        self.inner_sample_steps = inner_sample_steps
        self.inner_max_grad_norm = inner_max_grad_norm

    def init(self, key: jax.Array, spec: EnvSpec) -> ValueState:
        params = self.net.init(key, jnp.zeros((spec.obs_size,)))
        return ValueState(params, self.optimizer.init(params))

    # --- the inner loop -----------------------------------------------------------------------
    def inner_loss(self, params, obs, returns, mask):
        """``L_T[V]`` of Algorithm 1, as a mean over the group's (sampled) valid steps."""
        sq = (self.net.apply(params, obs) - returns) ** 2
        return jnp.sum(sq * mask) / jnp.maximum(jnp.sum(mask), 1.0)

    def adapt(self, params, obs, returns, mask):
        """``inner_steps`` SGD steps on one group of rollouts (Algorithm 1, lines 5 and 7)."""

        def sgd(p, _):
            grads = jax.grad(self.inner_loss)(p, obs, returns, mask)
            if self.inner_max_grad_norm is not None:
                norm = optax.tree.norm(grads)
                scale = jnp.minimum(1.0, self.inner_max_grad_norm / (norm + 1e-12))
                grads = jax.tree.map(lambda g: g * scale, grads)
            if self.first_order:
                grads = jax.lax.stop_gradient(grads)
            return jax.tree.map(lambda w, g: w - self.inner_learning_rate * g, p, grads), None

        adapted, _ = jax.lax.scan(sgd, params, None, length=self.inner_steps)
        return adapted

    def _inner_sample(self, key, obs, returns, mask):
        """What the inner loss fits: every step, or ``inner_sample_steps`` random valid steps
        of each rollout (gathered, so the inner loop's cost shrinks with the sample)."""
        steps = self.inner_sample_steps
        if steps is None or steps >= mask.shape[-1]:
            return obs, returns, mask
        scores = jax.random.uniform(key, mask.shape) + mask  # valid steps rank first
        _, index = jax.lax.top_k(scores, steps)  # [k, steps]
        take = lambda x: jnp.take_along_axis(x, index.reshape(index.shape + (1,) * (x.ndim - 2)), 1)
        return take(obs), take(returns), take(mask)

    def _per_input(self, params, obs, returns, mask, key):
        """Baselines ``[k, T]`` and the meta loss of one input sequence's k rollouts."""
        half = obs.shape[0] // 2
        fit_obs, fit_returns, fit_mask = self._inner_sample(key, obs, returns, mask)
        groups = [slice(0, half), slice(half, None)]
        values, loss = [], 0.0
        for fit, apply in ((groups[0], groups[1]), (groups[1], groups[0])):
            adapted = self.adapt(params, fit_obs[fit], fit_returns[fit], fit_mask[fit])
            v = self.net.apply(adapted, obs[apply])
            values.append(v)
            loss = loss + masked_mean((v - returns[apply]) ** 2, mask[apply])
        # values[0] is for the second half (adapted on the first), values[1] for the first
        return jnp.concatenate([values[1], values[0]], axis=0), loss / 2

    def _meta_loss(self, params, batch: BaselineBatch):
        keys = jax.random.split(batch.key, batch.obs.shape[0])
        per_input = jax.vmap(self._per_input, in_axes=(None, 0, 0, 0, 0))
        values, losses = per_input(params, batch.obs, batch.returns, batch.mask, keys)
        return jnp.mean(losses), values

    # --- the interface ------------------------------------------------------------------------
    def values(self, state: ValueState, batch: BaselineBatch) -> jax.Array:
        return self._meta_loss(state.params, batch)[1]

    def values_and_update(self, state: ValueState, batch: BaselineBatch):
        (loss, values), grads = jax.value_and_grad(self._meta_loss, has_aux=True)(
            state.params, batch
        )
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params)
        pre = value_loss(self.net, state.params, batch.obs, batch.returns, batch.mask)
        new = ValueState(optax.apply_updates(state.params, updates), opt_state)
        metrics = {"value_loss": loss, "meta_value_loss_unadapted": pre}
        return jax.lax.stop_gradient(values), new, metrics

    def update(self, state: ValueState, batch: BaselineBatch):
        _, state, metrics = self.values_and_update(state, batch)
        return state, metrics
