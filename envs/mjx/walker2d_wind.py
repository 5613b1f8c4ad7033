"""Walker2d in random wind (paper section 6.1 and appendix K), simulated with MuJoCo.

The input is the wind's path, a clipped random walk; decision ``t`` pushes the torso along x
with a force of ``wind[t]`` N. ``walker2d_wind`` observes the coming force (the MDP case),
``walker2d_wind_pomdp`` does not. The reward is the standard Walker2d one, and a fall ends the
episode. Model, input process, observation, reward, termination and reset: docs/ENVS.md.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.mjx import physics


@struct.dataclass
class Inputs:
    """One wind path: ``wind[t]`` (in units of ``wind_force_scale`` newtons) at decision t."""

    wind: jax.Array  # f32[episode_length]

    @classmethod
    def create(cls, wind: Any) -> Inputs:
        wind = np.asarray(wind, dtype=np.float64)
        _check_wind(wind)
        return cls(jnp.asarray(wind, jnp.float32))


def _check_wind(wind: np.ndarray) -> None:
    if wind.ndim != 1 or wind.shape[0] < 1:
        raise ValueError(f"Inputs: wind must be a non-empty 1-D array, got shape {wind.shape}")
    if not np.all(np.isfinite(wind)):
        i = int(np.flatnonzero(~np.isfinite(wind))[0])
        raise ValueError(f"Inputs: wind[{i}] is {wind[i]}; values must be finite")


@struct.dataclass
class Walker2dWindParams:
    forward_reward_weight: jax.Array
    ctrl_cost_weight: jax.Array
    healthy_reward: jax.Array
    healthy_z_range: jax.Array  # f32[2]: torso height bounds (m), exclusive
    healthy_angle_range: jax.Array  # f32[2]: torso angle bounds (rad), exclusive
    reset_noise_scale: jax.Array
    wind_init_bound: jax.Array  # wind[0] ~ U[-wind_init_bound, wind_init_bound]
    wind_step_std: jax.Array  # std of the N(0, std) step between decisions
    wind_bound: jax.Array  # the walk is clipped to [-wind_bound, wind_bound]
    wind_force_scale: jax.Array  # newtons per unit of wind
    observe_wind: bool = struct.field(pytree_node=False, default=True)
    frame_skip: int = struct.field(pytree_node=False, default=4)
    episode_length: int = struct.field(pytree_node=False, default=1000)


@struct.dataclass
class Walker2dWindState:
    inputs: Inputs
    data: Any  # the physics backend's state (an mjx.Data, or envs.mjx.c_physics.CState)
    t: jax.Array  # i32: index of the decision at hand
    done: jax.Array  # bool


class Walker2dWind(physics.MuJoCoEnv):
    """``walker2d_wind`` (MDP) and ``walker2d_wind_pomdp``; docs/ENVS.md has their dynamics."""

    discrete = False
    name = "walker2d_wind"
    reward_description = (
        "total reward = forward velocity + healthy bonus - control cost, summed over decisions "
        "(higher is better)"
    )
    may_end_early = True  # the walker falls

    def build_model(self, params: Walker2dWindParams):
        return physics.brax_asset("walker2d.xml"), [("body", "torso")], []

    @functools.cached_property
    def _torso(self) -> int:
        return physics.body_id(self._mj_model, "torso")

    def make_params(
        self,
        observe_wind: bool = True,
        frame_skip: int = 4,
        episode_length: int = 1000,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-3,
        healthy_reward: float = 1.0,
        healthy_z_range: tuple[float, float] = (0.8, 2.0),
        healthy_angle_range: tuple[float, float] = (-1.0, 1.0),
        reset_noise_scale: float = 5e-3,
        wind_init_bound: float = 1.0,
        wind_step_std: float = 1.0,
        wind_bound: float = 10.0,
        wind_force_scale: float = 1.0,
    ) -> Walker2dWindParams:
        if not isinstance(observe_wind, bool | np.bool_):
            raise ValueError(f"observe_wind must be a bool, got {observe_wind!r}")
        for name, v in (("frame_skip", frame_skip), ("episode_length", episode_length)):
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name, v in (
            ("forward_reward_weight", forward_reward_weight),
            ("ctrl_cost_weight", ctrl_cost_weight),
            ("healthy_reward", healthy_reward),
            ("wind_force_scale", wind_force_scale),
        ):
            if not math.isfinite(float(v)):
                raise ValueError(f"{name} must be finite, got {v!r}")
        for name, v in (
            ("reset_noise_scale", reset_noise_scale),
            ("wind_init_bound", wind_init_bound),
            ("wind_step_std", wind_step_std),
            ("wind_bound", wind_bound),
        ):
            if not math.isfinite(float(v)) or float(v) < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        for name, r in (
            ("healthy_z_range", healthy_z_range),
            ("healthy_angle_range", healthy_angle_range),
        ):
            r = np.asarray(r, dtype=np.float64)
            if r.shape != (2,) or not np.all(np.isfinite(r)) or not r[0] < r[1]:
                raise ValueError(f"{name} must be (low, high) with low < high, got {r.tolist()}")
        f32 = jnp.float32
        return Walker2dWindParams(
            forward_reward_weight=f32(forward_reward_weight),
            ctrl_cost_weight=f32(ctrl_cost_weight),
            healthy_reward=f32(healthy_reward),
            healthy_z_range=jnp.asarray(healthy_z_range, f32),
            healthy_angle_range=jnp.asarray(healthy_angle_range, f32),
            reset_noise_scale=f32(reset_noise_scale),
            wind_init_bound=f32(wind_init_bound),
            wind_step_std=f32(wind_step_std),
            wind_bound=f32(wind_bound),
            wind_force_scale=f32(wind_force_scale),
            observe_wind=bool(observe_wind),
            frame_skip=int(frame_skip),
            episode_length=int(episode_length),
        )

    def sample_inputs(self, key: jax.Array, params: Walker2dWindParams) -> Inputs:
        """Appendix K: ``U[-1, 1]`` start, ``N(0, 1)`` steps, clipped to ``[-10, 10]``."""
        k_start, k_steps = jax.random.split(key)
        bound = params.wind_bound
        start = jax.random.uniform(
            k_start, (), minval=-params.wind_init_bound, maxval=params.wind_init_bound
        )
        steps = params.wind_step_std * jax.random.normal(k_steps, (params.episode_length - 1,))
        wind = physics.clipped_random_walk(jnp.clip(start, -bound, bound), steps, -bound, bound)
        return Inputs(wind)

    def validate_inputs(self, inputs: Inputs, params: Walker2dWindParams) -> None:
        wind = np.asarray(inputs.wind)
        _check_wind(wind)
        if wind.shape[0] != params.episode_length:
            raise ValueError(
                f"Inputs hold {wind.shape[0]} wind values but params.episode_length is "
                f"{params.episode_length}"
            )

    def reset(
        self, key: jax.Array, params: Walker2dWindParams, inputs: Inputs
    ) -> tuple[jax.Array, Walker2dWindState]:
        chex.assert_shape(inputs.wind, (params.episode_length,))
        k_pos, k_vel = jax.random.split(key)
        noise = params.reset_noise_scale
        nq, nv = self._mj_model.nq, self._mj_model.nv
        qpos = jnp.asarray(self._mj_model.qpos0, jnp.float32)
        qpos = qpos + jax.random.uniform(k_pos, (nq,), minval=-noise, maxval=noise)
        qvel = jax.random.uniform(k_vel, (nv,), minval=-noise, maxval=noise)
        data = self._physics.init(qpos, qvel)
        state = Walker2dWindState(inputs, data, jnp.int32(0), jnp.bool_(False))
        return self._observation(state, params), state

    def step(
        self,
        key: jax.Array,
        state: Walker2dWindState,
        action: jax.Array,
        params: Walker2dWindParams,
    ) -> tuple[jax.Array, Walker2dWindState, jax.Array, jax.Array, dict[str, jax.Array]]:
        force = self._wind_force(state, params)
        xfrc = jnp.zeros((self._mj_model.nbody, 6), jnp.float32).at[self._torso, 0].set(force)
        sim = self._physics
        data = sim.step(
            state.data, action, params.frame_skip, xfrc_applied=xfrc, active=~state.done
        )

        dt = float(self._mj_model.opt.timestep) * params.frame_skip
        torso0, torso = sim.frames(state.data)[0], sim.frames(data)[0]
        x_velocity = (torso[0] - torso0[0]) / dt
        forward = params.forward_reward_weight * x_velocity
        ctrl_cost = params.ctrl_cost_weight * jnp.sum(jnp.square(action))
        reward = forward + params.healthy_reward - ctrl_cost

        height, angle = torso[2], sim.qpos(data)[2]
        z_lo, z_hi = params.healthy_z_range
        a_lo, a_hi = params.healthy_angle_range
        healthy = (height > z_lo) & (height < z_hi) & (angle > a_lo) & (angle < a_hi)
        t = state.t + 1
        out_of_time = t >= params.episode_length
        new = Walker2dWindState(state.inputs, data, t, ~healthy | out_of_time)
        info = {
            "wind_force": force,
            "x_position": torso[0],
            "x_velocity": x_velocity,
            "reward_forward": forward,
            "reward_ctrl": -ctrl_cost,
            "reward_healthy": params.healthy_reward,
            "truncated": out_of_time & healthy,
        }
        new, reward, info = physics.freeze_after_done(state.done, state, new, reward, info)
        return self._observation(new, params), new, reward, new.done, info

    def _wind_force(self, state: Walker2dWindState, params: Walker2dWindParams) -> jax.Array:
        """The force (N) of the wind that blows during decision ``state.t``."""
        t = jnp.minimum(state.t, params.episode_length - 1)
        return params.wind_force_scale * state.inputs.wind[t]

    def _observation(self, state: Walker2dWindState, params: Walker2dWindParams) -> jax.Array:
        sim = self._physics
        position = sim.qpos(state.data)[1:].at[0].set(sim.frames(state.data)[0, 2])
        parts = [position, jnp.clip(sim.qvel(state.data), -10.0, 10.0)]
        if params.observe_wind:
            parts.append(self._wind_force(state, params)[None])
        return jnp.concatenate(parts).astype(jnp.float32)

    def observation_size(self, params: Walker2dWindParams) -> int:
        return self._mj_model.nq - 1 + self._mj_model.nv + int(params.observe_wind)

    def action_size(self, params: Walker2dWindParams) -> int:
        return self._mj_model.nu

    def episode_length(self, params: Walker2dWindParams) -> int:
        return params.episode_length

    def input_features(self, inputs: Inputs, params: Walker2dWindParams) -> jax.Array:
        """Row t: ``wind[t] / wind_bound``, the wind of decision t scaled into [-1, 1]."""
        return (inputs.wind / jnp.maximum(params.wind_bound, 1e-6))[:, None]

    def reward_scale(self, params: Walker2dWindParams) -> float:
        """The healthy bonus: a walker that stands still earns about that much per step."""
        return 1.0
