"""Property-based tests (hypothesis) of every registered environment.

Whatever valid input sequence, parameters and actions drive an episode:

* observations and rewards are finite, at reset and at every step;
* the episode ends within ``episode_length`` decisions (exactly then for the discrete envs,
  whose decisions are the horizon's steps, the jobs or the chunks), ``done`` never turns back
  to False, and a step after ``done`` returns reward 0 and the final observation again
  (``envs.base``: no silent auto-reset);
* load balancing: work left and queue lengths are never negative, every sojourn time is at
  least the job's service time, and the return is minus the total sojourn time;
* abr: the buffer stays in ``[0, buffer_cap_s]`` (40 s by default), rebuffering is never
  negative and no reward exceeds the top bitrate.

Inputs come two ways: from ``env.sample_inputs``, with hypothesis-drawn keys and parameters
(and, for abr, each input source), and, for grid_world_1d, load balancing and abr, from
hypothesis-drawn raw arrays built through the validating constructors a user would call
(arrival times non-decreasing with ties, sizes > 0, absolute times far from 0; traces of one
to 24 samples, zero-bandwidth samples included but at least one positive, any offset).

Compiling is the cost, so each env's whole episode (reset, then ``lax.scan`` of
``episode_length + 2`` steps over a drawn action sequence) is jitted once per process, with the
parameters, inputs and actions as arguments of fixed shapes: hypothesis examples never
retrace, which ``Episode.run`` asserts. The MJX envs, slow to compile on a CPU, have short
episodes (``MJX_EPISODE_LENGTH``) and are marked manual (outside CI; keep them one compile
each).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import envs
from envs import abr, grid_world, load_balance
from tests.conftest import TINY_ENVS

DISCRETE_ENVS = ["grid_world_1d", "load_balance", "load_balance_2", "abr"]
MJX_ENVS = ["walker2d_wind", "walker2d_wind_pomdp", "halfcheetah_tiles", "arm7dof_tracking"]
MJX_EPISODE_LENGTH = 6
STEPS_AFTER_DONE = 2
EXAMPLES, MJX_EXAMPLES = 50, 10

seeds = st.integers(0, 2**31 - 1)


def test_every_registered_env_has_property_tests():
    """A newly registered env must get its own properties here."""
    assert sorted(envs.registered()) == sorted(DISCRETE_ENVS + MJX_ENVS)


# --- one compiled episode per env -----------------------------------------------------------
def _probe(name: str) -> Callable:
    """What each step records besides obs, reward and done: the state and info entries that
    the env-specific properties are about."""
    if name.startswith("load_balance"):
        return lambda state, info: {
            "work_left": state.work_left,
            "queue_length": state.queue_length,
            "sojourn_time": info["sojourn_time"],
        }
    if name == "abr":
        return lambda state, info: {"buffer_s": state.buffer_s, "rebuffer_s": info["rebuffer_s"]}
    return lambda state, info: {}


@dataclasses.dataclass
class Episode:
    env: envs.InputDrivenEnv
    params: object  # the default parameters: fixes every static field
    num_steps: int
    compiled: Callable
    sample: Callable  # jitted sample_inputs(key, params)
    traces: list  # one entry per trace of ``compiled``: its argument types

    def run(self, seed: int, params, inputs, actions) -> tuple[np.ndarray, dict]:
        # host arrays: sampled inputs may be weak-typed (grid_world's z), hand-made ones not
        inputs = jax.tree.map(np.asarray, inputs)
        obs0, out = self.compiled(jax.random.key(seed), params, inputs, actions)
        assert len(self.traces) == 1, f"{self.env.name} retraced: {self.traces}"
        return np.asarray(obs0), {k: np.asarray(v) for k, v in out.items()}


@functools.cache
def episode(name: str) -> Episode:
    overrides = {"episode_length": MJX_EPISODE_LENGTH} if name in MJX_ENVS else TINY_ENVS[name]
    env = envs.make(name, **overrides)
    params = env.default_params
    num_steps = env.episode_length(params) + STEPS_AFTER_DONE
    probe = _probe(name)
    traces = []

    def run(key, params, inputs, actions):
        traces.append(jax.tree.map(lambda x: x.aval.str_short(), (params, inputs, actions)))
        k_reset, k_steps = jax.random.split(key)
        obs0, state = env.reset(k_reset, params, inputs)

        def body(state, xs):
            key, action = xs
            obs, state, reward, done, info = env.step(key, state, action, params)
            return state, {"obs": obs, "reward": reward, "done": done, **probe(state, info)}

        _, out = jax.lax.scan(body, state, (jax.random.split(k_steps, num_steps), actions))
        return obs0, out

    return Episode(env, params, num_steps, jax.jit(run), jax.jit(env.sample_inputs), traces)


def actions_for(ep: Episode) -> st.SearchStrategy:
    """A whole episode's worth of valid actions (after done too)."""
    p = ep.params
    if ep.env.discrete:
        return hnp.arrays(
            np.int32, ep.num_steps, elements=st.integers(0, ep.env.num_actions(p) - 1)
        )
    shape = (ep.num_steps, ep.env.action_size(p))
    return hnp.arrays(np.float32, shape, elements=st.floats(-1.0, 1.0, width=32))


