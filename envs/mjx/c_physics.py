"""MuJoCo's C engine behind the MuJoCo environments (``physics="c"``), for CPUs.

MJX is written for accelerators; on a CPU MuJoCo's own C engine steps the same models many
times faster at training's batch sizes (docs/RESULTS.md). ``CPhysics`` keeps the environments'
contract (pure ``reset`` and ``step`` that jit and vmap, the state a pytree of fixed shapes) by
calling the C engine from inside the compiled step through one host callback
(``jax.pure_callback``):

- one call per control step for the whole batch: every seed, input and rollout that the
  surrounding ``vmap``s stack (``vmap_method="broadcast_all"``), so a training iteration stays
  one compiled program with its rollouts under ``lax.scan``;
- the batch is stepped by ``mujoco.rollout`` on ``threads`` C++ threads (default: the CPUs
  this process may use); rollouts whose episode has ended are not stepped
  (``step(active=...)``); per-rollout model parameters (the tiles' damping) go to one model
  copy per distinct value in the batch;
- the state is MuJoCo's own in float64 (``mjSTATE_FULLPHYSICS``: time, positions,
  velocities, activations...), carried through JAX as pairs of uint32 (``CState.raw``) so that
  float32 JAX loses none of it, together with the constraint solver's warm start;
- the frames an environment reads (``Physics.frames``) are framepos sensors added to a copy of
  the model, so they come out of the C loop too.

The warm start matters: the Brax walker's solver stops after 4 iterations, so where it starts
changes the result. A control step that starts it cold moves the fallen walker's joint
velocities by up to 0.4 rad/s against MuJoCo stepped in one loop. ``mujoco.rollout`` takes a
warm start but returns none, so the warm start of the next control step is MuJoCo's ``qacc``
of the last physics step recovered from the velocities, ``(qvel_after - qvel_before) /
timestep``: exact for undamped dofs, and off by the Euler integrator's implicit damping term for
damped ones (measured on the walker: at most 2e-4 rad/s per control step against the loop's
carried warm start, median 1e-15; ``tests/test_mjx_physics.py`` holds the comparison).

What the callback costs: no ``jax.grad`` through the physics (the policy-gradient methods here
never need it); ``"c"`` only where JAX computes on the CPU (``physics.resolve_physics``); the
C threads compete with XLA's own for the cores; with the batch sharded over several (forced)
CPU devices, XLA gathers it onto one device for the callback (one call for all shards, which
the C threads then spread over the cores; it warns "Involuntary full rematerialization").
MuJoCo's C engine resets a simulation that goes unstable (with a warning) where MJX would carry
NaNs.
"""

from __future__ import annotations

import copy
import functools
import os
import threading
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import rollout

from envs.mjx.backend import Physics, compile_model

_S = mujoco.mjtState
STATE_SPEC = _S.mjSTATE_FULLPHYSICS
"""The part of ``CState.raw`` that MuJoCo stores and restores; the warm start follows it."""


@struct.dataclass
class CState:
    raw: jax.Array  # u32[2 * (nstate + nv)]: MuJoCo's state and the warm start, float64 bits
    qpos: jax.Array  # f32[nq]
    qvel: jax.Array  # f32[nv]
    frames: jax.Array  # f32[len(frames), 3]


