"""The 1D grid world of appendix A, with its closed-form value function and variances.

``s_{t+1} = s_t + a_t + z_t``, ``r_t = a_t + z_t``, with actions and inputs in {-1, +1}; the
closed forms are for the appendix's policy ``pi(a=+1) = sigmoid(theta)`` at a finite horizon
(``pg_variance`` derives them). The observation and the closed forms' assumptions:
docs/ENVS.md, ``grid_world_1d``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.base import InputDrivenEnv


@struct.dataclass
class Inputs:
    z: jax.Array  # f32[horizon], each -1 or +1

    @classmethod
    def create(cls, z: Any) -> Inputs:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 1 or z.shape[0] < 1:
            raise ValueError(f"Inputs: z must be a non-empty 1-D array, got shape {z.shape}")
        if not np.all(np.isin(z, (-1.0, 1.0))):
            i = int(np.flatnonzero(~np.isin(z, (-1.0, 1.0)))[0])
            raise ValueError(f"Inputs: z[{i}] = {z[i]}; each input must be -1 or +1")
        return cls(jnp.asarray(z, jnp.float32))


@struct.dataclass
class GridWorldParams:
    horizon: int = struct.field(pytree_node=False, default=100)


@struct.dataclass
class GridWorldState:
    inputs: Inputs
    position: jax.Array  # f32
    t: jax.Array  # i32
    done: jax.Array  # bool


class GridWorld1D(InputDrivenEnv):
    """``grid_world_1d``; docs/ENVS.md has its dynamics."""

    discrete = True
    name = "grid_world_1d"
    reward_description = "total reward = final position on the line (higher is better)"

    def make_params(self, horizon: int = 100) -> GridWorldParams:
        if not isinstance(horizon, int | np.integer) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        return GridWorldParams(horizon=int(horizon))

    def sample_inputs(self, key: jax.Array, params: GridWorldParams) -> Inputs:
        return Inputs(jnp.where(jax.random.bernoulli(key, 0.5, (params.horizon,)), 1.0, -1.0))

    def validate_inputs(self, inputs: Inputs, params: GridWorldParams) -> None:
        Inputs.create(np.asarray(inputs.z))
        if inputs.z.shape[0] != params.horizon:
            raise ValueError(
                f"Inputs hold {inputs.z.shape[0]} steps but params.horizon is {params.horizon}"
            )

    def reset(self, key, params: GridWorldParams, inputs: Inputs):
        state = GridWorldState(inputs, jnp.float32(0.0), jnp.int32(0), jnp.bool_(False))
        return self._observation(state, params), state

    def step(self, key, state: GridWorldState, action, params: GridWorldParams):
        live = ~state.done
        move = 2.0 * action.astype(jnp.float32) - 1.0
        reward = jnp.where(live, move + state.inputs.z[state.t], 0.0)
        t = jnp.where(live, state.t + 1, state.t)
        done = state.done | (t >= params.horizon)
        new = GridWorldState(
            state.inputs, state.position + reward, jnp.minimum(t, params.horizon - 1), done
        )
        obs = self._observation(new, params)
        return obs, new, reward, done, {"position": new.position}

    def _observation(self, state: GridWorldState, params: GridWorldParams) -> jax.Array:
        left = jnp.where(state.done, 0.0, (params.horizon - state.t) / params.horizon)
        return jnp.stack([state.position, left]).astype(jnp.float32)

    def observation_size(self, params) -> int:
        return 2

    def num_actions(self, params) -> int:
        return 2

    def episode_length(self, params: GridWorldParams) -> int:
        return params.horizon

    def input_features(self, inputs: Inputs, params) -> jax.Array:
        return inputs.z[:, None]


# --- closed forms (appendix A), for tests and benchmarks ---------------------------------------
def expected_move(theta: float) -> float:
    """E[a] under pi(a=+1) = sigmoid(theta)."""
    return float(2.0 / (1.0 + np.exp(-theta)) - 1.0)


def value_function(t: int, horizon: int, gamma: float, theta: float = 0.0) -> float:
    """V(s_t) = E[sum_{l >= 0} gamma^l r_{t+l}]: the same for every position (E[z] = 0)."""
    steps = np.arange(horizon - t)
    return float(np.sum(gamma**steps) * expected_move(theta))


def input_dependent_baseline(z: np.ndarray, gamma: float, theta: float = 0.0) -> np.ndarray:
    """b(s_t, z_{t:}) = E[sum_l gamma^l r_{t+l} | z] for every t, given the whole sequence z."""
    z = np.asarray(z, dtype=np.float64)
    out, acc = np.zeros_like(z), 0.0
    for t in range(len(z) - 1, -1, -1):
        acc = expected_move(theta) + z[t] + gamma * acc
        out[t] = acc
    return out


def pg_variance(horizon: int, gamma: float, discount: str = "return") -> dict[str, float]:
    """Variance of the one-episode policy-gradient estimate at theta = 0, z uniform on {-1,+1}.

    The estimate is ``g = sum_t (a_t / 2) (G_t - b_t)``. With ``discount="return"`` (what
    ``idb_jax`` computes) ``G_t = sum_{t' >= t} gamma^(t'-t) r_t'``; with ``discount="paper"``
    (appendix A) ``G_t = sum_{t' >= t} gamma^t' r_t'``. Expanding ``g`` into products of
    independent zero-mean signs, only squared terms survive:

    * input-dependent baseline: ``g = sum_t 1/2 + sum_{t < t'} w(t, t') a_t a_t' / 2``, so
      ``V_input = 1/4 sum_{t < t'} w(t, t')^2``;
    * state baseline (here V = 0): the extra term ``sum_{t <= t'} w(t, t') a_t z_t' / 2`` is
      uncorrelated with the rest, so ``V_state - V_input = 1/4 sum_{t <= t'} w(t, t')^2``,

    with ``w(t, t') = gamma^(t'-t)`` or ``gamma^t'``. As ``horizon -> inf`` with
    ``discount="paper"`` the difference tends to ``1 / (4 (1 - gamma^2)^2)``.
    """
    if discount not in ("return", "paper"):
        raise ValueError(f"discount must be 'return' or 'paper', got {discount!r}")
    t = np.arange(horizon)
    tt, tp = np.meshgrid(t, t, indexing="ij")
    w = gamma ** (tp - tt) if discount == "return" else gamma**tp + 0.0 * tt
    w2 = np.where(tp >= tt, w, 0.0) ** 2
    diff = 0.25 * float(np.sum(w2))
    v_input = 0.25 * float(np.sum(np.where(tp > tt, w2, 0.0)))
    return {"state": v_input + diff, "input": v_input, "difference": diff}
