"""``multi``: N value networks for N input sequences fixed before training (appendix I).

Training draws its inputs only from the N sequences (``num_fixed_inputs``); the baseline of a
rollout of sequence ``i`` is ``V_{theta_i}``, and each iteration updates the networks of the
sequences it rolled out (Algorithm 2, line 6). The N parameter sets are stacked on a leading
axis and applied with vmap; the trainer draws distinct sequences per iteration, so each
selected network gets exactly one Adam step.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec
from idb_jax.baselines.state import ValueState, value_loss
from idb_jax.networks import ValueNetwork


class MultiValueBaseline(Baseline):
    name = "multi"

    def __init__(self, hidden_sizes: Sequence[int], learning_rate: float, num_networks: int):
        self.net = ValueNetwork(tuple(hidden_sizes))
        self.optimizer = optax.adam(learning_rate)
        self.num_fixed_inputs = num_networks

    def init(self, key: jax.Array, spec: EnvSpec) -> ValueState:
        keys = jax.random.split(key, self.num_fixed_inputs)
        params = jax.vmap(lambda k: self.net.init(k, jnp.zeros((spec.obs_size,))))(keys)
        return ValueState(params, jax.vmap(self.optimizer.init)(params))

    def _selected(self, tree, index):
        return jax.tree.map(lambda x: x[index], tree)

    def values(self, state: ValueState, batch: BaselineBatch) -> jax.Array:
        params = self._selected(state.params, batch.input_index)
        return jax.vmap(self.net.apply)(params, batch.obs)

    def update(self, state: ValueState, batch: BaselineBatch):
        index = batch.input_index
        params = self._selected(state.params, index)
        opt_state = self._selected(state.opt_state, index)

        def one(p, o, obs, returns, mask):
            loss, grads = jax.value_and_grad(value_loss, argnums=1)(self.net, p, obs, returns, mask)
            updates, o = self.optimizer.update(grads, o, p)
            return optax.apply_updates(p, updates), o, loss

        params, opt_state, losses = jax.vmap(one)(
            params, opt_state, batch.obs, batch.returns, batch.mask
        )
        scatter = lambda full, part: full.at[index].set(part)
        return ValueState(
            jax.tree.map(scatter, state.params, params),
            jax.tree.map(scatter, state.opt_state, opt_state),
        ), {"value_loss": jnp.mean(losses)}
