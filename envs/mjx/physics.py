"""The physics shared by the MuJoCo environments, on either backend.

``load_model`` compiles a model once, on the host; ``make_physics`` wraps it in a ``Physics``
(``envs.mjx.backend``): ``"mjx"`` (``MJXPhysics``, pure JAX), ``"c"``
(``envs.mjx.c_physics.CPhysics``, a host callback) or ``"auto"`` (``resolve_physics``: ``"c"``
on a CPU). Both give an environment the same view of a state, so its observations, rewards and
termination are one piece of code. Also the input processes' ``clipped_random_walk`` and
``freeze_after_done``. The backends compared: docs/ENVS.md, "Physics backends".
"""

from __future__ import annotations

import abc
import contextlib
import importlib
import importlib.metadata
import importlib.resources
import io
import os
import sys
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from types import ModuleType
from typing import ClassVar

import jax
import jax.numpy as jnp
import mujoco

from envs.base import InputDrivenEnv, PyTree, where_done
from envs.mjx.backend import Physics

# mujoco.mjx tries its optional Warp backend on import and prints these two lines to stdout
# when Warp is absent (mujoco/mjx/warp/__init__.py); these environments never use Warp.
WARP_IMPORT_MESSAGES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_without_lines(module: str, prefixes: tuple[str, ...]) -> ModuleType:
    """``importlib.import_module(module)``, dropping the lines it prints to stdout that start
    with one of ``prefixes``; whatever else it prints is passed on, and its errors raise."""
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            return importlib.import_module(module)
    finally:
        for line in printed.getvalue().splitlines(keepends=True):
            if not line.startswith(prefixes):
                sys.stdout.write(line)


mjx = import_without_lines("mujoco.mjx", WARP_IMPORT_MESSAGES)

# XLA's CPU fusion emitters (the default in jaxlib 0.10) turn MJX's kinematics, which chains one
# rotation per body down the tree, into code whose cost grows about geometrically with the tree's
# depth: the 10-level pusher arm's vmapped step is orders of magnitude slower than with XLA's
# older emitters (docs/RESULTS.md, "arm7dof_tracking on the CPU"). The flag only chooses how XLA
# generates CPU code. jaxlib 0.11 no longer knows it, and XLA aborts the process at start on an
# unknown flag in XLA_FLAGS (every MJX training run died at once with jaxlib 0.11.2), so it is
# set only for the jaxlib versions known to have it.
CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
CPU_FUSION_FLAG_JAXLIB = ((0, 10), (0, 10))  # first and last (major, minor) that know it


