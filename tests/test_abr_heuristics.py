"""The ``abr`` heuristics, on hand-made states and, along whole episodes, against their Python
versions (``tests/reference/abr.py``): robustMPC and fastMPC against a brute-force enumeration
of the plans, BOLA against dash.js's rule written out, the oracle MPC against every plan
replayed in a copy of the reference simulator.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import abr, heuristics
from envs.abr import Inputs
from envs.abr.clock import elapsed
from envs.abr.heuristics import bitrate_plans
from tests.abr_helpers import (
    ENV,
    F32,
    HAND_MADE,
    KEY,
    PARAMS,
    N,
    _policy_rollout,
    random_actions,
    reference_for,
)
from tests.reference import abr as ref


# --- heuristics ---------------------------------------------------------------------------------
def hand_state(buffer_s=0.0, chunk=0, throughputs=(), last_bitrate=0):
    """A state with the given buffer, chunk index, throughput history (oldest first) and last
    bitrate; the trace is irrelevant to the heuristics."""
    _, state = ENV.reset(KEY, PARAMS, Inputs.from_trace([0.0], [1.0]))
    history = np.zeros(abr.THROUGHPUT_MEMORY, np.float32)
    recent = np.asarray(throughputs, np.float32)[-abr.THROUGHPUT_MEMORY :]
    if recent.size:
        history[-recent.size :] = recent
    return state.replace(
        buffer_s=jnp.float32(buffer_s),
        chunk=jnp.int32(chunk),
        throughput_mbps=jnp.asarray(history),
        last_bitrate=jnp.int32(last_bitrate),
    )


def decide(policy, states):
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    obs = jnp.zeros((len(states), ENV.observation_size(PARAMS)))
    run = jax.vmap(policy, in_axes=(None, 0, 0, None))
    return np.asarray(jax.jit(run)(KEY, obs, batch, PARAMS)).tolist()


def test_buffer_based_by_hand():
    buffers = [0.0, 4.9, 5.0, 7.5, 14.9, 15.0, 30.0, 40.0]
    got = decide(
        abr.buffer_based, [hand_state(buffer_s=b, chunk=3, throughputs=[1.0]) for b in buffers]
    )
    assert got == [0, 0, 0, 1, 4, 5, 5, 5]


def test_rate_based_by_hand():
    cases = [
        ((), 0),  # no chunk yet: the lowest
        ((1.0, 2.0, 4.0, 4.0, 4.0), 3),  # harmonic mean 5 / 2.25 = 2.22: 1850 kbps
        ((9.0, 9.0, 1.0, 2.0, 4.0, 4.0, 4.0), 3),  # only the last 5 count
        ((1.0, 1.0), 1),  # 1 Mbps: 750 kbps
        ((0.1,), 0),  # below the lowest bitrate: the lowest
        ((10.0,) * 5, 5),
    ]
    states = [hand_state(chunk=len(t), throughputs=t) for t, _ in cases]
    assert decide(abr.rate_based, states) == [e for _, e in cases]


MPC_PREDICTIONS = {
    "robust_mpc": abr.robust_mpc_throughput,
    "fast_mpc": abr.harmonic_mean_throughput,
}
mpc_details = jax.jit(
    lambda state, params, name: (
        MPC_PREDICTIONS[name](state),
        abr.mpc_plan_values(state, params, MPC_PREDICTIONS[name](state)),
        abr.HEURISTICS[name](KEY, None, state, params),
    ),
    static_argnums=2,
)


def check_mpc_decision(action: int, sim: ref.ReferenceABR, heuristic=ref.robust_mpc, tol=1e-4):
    """The JAX choice is the brute-force one, or starts a plan worth the same up to ``tol``
    (relative)."""
    expected, values = heuristic(sim)
    if action != expected:
        best = max(values.values())
        mine = max(v for plan, v in values.items() if plan[0] == action)
        assert mine >= best - tol * (1 + abs(best)), (action, expected, mine, best)


@pytest.mark.parametrize("name", ["robust_mpc", "fast_mpc"])
@pytest.mark.parametrize(
    ("buffer_s", "chunk", "throughputs", "last"),
    [
        (6.0, 3, (2.0, 1.0, 3.0), 2),
        (2.0, 1, (1.5,), 0),
        (20.0, 12, (0.7, 4.1, 3.3, 2.2, 1.1, 0.9, 2.7, 3.8, 1.6, 2.4, 0.8, 2.0), 4),
        (39.0, 40, (4.0, 5.0, 6.0, 5.5, 4.5, 5.0, 6.5, 7.0, 5.0, 6.0), 3),
        (10.0, N - 2, (3.0, 2.5, 1.0, 0.5, 2.0, 1.5, 1.2, 2.2, 1.8, 1.1), 1),  # horizon 2
    ],
)
def test_mpc_brute_force(name, buffer_s, chunk, throughputs, last):
    state = hand_state(buffer_s, chunk, throughputs, last)
    prediction, values, action = mpc_details(state, PARAMS, name)
    sim = reference_for(Inputs.from_trace([0.0], [1.0]), PARAMS)
    sim.buffer, sim.chunk, sim.last_bitrate = buffer_s, chunk, last
    sim.throughputs = [float(np.float32(x)) for x in throughputs]
    if name == "robust_mpc":
        expected_prediction = ref.robust_mpc_throughput(sim.throughputs)
    else:
        expected_prediction = ref.harmonic_mean(sim.throughputs[-5:])
    assert float(prediction) == pytest.approx(expected_prediction, rel=1e-5)
    expected = ref.mpc_plan_values(sim, float(prediction))
    steps = len(next(iter(expected)))
    plans = bitrate_plans(6, abr.MPC_HORIZON)
    np.testing.assert_allclose(
        np.asarray(values), [expected[tuple(p[:steps])] for p in plans], rtol=1e-5, atol=1e-4
    )
    check_mpc_decision(int(action), sim, getattr(ref, name))


def test_fast_mpc_is_robust_mpc_without_the_discount():
    """Steady throughputs: no past error, so the two predict alike and decide alike; after a
    jump the robust one predicts less and never picks a higher bitrate."""
    steady = hand_state(8.0, 12, (2.0,) * 10, 2)
    jumpy = hand_state(8.0, 12, (2.0, 0.5, 3.0, 0.8, 2.5, 4.0, 0.6, 3.5, 1.0, 3.0), 2)
    for state, same in ((steady, True), (jumpy, False)):
        fast, _, fast_action = mpc_details(state, PARAMS, "fast_mpc")
        robust, _, robust_action = mpc_details(state, PARAMS, "robust_mpc")
        assert (float(fast) == pytest.approx(float(robust), rel=1e-6)) == same
        assert int(robust_action) <= int(fast_action)
    assert float(robust) < 0.6 * float(fast)  # the jumpy history: a max error near 100 %


def test_mpc_first_chunk():
    for policy in (abr.robust_mpc, abr.fast_mpc):
        assert decide(policy, [hand_state(buffer_s=0.0, chunk=0)]) == [0]


def test_bola_by_hand():
    """dash.js's parameters for the env's ladder (u_M = ln(4300 / 300) + 1 = 3.6626) and a
    36 s target: gamma_p = 2.6626 / 2.6 = 1.0241, V = 10 / gamma_p = 9.765; the lowest bitrate
    up to 13.8 s of buffer, the highest from 33.9 s (where its score first beats 2,850 kbps's:
    (V (u + gamma_p) - Q) / S equal at Q = 33.85 s)."""
    u, v, gamma_p = (float(x) if np.ndim(x) == 0 else np.asarray(x)
                     for x in abr.bola_parameters(PARAMS))  # fmt: skip
    assert u[0] == pytest.approx(1.0) and u[-1] == pytest.approx(math.log(4300 / 300) + 1)
    assert gamma_p == pytest.approx((math.log(4300 / 300)) / 2.6, rel=1e-6)
    assert v * gamma_p == pytest.approx(10.0, rel=1e-6)
    assert v * (u[-1] - 1 + gamma_p) == pytest.approx(36.0, rel=1e-6)
    s = np.asarray(abr.BITRATES_KBPS)
    top = v * (s[5] * (u[4] + gamma_p) - s[4] * (u[5] + gamma_p)) / (s[5] - s[4])
    assert top == pytest.approx(33.85, abs=0.01)
    got = decide_buffers(abr.bola, [0.0, 13.7, 13.9, 33.8, 33.9, 40.0])
    assert got[0] == 0 and got[1] == 0 and got[2] == 1 and got[3] == 4 and got[4:] == [5, 5]


def decide_buffers(policy, buffers) -> list[int]:
    """``policy``'s choices in one state at each of ``buffers`` (seconds), in one vmapped call."""
    base = hand_state(chunk=5, throughputs=[1.0])
    n = len(buffers)
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), base)
    batch = batch.replace(buffer_s=jnp.asarray(buffers, jnp.float32))
    run = jax.vmap(policy, in_axes=(None, None, 0, None))
    return np.asarray(jax.jit(run)(KEY, None, batch, PARAMS)).tolist()