# --- the properties ---------------------------------------------------------------------------
def check_episode(ep: Episode, obs0: np.ndarray, out: dict) -> None:
    """The properties every env has (module docstring)."""
    obs, reward, done = out["obs"], out["reward"], out["done"]
    length = ep.env.episode_length(ep.params)
    assert obs0.shape == (ep.env.observation_size(ep.params),) and np.all(np.isfinite(obs0))
    bad = ~np.all(np.isfinite(obs), axis=-1) | ~np.isfinite(reward)
    assert not np.any(bad), f"non-finite obs or reward at steps {np.flatnonzero(bad).tolist()}"
    assert done[length - 1], "the episode outlasted episode_length decisions"
    end = int(np.argmax(done))  # the step that ended the episode
    if ep.env.discrete:
        assert end == length - 1, f"ended after {end + 1} of {length} decisions"
    assert np.all(done[end:]), f"done turned back to False: {done.tolist()}"
    assert np.all(reward[end + 1 :] == 0), f"reward after done: {reward[end + 1 :].tolist()}"
    np.testing.assert_array_equal(obs[end + 1 :], np.broadcast_to(obs[end], obs[end + 1 :].shape))


def check_load_balance(ep: Episode, params, inputs, obs0, out) -> None:
    check_episode(ep, obs0, out)
    assert np.all(out["work_left"] >= 0), out["work_left"].min()
    assert np.all(out["queue_length"] >= 0), out["queue_length"].min()
    assert np.all(out["obs"][:, 1:] >= 0)  # the observed work left
    # FIFO without preemption: a job waits for the work ahead of it, then takes size / rate
    jobs = ep.env.episode_length(params)
    sojourn = out["sojourn_time"][:jobs]
    service = np.asarray(inputs.job_size) / np.asarray(params.service_rates)[out["server"]]
    assert np.all(sojourn >= service * (1 - 1e-6)), (sojourn, service)
    # an episode's return is minus the total sojourn time (envs.load_balance)
    total = np.sum(sojourn, dtype=np.float64)
    np.testing.assert_allclose(np.sum(out["reward"], dtype=np.float64), -total, rtol=1e-4)


def check_abr(ep: Episode, params, obs0, out) -> None:
    check_episode(ep, obs0, out)
    buffer, cap = out["buffer_s"], float(params.buffer_cap_s)
    assert np.all((buffer >= 0) & (buffer <= cap)), (buffer.min(), buffer.max(), cap)
    assert np.all(out["rebuffer_s"] >= 0), out["rebuffer_s"].min()
    assert np.all(out["reward"] <= float(params.bitrates_mbps[-1]) + 1e-6), out["reward"].max()


