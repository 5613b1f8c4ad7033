"""MJX plumbing shared by the MuJoCo environments.

Models compile once, on the host, when an environment is built (``load_model``); everything
else here is pure JAX that runs inside ``reset`` and ``step``: the control step with its frame
skip under ``lax.fori_loop`` (``simulate``), the bounded random walks that the input processes
are made of (``clipped_random_walk``), and the rule that a step after ``done`` changes nothing
(``freeze_after_done``).
"""

from __future__ import annotations

import importlib.resources
import os
import warnings
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs.base import PyTree, where_done

# XLA's CPU fusion emitters (the default in jaxlib 0.10) turn MJX's kinematics, which chains one
# rotation per body down the tree, into code whose cost grows about geometrically with the tree's
# depth. On a 2-core CPU, one vmapped ``mjx.step`` of the 10-level pusher arm took about 0.1 s
# at batch 1 and 6 s at batch 16, against about 2 ms for batch 16 with XLA's older emitters
# (docs/RESULTS.md, "arm7dof_tracking on the CPU"). The flag only chooses how XLA generates CPU
# code; GPUs ignore it.
CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"


def prefer_legacy_cpu_fusion() -> bool:
    """Add ``CPU_FUSION_FLAG`` to ``XLA_FLAGS`` unless that setting is already chosen there.

    XLA reads ``XLA_FLAGS`` once, when JAX first starts a backend, so this runs when
    ``envs.mjx`` is imported. Returns whether the flag is (or will be) in effect; warns when the
    backend had started already, in which case set ``XLA_FLAGS`` before starting Python.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return CPU_FUSION_FLAG in flags.split()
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
