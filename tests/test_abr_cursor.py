"""The trace clock's cursor (``envs.abr.clock._search_from``) against the plain searches and the
reference.

The cursor reads ``clock.WINDOW`` samples from where the clock is and falls back to the two
O(log L) searches (``WINDOW = 0``) when the answer is not among them. Both must find the same
sample, exactly: ``_search_from`` against ``_search`` on random tables, cursors and keys, under
``vmap`` (where some lanes of a call fall back and others do not); and whole episodes of random
actions on random traces batched together, with a window of 2 (falling back in most steps) as
well as the default, on traces that wrap within a chunk, on a slow trace that wraps tens of
thousands of times and far into a long fast one (float32 byte totals), where the clock's sample
and period counts must be equal and everything agrees with the float64 reference
(``tests/reference/abr.py``). The floats of the two paths are not always bit-identical: XLA's CPU
backend contracts a multiply and an add into one fused multiply-add within a fused kernel, and
the two paths fuse the download's arithmetic differently at the tests' optimization level 0
(at XLA's default level, the benchmark's, their returns came out bit-identical), so rounding of
~1 ulp in a step's offset may differ and drift by up to ~1e-4 over an episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.abr import Inputs, clock
from envs.abr.heuristics import oracle_plan_values
from tests.abr_helpers import reference_for

ENV = envs.make("abr")
PARAMS = ENV.default_params
N = PARAMS.num_chunks
STEPS = N + 2  # two steps after done
KEY = jax.random.key(0)
F32 = {"rtol": 1e-4, "atol": 5e-3}  # the float32 tolerances of tests/test_abr.py


def _rollout(inputs, actions):
    obs0, state = ENV.reset(KEY, PARAMS, inputs)

    def body(state, action):
        obs, state, reward, done, info = ENV.step(KEY, state, action, PARAMS)
        p = state.position
        return state, (obs, reward, done, info, p.segment, p.offset_s, p.periods)

    return obs0, jax.lax.scan(body, state, actions)[1]


def rollouts(inputs, actions, window: int, monkeypatch):
    """Batched episodes with ``clock.WINDOW = window`` (a fresh trace: WINDOW is read then)."""
    monkeypatch.setattr(clock, "WINDOW", window)
    fn = jax.jit(jax.vmap(lambda i, a: _rollout(i, a)))
    return jax.tree.map(np.asarray, fn(inputs, jnp.asarray(actions)))


def random_trace(rng: np.random.Generator, kind: str) -> Inputs:
    """A random trace of one of several kinds; every one padded to the env's length."""
    if kind == "norway_like":  # ~1 s samples, 0.1-6 Mbps
        n = int(rng.integers(30, 300))
        dt, bw = rng.uniform(0.5, 1.5, n), rng.uniform(0.1, 6.0, n)
    elif kind == "outages":  # zero-bandwidth runs
        n = int(rng.integers(10, 200))
        dt, bw = rng.uniform(0.2, 3.0, n), rng.uniform(0.0, 4.0, n) * (rng.random(n) > 0.3)
        bw[0] = max(bw[0], 0.5)
    elif kind == "short":  # a few samples: a chunk wraps the trace, often several times
        n = int(rng.integers(1, 6))
        dt, bw = rng.uniform(0.3, 2.0, n), rng.uniform(0.05, 1.0, n)
    elif kind == "fine":  # 0.1 s samples: a download crosses tens of them
        n = int(rng.integers(200, 512))
        dt, bw = np.full(n, 0.1), rng.uniform(0.2, 3.0, n)
    else:
        raise ValueError(kind)
    time_s = np.concatenate([[0.0], np.cumsum(dt[:-1])])
    period = time_s[-1] + 1.0
    return Inputs.from_trace(time_s, bw, start=float(rng.uniform(0.0, period)))


KINDS = ("norway_like", "outages", "short", "fine")


def batch(traces: list[Inputs]) -> Inputs:
    return jax.tree.map(lambda *x: jnp.stack(x), *traces)


def reference_steps(inputs: Inputs, actions: np.ndarray) -> list[dict]:
    sim = reference_for(inputs, PARAMS)
    return [sim.step(int(a)) for a in actions]


def assert_same(a, b):
    """Integers and booleans equal, floats within the reference tests' float32 tolerances."""
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, **F32)
        else:
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("window", [2, 16])
def test_search_from_finds_what_the_search_finds(window, monkeypatch):
    """Random nondecreasing tables (with runs of equal entries, as zero-rate samples give),
    random cursors at or below the answer (or anywhere, or 0) and keys, vmapped: the same
    index as ``_search``, whether the window holds it or not."""
    monkeypatch.setattr(clock, "WINDOW", window)
    rng = np.random.default_rng(window)
    size, lanes = 300, 4096
    steps = rng.uniform(0.0, 1.0, (lanes, size + 1)) * (rng.random((lanes, size + 1)) > 0.2)
    table = np.cumsum(steps, axis=1).astype(np.float32)
    table[:, size:] = table[:, size - 1 : size]  # the period's end, as make_link pads
    key = rng.uniform(-1.0, table[:, -1] + 1.0).astype(np.float32)
    accept_of = lambda q: lambda t: t <= q
    coarse = table[:, :size:32]
    searched = jax.jit(jax.vmap(lambda t, c, q: clock._search(t, c, size, accept_of(q))))(
        table, coarse, key
    )
    answer = np.asarray(searched)
    cursor = np.where(
        rng.random(lanes) < 0.7,
        np.maximum(answer - rng.integers(0, 2 * window, lanes), 0),
        rng.integers(0, size + 1, lanes),
    ).astype(np.int32)
    cursor[:16] = 0
    found = jax.jit(
        jax.vmap(lambda t, c, q, k: clock._search_from(t, c, size, accept_of, (q,), k))
    )(table, coarse, key, cursor)
    np.testing.assert_array_equal(np.asarray(found), answer)
    assert np.any(answer - cursor >= window) and np.any(answer - cursor < window - 1)
    assert np.any(cursor > answer)  # the answer before the cursor: the search finds it


