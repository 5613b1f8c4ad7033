"""The MuJoCo environments (``envs/mjx``) on their MJX backend, and MJX against the C engine.

MJX compiles slowly on a CPU, so each environment compiles one batched reset and one batched
step (``jit(vmap(...))``, batch 2), shared by its tests through a module fixture; every
physics test then runs a handful of decisions. Tests that need no compiled physics (input
processes, model building, sizes via ``eval_shape``) run unmarked; those that compile an MJX
environment are marked slow. ``tests/test_c_physics.py`` checks the C backend against plain
MuJoCo; the last tests here check that the two backends agree.
"""

from __future__ import annotations

import os
import types
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs.mjx import halfcheetah_tiles, physics, walker2d_wind

BATCH = 2
MJX_ENVS = ["walker2d_wind", "walker2d_wind_pomdp", "halfcheetah_tiles", "arm7dof_tracking"]


def _stack(*trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _row(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _trees_differ(a, b) -> bool:
    return any(
        not np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def _compiled(name: str) -> types.SimpleNamespace:
    env = envs.make(name, physics="mjx")
    params = env.default_params
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None, 0)))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))

    def inputs(*seeds):
        return _stack(*(env.sample_inputs(jax.random.key(s), params) for s in seeds))

    def run(z, keys, num_steps, action_seed=0):
        """Reset with batched inputs ``z``, then take the same random actions in every row."""
        obs, state = reset(keys, params, z)
        shape = (num_steps, 1, env.action_size(params))
        actions = jax.random.uniform(jax.random.key(action_seed), shape, minval=-1, maxval=1)
        actions = jnp.repeat(actions, BATCH, axis=1)
        trace = [(obs, state, None, None, None)]
        for a in actions:
            obs, state, reward, done, info = step(keys, state, a, params)
            trace.append((obs, state, reward, done, info))
        return trace

    return types.SimpleNamespace(
        env=env, params=params, reset=reset, step=step, inputs=inputs, run=run
    )


def _keys(*seeds):
    return jnp.stack([jax.random.key(s) for s in seeds])


@pytest.fixture(scope="module")
def walker():
    return _compiled("walker2d_wind")


@pytest.fixture(scope="module")
def cheetah():
    return _compiled("halfcheetah_tiles")


@pytest.fixture(scope="module")
def arm():
    return _compiled("arm7dof_tracking")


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


# --- compiled physics (slow: one compile per environment) --------------------------------------


@pytest.mark.slow
def test_walker_replays_its_wind(walker):
    z_a = walker.inputs(0, 0)
    trace = walker.run(z_a, _keys(1, 2), num_steps=3)  # same wind, different reset noise
    wind = np.asarray(z_a.wind[0])
    torso = physics.body_id(walker.env._mj_model, "torso")
    for t, (obs, state, _reward, done, info) in enumerate(trace):
        np.testing.assert_array_equal(obs[:, -1], wind[t])  # the force sensor reads wind[t]
        if t:
            np.testing.assert_array_equal(info["wind_force"], wind[t - 1])
            np.testing.assert_array_equal(state.data.xfrc_applied[:, torso, 0], wind[t - 1])
            assert not np.any(done)
    assert _trees_differ(_row(trace[-1][1].data, 0), _row(trace[-1][1].data, 1))

    same = walker.run(z_a, _keys(1, 1), num_steps=3)  # same wind, same noise, same actions
    _assert_trees_equal(_row(same[-1][1], 0), _row(same[-1][1], 1))
    mixed = walker.run(walker.inputs(0, 1), _keys(1, 1), num_steps=3)
    _assert_trees_equal(_row(mixed[-1][1], 0), _row(same[-1][1], 0))  # replay across calls
    assert _trees_differ(_row(mixed[-1][1].data, 0), _row(mixed[-1][1].data, 1))
    assert not np.array_equal(mixed[-1][4]["wind_force"][0], mixed[-1][4]["wind_force"][1])


