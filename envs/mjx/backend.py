"""What a MuJoCo backend is: the ``Physics`` interface that both ``envs.mjx.physics.MJXPhysics``
and ``envs.mjx.c_physics.CPhysics`` implement, and the host compile of a model they share."""

from __future__ import annotations

import abc
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import ClassVar

import jax
import mujoco
import numpy as np

from envs.base import PyTree


def compile_model(mjcf: ET.Element | str) -> mujoco.MjModel:
    """Compile an MJCF model (an element or its XML text) with MuJoCo, on the host."""
    if isinstance(mjcf, ET.Element):
        mjcf = ET.tostring(mjcf, encoding="unicode")
    return mujoco.MjModel.from_xml_string(mjcf)


class Physics(abc.ABC):
    """One MuJoCo model, stepped by one backend, as the environments see it.

    A physics state (``init`` and ``step`` return one; a pytree of fixed shapes) is what the
    environment keeps in its own state. The environment reads it through ``qpos``, ``qvel``
    and ``frames`` only, and drives it with the arguments of ``step``:

    - ``ctrl``: the actuator commands, held for ``frame_skip`` physics steps (MuJoCo clamps
      them to each actuator's ``ctrlrange``);
    - ``xfrc_applied``: ``f32[nbody, 6]``, a force and torque on each body (at its centre of
      mass, world frame), held likewise;
    - ``mocap_pos``: ``f32[nmocap, 3]``, where the mocap bodies are;
    - ``dof_damping``: the damping of the dofs of the ``damped_joints`` named at construction
      (``damped_dofs``), one value each, for this rollout (an input that lives in the model's
      parameters).

    ``frames`` are the world positions of the bodies and sites named at construction
    (``("body", "torso")``, ``("site", "hand")``), in that order, ``f32[len(frames), 3]``. After
    ``step`` they are MuJoCo's ``xpos`` / ``site_xpos`` as the last physics step left them,
    i.e. computed from the positions before that step's integration, on both backends (both
    compute kinematics in the forward pass that precedes integrating). After ``init`` they match
    the initial positions.
    """

    backend: ClassVar[str]

    def __init__(
        self,
        mjcf: ET.Element,
        frames: Sequence[tuple[str, str]] = (),
        damped_joints: Sequence[str] = (),
    ):
        self.mj_model = mj_model = compile_model(mjcf)
        self.frames_spec = tuple(frames)
        self.frame_ids = tuple(_frame_id(mj_model, kind, name) for kind, name in self.frames_spec)
        self.damped_dofs = np.asarray(
            [mj_model.jnt_dofadr[_joint_id(mj_model, name)] for name in damped_joints],
            dtype=np.int64,
        )

    @abc.abstractmethod
    def init(
        self,
        qpos: jax.Array,
        qvel: jax.Array,
        *,
        mocap_pos: jax.Array | None = None,
        dof_damping: jax.Array | None = None,
    ) -> PyTree:
        """The state at ``(qpos, qvel)``, at rest otherwise, with its derived quantities."""

    @abc.abstractmethod
    def step(
        self,
        state: PyTree,
        ctrl: jax.Array,
        frame_skip: int,
        *,
        xfrc_applied: jax.Array | None = None,
        mocap_pos: jax.Array | None = None,
        dof_damping: jax.Array | None = None,
        active: jax.Array | None = None,
    ) -> PyTree:
        """One control step of ``frame_skip`` physics steps.

        ``active`` (bool) may be ``False`` for a rollout whose episode has ended: its result is
        then unspecified (the environment keeps the old state, ``freeze_after_done``), and the
        C backend skips its physics.
        """

    @abc.abstractmethod
    def qpos(self, state: PyTree) -> jax.Array: ...

    @abc.abstractmethod
    def qvel(self, state: PyTree) -> jax.Array: ...

    @abc.abstractmethod
    def frames(self, state: PyTree) -> jax.Array: ...


def _joint_id(mj_model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if i < 0:
        raise ValueError(f"model has no joint named {name!r}")
    one_dof = (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))
    if int(mj_model.jnt_type[i]) not in one_dof:
        raise ValueError(f"joint {name!r} has several dofs; damp slide or hinge joints")
    return int(i)


def _frame_id(mj_model: mujoco.MjModel, kind: str, name: str) -> int:
    kinds = {"body": mujoco.mjtObj.mjOBJ_BODY, "site": mujoco.mjtObj.mjOBJ_SITE}
    if kind not in kinds:
        raise ValueError(f"a frame is ('body' or 'site', name), got kind {kind!r}")
    i = mujoco.mj_name2id(mj_model, kinds[kind], name)
    if i < 0:
        raise ValueError(f"model has no {kind} named {name!r}")
    return int(i)