def test_the_cursor_steps_as_the_searches_do(monkeypatch):
    """Random traces of every kind, bundled ones and the far-into-a-long-fast-trace and
    wrapping ones of tests/test_abr.py, one batch, random actions over whole episodes: with the
    window of 16, a window of 2 (falling back to the searches in most steps) and the searches
    alone, the same samples and periods of the clock, step by step, and the same observations,
    rewards, done and infos (floats to float32 rounding); and the cursor's steps agree with
    the reference."""
    rng = np.random.default_rng(29)
    traces = [random_trace(rng, KINDS[i % len(KINDS)]) for i in range(12)]
    for seed in range(4):
        traces.append(ENV.sample_inputs(jax.random.key(seed), PARAMS))
    fast = (51.0 * np.arange(256)[:, None] + np.array([0.0, 1.0])).ravel()
    traces.append(Inputs.from_trace(fast, np.tile([20.0, 0.02], 256), start=0.9 * 51.0 * 256))
    traces.append(Inputs.from_trace([0.0, 1.0, 2.0], [0.05, 0.0, 0.1], start=2.5))
    traces.append(Inputs.from_trace([0.0, 1.0, 3.0, 3.5], [2.0, 0.0, 0.5, 0.0], start=3.9))
    traces.append(Inputs.from_trace([0.0], [1.5], start=0.25))
    inputs = batch(traces)
    actions = rng.choice(6, size=(len(traces), STEPS), p=(0.35, 0.25, 0.15, 0.1, 0.08, 0.07))
    searched = rollouts(inputs, actions, 0, monkeypatch)
    cursor = rollouts(inputs, actions, 16, monkeypatch)
    assert_same(cursor, searched)
    assert_same(rollouts(inputs, actions, 2, monkeypatch), searched)

    _, (obs, reward, done, info, *_) = cursor
    periods = cursor[1][-1]
    assert np.any(periods[:, N - 1] > 1000)  # the slow trace wrapped many times
    for i, trace in enumerate(traces):
        expected = reference_steps(trace, actions[i])
        np.testing.assert_array_equal(done[i], [e["done"] for e in expected])
        np.testing.assert_allclose(reward[i], [e["reward"] for e in expected], **F32)
        for key in ("download_time_s", "buffer_s", "rebuffer_s", "sleep_s", "wall_time_s"):
            np.testing.assert_allclose(
                info[key][i, :N], [e[key] for e in expected[:N]], err_msg=f"{i} {key}", **F32
            )


def test_the_cursor_goes_forward_a_few_samples_a_step(monkeypatch):
    """What the window rests on: on the bundled traces a step moves the clock by a few samples
    (from the cursor, or from the period's start after a wrap), so with the buffer-based mix
    of actions the window of 16 rarely misses; and when it misses, the search answers."""
    inputs = batch([ENV.sample_inputs(jax.random.key(s), PARAMS) for s in range(16)])
    rng = np.random.default_rng(3)
    actions = rng.choice(6, size=(16, STEPS))
    segment, periods = rollouts(inputs, actions, 16, monkeypatch)[1][4:7:2]
    step = np.diff(segment[:, :N], axis=1)
    moved = np.where(np.diff(periods[:, :N], axis=1) == 0, step, segment[:, 1:N])
    assert np.all(moved >= 0)
    assert np.percentile(moved, 99) < clock.WINDOW - 1


@pytest.mark.parametrize("seed", [0, 1])
def test_the_oracle_plans_the_same_with_the_cursor(seed, monkeypatch):
    """The oracle MPC steps the clock through ``vmap`` over 9,330 plan nodes: the same values
    (to float32 rounding: see the module's docstring)."""
    inputs = random_trace(np.random.default_rng(seed), ("outages", "fine")[seed])
    _, state = ENV.reset(KEY, PARAMS, inputs)
    for a in (5, 0, 3):
        _, state, *_ = ENV.step(KEY, state, jnp.int32(a), PARAMS)
    values = {}
    for window in (0, 16):
        monkeypatch.setattr(clock, "WINDOW", window)
        values[window] = np.asarray(jax.jit(lambda s: oracle_plan_values(s, PARAMS))(state))
    np.testing.assert_allclose(values[16], values[0], rtol=1e-5, atol=1e-4)
