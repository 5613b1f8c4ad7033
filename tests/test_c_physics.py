"""The MuJoCo environments on MuJoCo's C engine (``physics="c"``, ``envs.mjx.c_physics``).

Checked against ``tests/reference/mujoco_envs.py`` (one ``MjData`` stepped in a plain loop,
float64): started from the reference's exact state, every control step of the compiled C
backend gives the reference's next state bit for bit and its observation, reward and ``done``
to float32 rounding, over episodes with random actions and inputs (falls, landings on the
tiles, joint limits and time limits among them). Run on their own, the backend's trajectories
follow the reference's (the warm start it carries is the only difference). These tests compile
no MJX program, so they are cheap; ``tests/test_mjx_physics.py`` compares the two backends.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.mjx import c_physics, physics
from idb_jax import TrainConfig, Trainer, train
from tests.conftest import tiny_config
from tests.reference import mujoco_envs as ref

# (env name, make overrides): the walker also with its health check off, so that it lies on
# the ground and keeps the contact solver busy for the whole comparison
CASES = {
    "walker": ("walker2d_wind", {}),
    "walker_on_the_ground": (
        "walker2d_wind",
        {"healthy_z_range": (-1e3, 1e3), "healthy_angle_range": (-1e3, 1e3)},
    ),
    "walker_pomdp": ("walker2d_wind_pomdp", {}),
    "cheetah": ("halfcheetah_tiles", {}),
    "arm": ("arm7dof_tracking", {"episode_length": 60}),
}
ROWS = 3
STEPS = 60


def _reference(env, z, state, row: int):
    """The plain-loop reference of rollout ``row``, from the env's reset state."""
    p = env.default_params
    qpos = np.asarray(state.data.raw[row]).view(np.float64)[1 : 1 + env._mj_model.nq]
    qvel_at = 1 + env._mj_model.nq
    qvel = np.asarray(state.data.raw[row]).view(np.float64)[qvel_at : qvel_at + env._mj_model.nv]
    zr = jax.tree.map(lambda x: np.asarray(x[row], np.float64), z)
    if env.name.startswith("walker2d_wind"):
        ranges = (p.healthy_z_range, p.healthy_angle_range)
        health = [tuple(np.asarray(r, np.float64)) for r in ranges]
        return ref.Walker(
            env._mj_model, qpos, qvel, zr.wind, p.observe_wind, p.episode_length, *health
        )
    if env.name == "halfcheetah_tiles":
        return ref.Cheetah(env._mj_model, qpos, qvel, zr.damping, env._tile_dofs)
    return ref.Arm(env._mj_model, qpos, zr.target, p.episode_length)


def _c_state_of(references, template):
    """The backend's state holding each reference's exact MuJoCo state and frames."""
    raw = np.stack([r.state() for r in references]).view(np.uint32)
    data = c_physics.CState(
        raw=jnp.asarray(raw),
        qpos=jnp.asarray(np.stack([r.d.qpos for r in references]), jnp.float32),
        qvel=jnp.asarray(np.stack([r.d.qvel for r in references]), jnp.float32),
        frames=jnp.asarray(np.stack([r.frames() for r in references]), jnp.float32),
    )
    return template.replace(
        data=data,
        t=jnp.asarray([r.t for r in references], jnp.int32),
        done=jnp.asarray([r.done for r in references]),
    )


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    name, overrides = CASES[request.param]
    env = envs.make(name, physics="c", **overrides)
    p = env.default_params
    keys = jax.random.split(jax.random.key(7), ROWS)
    z = jax.vmap(env.sample_inputs, in_axes=(0, None))(keys, p)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None, 0)))(keys, p, z)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    shape = (STEPS, ROWS, env.action_size(p))
    actions = np.asarray(jax.random.uniform(jax.random.key(8), shape, minval=-1, maxval=1))
    return request.param, env, z, keys, obs, state, step, actions


def test_each_control_step_is_plain_mujoco(case):
    """From the reference's state, one control step of the backend is the reference's."""
    label, env, z, keys, obs, state, step, actions = case
    p = env.default_params
    references = [_reference(env, z, state, i) for i in range(ROWS)]
    np.testing.assert_allclose(obs, [r.observation() for r in references], rtol=1e-6, atol=1e-6)
    nstate = mujoco_state_size(env)
    ended = 0
    for t in range(STEPS):
        before = _c_state_of(references, state)
        obs, after, reward, done, _ = step(keys, before, jnp.asarray(actions[t]), p)
        expected = [r.step(actions[t, i]) for i, r in enumerate(references)]
        for i, r in enumerate(references):
            got = np.asarray(after.data.raw[i]).view(np.float64)[:nstate]
            # bit for bit where the episode went on; a step after done keeps the state
            np.testing.assert_array_equal(got, r.state()[:nstate], err_msg=f"{label} t={t} {i}")
        np.testing.assert_allclose(obs, [e[0] for e in expected], rtol=1e-5, atol=1e-5)
        # rewards difference float32 positions: x / dt loses about 1e-7 |x| / dt
        np.testing.assert_allclose(reward, [e[1] for e in expected], rtol=1e-5, atol=1e-3)
        assert done.tolist() == [e[2] for e in expected], (label, t)
        ended += int(np.sum(done))
    if label in ("walker", "walker_pomdp"):
        assert ended > 0  # random actions fell the walker: termination and freezing are covered
    if label == "arm":
        assert all(r.done for r in references)  # the time limit, at 60 decisions


