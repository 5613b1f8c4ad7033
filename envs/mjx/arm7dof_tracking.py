"""A 7-DoF arm tracking a randomly moving target (paper section 6.1, appendix K), in MuJoCo.

The input is the target's path, a Gaussian random walk clipped to a box nearly all within the
arm's reach; the reward is minus the squared distance from the hand to the observed target.
The arm, the box and how much of it is out of reach, the timing of a decision, observation and
reset: docs/ENVS.md.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.mjx import physics


@struct.dataclass
class Inputs:
    """One target path: ``target[t]`` (world frame, m) during decision t, ``f32[T, 3]``."""

    target: jax.Array

    @classmethod
    def create(cls, target: Any) -> Inputs:
        target = np.asarray(target, dtype=np.float64)
        _check_target(target)
        return cls(jnp.asarray(target, jnp.float32))


def _check_target(target: np.ndarray) -> None:
    if target.ndim != 2 or target.shape[0] < 1 or target.shape[1] != 3:
        raise ValueError(f"Inputs: target must have shape (T, 3), T >= 1, got {target.shape}")
    if not np.all(np.isfinite(target)):
        i = int(np.flatnonzero(~np.all(np.isfinite(target), axis=1))[0])
        raise ValueError(f"Inputs: target[{i}] is {target[i].tolist()}; must be finite")


@struct.dataclass
class Arm7DofTrackingParams:
    target_low: jax.Array  # f32[3]: the box's low corner (and the start distribution's)
    target_high: jax.Array  # f32[3]
    target_step_std: jax.Array  # std of the N(0, std) step per coordinate per decision
    ctrl_cost_weight: jax.Array
    reset_noise_scale: jax.Array
    frame_skip: int = struct.field(pytree_node=False, default=5)
    episode_length: int = struct.field(pytree_node=False, default=1000)


@struct.dataclass
class Arm7DofTrackingState:
    inputs: Inputs
    data: Any  # the physics backend's state (an mjx.Data, or envs.mjx.c_physics.CState)
    t: jax.Array  # i32: index of the decision at hand
    done: jax.Array  # bool


def arm_mjcf() -> ET.Element:
    """Brax's pusher arm alone, with a hand site, a target marker and actions in [-1, 1]."""
    root = physics.brax_asset("pusher.xml")
    worldbody = root.find("worldbody")
    for name in ("table", "object", "goal"):
        worldbody.remove(worldbody.find(f"*[@name='{name}']"))
    tips = root.find(".//body[@name='tips_arm']")
    ET.SubElement(tips, "site", name="hand", pos="0.1 0 0", size="0.02", rgba="0 0 1 1")
    target = ET.SubElement(worldbody, "body", name="target", mocap="true", pos="0.15 0 0")
    ET.SubElement(
        target, "geom", type="sphere", size="0.03", rgba="1 0 0 1", contype="0", conaffinity="0"
    )
    for motor in root.find("actuator"):
        lo, hi = (float(v) for v in motor.get("ctrlrange").split())
        if lo != -hi:
            raise ValueError(f"expected a symmetric ctrlrange, got {lo, hi}")
        motor.set("ctrlrange", "-1 1")
        motor.set("gear", repr(float(motor.get("gear", "1")) * hi))
    return root


