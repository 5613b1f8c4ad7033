"""The MuJoCo environments (``envs/mjx``) on their MJX backend, and MJX against the C engine
(all slow).

MJX compiles slowly on a CPU, so each environment compiles one batched reset and one batched
step (``jit(vmap(...))``, batch 2), shared by its tests through a module fixture; every
physics test then runs a handful of decisions. ``test_mjx_envs`` has the tests that need no
compiled physics; ``tests/test_c_physics.py`` checks the C backend against plain MuJoCo.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs.mjx import physics
from tests.mjx_helpers import BATCH, _assert_trees_equal, _row, _stack, _trees_differ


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