@pytest.mark.slow
def test_walker_falls_times_out_and_stays_done(walker):
    p = walker.params
    _, state = walker.reset(_keys(1, 2), p, walker.inputs(0, 1))
    # Row 0 tilted beyond the healthy angle falls; row 1 takes the last decision.
    tilted = state.data.qpos.at[0, 2].set(1.3)
    state = state.replace(data=state.data.replace(qpos=tilted), t=state.t.at[1].set(999))
    obs, state, reward, done, info = walker.step(_keys(1, 2), state, jnp.zeros((2, 6)), p)
    assert done.tolist() == [True, True]
    assert info["truncated"].tolist() == [False, True]
    assert np.all(reward != 0)
    obs2, state2, reward2, done2, info2 = walker.step(_keys(3, 4), state, jnp.ones((2, 6)), p)
    assert done2.tolist() == [True, True] and reward2.tolist() == [0.0, 0.0]
    _assert_trees_equal(state2, state)
    np.testing.assert_array_equal(obs2, obs)
    assert all(np.all(v == 0) for v in info2.values())


@pytest.mark.slow
def test_pomdp_walker_hides_the_wind(walker):
    pomdp = envs.make("walker2d_wind_pomdp", physics="mjx")
    z = walker.inputs(0, 1)
    obs_mdp, _ = walker.reset(_keys(1, 2), walker.params, z)
    obs, _ = jax.jit(jax.vmap(pomdp.reset, in_axes=(0, None, 0)))(
        _keys(1, 2), pomdp.default_params, z
    )
    assert obs.shape == (BATCH, pomdp.observation_size(pomdp.default_params)) == (BATCH, 17)
    np.testing.assert_array_equal(obs, obs_mdp[:, :-1])


@pytest.mark.slow
def test_cheetah_damping_enters_the_model_per_rollout(cheetah):
    env, p = cheetah.env, cheetah.params
    z = cheetah.inputs(0, 1)
    models = jax.vmap(lambda z: env._physics._model(env._tile_damping(z, p)))(z)
    np.testing.assert_array_equal(models.dof_damping[:, env._tile_dofs], z.damping)

    same = cheetah.run(cheetah.inputs(0, 0), _keys(1, 1), num_steps=8)
    _assert_trees_equal(_row(same[-1][1], 0), _row(same[-1][1], 1))
    mixed = cheetah.run(z, _keys(1, 1), num_steps=8)
    _assert_trees_equal(_row(mixed[-1][1], 0), _row(same[-1][1], 0))
    # By the eighth decision the cheetah has landed: the tiles' damping shows in the motion.
    assert _trees_differ(_row(mixed[-1][1].data, 0), _row(mixed[-1][1].data, 1))
    tile_qpos = np.asarray(mixed[-1][1].data.qpos[:, 9:])
    assert np.any(tile_qpos < -1e-3)  # the cheetah's weight sinks the tiles it stands on
    obs, state, reward, done, info = mixed[-1]
    assert not np.any(done) and np.all(np.isfinite(obs))
    np.testing.assert_allclose(reward, info["reward_forward"] + info["reward_ctrl"], rtol=1e-6)
    assert np.all(info["tile"] >= 0)


@pytest.mark.slow
def test_cheetah_times_out_and_stays_done(cheetah):
    p = cheetah.params
    _, state = cheetah.reset(_keys(1, 2), p, cheetah.inputs(0, 1))
    state = state.replace(t=state.t.at[1].set(999), done=state.done.at[0].set(True))
    obs, state2, reward, done, info = cheetah.step(_keys(1, 2), state, jnp.ones((2, 6)), p)
    assert done.tolist() == [True, True] and info["truncated"].tolist() == [False, True]
    assert reward[0] == 0.0 and reward[1] != 0.0
    _assert_trees_equal(_row(state2, 0), _row(state, 0))
    _, state3, reward3, done3, _ = cheetah.step(_keys(1, 2), state2, jnp.ones((2, 6)), p)
    assert done3.tolist() == [True, True] and reward3.tolist() == [0.0, 0.0]
    _assert_trees_equal(state3, state2)