class Arm7DofTracking(physics.MuJoCoEnv):
    """``arm7dof_tracking``; docs/ENVS.md has its dynamics."""

    discrete = False
    name = "arm7dof_tracking"
    reward_description = (
        "total reward = minus the squared distance to the target, summed over decisions (higher "
        "is better)"
    )

    def build_model(self, params: Arm7DofTrackingParams):
        return arm_mjcf(), [("site", "hand")], []

    def make_params(
        self,
        frame_skip: int = 5,
        episode_length: int = 1000,
        target_low: Sequence[float] = (-0.1, -0.2, -0.5),
        target_high: Sequence[float] = (0.4, 0.2, 0.5),
        target_step_std: float = 0.1,
        ctrl_cost_weight: float = 0.0,
        reset_noise_scale: float = 0.1,
    ) -> Arm7DofTrackingParams:
        for name, v in (("frame_skip", frame_skip), ("episode_length", episode_length)):
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        low = np.asarray(target_low, dtype=np.float64)
        high = np.asarray(target_high, dtype=np.float64)
        for name, v in (("target_low", low), ("target_high", high)):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 3 finite numbers, got {v.tolist()}")
        if np.any(low > high):
            raise ValueError(
                f"target_low must be <= target_high coordinatewise, got {low.tolist()} and "
                f"{high.tolist()}"
            )
        for name, v in (
            ("target_step_std", target_step_std),
            ("ctrl_cost_weight", ctrl_cost_weight),
            ("reset_noise_scale", reset_noise_scale),
        ):
            if not math.isfinite(float(v)) or float(v) < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        f32 = jnp.float32
        return Arm7DofTrackingParams(
            target_low=jnp.asarray(low, f32),
            target_high=jnp.asarray(high, f32),
            target_step_std=f32(target_step_std),
            ctrl_cost_weight=f32(ctrl_cost_weight),
            reset_noise_scale=f32(reset_noise_scale),
            frame_skip=int(frame_skip),
            episode_length=int(episode_length),
        )

    def sample_inputs(self, key: jax.Array, params: Arm7DofTrackingParams) -> Inputs:
        """Appendix K: uniform start in the box, ``N(0, 0.1)`` steps, clipped to the box."""
        k_start, k_steps = jax.random.split(key)
        low, high = params.target_low, params.target_high
        start = jax.random.uniform(k_start, (3,), minval=low, maxval=high)
        steps = params.target_step_std * jax.random.normal(k_steps, (params.episode_length - 1, 3))
        return Inputs(physics.clipped_random_walk(start, steps, low, high))

    def validate_inputs(self, inputs: Inputs, params: Arm7DofTrackingParams) -> None:
        target = np.asarray(inputs.target)
        _check_target(target)
        if target.shape[0] != params.episode_length:
            raise ValueError(
                f"Inputs hold {target.shape[0]} target positions but params.episode_length is "
                f"{params.episode_length}"
            )

    def reset(
        self, key: jax.Array, params: Arm7DofTrackingParams, inputs: Inputs
    ) -> tuple[jax.Array, Arm7DofTrackingState]:
        chex.assert_shape(inputs.target, (params.episode_length, 3))
        noise = params.reset_noise_scale
        nq = self._mj_model.nq
        qpos = jnp.asarray(self._mj_model.qpos0, jnp.float32)
        qpos = qpos + jax.random.uniform(key, (nq,), minval=-noise, maxval=noise)
        qpos = jnp.clip(qpos, self._mj_model.jnt_range[:, 0], self._mj_model.jnt_range[:, 1])
        qvel = jnp.zeros(self._mj_model.nv, jnp.float32)
        data = self._physics.init(qpos, qvel, mocap_pos=inputs.target[:1].astype(jnp.float32))
        state = Arm7DofTrackingState(inputs, data, jnp.int32(0), jnp.bool_(False))
        return self._observation(state, params), state

    def step(
        self,
        key: jax.Array,
        state: Arm7DofTrackingState,
        action: jax.Array,
        params: Arm7DofTrackingParams,
    ) -> tuple[jax.Array, Arm7DofTrackingState, jax.Array, jax.Array, dict[str, jax.Array]]:
        target = self._target(state, params)
        data = self._physics.step(
            state.data, action, params.frame_skip, mocap_pos=target[None], active=~state.done
        )
        hand = self._physics.frames(data)[0]
        distance = jnp.linalg.norm(target - hand)
        ctrl_cost = params.ctrl_cost_weight * jnp.sum(jnp.square(action))
        reward = -jnp.square(distance) - ctrl_cost
        t = state.t + 1
        done = t >= params.episode_length
        new = Arm7DofTrackingState(state.inputs, data, t, done)
        info = {
            "distance": distance,
            "hand_position": hand,
            "target_position": target,
            "reward_ctrl": -ctrl_cost,
            "truncated": done,
        }
        new, reward, info = physics.freeze_after_done(state.done, state, new, reward, info)
        return self._observation(new, params), new, reward, new.done, info

    def _target(self, state: Arm7DofTrackingState, params: Arm7DofTrackingParams) -> jax.Array:
        """The target position during decision ``state.t``."""
        return state.inputs.target[jnp.minimum(state.t, params.episode_length - 1)]

    def _observation(self, state: Arm7DofTrackingState, params: Arm7DofTrackingParams) -> jax.Array:
        sim = self._physics
        hand, target = sim.frames(state.data)[0], self._target(state, params)
        parts = [sim.qpos(state.data), sim.qvel(state.data), hand, target, target - hand]
        return jnp.concatenate(parts).astype(jnp.float32)

    def observation_size(self, params: Arm7DofTrackingParams) -> int:
        return self._mj_model.nq + self._mj_model.nv + 9

    def action_size(self, params: Arm7DofTrackingParams) -> int:
        return self._mj_model.nu

    def episode_length(self, params: Arm7DofTrackingParams) -> int:
        return params.episode_length

    def input_features(self, inputs: Inputs, params: Arm7DofTrackingParams) -> jax.Array:
        """Row t: ``target[t]``, the target's position (m) during decision t."""
        return inputs.target

    def reward_scale(self, params: Arm7DofTrackingParams) -> float:
        """About the squared distance from the arm at rest to a random target."""
        return 0.5