def mujoco_state_size(env) -> int:
    return c_physics.mujoco.mj_stateSize(env._mj_model, c_physics.STATE_SPEC)


def test_a_free_run_follows_plain_mujoco(case):
    """The backend on its own against the reference on its own, 30 control steps. The only
    difference is the warm start that the backend estimates between control steps
    (``envs.mjx.c_physics``), which starts the two states apart by about 1e-13; contacts then
    amplify it about tenfold every five control steps (the cheetah's states differ by 4e-7
    after 40 steps and 4e-3 after 45), so a longer free run would compare chaos."""
    label, env, z, keys, obs, state, step, actions = case
    p = env.default_params
    references = [_reference(env, z, state, i) for i in range(ROWS)]
    for t in range(30):
        obs, state, reward, done, _ = step(keys, state, jnp.asarray(actions[t]), p)
        expected = [r.step(actions[t, i]) for i, r in enumerate(references)]
        np.testing.assert_allclose(obs, [e[0] for e in expected], rtol=1e-5, atol=1e-5)
        assert done.tolist() == [e[2] for e in expected], (label, t)


def test_one_host_call_steps_the_whole_batch():
    """Nested vmaps (seeds x rollouts) and a scan: one callback per control step, which gets
    every row of the batch."""
    env = envs.make("walker2d_wind", physics="c", episode_length=20)
    p = env.default_params
    sim = env._physics
    calls = []
    host_step = sim._host_step

    def counted(*args):
        calls.append(np.asarray(args[4]).shape[:-1])  # the batch shape of raw
        return host_step(*args)

    sim._host_step = counted
    keys = jax.random.split(jax.random.key(0), 6).reshape(2, 3)
    z = jax.vmap(jax.vmap(env.sample_inputs, in_axes=(0, None)), in_axes=(0, None))(keys, p)

    def episode(key, z):
        obs, state = env.reset(key, p, z)

        def body(state, k):
            a = jax.random.uniform(k, (env.action_size(p),), minval=-1, maxval=1)
            _, state, reward, _, _ = env.step(k, state, a, p)
            return state, reward

        return jax.lax.scan(body, state, jax.random.split(key, 5))[1]

    rewards = jax.jit(jax.vmap(jax.vmap(episode)))(keys, z)
    assert rewards.shape == (2, 3, 5)
    assert calls == [(2, 3)] * 5


def test_physics_choices_and_their_errors():
    assert envs.make("walker2d_wind").physics == "c"  # auto on a CPU
    assert envs.make("arm7dof_tracking", physics="mjx").physics == "mjx"
    assert envs.make("halfcheetah_tiles", physics_threads=1)._physics.threads == 1
    assert physics.resolve_physics("auto") == "c"
    with pytest.raises(ValueError, match="physics must be one of 'auto', 'c', 'mjx'"):
        envs.make("walker2d_wind", physics="gpu")
    with pytest.raises(ValueError, match="load_balance has no physics backend"):
        envs.make("load_balance", physics="c")
    with pytest.raises(ValueError, match="physics_threads must be an integer >= 1"):
        envs.make("walker2d_wind", physics_threads=0)
    assert envs.has_physics("walker2d_wind_pomdp") and not envs.has_physics("abr")
    with pytest.raises(ValueError, match="abr has one simulator"):
        TrainConfig(env="abr", physics="c")
    with pytest.raises(ValueError, match="give it once"):
        TrainConfig(env="walker2d_wind", physics="mjx", env_kwargs={"physics": "c"})
    cfg = TrainConfig(env="walker2d_wind", physics="mjx", physics_threads=2)
    assert cfg.make_env().physics == "mjx"
    assert TrainConfig(env="walker2d_wind", env_kwargs={"physics": "mjx"}).make_env().physics == (
        "mjx"
    )


def test_training_on_the_c_engine_compiles_once_and_repeats_exactly(tmp_path):
    """A whole run (PPO and the meta baseline, 2 seeds, early exit) on the C engine: its
    training chunk traces once, a second run with the same seed gives the same metrics and
    test returns, and config.json records the backend that "auto" chose."""
    cfg = tiny_config(
        preset="walker2d_wind",
        env_kwargs={"episode_length": 24},
        algo="ppo",
        ppo_epochs=2,
        ppo_minibatches=2,
        baseline="meta",
        num_seeds=2,
        num_test_inputs=3,
    )
    trainer = Trainer(cfg)
    first = train(cfg, trainer=trainer, run_dir=tmp_path / "run")
    assert trainer.traces == 1
    second = train(cfg)
    for key, values in first.metrics.items():
        np.testing.assert_array_equal(values, second.metrics[key], err_msg=key)
    np.testing.assert_array_equal(
        first.evaluations["test_return"], second.evaluations["test_return"]
    )
    assert TrainConfig.load(tmp_path / "run" / "config.json").physics == "c"