def default_threads() -> int:
    """The CPUs this process may run on (its affinity), else the machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


_POOLS: dict[int, tuple[rollout.Rollout, threading.Lock]] = {}
_POOLS_LOCK = threading.Lock()


def _pool(threads: int) -> tuple[rollout.Rollout, threading.Lock]:
    """One thread pool per thread count, shared by every environment, and its lock (a pool
    runs one batch at a time)."""
    with _POOLS_LOCK:
        if threads not in _POOLS:
            _POOLS[threads] = (rollout.Rollout(nthread=threads), threading.Lock())
        return _POOLS[threads]


def with_frame_sensors(mjcf: ET.Element, frames) -> ET.Element:
    """A copy of ``mjcf`` with one framepos sensor per frame, appended after any it has:
    ``("body", name)`` reads the body's frame (``xpos``), ``("site", name)`` the site's."""
    root = copy.deepcopy(mjcf)
    sensors = root.find("sensor")
    if sensors is None:
        sensors = ET.SubElement(root, "sensor")
    for i, (kind, name) in enumerate(frames):
        objtype = {"body": "xbody", "site": "site"}[kind]
        ET.SubElement(sensors, "framepos", name=f"idb_frame{i}", objtype=objtype, objname=name)
    return root


class CPhysics(Physics):
    """MuJoCo's C engine, batched over C++ threads, called back from the compiled step."""

    backend = "c"

    def __init__(self, mjcf, frames=(), damped_joints=(), threads: int | None = None):
        super().__init__(mjcf, frames, damped_joints)
        threads = default_threads() if threads is None else threads
        if isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1:
            raise ValueError(f"physics_threads must be an integer >= 1, got {threads!r}")
        self.threads = int(threads)
        m = self.c_model = compile_model(with_frame_sensors(mjcf, self.frames_spec))
        if (m.nq, m.nv, m.nu, m.nbody) != (self.mj_model.nq, self.mj_model.nv, self.mj_model.nu,
                                          self.mj_model.nbody):  # fmt: skip
            raise AssertionError("adding sensors changed the model's sizes")
        self.nstate = mujoco.mj_stateSize(m, STATE_SPEC)
        self._qvel = slice(1 + m.nq, 1 + m.nq + m.nv)  # TIME, QPOS, QVEL, ... in the state
        names = [f"idb_frame{i}" for i in range(len(self.frames_spec))]
        adr = [m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)] for n in names]
        self._frame_adr = (np.asarray(adr, dtype=np.int64)[:, None] + np.arange(3)).reshape(-1)
        self._datas = [mujoco.MjData(m) for _ in range(self.threads)]
        # Model copies, one per distinct damping in a batch (the damped dofs' values of each).
        self._models: list[mujoco.MjModel] = []
        self._model_damping = np.zeros((0, len(self.damped_dofs)))

    # --- the JAX side ---------------------------------------------------------------------
    def _shapes(self) -> CState:
        m = self.c_model
        return CState(
            raw=jax.ShapeDtypeStruct((2 * (self.nstate + m.nv),), jnp.uint32),
            qpos=jax.ShapeDtypeStruct((m.nq,), jnp.float32),
            qvel=jax.ShapeDtypeStruct((m.nv,), jnp.float32),
            frames=jax.ShapeDtypeStruct((len(self.frames_spec), 3), jnp.float32),
        )

    def init(self, qpos, qvel, *, mocap_pos=None, dof_damping=None) -> CState:
        f32 = jnp.float32
        args = (jnp.asarray(qpos, f32), jnp.asarray(qvel, f32))
        args += _given(mocap_pos, dof_damping)
        host = functools.partial(self._host_init, mocap_pos is not None, dof_damping is not None)
        return jax.pure_callback(host, self._shapes(), *args, vmap_method="broadcast_all")

    def step(
        self,
        state: CState,
        ctrl,
        frame_skip,
        *,
        xfrc_applied=None,
        mocap_pos=None,
        dof_damping=None,
        active=None,
    ) -> CState:
        active = jnp.bool_(True) if active is None else jnp.asarray(active, jnp.bool_)
        args = (state.raw, jnp.asarray(ctrl, jnp.float32), active)
        args += _given(xfrc_applied, mocap_pos, dof_damping)
        host = functools.partial(
            self._host_step,
            int(frame_skip),
            xfrc_applied is not None,
            mocap_pos is not None,
            dof_damping is not None,
        )
        return jax.pure_callback(host, self._shapes(), *args, vmap_method="broadcast_all")

    def qpos(self, state: CState) -> jax.Array:
        return state.qpos

    def qvel(self, state: CState) -> jax.Array:
        return state.qvel

    def frames(self, state: CState) -> jax.Array:
        return state.frames

    # --- the host side: numpy, the batch's rows -----------------------------------------------
    def _result(self, batch, state, warmstart, sensordata) -> CState:
        """The batch's ``CState`` from its float64 state, warm start and sensor rows."""
        m = self.c_model
        raw = np.concatenate([state, warmstart], axis=1)
        return CState(
            raw=raw.view(np.uint32).reshape(*batch, -1),
            qpos=state[:, 1 : 1 + m.nq].astype(np.float32).reshape(*batch, m.nq),
            qvel=state[:, self._qvel].astype(np.float32).reshape(*batch, m.nv),
            frames=sensordata[:, self._frame_adr]
            .astype(np.float32)
            .reshape(*batch, len(self.frames_spec), 3),
        )

    def _models_for(self, damping: np.ndarray | None, n: int) -> list[mujoco.MjModel]:
        """A model per row with that row's damping, one copy per distinct damping."""
        if damping is None or not len(self.damped_dofs):
            return [self.c_model] * n
        values, which = np.unique(damping, axis=0, return_inverse=True)
        while len(self._models) < len(values):
            self._models.append(copy.copy(self.c_model))
        if len(self._model_damping) < len(values):
            grown = np.full((len(values), len(self.damped_dofs)), np.nan)
            grown[: len(self._model_damping)] = self._model_damping
            self._model_damping = grown
        stale = np.flatnonzero(np.any(self._model_damping[: len(values)] != values, axis=1))
        for j in stale:
            self._models[j].dof_damping[self.damped_dofs] = values[j]
            self._model_damping[j] = values[j]
        return [self._models[j] for j in which.reshape(-1)]

    def _host_init(self, has_mocap, has_damping, qpos, qvel, *given) -> CState:
        qpos, qvel, given = np.asarray(qpos), np.asarray(qvel), [np.asarray(a) for a in given]
        batch = qpos.shape[:-1]
        n = int(np.prod(batch, dtype=np.int64))
        qpos, qvel = qpos.reshape(n, -1), qvel.reshape(n, -1)
        mocap = given.pop(0).reshape(n, -1, 3) if has_mocap else None
        damping = given.pop(0).reshape(n, -1).astype(np.float64) if has_damping else None
        m = self.c_model
        state = np.zeros((n, self.nstate))
        sensordata = np.zeros((n, m.nsensordata))
        _, lock = _pool(self.threads)
        with lock:
            models = self._models_for(damping, n)
            d = self._datas[0]
            for i in range(n):
                mujoco.mj_resetData(models[i], d)
                d.qpos[:] = qpos[i]
                d.qvel[:] = qvel[i]
                if mocap is not None:
                    d.mocap_pos[:] = mocap[i]
                mujoco.mj_forward(models[i], d)
                mujoco.mj_getState(models[i], d, state[i], STATE_SPEC)
                sensordata[i] = d.sensordata
        return self._result(batch, state, np.zeros((n, m.nv)), sensordata)

    def _host_step(
        self, frame_skip, has_xfrc, has_mocap, has_damping, raw, ctrl, active, *given
    ) -> CState:
        raw, ctrl, active = np.asarray(raw), np.asarray(ctrl), np.asarray(active)
        given = [np.asarray(a) for a in given]
        batch = raw.shape[:-1]
        n = int(np.prod(batch, dtype=np.int64))
        m = self.c_model
        # A fresh (so aligned, contiguous) copy of the bits, read as float64.
        full = raw.reshape(n, -1).astype(np.uint32, copy=True).view(np.float64)
        state, warmstart = full[:, : self.nstate].copy(), full[:, self.nstate :].copy()
        # What the control step holds, one vector per row in mjtState's order (ctrl, xfrc, mocap).
        spec, controls = _S.mjSTATE_CTRL, [ctrl.reshape(n, -1)]
        if has_xfrc:
            spec |= _S.mjSTATE_XFRC_APPLIED
            controls.append(given.pop(0).reshape(n, -1))
        if has_mocap:
            spec |= _S.mjSTATE_MOCAP_POS
            controls.append(given.pop(0).reshape(n, -1))
        damping = given.pop(0).reshape(n, -1).astype(np.float64) if has_damping else None
        controls = np.concatenate(controls, axis=1, dtype=np.float64)

        rows = np.flatnonzero(active.reshape(n))
        sensordata = np.zeros((n, m.nsensordata))
        if len(rows):
            pool, lock = _pool(self.threads)
            with lock:
                models = self._models_for(None if damping is None else damping[rows], len(rows))
                states, sensors = pool.rollout(
                    models,
                    self._datas,
                    state[rows],
                    controls[rows, None, :],
                    control_spec=spec,
                    nstep=frame_skip,
                    initial_warmstart=warmstart[rows],
                )
            before = states[:, -2, self._qvel] if frame_skip > 1 else state[rows, self._qvel]
            state[rows] = states[:, -1]
            warmstart[rows] = (states[:, -1, self._qvel] - before) / m.opt.timestep
            sensordata[rows] = sensors[:, -1]
        return self._result(batch, state, warmstart, sensordata)


def _given(*arrays) -> tuple[jax.Array, ...]:
    return tuple(jnp.asarray(a, jnp.float32) for a in arrays if a is not None)