@pytest.mark.parametrize("target", [None, 12.0, 30.0])
def test_bola_matches_reference(target):
    """Every 0.05 s of buffer from 0 to 40 s against dash.js's rule written out (``ref.bola``),
    with the default target (the cap less a chunk), dash.js's default stable buffer (12 s: the
    target is then 10 + 2 * 6 = 22 s) and 30 s."""
    buffers = np.arange(0.0, 40.0, 0.05)
    policy = abr.make_bola() if target is None else abr.make_bola(buffer_target_s=target)
    got = decide_buffers(policy, buffers)
    sim = reference_for(Inputs.from_trace([0.0], [1.0]), PARAMS)
    expected = []
    for b in buffers:
        sim.buffer = float(np.float32(b))
        expected.append(ref.bola(sim, target))
    assert len(set(expected)) == 6  # every bitrate is chosen somewhere in [0, 40)
    mismatches = [(b, g, e) for b, g, e in zip(buffers, got, expected, strict=True) if g != e]
    assert not mismatches
    assert got == sorted(got)  # the bitrate never falls as the buffer grows


@pytest.fixture(scope="module")
def heuristic_runs():
    """Every heuristic but the oracle (``test_oracle_mpc_*``) over the 16 test traces, vmapped:
    one program for all, the heuristic chosen by ``lax.switch`` (one compile, not five)."""
    inputs = ENV.test_traces(PARAMS)
    names = [n for n, policy in abr.HEURISTICS.items() if not heuristics.is_oracle(policy)]
    policies = [abr.HEURISTICS[n] for n in names]

    def run(params, inputs, index):
        policy = lambda key, obs, state, params: jax.lax.switch(
            index, policies, key, obs, state, params
        )
        return jax.vmap(_policy_rollout, in_axes=(None, 0, None))(params, inputs, policy)

    run = jax.jit(run)
    return inputs, {name: run(PARAMS, inputs, i) for i, name in enumerate(names)}