def _jaxlib_knows_cpu_fusion_flag(version: str | None = None) -> bool:
    """Whether this jaxlib (or ``version``) is one of ``CPU_FUSION_FLAG_JAXLIB``; False when
    the version cannot be read (an unknown flag is fatal, a slow arm is not)."""
    try:
        version = version or importlib.metadata.version("jaxlib")
        major_minor = tuple(int(part) for part in version.split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return False
    first, last = CPU_FUSION_FLAG_JAXLIB
    return first <= major_minor <= last


def prefer_legacy_cpu_fusion() -> bool:
    """Add ``CPU_FUSION_FLAG`` to ``XLA_FLAGS`` unless that setting is already chosen there,
    or this jaxlib does not know the flag.

    XLA reads ``XLA_FLAGS`` once, when JAX first starts a backend, so this runs when
    ``envs.mjx`` is imported. Returns whether the flag is (or will be) in effect; warns when the
    backend had started already, in which case set ``XLA_FLAGS`` before starting Python.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return CPU_FUSION_FLAG in flags.split()
    if not _jaxlib_knows_cpu_fusion_flag():
        return False
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # a JAX without it: assume not started
        started = False
    else:
        started = backends_are_initialized()
    if started:
        warnings.warn(
            f"JAX started before envs.mjx was imported, so XLA_FLAGS lacks {CPU_FUSION_FLAG}; "
            "MJX models with deep body trees (arm7dof_tracking) then step ~1000x slower on the "
            f"CPU. Set XLA_FLAGS={CPU_FUSION_FLAG} before starting Python.",
            stacklevel=2,
        )
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {CPU_FUSION_FLAG}".strip()
    return True


prefer_legacy_cpu_fusion()  # on import: before any MJX program compiles


def brax_asset(name: str) -> ET.Element:
    """The root element of one of the MJCF models bundled with Brax (``walker2d.xml``...).

    Brax is used here only as the source of these standard model files; the environments
    simulate with ``mujoco.mjx`` directly.
    """
    text = (importlib.resources.files("brax") / "envs" / "assets" / name).read_text()
    return ET.fromstring(text)


def load_model(mjcf: ET.Element | str) -> tuple[mujoco.MjModel, mjx.Model]:
    """Compile an MJCF model on the host and put it on the default device (JAX backend).

    Call once, when the environment is built: a compile inside ``jit`` would recompile per
    trace, and the ``mjx.Model`` then enters the compiled programs as a constant.
    """
    if isinstance(mjcf, ET.Element):
        mjcf = ET.tostring(mjcf, encoding="unicode")
    mj_model = mujoco.MjModel.from_xml_string(mjcf)
    return mj_model, mjx.put_model(mj_model, impl="jax")


def body_id(mj_model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        raise ValueError(f"model has no body named {name!r}")
    return int(i)


def init_data(model: mjx.Model, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
    """Data at ``(qpos, qvel)`` with every derived quantity (positions, contacts) computed."""
    data = mjx.make_data(model).replace(qpos=qpos, qvel=qvel)
    return mjx.forward(model, data)


def simulate(model: mjx.Model, data: mjx.Data, ctrl: jax.Array, frame_skip: int) -> mjx.Data:
    """One control step: hold ``ctrl`` (and ``data.xfrc_applied``) for ``frame_skip`` steps.

    MuJoCo clamps ``ctrl`` to each actuator's ``ctrlrange``.
    """
    data = data.replace(ctrl=ctrl)
    return jax.lax.fori_loop(0, frame_skip, lambda _, d: mjx.step(model, d), data)


PHYSICS = ("auto", "c", "mjx")
"""The choices of ``envs.make(name, physics=...)`` for the MuJoCo environments."""


def resolve_physics(physics: str) -> str:
    """``"c"`` or ``"mjx"`` for a requested ``physics``; ``"auto"`` picks ``"c"`` when JAX's
    default backend is the CPU and ``"mjx"`` otherwise.

    ``"c"`` runs MuJoCo's C engine on the host, so it needs the computation itself on the CPU:
    asked for with an accelerator as JAX's default backend it is an error (every step would
    copy the batch's state to the host and back), before anything compiles.
    """
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {', '.join(map(repr, PHYSICS))}, got {physics!r}")
    backend = jax.default_backend()
    if physics == "auto":
        return "c" if backend == "cpu" else "mjx"
    if physics == "c" and backend != "cpu":
        raise ValueError(
            f"physics='c' steps MuJoCo's C engine on the host CPU, but JAX's default backend is "
            f"{backend!r}: use physics='mjx' (or 'auto') there, or run on the CPU "
            f"(JAX_PLATFORMS=cpu)"
        )
    return physics


class MJXPhysics(Physics):
    """MuJoCo's JAX implementation (``mujoco.mjx``); the state is an ``mjx.Data``."""

    backend = "mjx"

    def __init__(self, mjcf, frames=(), damped_joints=()):
        super().__init__(mjcf, frames, damped_joints)
        self.model = mjx.put_model(self.mj_model, impl="jax")

    def _model(self, dof_damping: jax.Array | None) -> mjx.Model:
        if dof_damping is None:
            return self.model
        damping = self.model.dof_damping.at[self.damped_dofs].set(dof_damping)
        return self.model.replace(dof_damping=damping)

    def init(self, qpos, qvel, *, mocap_pos=None, dof_damping=None) -> mjx.Data:
        data = mjx.make_data(self.model).replace(qpos=qpos, qvel=qvel)
        if mocap_pos is not None:
            data = data.replace(mocap_pos=mocap_pos)
        return mjx.forward(self._model(dof_damping), data)

    def step(
        self,
        state,
        ctrl,
        frame_skip,
        *,
        xfrc_applied=None,
        mocap_pos=None,
        dof_damping=None,
        active=None,
    ) -> mjx.Data:
        data = state
        if xfrc_applied is not None:
            data = data.replace(xfrc_applied=xfrc_applied)
        if mocap_pos is not None:
            data = data.replace(mocap_pos=mocap_pos)
        return simulate(self._model(dof_damping), data, ctrl, frame_skip)

    def qpos(self, state: mjx.Data) -> jax.Array:
        return state.qpos

    def qvel(self, state: mjx.Data) -> jax.Array:
        return state.qvel

    def frames(self, state: mjx.Data) -> jax.Array:
        rows = [
            (state.xpos if kind == "body" else state.site_xpos)[i]
            for (kind, _), i in zip(self.frames_spec, self.frame_ids, strict=True)
        ]
        return jnp.stack(rows) if rows else jnp.zeros((0, 3), jnp.float32)


def make_physics(
    backend: str,
    mjcf: ET.Element,
    frames: Sequence[tuple[str, str]] = (),
    damped_joints: Sequence[str] = (),
    threads: int | None = None,
) -> Physics:
    """The ``Physics`` of ``backend`` (``"c"`` or ``"mjx"``, see ``resolve_physics``) for an
    MJCF model; ``threads`` steps the batch of ``"c"`` on that many host threads (default: the
    CPUs this process may use; ``"mjx"`` has none and ignores it)."""
    if backend == "mjx":
        return MJXPhysics(mjcf, frames, damped_joints)
    if backend == "c":
        from envs.mjx.c_physics import CPhysics

        return CPhysics(mjcf, frames, damped_joints, threads=threads)
    raise ValueError(f"backend must be 'c' or 'mjx', got {backend!r}")


class MuJoCoEnv(InputDrivenEnv):
    """An environment whose dynamics are a MuJoCo model, stepped by either backend.

    ``physics`` (``"auto"``, ``"c"`` or ``"mjx"``; ``resolve_physics``) and ``physics_threads``
    (``"c"``: host threads, default the CPUs) choose the backend when the environment is built;
    ``env.physics`` says which one it got. Subclasses build their model in ``build_model``
    (after their parameters exist) and step it through ``self._physics`` alone.
    """

    physics_choices: ClassVar[tuple[str, ...]] = PHYSICS

    def __init__(self, physics: str = "auto", physics_threads: int | None = None, **overrides):
        super().__init__(**overrides)
        self.physics = resolve_physics(physics)
        mjcf, frames, damped_joints = self.build_model(self.default_params)
        self._physics = make_physics(self.physics, mjcf, frames, damped_joints, physics_threads)
        self._mj_model = self._physics.mj_model  # compiled once, the same for both backends

    @abc.abstractmethod
    def build_model(
        self, params: PyTree
    ) -> tuple[ET.Element, Sequence[tuple[str, str]], Sequence[str]]:
        """The MJCF model, the frames the environment reads (``Physics.frames``) and the joints
        whose damping is an input (``Physics.step``'s ``dof_damping``)."""

    def __repr__(self) -> str:
        return f"envs.make({self.name!r}, physics={self.physics!r})"


def clipped_random_walk(
    start: jax.Array, increments: jax.Array, low: jax.Array, high: jax.Array
) -> jax.Array:
    """``x_0 = start``, ``x_t = clip(x_{t-1} + increments[t-1], low, high)``; ``T + 1`` rows.

    Computed with an associative scan, in O(log T) depth rather than a T-step loop: every
    step is a map ``x -> clip(x + a, l, h)``, and these maps are closed under composition,
    ``clip(clip(x + a1, l1, h1) + a2, l2, h2) = clip(x + a1 + a2, l', h')`` with
    ``l' = clip(l1 + a2, l2, h2)`` and ``h' = clip(h1 + a2, l2, h2)``. Works per coordinate:
    ``start`` has shape ``S``, ``increments`` shape ``(T, *S)``.
    """
    low = jnp.broadcast_to(low, increments.shape)
    high = jnp.broadcast_to(high, increments.shape)

    def compose(first, then):
        a1, l1, h1 = first
        a2, l2, h2 = then
        return a1 + a2, jnp.clip(l1 + a2, l2, h2), jnp.clip(h1 + a2, l2, h2)

    shift, lo, hi = jax.lax.associative_scan(compose, (increments, low, high))
    path = jnp.clip(start + shift, lo, hi)
    return jnp.concatenate([start[None], path])


def freeze_after_done(
    done_before: jax.Array,
    old_state: PyTree,
    new_state: PyTree,
    reward: jax.Array,
    info: dict[str, jax.Array],
) -> tuple[PyTree, jax.Array, dict[str, jax.Array]]:
    """A step taken after ``done`` keeps the old state and gives reward 0 and a zero ``info``.

    Under ``vmap`` the physics of a finished rollout still runs (no branch can skip it); its
    result is discarded here.
    """
    state = where_done(done_before, old_state, new_state)
    reward = jnp.where(done_before, 0.0, reward).astype(jnp.float32)
    info = {k: jnp.where(done_before, jnp.zeros_like(v), v) for k, v in info.items()}
    return state, reward, info
