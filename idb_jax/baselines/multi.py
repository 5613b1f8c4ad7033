"""``multi``: N value networks for N input sequences fixed before training (appendix I).

Training draws its inputs only from those N sequences, the input pool
(``TrainState.input_pool``, N = ``num_value_networks``); the baseline of a rollout of sequence
``i`` is ``V_{theta_i}``, and each iteration updates the networks of the sequences it rolled
out (Algorithm 2, line 6). The N parameter sets are stacked on a leading axis and applied with
vmap; the trainer draws distinct sequences per iteration, so each selected network gets exactly
one update (``epochs`` Adam steps).

For a fixed input sequence the return-to-go is mostly a function of the step (a burst of large
jobs at step 300 lowers every return before it), with jumps a network of the observation alone
cannot place: with ``time_frequencies > 0`` each network also reads the step features of
``features.time_features``.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax

from idb_jax.baselines.base import Baseline, BaselineBatch, EnvSpec
from idb_jax.baselines.state import TimedInputs, ValueState, fit_steps, value_loss
from idb_jax.networks import ValueNetwork


class MultiValueBaseline(TimedInputs, Baseline):
    name = "multi"

    def __init__(
        self,
        *,
        hidden_sizes: Sequence[int],
        value_learning_rate: float,
        num_value_networks: int,
        value_time_frequencies: int = 0,
        value_epochs: int = 1,
        value_huber_delta: float | None = None,
    ):
        self.net = ValueNetwork(tuple(hidden_sizes))
        self.optimizer = optax.adam(value_learning_rate)
        self.num_value_networks = num_value_networks
        self.time_frequencies = value_time_frequencies
        self.epochs = value_epochs
        self.huber_delta = value_huber_delta

    def init(self, key: jax.Array, spec: EnvSpec) -> ValueState:
        keys = jax.random.split(key, self.num_value_networks)
        x = jnp.zeros((self.input_size(spec),))
        params = jax.vmap(lambda k: self.net.init(k, x))(keys)
        return ValueState(params, jax.vmap(self.optimizer.init)(params))

    def _selected(self, tree, index):
        return jax.tree.map(lambda x: x[index], tree)

    def apply(self, params, obs: jax.Array) -> jax.Array:
        """Network ``params`` (one parameter set) on ``obs [..., T, D]`` -> ``[..., T]``."""
        return self.net.apply(params, self.inputs(obs))

    def values(self, state: ValueState, batch: BaselineBatch) -> jax.Array:
        params = self._selected(state.params, batch.input_index)
        return jax.vmap(self.apply)(params, batch.obs)

    def fit(self, state: ValueState, batch: BaselineBatch):
        values = self.values(state, batch)
        index = batch.input_index
        params = self._selected(state.params, index)
        opt_state = self._selected(state.opt_state, index)

        def one(p, o, obs, returns, mask):
            inputs = self.inputs(obs)
            loss_fn = lambda q: value_loss(self.net, q, inputs, returns, mask, self.huber_delta)
            return fit_steps(loss_fn, self.optimizer, p, o, self.epochs)

        params, opt_state, losses = jax.vmap(one)(
            params, opt_state, batch.obs, batch.returns, batch.mask
        )
        scatter = lambda full, part: full.at[index].set(part)
        new = ValueState(
            jax.tree.map(scatter, state.params, params),
            jax.tree.map(scatter, state.opt_state, opt_state),
        )
        return values, new, {"value_loss": jnp.mean(losses)}