def test_heuristics_vmapped(heuristic_runs):
    _, runs = heuristic_runs
    returns = {}
    for name, (actions, rewards, _) in runs.items():
        assert actions.shape == (16, N) and rewards.shape == (16, N)
        assert np.all((np.asarray(actions) >= 0) & (np.asarray(actions) < 6))
        returns[name] = float(np.mean(np.sum(rewards, axis=1)))
    assert returns["robust_mpc"] > max(returns["buffer_based"], returns["rate_based"]), returns
    assert returns["bola"] > max(returns["buffer_based"], returns["rate_based"]), returns


def _bola_clear(sim: ref.ReferenceABR, margin: float = 1e-3) -> bool:
    """Whether BOLA's choice stays the same within ``margin`` seconds of the buffer (float32
    rounding may flip it right at a switch point)."""
    buffer = sim.buffer
    sim.buffer = buffer - margin
    low = ref.bola(sim)
    sim.buffer = buffer + margin
    high = ref.bola(sim)
    sim.buffer = buffer
    return low == high


@pytest.mark.parametrize("trace", [0, 7])
def test_heuristics_match_reference_along_episodes(heuristic_runs, trace):
    inputs, runs = heuristic_runs
    one = jax.tree.map(lambda x: x[trace], inputs)
    boundaries = 5.0 + 10.0 * np.arange(6) / 5
    ladder = np.asarray(abr.BITRATES_KBPS) / 1000
    checked = dict.fromkeys(runs, 0)
    for name, (actions, rewards, _) in runs.items():
        actions, rewards = np.asarray(actions[trace]), np.asarray(rewards[trace])
        sim = reference_for(one, PARAMS)
        mpc_checks = set(range(0, N, 37)) | {1, 2, 3, N - 3, N - 1}
        for t, a in enumerate(actions.tolist()):
            if name == "buffer_based":
                if np.min(np.abs(sim.buffer - boundaries)) > 1e-3:
                    assert a == ref.buffer_based(sim), (t, sim.buffer)
                    checked[name] += 1
            elif name == "bola":
                if _bola_clear(sim):
                    assert a == ref.bola(sim), (t, sim.buffer)
                    checked[name] += 1
            elif name == "rate_based":
                estimate = ref.harmonic_mean(sim.throughputs[-5:]) if sim.throughputs else 0.0
                if np.min(np.abs(estimate - ladder)) > 1e-4 * estimate:
                    assert a == ref.rate_based(sim), (t, estimate)
                    checked[name] += 1
            elif t in mpc_checks:
                check_mpc_decision(a, sim, getattr(ref, name))
                checked[name] += 1
            out = sim.step(a)
            assert rewards[t] == pytest.approx(out["reward"], rel=F32["rtol"], abs=F32["atol"])
    assert min(checked.values()) >= 15, checked
    for name in ("buffer_based", "bola", "rate_based"):
        assert checked[name] > 0.95 * N, checked  # the rounding margins skip few decisions