# --- the checks themselves can fail ----------------------------------------------------------
def handmade_episode(name: str) -> tuple[Episode, object, object, np.ndarray, dict]:
    """A valid episode of ``name``'s shapes, made by hand (no compile): every check passes on
    it, and each corruption of ``CORRUPTIONS`` must make one fail."""
    ep = episode(name)
    params, length, n = ep.params, ep.env.episode_length(ep.params), ep.num_steps
    out = {
        "obs": np.ones((n, ep.env.observation_size(params)), np.float32),
        "reward": np.zeros(n, np.float32),
        "done": np.arange(n) >= length - 1,
    }
    inputs = None
    if name == "load_balance_2":
        inputs = load_balance.Inputs.create(np.arange(length), np.ones(length))
        out |= {
            "work_left": np.zeros((n, 2), np.float32),
            "queue_length": np.zeros((n, 2), np.int32),
            "sojourn_time": np.ones(n, np.float32),
            "server": np.zeros(length, np.int32),
        }
        out["reward"][0] = -length  # the return is minus the total sojourn time
    if name == "abr":
        out |= {"buffer_s": np.full(n, 40.0, np.float32), "rebuffer_s": np.zeros(n, np.float32)}
        out["reward"][:length] = 4.3
    return ep, params, inputs, np.ones_like(out["obs"][0]), out


def _set(key, index, value):
    def corrupt(obs0, out):
        out[key][index] = value
        return obs0, out

    return corrupt


CORRUPTIONS = {
    "grid_world_1d": {
        "nan observation": _set("obs", (3, 0), np.nan),
        "infinite reward": _set("reward", 3, np.inf),
        "non-finite reset observation": lambda obs0, out: (obs0 * np.inf, out),
        "reward after done": _set("reward", 12, 1.0),
        "done turns back to False": _set("done", 12, False),
        "ends early": _set("done", 4, True),
        "never ends": lambda obs0, out: (obs0, out | {"done": np.zeros_like(out["done"])}),
        "moves after done": _set("obs", (13, 1), 2.0),
    },
    "load_balance_2": {
        "negative work left": _set("work_left", (5, 1), -1e-3),
        "negative queue": _set("queue_length", (5, 0), -1),
        "sojourn below the service time": _set("sojourn_time", 7, 0.5),
        "return is not minus the total sojourn": _set("reward", 9, -1.0),
    },
    "abr": {
        "buffer above the cap": _set("buffer_s", 4, 40.001),
        "negative buffer": _set("buffer_s", 4, -1e-6),
        "negative rebuffering": _set("rebuffer_s", 4, -1e-3),
        "reward above the top bitrate": _set("reward", 4, 4.4),
    },
}
CHECKS = {
    "grid_world_1d": lambda ep, params, inputs, obs0, out: check_episode(ep, obs0, out),
    "load_balance_2": check_load_balance,
    "abr": lambda ep, params, inputs, obs0, out: check_abr(ep, params, obs0, out),
}


@pytest.mark.parametrize(
    ("name", "corruption"), [(n, c) for n, cases in CORRUPTIONS.items() for c in cases]
)
def test_the_checks_catch_a_broken_episode(name, corruption):
    """Each property check passes on a valid hand-made episode and fails once it is broken."""
    ep, params, inputs, obs0, out = handmade_episode(name)
    CHECKS[name](ep, params, inputs, obs0, out)
    obs0, out = CORRUPTIONS[name][corruption](obs0, out)
    with pytest.raises(AssertionError):
        CHECKS[name](ep, params, inputs, obs0, out)


