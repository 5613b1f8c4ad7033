"""HalfCheetah running over floating tiles of random buoyancy (paper section 6.1, appendix K).

The input is each of the 50 tiles' damping, drawn from ``U[0, 10]`` and set per rollout in the
model's parameters, so rollouts of different inputs share one compiled program; nothing about
the tiles is observed (a POMDP). The standard HalfCheetah reward, no early termination. The
tiles, observation, reward and reset: docs/ENVS.md; the contact pruning: docs/DESIGN.md.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from typing import Any

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs.mjx import physics

_CHEETAH_NQ = 9  # rootx, rootz, rooty and six hinges: the cheetah's joints come first
_TILE_WIDTH = 0.6
_TILE_THICKNESS = 0.1
_TILE_GAP = 0.01


@struct.dataclass
class Inputs:
    """One input sequence: the buoyancy damping of each tile, ``f32[num_tiles]``, >= 0."""

    damping: jax.Array

    @classmethod
    def create(cls, damping: Any) -> Inputs:
        damping = np.asarray(damping, dtype=np.float64)
        _check_damping(damping)
        return cls(jnp.asarray(damping, jnp.float32))


def _check_damping(damping: np.ndarray) -> None:
    if damping.ndim != 1 or damping.shape[0] < 1:
        raise ValueError(f"Inputs: damping must be a non-empty 1-D array, got {damping.shape}")
    bad = ~np.isfinite(damping) | (damping < 0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"Inputs: damping[{i}] is {damping[i]}; dampings must be finite, >= 0")


@struct.dataclass
class HalfCheetahTilesParams:
    forward_reward_weight: jax.Array
    ctrl_cost_weight: jax.Array
    reset_noise_scale: jax.Array
    damping_low: jax.Array  # damping[i] ~ U[damping_low, damping_high]
    damping_high: jax.Array
    damping_scale: jax.Array  # joint damping (N s/m) per unit of input damping
    frame_skip: int = struct.field(pytree_node=False, default=5)
    episode_length: int = struct.field(pytree_node=False, default=1000)
    # The tiles are part of the compiled MuJoCo model, built once from these.
    num_tiles: int = struct.field(pytree_node=False, default=50)
    tile_length: float = struct.field(pytree_node=False, default=1.0)
    first_tile_x: float = struct.field(pytree_node=False, default=-2.0)
    tile_mass: float = struct.field(pytree_node=False, default=1.0)
    tile_stiffness: float = struct.field(pytree_node=False, default=1000.0)
    seabed_depth: float = struct.field(pytree_node=False, default=1.0)
    max_tile_pairs: int = struct.field(pytree_node=False, default=10)
    feature_blocks: int = struct.field(pytree_node=False, default=10)


@struct.dataclass
class HalfCheetahTilesState:
    inputs: Inputs
    data: Any  # the physics backend's state (an mjx.Data, or envs.mjx.c_physics.CState)
    t: jax.Array  # i32: index of the decision at hand
    done: jax.Array  # bool


def tiles_mjcf(params: HalfCheetahTilesParams) -> ET.Element:
    """Brax's HalfCheetah with the floating tiles added (docs/ENVS.md, ``halfcheetah_tiles``)."""
    root = physics.brax_asset("half_cheetah.xml")
    # The file scales the cheetah to 14 kg with compiler/settotalmass, which would scale the
    # tiles too (and is deprecated): scale the cheetah's density instead, which gives the
    # same masses and inertias.
    total_mass = float(root.find("compiler").attrib.pop("settotalmass"))
    unscaled = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    density = 1000.0 * total_mass / float(unscaled.body_mass.sum())
    root.find("default/geom").set("density", repr(density))

    root.find(".//geom[@name='floor']").set("pos", f"0 0 {-params.seabed_depth!r}")
    worldbody = root.find("worldbody")
    half = params.tile_length / 2
    for i in range(params.num_tiles):
        x = params.first_tile_x + (i + 0.5) * params.tile_length
        body = ET.SubElement(worldbody, "body", name=f"tile{i}", pos=f"{x!r} 0 0")
        ET.SubElement(
            body,
            "joint",
            name=f"tile{i}",
            type="slide",
            axis="0 0 1",
            limited="false",
            stiffness=repr(params.tile_stiffness),
            springref=repr(params.tile_mass * 9.81 / params.tile_stiffness),
            damping="0",
            armature="0",
        )
        ET.SubElement(
            body,
            "geom",
            name=f"tile{i}",
            type="box",
            size=f"{half - _TILE_GAP / 2!r} {_TILE_WIDTH / 2!r} {_TILE_THICKNESS / 2!r}",
            pos=f"0 0 {-_TILE_THICKNESS / 2!r}",
            mass=repr(params.tile_mass),
            contype="0",
            conaffinity="1",
            rgba="0.3 0.5 0.7 1",
        )
    # First in <custom>: MJX 3.17 reads a numeric at numeric_data[id] rather than at its
    # address, which is only right for numerics before any multi-valued one.
    limit = ET.Element("numeric", name="max_geom_pairs", data=str(params.max_tile_pairs))
    root.find("custom").insert(0, limit)
    return root