@pytest.mark.slow
def test_arm_tracks_the_replayed_target(arm):
    env, p = arm.env, arm.params
    z = arm.inputs(0, 1)
    trace = arm.run(z, _keys(1, 1), num_steps=3)
    target = np.asarray(z.target)
    for t, (obs, state, reward, _done, info) in enumerate(trace):
        np.testing.assert_array_equal(obs[:, 17:20], target[:, t])  # observes target[t]
        if t:
            np.testing.assert_array_equal(info["target_position"], target[:, t - 1])
            np.testing.assert_array_equal(state.data.mocap_pos[:, 0], target[:, t - 1])
            hand = np.asarray(info["hand_position"])
            np.testing.assert_allclose(obs[:, 14:17], hand)
            expected = -np.sum((hand - target[:, t - 1]) ** 2, axis=-1)
            np.testing.assert_allclose(reward, expected, rtol=1e-5)
    assert _trees_differ(_row(trace[-1][1].data, 0), _row(trace[-1][1].data, 1))
    same = arm.run(arm.inputs(0, 0), _keys(1, 1), num_steps=3)
    _assert_trees_equal(_row(same[-1][1], 0), _row(same[-1][1], 1))
    _assert_trees_equal(_row(same[-1][1], 0), _row(trace[-1][1], 0))

    _, state = arm.reset(_keys(1, 2), p, z)
    state = state.replace(t=state.t.at[1].set(999), done=state.done.at[0].set(True))
    obs, state2, reward, done, info = arm.step(_keys(1, 2), state, jnp.ones((2, 7)), p)
    assert done.tolist() == [True, True] and info["truncated"].tolist() == [False, True]
    assert reward[0] == 0.0 and reward[1] < 0.0
    _assert_trees_equal(_row(state2, 0), _row(state, 0))
    assert env.action_size(p) == 7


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