# --- grid_world_1d ----------------------------------------------------------------------------
@settings(max_examples=EXAMPLES, deadline=None)
@given(data=st.data(), seed=seeds, raw=st.booleans())
def test_grid_world_episodes(data, seed, raw):
    """Sampled or hand-made +-1 inputs: finite, ends on time, stays done with reward 0."""
    ep = episode("grid_world_1d")
    horizon = ep.params.horizon
    if raw:
        z = data.draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=horizon, max_size=horizon))
        inputs = grid_world.Inputs.create(z)
    else:
        inputs = ep.sample(jax.random.key(seed), ep.params)
    actions = data.draw(actions_for(ep))
    obs0, out = ep.run(seed, ep.params, inputs, actions)
    check_episode(ep, obs0, out)
    # |position| grows by at most 2 per step and the walker moves only while the episode runs
    assert np.all(np.abs(out["obs"][:, 0]) <= 2 * np.minimum(np.arange(ep.num_steps) + 1, horizon))


# --- load balancing ---------------------------------------------------------------------------
@st.composite
def load_balance_params(draw, ep: Episode):
    p = ep.params
    rate = st.floats(0.05, 5.0)
    return ep.env.make_params(
        num_servers=p.num_servers,
        num_jobs=p.num_jobs,
        service_rates=draw(st.lists(rate, min_size=p.num_servers, max_size=p.num_servers)),
        mean_interarrival=draw(st.floats(1.0, 500.0)),
        job_size_scale=draw(st.floats(1.0, 500.0)),
        job_size_shape=draw(st.floats(1.05, 4.0)),
    )


@st.composite
def raw_jobs(draw, num_jobs: int):
    """Non-decreasing arrival times, ties included, possibly far from 0; sizes > 0."""
    gap = st.one_of(st.just(0.0), st.floats(1e-3, 1e3))
    gaps = draw(st.lists(gap, min_size=num_jobs, max_size=num_jobs))
    start = draw(st.one_of(st.just(0.0), st.floats(0.0, 1e6)))
    sizes = draw(st.lists(st.floats(1e-3, 1e4), min_size=num_jobs, max_size=num_jobs))
    return load_balance.Inputs.create(start + np.cumsum(gaps), sizes)


@pytest.mark.parametrize("name", ["load_balance", "load_balance_2"])
@settings(max_examples=EXAMPLES, deadline=None)
@given(data=st.data(), seed=seeds, raw=st.booleans())
def test_load_balance_episodes(name, data, seed, raw):
    """Sampled jobs (drawn rates, gaps and Pareto sizes) or hand-made job lists: no negative
    work or queue, sojourns at least the service time, return = -total sojourn time."""
    ep = episode(name)
    params = data.draw(load_balance_params(ep))
    if raw:
        inputs = data.draw(raw_jobs(params.num_jobs))
    else:
        inputs = ep.sample(jax.random.key(seed), params)
    ep.env.validate_inputs(inputs, params)
    actions = data.draw(actions_for(ep))
    obs0, out = ep.run(seed, params, inputs, actions)
    out["server"] = actions[: params.num_jobs]
    check_load_balance(ep, params, inputs, obs0, out)


# --- abr ----------------------------------------------------------------------------------------
@st.composite
def abr_params(draw, ep: Episode):
    p = ep.params
    cap = float(p.buffer_cap_s)
    return ep.env.make_params(
        num_chunks=p.num_chunks,
        chunk_duration_s=draw(st.floats(0.5, 10.0)),
        # ticks of at least 1 ms: make_params accepts any tick in [0, cap], but one below
        # ~1e-37 s overflows ceil(excess / tick) to inf (reported; not what this test is about)
        drain_quantum_s=draw(st.one_of(st.just(0.0), st.just(0.5), st.floats(1e-3, cap))),
        link_rtt_s=draw(st.one_of(st.just(0.0), st.floats(0.0, 0.5))),
        packet_payload_portion=draw(st.floats(0.5, 1.0)),
        rebuffer_penalty=draw(st.floats(0.0, 10.0)),
        smoothness_penalty=draw(st.floats(0.0, 3.0)),
    )


