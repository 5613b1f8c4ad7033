"""Plain-Python references of the MuJoCo environments: one ``mujoco.MjData`` stepped in a loop.

Written to be clear rather than fast: one rollout, float64 throughout, MuJoCo's C engine called
the plainest way (``mj_step`` with the inputs written into ``MjData`` before each control step),
and each environment's observation, reward and termination written out from its section of
docs/ENVS.md, sharing no code with ``envs.mjx``. The model is the environment's own compiled
``MjModel`` (what is being checked is everything around it).

``state()`` / ``frames()`` expose what the C backend keeps (``envs.mjx.c_physics``): MuJoCo's
full physics state, the solver's warm start, and the frame positions MuJoCo left after the last
physics step, so a test can start the backend from the reference's exact state.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS


class _Reference:
    frame_skip: int

    def __init__(self, mj_model: mujoco.MjModel, qpos, qvel):
        self.m = copy.copy(mj_model)  # may get this rollout's own parameters
        self.d = mujoco.MjData(self.m)
        self.d.qpos[:] = qpos
        self.d.qvel[:] = qvel
        self.t = 0
        self.done = False

    def state(self) -> np.ndarray:
        """MuJoCo's state (``mjSTATE_FULLPHYSICS``) followed by the warm start."""
        s = np.empty(mujoco.mj_stateSize(self.m, FULLPHYSICS))
        mujoco.mj_getState(self.m, self.d, s, FULLPHYSICS)
        return np.concatenate([s, self.d.qacc_warmstart])

    def physics_step(self, action) -> None:
        self.d.ctrl[:] = action
        for _ in range(self.frame_skip):
            mujoco.mj_step(self.m, self.d)


class Walker(_Reference):
    """``walker2d_wind`` (``observe_wind``) and ``walker2d_wind_pomdp``: the wind pushes the
    torso along +x with ``wind[t]`` N during decision t; Gym's Walker2d reward and health."""

    frame_skip = 4

    def __init__(
        self,
        mj_model,
        qpos,
        qvel,
        wind,
        observe_wind=True,
        episode_length=1000,
        healthy_z=(0.8, 2.0),
        healthy_angle=(-1.0, 1.0),
    ):
        super().__init__(mj_model, qpos, qvel)
        self.healthy_z, self.healthy_angle = healthy_z, healthy_angle
        self.torso = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self.wind = np.asarray(wind, np.float64)
        self.observe_wind = observe_wind
        self.episode_length = episode_length
        mujoco.mj_forward(self.m, self.d)

    def frames(self) -> np.ndarray:
        return self.d.xpos[[self.torso]].copy()

    def observation(self) -> np.ndarray:
        position = self.d.qpos[1:].copy()
        position[0] = self.d.xpos[self.torso, 2]  # the torso's height
        parts = [position, np.clip(self.d.qvel, -10.0, 10.0)]
        if self.observe_wind:
            parts.append([self.wind[min(self.t, self.episode_length - 1)]])
        return np.concatenate(parts)

    def step(self, action):
        if self.done:
            return self.observation(), 0.0, True
        x_before = self.d.xpos[self.torso, 0]
        self.d.xfrc_applied[:] = 0.0
        self.d.xfrc_applied[self.torso, 0] = self.wind[self.t]
        self.physics_step(action)
        x_velocity = (self.d.xpos[self.torso, 0] - x_before) / (self.m.opt.timestep * 4)
        reward = x_velocity + 1.0 - 1e-3 * float(np.sum(np.square(action)))
        height, angle = self.d.xpos[self.torso, 2], self.d.qpos[2]
        (z_lo, z_hi), (a_lo, a_hi) = self.healthy_z, self.healthy_angle
        healthy = z_lo < height < z_hi and a_lo < angle < a_hi
        self.t += 1
        self.done = not healthy or self.t >= self.episode_length
        return self.observation(), reward, self.done


class Cheetah(_Reference):
    """``halfcheetah_tiles``: tile i's slide joint has damping ``damping[i]``; Gym's
    HalfCheetah reward (forward speed - 0.1 |action|^2); no early termination."""

    frame_skip = 5

    def __init__(self, mj_model, qpos, qvel, damping, tile_dofs, episode_length=1000):
        super().__init__(mj_model, qpos, qvel)
        self.m.dof_damping[tile_dofs] = damping
        self.torso = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self.episode_length = episode_length
        mujoco.mj_forward(self.m, self.d)

    def frames(self) -> np.ndarray:
        return self.d.xpos[[self.torso]].copy()

    def observation(self) -> np.ndarray:
        return np.concatenate([self.d.qpos[1:9], self.d.qvel[:9]])

    def step(self, action):
        if self.done:
            return self.observation(), 0.0, True
        x_before = self.d.xpos[self.torso, 0]
        self.physics_step(action)
        x_velocity = (self.d.xpos[self.torso, 0] - x_before) / (self.m.opt.timestep * 5)
        reward = x_velocity - 0.1 * float(np.sum(np.square(action)))
        self.t += 1
        self.done = self.t >= self.episode_length
        return self.observation(), reward, self.done


class Arm(_Reference):
    """``arm7dof_tracking``: the target (a mocap body) sits at ``target[t]`` during decision t;
    the reward is minus the squared distance of the hand to it after the decision."""

    frame_skip = 5

    def __init__(self, mj_model, qpos, target, episode_length=1000):
        super().__init__(mj_model, qpos, np.zeros(mj_model.nv))
        self.hand = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, "hand")
        self.target = np.asarray(target, np.float64)
        self.episode_length = episode_length
        self.d.mocap_pos[0] = self.target[0]
        mujoco.mj_forward(self.m, self.d)

    def frames(self) -> np.ndarray:
        return self.d.site_xpos[[self.hand]].copy()

    def observation(self) -> np.ndarray:
        hand = self.d.site_xpos[self.hand]
        target = self.target[min(self.t, self.episode_length - 1)]
        return np.concatenate([self.d.qpos, self.d.qvel, hand, target, target - hand])

    def step(self, action):
        if self.done:
            return self.observation(), 0.0, True
        target = self.target[self.t]
        self.d.mocap_pos[0] = target
        self.physics_step(action)
        reward = -float(np.sum(np.square(self.d.site_xpos[self.hand] - target)))
        self.t += 1
        self.done = self.t >= self.episode_length
        return self.observation(), reward, self.done