# --- the oracle MPC ------------------------------------------------------------------------------
SHORT = envs.make("abr", num_chunks=30).default_params


short_rollout = jax.jit(lambda p, z, policy: _policy_rollout(p, z, policy)[:2], static_argnums=2)
ORACLE_3 = abr.make_oracle_mpc(horizon=3)


@pytest.mark.parametrize(
    ("params", "inputs"),
    [
        (SHORT, ENV.sample_inputs(jax.random.key(21), PARAMS.replace(input_source="test"))),
        (
            SHORT.replace(drain_quantum_s=jnp.float32(0.5)),  # Pensieve's ticks, outages, wraps
            Inputs.from_trace(*HAND_MADE["outages_fast"][:2], start=HAND_MADE["outages_fast"][2]),
        ),
    ],  # fmt: skip
    ids=["test-trace", "outages-ticks"],
)
def test_oracle_mpc_matches_reference_along_episodes(params, inputs):
    """A 3-chunk-horizon oracle along a 30-chunk session: at every decision its choice is the
    brute force's over copies of the reference simulator (or worth the same up to float32
    rounding), and the session's rewards agree step by step."""
    actions, rewards = map(np.asarray, short_rollout(params, inputs, ORACLE_3))
    sim = reference_for(inputs, params)
    for t, a in enumerate(actions.tolist()):
        check_mpc_decision(a, sim, lambda s: ref.oracle_mpc(s, horizon=3), tol=1e-3)
        out = sim.step(a)
        assert rewards[t] == pytest.approx(out["reward"], rel=F32["rtol"], abs=F32["atol"])
    assert len(set(actions.tolist())) >= 2  # it adapts


oracle_values = jax.jit(abr.oracle_plan_values)
oracle_choice = jax.jit(abr.oracle_mpc)