@st.composite
def raw_trace(draw, max_len: int):
    """1 to 24 samples, 0.05 s to 10 s apart from any first time; bandwidths 0 or in
    [0.01, 100] Mbps with at least one positive; any start offset."""
    n = draw(st.integers(1, 24))
    gaps = draw(st.lists(st.floats(0.05, 10.0), min_size=n, max_size=n))
    time = draw(st.floats(0.0, 1e5)) + np.cumsum(gaps)
    bandwidth = draw(
        st.lists(st.one_of(st.just(0.0), st.floats(0.01, 100.0)), min_size=n, max_size=n)
    )
    bandwidth[draw(st.integers(0, n - 1))] = draw(st.floats(0.01, 100.0))
    start = draw(st.floats(0.0, 1e4))
    return abr.Inputs.from_trace(time, bandwidth, start=start, max_len=max_len)


@settings(max_examples=EXAMPLES, deadline=None)
@given(data=st.data(), seed=seeds, source=st.sampled_from(["raw", *abr.INPUT_SOURCES]))
def test_abr_episodes(data, seed, source):
    """Bundled train/test traces, synthetic ones, or hand-made traces with zero-bandwidth
    samples, under drawn RTT, payload share, waiting ticks and penalties: the buffer stays in
    [0, cap], no negative rebuffering, finite everything."""
    ep = episode("abr")
    params = data.draw(abr_params(ep))
    if source == "raw":
        inputs = data.draw(raw_trace(params.max_trace_len))
    else:
        inputs = ep.sample(jax.random.key(seed), params.replace(input_source=source))
    ep.env.validate_inputs(inputs, params)
    actions = data.draw(actions_for(ep))
    obs0, out = ep.run(seed, params, inputs, actions)
    assert float(params.buffer_cap_s) == 40.0  # the cap is not drawn: [0, cap] is [0, 40] s
    check_abr(ep, params, obs0, out)


# --- MJX ----------------------------------------------------------------------------------------
def mjx_params(ep: Episode) -> st.SearchStrategy:
    """Drawn input-process, reset-noise and reward parameters (the static ones fixed)."""
    p, make = ep.params, ep.env.make_params
    common = {"episode_length": p.episode_length}
    name = ep.env.name
    if name.startswith("walker2d_wind"):
        return st.builds(
            make,
            observe_wind=st.just(p.observe_wind),
            reset_noise_scale=st.floats(0.0, 0.1),
            wind_init_bound=st.floats(0.0, 5.0),
            wind_step_std=st.floats(0.0, 3.0),
            wind_bound=st.floats(0.0, 20.0),
            wind_force_scale=st.floats(0.0, 5.0),
            **{k: st.just(v) for k, v in common.items()},
        )
    if name == "halfcheetah_tiles":
        return st.builds(
            make,
            reset_noise_scale=st.floats(0.0, 0.2),
            damping_low=st.just(0.0),
            damping_high=st.floats(0.0, 20.0),
            damping_scale=st.floats(0.0, 2.0),
            ctrl_cost_weight=st.floats(0.0, 1.0),
            **{k: st.just(v) for k, v in common.items()},
        )
    assert name == "arm7dof_tracking", name
    return st.builds(
        make,
        reset_noise_scale=st.floats(0.0, 0.2),
        target_step_std=st.floats(0.0, 0.3),
        ctrl_cost_weight=st.floats(0.0, 1.0),
        **{k: st.just(v) for k, v in common.items()},
    )


@pytest.mark.manual  # minutes of MJX compiles: outside CI's 15 minutes; run with -m manual
@pytest.mark.parametrize("name", MJX_ENVS)
@settings(max_examples=MJX_EXAMPLES, deadline=None)
@given(data=st.data(), seed=seeds)
def test_mjx_episodes(name, data, seed):
    """Sampled wind, tile dampings or target paths under drawn parameters and random motor
    commands in [-1, 1]: finite, ends by episode_length, frozen after done."""
    ep = episode(name)
    params = data.draw(mjx_params(ep))
    inputs = ep.sample(jax.random.key(seed), params)
    actions = data.draw(actions_for(ep))
    obs0, out = ep.run(seed, params, inputs, actions)
    check_episode(ep, obs0, out)