@pytest.mark.slow
def test_arm_follows_mujoco_under_random_actions(arm):
    """The compiled MJX arm (float32) against MuJoCo's C engine (float64) on the same model, the
    same start and the same random actions, 20 decisions (100 physics steps): joint angles,
    velocities and the hand agree to float32 precision, the joint limits are hit and no
    contact occurs. Guards the compiler flag (``physics.CPU_FUSION_FLAG``): it may change how
    XLA computes, never what."""
    env, p = arm.env, arm.params
    num_steps = 20
    z = arm.inputs(3, 4)
    trace = arm.run(z, _keys(5, 6), num_steps=num_steps, action_seed=7)
    shape = (num_steps, 1, env.action_size(p))
    actions = np.asarray(jax.random.uniform(jax.random.key(7), shape, minval=-1, maxval=1))
    target = np.asarray(z.target, np.float64)
    mj = env._mj_model
    limited = 0
    for row in range(BATCH):
        d = mujoco.MjData(mj)
        d.qpos[:] = np.asarray(trace[0][1].data.qpos[row], np.float64)
        for t in range(num_steps):
            d.ctrl[:] = actions[t, 0]
            d.mocap_pos[0] = target[row, t]
            for _ in range(p.frame_skip):
                mujoco.mj_step(mj, d)
                assert d.ncon == 0
                limited += int(np.any(d.efc_type == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT))
            data = trace[t + 1][1].data
            # measured: at most 4e-7 rad, 1.1e-5 rad/s (speeds up to 4 rad/s), 2e-7 m
            np.testing.assert_allclose(data.qpos[row], d.qpos, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(data.qvel[row], d.qvel, rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(data.site_xpos[row], d.site_xpos, atol=1e-5)
    assert limited > 0  # the comparison covers the constraint solver, not free motion alone


# --- the two backends against each other ------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, exact_share",
    [("walker2d_wind", 1.0), ("halfcheetah_tiles", 0.9), ("arm7dof_tracking", 1.0)],
)
def test_mjx_in_float64_takes_each_control_step_as_the_c_engine(name, exact_share):
    """In float64, one control step of MJX from a state of a C-engine rollout (its positions,
    velocities and warm start) lands where the C engine did, to 1e-9: the same model, and the
    same wind force, tile dampings and target, reach both engines the same way. (In float32,
    MJX's own precision is what differs; the next test.)

    The exception is the cheetah's feet on the tiles: MJX's capsule-box collision places a
    contact point differently from MuJoCo's in some configurations (seen: a penetration of
    0.82 mm where MuJoCo has 0.89 mm, in one physics step of 60 control steps), which moves
    the velocities by up to 0.1 in that step. Each control step here starts from the C state,
    so such a step does not carry over."""
    c_env = envs.make(name, physics="c")
    p = c_env.default_params
    keys = jax.random.split(jax.random.key(0), 3)
    z = jax.vmap(c_env.sample_inputs, in_axes=(0, None))(keys, p)
    _, state = jax.jit(jax.vmap(c_env.reset, in_axes=(0, None, 0)))(keys, p, z)
    step = jax.jit(jax.vmap(c_env.step, in_axes=(0, 0, 0, None)))
    nq, nv = c_env._mj_model.nq, c_env._mj_model.nv
    nstate = mujoco.mj_stateSize(c_env._mj_model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    with jax.enable_x64(True):
        mjcf, frames, damped = c_env.build_model(p)
        sim = physics.MJXPhysics(mjcf, frames, damped)

        @jax.jit
        @jax.vmap
        def mjx_step(qpos, qvel, warmstart, action, state):
            """The MJX twin of ``c_env.step``'s physics from the same state."""
            data = mjx.make_data(sim.model).replace(qpos=qpos, qvel=qvel)
            kwargs = {}
            if name == "walker2d_wind":
                force = c_env._wind_force(state, p)
                kwargs["xfrc_applied"] = jnp.zeros((sim.mj_model.nbody, 6)).at[1, 0].set(force)
            if name == "halfcheetah_tiles":
                kwargs["dof_damping"] = c_env._tile_damping(state.inputs, p)
            if name == "arm7dof_tracking":
                kwargs["mocap_pos"] = c_env._target(state, p)[None]
            data = mjx.forward(sim._model(kwargs.get("dof_damping")), data)
            data = data.replace(qacc_warmstart=warmstart)
            data = sim.step(data, action, p.frame_skip, **kwargs)
            return jnp.concatenate([data.qpos, data.qvel]), sim.frames(data)

        rng = np.random.default_rng(0)
        errors, frame_errors = [], []
        for _ in range(30):
            raw = np.asarray(state.data.raw).view(np.float64)
            qpos, qvel = raw[:, 1 : 1 + nq], raw[:, 1 + nq : 1 + nq + nv]
            action = rng.uniform(-1, 1, (3, c_env.action_size(p))).astype(np.float32)
            want, want_frames = mjx_step(qpos, qvel, raw[:, nstate:], action.astype(float), state)
            going = ~np.asarray(state.done)  # a fallen walker is not stepped any more
            state = step(keys, state, jnp.asarray(action), p)[1]
            got = np.asarray(state.data.raw).view(np.float64)[:, 1 : 1 + nq + nv]
            errors += np.max(np.abs(np.asarray(want) - got), axis=1)[going].tolist()
            frame_error = np.abs(np.asarray(want_frames) - np.asarray(state.data.frames))
            frame_errors += np.max(frame_error, axis=(1, 2))[going].tolist()
    errors, frame_errors = np.asarray(errors), np.asarray(frame_errors)
    assert len(errors) >= 30
    exact = errors < 1e-9
    assert exact.mean() >= exact_share, np.sort(errors)[-5:]
    assert np.all(frame_errors[exact] < 1e-6)  # the C frames are float32
    assert np.all(errors < 0.2), errors.max()


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, steps, tolerance",
    [("walker2d_wind", 12, 1e-3), ("halfcheetah_tiles", 5, 1e-3), ("arm7dof_tracking", 40, 1e-3)],
)
def test_float32_mjx_and_the_c_engine_agree_until_contacts_amplify_rounding(name, steps, tolerance):
    """The same keys, inputs and actions on both backends, as a user runs them (MJX in
    float32): observations, rewards and done agree within ``tolerance`` for ``steps`` control
    steps. Measured (2026-12-17): the walker's observations within 6e-5 until every walker has
    fallen (12 to 18 steps), the arm's within 2e-4 for 40 steps; the cheetah's within 4e-4 for
    6 steps, after which its landings on the tiles amplify float32 rounding (2.6e-2 after 8)."""
    runs = {}
    for backend in ("c", "mjx"):
        env = envs.make(name, physics=backend)
        p = env.default_params
        keys = jax.random.split(jax.random.key(0), 4)
        z = jax.vmap(env.sample_inputs, in_axes=(0, None))(keys, p)
        obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None, 0)))(keys, p, z)
        step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
        shape = (steps, 4, env.action_size(p))
        actions = jax.random.uniform(jax.random.key(3), shape, minval=-1, maxval=1)
        trace = [(obs, None, None)]
        for t in range(steps):
            obs, state, reward, done, _ = step(keys, state, actions[t], p)
            trace.append((obs, reward, done))
        runs[backend] = trace
    for (obs_c, r_c, d_c), (obs_m, r_m, d_m) in zip(runs["c"], runs["mjx"], strict=True):
        np.testing.assert_allclose(obs_c, obs_m, atol=tolerance, rtol=tolerance)
        if r_c is not None:
            np.testing.assert_allclose(r_c, r_m, atol=tolerance, rtol=tolerance)
            np.testing.assert_array_equal(d_c, d_m)