class HalfCheetahTiles(physics.MuJoCoEnv):
    """``halfcheetah_tiles``; docs/ENVS.md has its dynamics."""

    discrete = False
    name = "halfcheetah_tiles"
    reward_description = (
        "total reward = forward velocity - control cost, summed over decisions (higher is better)"
    )

    def build_model(self, params: HalfCheetahTilesParams):
        tiles = [f"tile{i}" for i in range(params.num_tiles)]
        return tiles_mjcf(params), [("body", "torso")], tiles

    @property
    def _tile_dofs(self) -> np.ndarray:
        """The tiles' slide dofs, in tile order."""
        return self._physics.damped_dofs

    def make_params(
        self,
        frame_skip: int = 5,
        episode_length: int = 1000,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        reset_noise_scale: float = 0.1,
        damping_low: float = 0.0,
        damping_high: float = 10.0,
        damping_scale: float = 1.0,
        num_tiles: int = 50,
        tile_length: float = 1.0,
        first_tile_x: float = -2.0,
        tile_mass: float = 1.0,
        tile_stiffness: float = 1000.0,
        seabed_depth: float = 1.0,
        max_tile_pairs: int = 10,
        feature_blocks: int = 10,
    ) -> HalfCheetahTilesParams:
        for name, v in (
            ("frame_skip", frame_skip),
            ("episode_length", episode_length),
            ("num_tiles", num_tiles),
            ("max_tile_pairs", max_tile_pairs),
            ("feature_blocks", feature_blocks),
        ):
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if num_tiles % feature_blocks:
            raise ValueError(
                f"feature_blocks ({feature_blocks}) must divide num_tiles ({num_tiles})"
            )
        for name, v in (
            ("forward_reward_weight", forward_reward_weight),
            ("ctrl_cost_weight", ctrl_cost_weight),
            ("first_tile_x", first_tile_x),
        ):
            if not math.isfinite(float(v)):
                raise ValueError(f"{name} must be finite, got {v!r}")
        for name, v in (
            ("reset_noise_scale", reset_noise_scale),
            ("damping_low", damping_low),
            ("damping_scale", damping_scale),
        ):
            if not math.isfinite(float(v)) or float(v) < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        for name, v in (
            ("tile_length", tile_length),
            ("tile_mass", tile_mass),
            ("tile_stiffness", tile_stiffness),
            ("seabed_depth", seabed_depth),
        ):
            if not math.isfinite(float(v)) or float(v) <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not math.isfinite(float(damping_high)) or float(damping_high) < float(damping_low):
            raise ValueError(
                f"damping_high must be finite and >= damping_low ({damping_low}), got "
                f"{damping_high!r}"
            )
        if float(tile_length) <= _TILE_GAP:
            raise ValueError(f"tile_length must exceed the {_TILE_GAP} m gap, got {tile_length}")
        f32 = jnp.float32
        return HalfCheetahTilesParams(
            forward_reward_weight=f32(forward_reward_weight),
            ctrl_cost_weight=f32(ctrl_cost_weight),
            reset_noise_scale=f32(reset_noise_scale),
            damping_low=f32(damping_low),
            damping_high=f32(damping_high),
            damping_scale=f32(damping_scale),
            frame_skip=int(frame_skip),
            episode_length=int(episode_length),
            num_tiles=int(num_tiles),
            tile_length=float(tile_length),
            first_tile_x=float(first_tile_x),
            tile_mass=float(tile_mass),
            tile_stiffness=float(tile_stiffness),
            seabed_depth=float(seabed_depth),
            max_tile_pairs=int(max_tile_pairs),
            feature_blocks=int(feature_blocks),
        )

    def sample_inputs(self, key: jax.Array, params: HalfCheetahTilesParams) -> Inputs:
        """Appendix K: each tile's damping ``U[0, 10]``, independently."""
        damping = jax.random.uniform(
            key, (params.num_tiles,), minval=params.damping_low, maxval=params.damping_high
        )
        return Inputs(damping)

    def validate_inputs(self, inputs: Inputs, params: HalfCheetahTilesParams) -> None:
        damping = np.asarray(inputs.damping)
        _check_damping(damping)
        if damping.shape[0] != params.num_tiles:
            raise ValueError(
                f"Inputs hold {damping.shape[0]} dampings but params.num_tiles is "
                f"{params.num_tiles}"
            )

    def _tile_damping(self, inputs: Inputs, params: HalfCheetahTilesParams) -> jax.Array:
        """The tiles' joint damping (N s/m) under this input sequence, one per tile."""
        if params.num_tiles != len(self._tile_dofs):
            raise ValueError(
                f"params.num_tiles is {params.num_tiles} but this environment's model has "
                f"{len(self._tile_dofs)} tiles; the tiles are fixed when the env is made"
            )
        return params.damping_scale * inputs.damping

    def reset(
        self, key: jax.Array, params: HalfCheetahTilesParams, inputs: Inputs
    ) -> tuple[jax.Array, HalfCheetahTilesState]:
        chex.assert_shape(inputs.damping, (params.num_tiles,))
        k_pos, k_vel = jax.random.split(key)
        noise = params.reset_noise_scale
        qpos = jnp.asarray(self._mj_model.qpos0, jnp.float32)
        qpos = qpos.at[:_CHEETAH_NQ].add(
            jax.random.uniform(k_pos, (_CHEETAH_NQ,), minval=-noise, maxval=noise)
        )
        qvel = jnp.zeros(self._mj_model.nv, jnp.float32)
        qvel = qvel.at[:_CHEETAH_NQ].set(noise * jax.random.normal(k_vel, (_CHEETAH_NQ,)))
        data = self._physics.init(qpos, qvel, dof_damping=self._tile_damping(inputs, params))
        state = HalfCheetahTilesState(inputs, data, jnp.int32(0), jnp.bool_(False))
        return self._observation(state), state

    def step(
        self,
        key: jax.Array,
        state: HalfCheetahTilesState,
        action: jax.Array,
        params: HalfCheetahTilesParams,
    ) -> tuple[jax.Array, HalfCheetahTilesState, jax.Array, jax.Array, dict[str, jax.Array]]:
        sim = self._physics
        data = sim.step(
            state.data,
            action,
            params.frame_skip,
            dof_damping=self._tile_damping(state.inputs, params),
            active=~state.done,
        )

        dt = float(self._mj_model.opt.timestep) * params.frame_skip
        x = sim.frames(data)[0, 0]
        x_velocity = (x - sim.frames(state.data)[0, 0]) / dt
        forward = params.forward_reward_weight * x_velocity
        ctrl_cost = params.ctrl_cost_weight * jnp.sum(jnp.square(action))
        t = state.t + 1
        done = t >= params.episode_length
        new = HalfCheetahTilesState(state.inputs, data, t, done)

        tile = jnp.floor((x - params.first_tile_x) / params.tile_length).astype(jnp.int32)
        on_path = (tile >= 0) & (tile < params.num_tiles)
        info = {
            "x_position": x,
            "x_velocity": x_velocity,
            "reward_forward": forward,
            "reward_ctrl": -ctrl_cost,
            "tile": jnp.where(on_path, tile, -1),
            "tile_damping": jnp.where(
                on_path, state.inputs.damping[jnp.clip(tile, 0, params.num_tiles - 1)], 0.0
            ),
            "truncated": done,
        }
        new, reward, info = physics.freeze_after_done(
            state.done, state, new, forward - ctrl_cost, info
        )
        return self._observation(new), new, reward, new.done, info

    def _observation(self, state: HalfCheetahTilesState) -> jax.Array:
        qpos, qvel = self._physics.qpos(state.data), self._physics.qvel(state.data)
        return jnp.concatenate([qpos[1:_CHEETAH_NQ], qvel[:_CHEETAH_NQ]]).astype(jnp.float32)

    def observation_size(self, params: HalfCheetahTilesParams) -> int:
        return 2 * _CHEETAH_NQ - 1

    def action_size(self, params: HalfCheetahTilesParams) -> int:
        return self._mj_model.nu

    def episode_length(self, params: HalfCheetahTilesParams) -> int:
        return params.episode_length

    def input_features(self, inputs: Inputs, params: HalfCheetahTilesParams) -> jax.Array:
        """Every row: the mean damping of each block of ``num_tiles / feature_blocks`` tiles.

        The dampings are fixed for the episode, so the rows are equal: 10 numbers (blocks of
        5 tiles, 5 m of pathway each), divided by ``damping_high`` to lie in [0, 1].
        """
        blocks = inputs.damping.reshape(params.feature_blocks, -1).mean(axis=-1)
        row = blocks / jnp.maximum(params.damping_high, 1e-6)
        return jnp.broadcast_to(row, (params.episode_length, params.feature_blocks))

    def reward_scale(self, params: HalfCheetahTilesParams) -> float:
        """Forward speed in m/s, about 1 for a cheetah that has begun to run."""
        return 1.0
