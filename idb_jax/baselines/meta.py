"""``meta``: the MAML meta value network of Algorithm 1; ``meta_head``: ours, Algorithm 1 plus a
per-step bias that the inner loop fits exactly (not the paper's method).

Algorithm 1, per input sequence and its ``k`` rollouts (vmapped over the sequences): line 5
adapts the meta parameters on the first k/2 rollouts with ``inner_steps`` plain SGD steps;
line 6 gives the other half its baseline from them; lines 7-8 swap the halves; line 10 is the
MAML gradient through the inner loop (second order, or ``first_order``), applied with Adam. A
rollout's baseline comes from parameters adapted on the other half only, so Theorem 1 holds.
The inner loss is a mean (the paper's is a sum), at an inner rate of 1e-2 (the paper's 1e-4;
``TrainConfig.inner_learning_rate`` says why). ``meta_head`` adds a per-step output bias that
the inner loop solves in closed form, so that it works much like ``group`` on top of a state
network (``group_residual`` is that control without meta-learning). The derivation, and why
the head helps: docs/DESIGN.md, "idb_jax/baselines/meta.py".
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec, regression_error
from idb_jax.baselines.state import TimedInputs, ValueState
from idb_jax.networks import ValueNetwork
from idb_jax.ops import apply_gradients, masked_mean


class MetaBaseline(TimedInputs, Baseline):
    name = "meta"
    step_head = False  # meta_head's per-step bias, fit exactly in the inner loop

    def __init__(
        self,
        *,
        hidden_sizes: Sequence[int],
        meta_learning_rate: float,
        inner_learning_rate: float,
        inner_steps: int,
        first_order: bool = False,
        inner_sample_steps: int | None = None,
        inner_max_grad_norm: float | None = None,
        value_time_frequencies: int = 0,
        value_huber_delta: float | None = None,
        meta_head_strength: float = 0.1,
    ):
        self.net = ValueNetwork(tuple(hidden_sizes))
        self.optimizer = optax.adam(meta_learning_rate)
        self.inner_learning_rate = inner_learning_rate
        self.inner_steps = inner_steps
        self.first_order = first_order
        self.inner_sample_steps = inner_sample_steps
        self.inner_max_grad_norm = inner_max_grad_norm
        self.time_frequencies = value_time_frequencies
        self.huber_delta = value_huber_delta
        self.head_strength = meta_head_strength

    def init(self, key: jax.Array, spec: EnvSpec) -> ValueState:
        params = {"net": self.net.init(key, jnp.zeros((self.input_size(spec),)))}
        if self.step_head:
            params["prior"] = jnp.zeros(spec.episode_length)
            params["log_strength"] = jnp.log(jnp.float32(self.head_strength))
        return ValueState(params, self.optimizer.init(params))

    def unadapted(self, params, obs: jax.Array) -> jax.Array:
        """The meta value network before any adaptation, ``obs [..., T, D] -> [..., T]``."""
        v = self.net.apply(params["net"], self.inputs(obs))
        return v + params["prior"] if self.step_head else v

    # --- the inner loop -----------------------------------------------------------------------
    def inner_loss(self, net_params, inputs, targets, mask):
        """``L_T[V]`` of Algorithm 1, as a mean over the group's (sampled) valid steps."""
        error = regression_error(self.net.apply(net_params, inputs), targets, self.huber_delta)
        return masked_mean(error, mask)

    def adapt(self, net_params, inputs, targets, mask):
        """``inner_steps`` SGD steps on one group of rollouts (Algorithm 1, lines 5 and 7)."""

        def sgd(p, _):
            grads = jax.grad(self.inner_loss)(p, inputs, targets, mask)
            if self.inner_max_grad_norm is not None:
                norm = optax.tree.norm(grads)
                scale = jnp.minimum(1.0, self.inner_max_grad_norm / (norm + 1e-12))
                grads = jax.tree.map(lambda g: g * scale, grads)
            if self.first_order:
                grads = jax.lax.stop_gradient(grads)
            return jax.tree.map(lambda w, g: w - self.inner_learning_rate * g, p, grads), None

        adapted, _ = jax.lax.scan(sgd, net_params, None, length=self.inner_steps)
        return adapted

    def _inner_sample(self, key, inputs, targets, mask):
        """What the inner SGD fits: every step, or ``inner_sample_steps`` random valid steps
        of each rollout (gathered, so the inner loop's cost shrinks with the sample)."""
        steps = self.inner_sample_steps
        if steps is None or steps >= mask.shape[-1]:
            return inputs, targets, mask
        scores = jax.random.uniform(key, mask.shape) + mask  # valid steps rank first
        _, index = jax.lax.top_k(scores, steps)  # [k, steps]
        take = lambda x: jnp.take_along_axis(x, index.reshape(index.shape + (1,) * (x.ndim - 2)), 1)
        return take(inputs), take(targets), take(mask)

    def _adapted_values(self, params, fit, apply, key):
        """Adapt on the rollouts ``fit`` (inputs, returns, mask of one group) and give the
        values of the rollouts ``apply`` (their inputs)."""
        inputs, returns, mask = fit
        prior = params["prior"] if self.step_head else 0.0
        sample = self._inner_sample(key, inputs, returns - prior, mask)
        adapted = self.adapt(params["net"], *sample)
        v = self.net.apply(adapted, apply)
        if not self.step_head:
            return v
        resid = (returns - prior - self.net.apply(adapted, inputs)) * mask
        strength = jnp.exp(params["log_strength"])
        head = prior + jnp.sum(resid, axis=0) / (jnp.sum(mask, axis=0) + strength)
        return v + head

    def _per_input(self, params, obs, returns, mask, key):
        """Baselines ``[k, T]`` and the meta loss of one input sequence's k rollouts."""
        half = obs.shape[0] // 2
        inputs = self.inputs(obs)
        groups = [slice(0, half), slice(half, None)]
        values, loss = [], 0.0
        for fit, apply in ((groups[0], groups[1]), (groups[1], groups[0])):
            v = self._adapted_values(
                params, (inputs[fit], returns[fit], mask[fit]), inputs[apply], key
            )
            values.append(v)
            loss = loss + masked_mean(
                regression_error(v, returns[apply], self.huber_delta), mask[apply]
            )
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

    def fit(self, state: ValueState, batch: BaselineBatch):
        # The values are the meta loss's own adapted values, at the parameters before the step.
        (loss, values), grads = jax.value_and_grad(self._meta_loss, has_aux=True)(
            state.params, batch
        )
        params, opt_state = apply_gradients(self.optimizer, state.params, state.opt_state, grads)
        pre = masked_mean(
            (self.unadapted(state.params, batch.obs) - batch.returns) ** 2, batch.mask
        )
        metrics = {"value_loss": loss, "meta_value_loss_unadapted": pre}
        return values, ValueState(params, opt_state), metrics


class MetaHeadBaseline(MetaBaseline):
    """``meta`` with the per-step head (``step_head``), as described above."""

    name = "meta_head"
    step_head = True
