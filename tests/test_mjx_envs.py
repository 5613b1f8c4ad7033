"""The MuJoCo environments (``envs/mjx``) without compiled physics: input processes, model
building, sizes via ``eval_shape`` (and, marked slow, the MJX backend's), MJX's CPU fusion flag
and the warp import messages. These run unmarked; the compiled physics, and MJX against the C
engine, are ``test_mjx_physics``'s (slow). ``tests/test_c_physics.py`` checks the C backend
against plain MuJoCo.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.mjx import halfcheetah_tiles, physics, walker2d_wind
from tests.mjx_helpers import _row

MJX_ENVS = ["walker2d_wind", "walker2d_wind_pomdp", "halfcheetah_tiles", "arm7dof_tracking"]


# --- input processes (no physics) -------------------------------------------------------------


def test_clipped_random_walk_matches_a_loop():
    rng = np.random.default_rng(0)
    start = rng.uniform(-1, 1, (3,)).astype(np.float32)
    steps = rng.normal(0, 2.0, (200, 3)).astype(np.float32)
    low, high = np.float32([-3, -1, -5]), np.float32([3, 4, 5])
    expected = [start]
    for s in steps:
        expected.append(np.clip(expected[-1] + s, low, high))
    path = physics.clipped_random_walk(jnp.asarray(start), jnp.asarray(steps), low, high)
    assert path.shape == (201, 3)
    np.testing.assert_allclose(np.asarray(path), np.stack(expected), atol=1e-4)
    assert np.any(np.isclose(np.stack(expected), low) | np.isclose(np.stack(expected), high))


def _samples(env, params, n: int):
    """``n`` input sequences, drawn by one compiled program per env (params are arguments)."""
    keys = jax.random.split(jax.random.key(0), n)
    return jax.jit(jax.vmap(env.sample_inputs, in_axes=(0, None)))(keys, params)


def test_wind_follows_appendix_k():
    env = envs.make("walker2d_wind")
    p = env.default_params
    wind = np.asarray(_samples(env, p, 32).wind)
    assert wind.shape == (32, 1000) and wind.dtype == np.float32
    assert np.all(np.abs(wind[:, 0]) <= 1.0)
    assert np.all(np.abs(wind) <= 10.0)
    assert np.any(np.abs(wind) == 10.0)  # a N(0, 1) walk reaches the bound within 1000 steps
    assert not np.array_equal(wind[0], wind[1])
    unbounded = np.asarray(_samples(env, p.replace(wind_bound=jnp.float32(1e6)), 32).wind)
    np.testing.assert_array_equal(unbounded[:, 0], wind[:, 0])
    assert abs(np.std(np.diff(unbounded, axis=1)) - 1.0) < 0.02


def test_tile_damping_follows_appendix_k():
    env = envs.make("halfcheetah_tiles")
    damping = np.asarray(_samples(env, env.default_params, 64).damping)
    assert damping.shape == (64, 50)
    assert np.all((damping >= 0.0) & (damping <= 10.0))
    assert abs(damping.mean() - 5.0) < 0.3
    assert not np.array_equal(damping[0], damping[1])


def test_target_follows_appendix_k():
    env = envs.make("arm7dof_tracking")
    p = env.default_params
    target = np.asarray(_samples(env, p, 32).target)
    low, high = np.float32([-0.1, -0.2, -0.5]), np.float32([0.4, 0.2, 0.5])
    assert target.shape == (32, 1000, 3)
    assert np.all((target >= low) & (target <= high))
    assert np.all(np.any((target == low) | (target == high), axis=(0, 1)))
    assert not np.array_equal(target[0], target[1])
    # Without the box the same draws are a plain N(0, 0.1) walk from the same start.
    wide = p.replace(target_low=jnp.full(3, -1e6), target_high=jnp.full(3, 1e6))
    free = np.asarray(_samples(env, wide, 32).target)
    assert abs(np.std(np.diff(free, axis=1)) - 0.1) < 0.002


def test_input_features():
    for name, width in (("walker2d_wind", 1), ("halfcheetah_tiles", 10), ("arm7dof_tracking", 3)):
        env = envs.make(name)
        p = env.default_params
        z = _row(_samples(env, p, 1), 0)
        features = np.asarray(env.input_features(z, p))
        assert features.shape == (env.episode_length(p), width) == (1000, width)
        assert env.input_feature_size(p) == width
        assert 0.1 <= env.reward_scale(p) <= 10.0
        if name == "walker2d_wind":
            np.testing.assert_allclose(features[:, 0], np.asarray(z.wind) / 10.0, rtol=1e-6)
        if name == "halfcheetah_tiles":
            blocks = np.asarray(z.damping).reshape(10, 5).mean(1) / 10.0
            np.testing.assert_allclose(features[3], blocks, rtol=1e-6)
            assert np.all(features == features[0])
        if name == "arm7dof_tracking":
            np.testing.assert_array_equal(features, np.asarray(z.target))


def test_bad_parameters_and_inputs_are_rejected():
    with pytest.raises(ValueError, match="wind_step_std"):
        envs.make("walker2d_wind", wind_step_std=-1.0)
    with pytest.raises(ValueError, match="feature_blocks"):
        envs.make("halfcheetah_tiles", feature_blocks=7)
    with pytest.raises(ValueError, match="target_low"):
        envs.make("arm7dof_tracking", target_low=(1.0, 0.0, 0.0), target_high=(0.0, 1.0, 1.0))
    walker = envs.make("walker2d_wind")
    with pytest.raises(ValueError, match="episode_length"):
        walker.validate_inputs(walker2d_wind.Inputs(jnp.zeros(10)), walker.default_params)
    with pytest.raises(ValueError, match="damping"):
        halfcheetah_tiles.Inputs.create(np.full(50, -1.0))


# --- models and sizes (no compiled physics) ----------------------------------------------------


@pytest.mark.parametrize(
    "backend", ["c", pytest.param("mjx", marks=pytest.mark.slow)]
)  # tracing MJX's step costs about a minute on a CPU
def test_sizes_match_what_reset_and_step_return(backend):
    expected_obs = {
        "walker2d_wind": 18,
        "walker2d_wind_pomdp": 17,
        "halfcheetah_tiles": 17,
        "arm7dof_tracking": 23,
    }
    for name in MJX_ENVS:
        env = envs.make(name, physics=backend)
        p = env.default_params
        assert not env.discrete and env.episode_length(p) == 1000
        z = env.sample_inputs(jax.random.key(0), p)
        obs, state = jax.eval_shape(env.reset, jax.random.key(0), p, z)
        action = jnp.zeros(env.action_size(p))
        out = jax.eval_shape(env.step, jax.random.key(0), state, action, p)
        assert obs.shape == out[0].shape == (env.observation_size(p),) == (expected_obs[name],)
        assert obs.dtype == out[0].dtype == jnp.float32
        assert out[2].shape == out[3].shape == ()
        assert out[2].dtype == jnp.float32 and out[3].dtype == jnp.bool_
        assert jax.tree.structure(out[1]) == jax.tree.structure(state)
        if backend == "mjx":
            assert state.data.ctrl.shape == (env.action_size(p),)


def test_cheetah_keeps_the_standard_masses_and_floats_its_tiles():
    env = envs.make("halfcheetah_tiles")
    m = env._mj_model
    # Brax's file scales the cheetah to compiler/settotalmass (14 kg), i.e. multiplies every
    # mass and inertia of the density-1000 model by one factor; the env must match that.
    root = physics.brax_asset("half_cheetah.xml")
    total = float(root.find("compiler").attrib.pop("settotalmass"))
    standard = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    scale = total / standard.body_mass.sum()
    n = standard.nbody
    np.testing.assert_allclose(m.body_mass[:n], scale * standard.body_mass, rtol=1e-6)
    np.testing.assert_allclose(m.body_inertia[:n], scale * standard.body_inertia, rtol=1e-6)
    assert m.body_mass[:n].sum() == pytest.approx(14.0)
    assert m.nbody == n + 50 and m.nv == standard.nv + 50
    # A tile at rest sits at the water line: its spring carries its weight at q = 0.
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qacc[env._tile_dofs], 0.0, atol=1e-6)
    # MJX reads max_geom_pairs at numeric_data[id]; that is its value only if it comes first.
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "max_geom_pairs")
    assert m.numeric_data[i] == env.default_params.max_tile_pairs == 10


def test_tile_pair_limit_keeps_every_contact():
    """Every tile contact MuJoCo finds lies among the pairs MJX's broad phase keeps.

    MuJoCo (C) checks all 250 cheetah-tile pairs; MJX narrows them to the ``max_tile_pairs``
    closest by bounding-sphere distance. Random and periodic motions, which flip the cheetah
    onto its back, must never touch a tile through a pair outside that set.
    """
    env = envs.make("halfcheetah_tiles")
    m, k = env._mj_model, env.default_params.max_tile_pairs
    tiles = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"tile{i}") for i in range(50)]
    pairs = np.array([(g, t) for g in np.flatnonzero(m.geom_contype) for t in tiles])
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(pairs)}
    rng = np.random.default_rng(0)
    touching = 0
    for episode in range(4):
        d = mujoco.MjData(m)
        d.qpos[:9] += rng.uniform(-0.1, 0.1, 9)
        m.dof_damping[env._tile_dofs] = rng.uniform(0, 10, 50)
        for t in range(200):
            d.ctrl[:] = rng.uniform(-1, 1, 6) if episode % 2 else np.sin(0.3 * t + np.arange(6))
            for _ in range(env.default_params.frame_skip):
                mujoco.mj_step(m, d)
                gap = np.linalg.norm(d.geom_xpos[pairs[:, 0]] - d.geom_xpos[pairs[:, 1]], axis=1)
                gap -= m.geom_rbound[pairs[:, 0]] + m.geom_rbound[pairs[:, 1]]
                kept = set(np.argsort(gap, kind="stable")[:k].tolist())
                for c in d.contact[: d.ncon]:
                    i = index.get((c.geom1, c.geom2), index.get((c.geom2, c.geom1)))
                    if i is not None:
                        touching += 1
                        assert i in kept, (episode, t, c.geom1, c.geom2)
    assert touching > 100


def test_arm_cannot_collide_and_mjx_gets_the_cpu_fusion_flag():
    """No geom pair of the arm passes MuJoCo's contype/conaffinity filter, so contacts never
    occur; and importing ``envs.mjx`` chose XLA's older CPU emitters (``physics``) where this
    jaxlib has them."""
    m = envs.make("arm7dof_tracking")._mj_model
    ct, ca = m.geom_contype, m.geom_conaffinity
    assert not np.any((ct[:, None] & ca[None, :]) | (ca[:, None] & ct[None, :]))
    flags = os.environ.get("XLA_FLAGS", "").split()
    assert (physics.CPU_FUSION_FLAG in flags) == physics._jaxlib_knows_cpu_fusion_flag()


def test_the_cpu_fusion_flag_is_set_only_for_a_jaxlib_that_knows_it():
    """jaxlib 0.11 aborts at start on the flag (unknown there): only 0.10 gets it."""
    known = physics._jaxlib_knows_cpu_fusion_flag
    assert known("0.10.2") and known("0.10.0")
    assert not known("0.11.2") and not known("0.9.2") and not known("1.0.0")
    assert not known("not-a-version")


def test_warp_import_messages(tmp_path, capsys):
    """``mujoco.mjx`` printed "Failed to import warp: ..." and "Failed to import mujoco_warp:
    ..." on every import (after pytest's summary too, from stdout's buffer): its optional Warp
    backend, which these environments never use. envs.mjx imports it without those two lines,
    and passes on anything else an import prints."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-c", "import envs.mjx.physics; from mujoco import mjx; print(mjx.step)"],
        cwd=root, capture_output=True, text=True, timeout=120,
        env={**os.environ, "PYTHONPATH": str(root)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "Failed to import" not in done.stdout + done.stderr
    assert "<function step" in done.stdout
    (tmp_path / "noisy_module.py").write_text(
        "print('Failed to import warp: no warp')\nprint('something else')\nVALUE = 3\n"
    )
    sys.path.insert(0, str(tmp_path))
    try:
        capsys.readouterr()
        module = physics.import_without_lines("noisy_module", physics.WARP_IMPORT_MESSAGES)
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("noisy_module", None)
    assert module.VALUE == 3
    assert capsys.readouterr().out == "something else\n"