@pytest.mark.parametrize("seed", [0, 1])
def test_oracle_plan_values_match_reference(seed):
    """Every one of the 6 ** 5 plans of the full-horizon oracle, valued in the JAX tree and by
    replaying it in a copy of the reference, somewhere in a real session (after random
    choices), and near the end of the video where the horizon is cut short."""
    inputs = ENV.sample_inputs(jax.random.key(30 + seed), PARAMS.replace(input_source="test"))
    stop = (40, N - 3)[seed]
    _, state = jax.jit(ENV.reset)(KEY, PARAMS, inputs)
    sim = reference_for(inputs, PARAMS)
    step = jax.jit(ENV.step)
    for a in random_actions(30 + seed)[:stop].tolist():
        _, state, *_ = step(KEY, state, a, PARAMS)
        sim.step(a)
    values = np.asarray(oracle_values(state, PARAMS))
    expected = ref.oracle_plan_values(sim)
    steps = len(next(iter(expected)))
    assert steps == min(5, N - stop)
    plans = bitrate_plans(6, abr.MPC_HORIZON)
    want = np.array([expected[tuple(p[:steps])] for p in plans])
    np.testing.assert_allclose(values, want, rtol=1e-4, atol=5e-3)
    assert want.max() - want.min() > 1.0  # the plans do differ
    action = int(oracle_choice(KEY, None, state, PARAMS))
    check_mpc_decision(action, sim, ref.oracle_mpc, tol=1e-3)


def test_oracle_mpc_sees_the_outage_coming():
    """10 Mbps, collapsing to 0.2 Mbps for minutes just as the 7th chunk is requested. After 6
    chunks at the top bitrate (some 13 s of buffer) the throughput history says 10 Mbps, so
    fastMPC picks a high bitrate; the oracle knows the link is about to collapse, where a top
    chunk would take 90 s, and picks the lowest."""
    step, reset = jax.jit(ENV.step), jax.jit(ENV.reset)

    def after_six_top_chunks(collapse_s):
        inputs = Inputs.from_trace([0.0, collapse_s, 300.0], [10.0, 0.2, 0.2], start=0.0)
        _, state = reset(KEY, PARAMS, inputs)
        for _ in range(6):
            _, state, *_ = step(KEY, state, 5, PARAMS)
        return state

    six_s = float(_elapsed_s(after_six_top_chunks(100.0)))  # how long the 6 chunks take
    state = after_six_top_chunks(six_s + 0.05)  # the same 6 chunks; the 7th meets the collapse
    assert float(_elapsed_s(state)) == pytest.approx(six_s, abs=1e-4)
    assert float(state.buffer_s) > 10.0
    fast = int(jax.jit(abr.fast_mpc)(KEY, None, state, PARAMS))
    oracle = int(oracle_choice(KEY, None, state, PARAMS))
    assert fast >= 4 and oracle == 0, (fast, oracle)


def _elapsed_s(state):
    return elapsed(state.link, state.start, state.position)


def test_the_oracle_is_labelled_and_never_the_best_heuristic():
    """In ``Scores`` and in train.py's final table the oracle's row says "(oracle)" and the
    gaps are to the best other heuristic (robustMPC here), the oracle's own gap included."""
    from types import SimpleNamespace

    import train as cli
    from idb_jax import TrainConfig
    from idb_jax.evaluate import Scores

    row = lambda mean, heuristic: {"mean": mean, "std": 0.0, "returns": [mean],
                                   "heuristic": heuristic}  # fmt: skip
    scores = Scores(policy=row(500.0, False), robust_mpc=row(400.0, True),
                    oracle_mpc={**row(600.0, True), "oracle": True})  # fmt: skip
    table = repr(scores)
    assert "oracle_mpc (oracle)" in table and "+25.0%" in table and "+50.0%" in table

    returns = lambda mean: np.full(3, mean)
    heuristic_returns = {"robust_mpc": returns(400.0), "oracle_mpc": returns(600.0),
                         "bola": returns(380.0)}  # fmt: skip
    result = SimpleNamespace(
        evaluations={"test_return": np.stack([returns(300.0), returns(500.0)])},
        heuristics=heuristic_returns,
    )
    text = cli.report(TrainConfig(env="abr"), {"state": result})
    lines = {line.split()[0]: line for line in text.splitlines()[1:] if line.strip()}
    assert "oracle_mpc (oracle)" in lines["oracle_mpc"] and lines["oracle_mpc"].endswith("+50.0%")
    assert lines["policy"].endswith("+25.0%") and lines["robust_mpc"].endswith("+0.0%")
    assert "upper reference" in text
