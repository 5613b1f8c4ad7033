"""Heuristic policies of ``abr``: buffer-based (BBA), BOLA, rate-based (RB), fastMPC, robustMPC,
and the oracle MPC, an upper reference that sees the future of the trace.

Each has ``envs.heuristics``' signature and reads the env state, as Pensieve's baselines read
their simulator's; ``HEURISTICS`` names them for ``envs.heuristics.for_env("abr")``. What each
decides: docs/ENVS.md, "ABR heuristics".
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from envs.abr.dynamics import deliver, request_start
from envs.abr.params import MPC_WINDOW, THROUGHPUT_MEMORY, ABRParams, ABRState
from envs.abr.traces import BYTES_PER_MBIT

MPC_HORIZON = 5  # the MPCs plan this many chunks ahead


def _harmonic_mean(values: jax.Array, valid: jax.Array) -> jax.Array:
    """Harmonic mean over the last axis of the valid entries (0 where none is valid)."""
    count = jnp.sum(valid, axis=-1)
    inverse = jnp.sum(jnp.where(valid, 1.0 / jnp.where(valid, values, 1.0), 0.0), axis=-1)
    return jnp.where(count > 0, count / jnp.where(count > 0, inverse, 1.0), 0.0)


def _throughput_window(state: ABRState) -> tuple[jax.Array, jax.Array]:
    """The last ``THROUGHPUT_MEMORY`` throughputs and which of them were measured."""
    chunk_index = state.chunk - THROUGHPUT_MEMORY + jnp.arange(THROUGHPUT_MEMORY)
    return state.throughput_mbps, chunk_index >= 0


def harmonic_mean_throughput(state: ABRState) -> jax.Array:
    """Harmonic mean of the last ``MPC_WINDOW`` (5) measured throughputs, Mbps (0 before any)."""
    values, valid = _throughput_window(state)
    return _harmonic_mean(values[-MPC_WINDOW:], valid[-MPC_WINDOW:])


def make_buffer_based(reservoir_s: float = 5.0, cushion_s: float = 10.0):
    """Buffer-based (BBA, Huang et al. 2014) as in Pensieve's BB baseline.

    The lowest bitrate while the buffer is below ``reservoir_s``, the highest from
    ``reservoir_s + cushion_s`` on, and in between the bitrate index growing linearly with the
    buffer: ``floor((num_bitrates - 1) * (buffer - reservoir) / cushion)``.
    """

    def buffer_based(key, obs, state, params) -> jax.Array:
        top = params.num_bitrates - 1
        level = jnp.floor(top * (state.buffer_s - reservoir_s) / cushion_s)
        return jnp.clip(level, 0, top).astype(jnp.int32)

    return buffer_based


buffer_based = make_buffer_based()


def rate_based(key, obs, state, params) -> jax.Array:
    """The highest bitrate not above the harmonic mean of the last 5 throughputs (the lowest if
    none is, or before the first chunk)."""
    estimate = harmonic_mean_throughput(state)
    fits = jnp.sum(params.bitrates_mbps <= estimate) - 1
    return jnp.where(state.chunk > 0, jnp.maximum(fits, 0), 0).astype(jnp.int32)


@functools.lru_cache(maxsize=4)
def bitrate_plans(num_bitrates: int, horizon: int) -> np.ndarray:
    """Every bitrate plan over the horizon, ``[num_bitrates ** horizon, horizon]``, in
    lexicographic order (``itertools.product``)."""
    return np.array(list(itertools.product(range(num_bitrates), repeat=horizon)), np.int32)


def robust_mpc_throughput(state: ABRState) -> jax.Array:
    """robustMPC's throughput prediction (Yin et al. 2015, as in Pensieve's ``mpc.py``).

    The harmonic mean of the last 5 throughputs divided by ``1 + max error``, the largest
    relative error ``|estimate_{d-1} - throughput_{d-1}| / throughput_{d-1}`` of the last 5
    decisions ``d`` (each decision's estimate being the harmonic mean at that decision). All of
    it is a function of the last 10 throughputs, which the env state keeps, so the heuristic
    needs no state of its own. The first decision after a chunk has error 0 (no past estimate).
    """
    values, valid = _throughput_window(state)
    k = np.arange(MPC_WINDOW)
    windows = k[:, None] + np.arange(MPC_WINDOW)[None, :]  # chunks d-6..d-2 for d = chunk-4+k
    past_estimate = _harmonic_mean(values[windows], valid[windows])
    actual = values[MPC_WINDOW + k]  # chunk d-1
    decision = state.chunk - (MPC_WINDOW - 1) + k
    has_error = decision >= 2
    error = jnp.abs(past_estimate - actual) / jnp.where(has_error, actual, 1.0)
    max_error = jnp.max(jnp.where(has_error, error, 0.0))
    return harmonic_mean_throughput(state) / (1.0 + max_error)


def mpc_plan_values(state: ABRState, params: ABRParams, throughput_mbps: jax.Array) -> jax.Array:
    """QoE of every plan of ``bitrate_plans`` over the next ``MPC_HORIZON`` chunks, at a constant
    throughput, with the env's buffer model (rebuffering, the cap; no RTT or waiting, which a
    throughput measured over whole downloads already folds in). Chunks past the end of the
    video count nothing."""
    plans = jnp.asarray(bitrate_plans(params.num_bitrates, MPC_HORIZON))
    mbps = params.bitrates_mbps
    buffer = jnp.full(plans.shape[0], state.buffer_s)
    previous = jnp.full(plans.shape[0], mbps[state.last_bitrate])
    has_previous = state.chunk > 0
    value = jnp.zeros(plans.shape[0], jnp.float32)
    for j in range(MPC_HORIZON):
        chunk = state.chunk + j
        bitrate = plans[:, j]
        nbytes = params.chunk_bytes[bitrate, jnp.minimum(chunk, params.num_chunks - 1)]
        download = nbytes / BYTES_PER_MBIT / throughput_mbps
        rebuffer = jnp.maximum(download - buffer, 0.0)
        change = jnp.where(has_previous, jnp.abs(mbps[bitrate] - previous), 0.0)
        reward = (
            mbps[bitrate] - params.rebuffer_penalty * rebuffer - params.smoothness_penalty * change
        )
        in_video = chunk < params.num_chunks
        value = value + jnp.where(in_video, reward, 0.0)
        after = jnp.minimum(
            jnp.maximum(buffer - download, 0.0) + params.chunk_duration_s, params.buffer_cap_s
        )
        buffer = jnp.where(in_video, after, buffer)
        previous, has_previous = mbps[bitrate], True
    return value


def mpc_choice(state: ABRState, params: ABRParams, throughput_mbps: jax.Array) -> jax.Array:
    """The first bitrate of the best plan of ``mpc_plan_values`` at ``throughput_mbps`` (the
    first in lexicographic order among equals, as Pensieve's loop takes it); the lowest bitrate
    before the first chunk, when there is no throughput to predict from."""
    values = mpc_plan_values(state, params, jnp.where(state.chunk > 0, throughput_mbps, 1.0))
    best = jnp.asarray(bitrate_plans(params.num_bitrates, MPC_HORIZON))[jnp.argmax(values), 0]
    return jnp.where(state.chunk > 0, best, 0).astype(jnp.int32)


def robust_mpc(key, obs, state, params) -> jax.Array:
    """robustMPC (Yin et al. 2015): enumerate all ``6 ** 5`` plans over the next 5 chunks in one
    vectorized evaluation at the robust throughput prediction, and take the first bitrate of the
    best plan (the first in lexicographic order among equals, as Pensieve's loop does). The
    lowest bitrate before the first chunk, when there is no throughput to predict from."""
    return mpc_choice(state, params, robust_mpc_throughput(state))


def fast_mpc(key, obs, state, params) -> jax.Array:
    """MPC with the harmonic mean of the last 5 throughputs as the prediction, undiscounted:
    robustMPC without its ``1 + max error`` division (Yin et al. 2015's MPC, whose fastMPC
    variant looks the same decision up in a precomputed table; here it is enumerated)."""
    return mpc_choice(state, params, harmonic_mean_throughput(state))


# --- BOLA ----------------------------------------------------------------------------------------
BOLA_MINIMUM_BUFFER_S = 10.0  # dash.js MINIMUM_BUFFER_S
BOLA_BUFFER_PER_LEVEL_S = 2.0  # dash.js MINIMUM_BUFFER_PER_BITRATE_LEVEL_S


def bola_parameters(
    params: ABRParams,
    buffer_target_s: float | None = None,
    minimum_buffer_s: float = BOLA_MINIMUM_BUFFER_S,
    buffer_per_level_s: float = BOLA_BUFFER_PER_LEVEL_S,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """BOLA's utilities and control parameters ``(u, V, gamma_p)`` as dash.js derives them
    (``BolaRule.calculateBolaParameters``), from the bitrates ``S_m`` and the buffer target.

    ``u_m = ln(S_m / S_1) + 1``: the BOLA paper's utility ``v_m = ln(S_m / S_1)`` plus dash.js's
    offset of 1 (its utilities are normalized so that ``u_1 = 1``). The buffer target is
    ``max(buffer_target_s, minimum_buffer_s + buffer_per_level_s * num_bitrates)``, with
    ``buffer_target_s`` by default the cap less one chunk (36 s here: the buffer in which the
    next chunk still fits below the cap, the BOLA paper's ``Q_max - 1`` chunk, where dash.js
    uses its ``stableBufferTime``, 12 s by default). Then ``gamma_p = (u_M - 1) / (target /
    minimum_buffer_s - 1)`` and ``V = minimum_buffer_s / gamma_p``, i.e. ``V gamma_p =
    minimum_buffer_s`` and ``V (v_M + gamma_p) = target``. (Scored with ``u = v + 1``, the rule
    is the paper's ``(V (v_m + gamma) - Q) / S_m`` with ``gamma = gamma_p + 1``.)
    """
    bitrates = params.bitrates_kbps
    utility = jnp.log(bitrates / bitrates[0]) + 1.0
    target = (
        params.buffer_cap_s - params.chunk_duration_s
        if buffer_target_s is None
        else jnp.float32(buffer_target_s)
    )
    target = jnp.maximum(target, minimum_buffer_s + buffer_per_level_s * params.num_bitrates)
    gamma_p = (utility[-1] - 1.0) / (target / minimum_buffer_s - 1.0)
    return utility, minimum_buffer_s / gamma_p, gamma_p


def make_bola(
    buffer_target_s: float | None = None,
    minimum_buffer_s: float = BOLA_MINIMUM_BUFFER_S,
    buffer_per_level_s: float = BOLA_BUFFER_PER_LEVEL_S,
):
    """BOLA-BASIC (Spiteri et al., "BOLA: Near-optimal bitrate adaptation for online videos",
    INFOCOM 2016), the buffer-level rule of dash.js's ``BolaRule`` (``getQualityFromBufferLevel``):

        argmax_m (V (u_m + gamma_p) - buffer_s) / S_m

    over the bitrates ``S_m`` (kbps; the rule is scale-free), with ``u, V, gamma_p`` of
    ``bola_parameters`` and the highest such ``m`` among equal scores (dash.js's ``>=``). With
    the env's ladder, 4 s chunks and 40 s cap (target 36 s) it steps up one bitrate at about
    13.8, 21.1, 25.5, 29.8 and 33.9 s of buffer: the lowest below 13.8 s, the highest from
    33.9 s. It is BOLA-BASIC alone: none of dash.js's other BOLA states (the throughput rule
    during startup, the placeholder buffer, BOLA-O's oscillation guard) and no waiting of its
    own (the env's client waits at the cap). The first chunk, on an empty buffer, is at the
    lowest bitrate.
    """

    def bola(key, obs, state, params) -> jax.Array:
        utility, v, gamma_p = bola_parameters(
            params, buffer_target_s, minimum_buffer_s, buffer_per_level_s
        )
        score = (v * (utility + gamma_p) - state.buffer_s) / params.bitrates_kbps
        last = params.num_bitrates - 1
        return (last - jnp.argmax(score[::-1])).astype(jnp.int32)  # the highest of the best

    return bola


bola = make_bola()


# --- the oracle ----------------------------------------------------------------------------------
def oracle_plan_values(state: ABRState, params: ABRParams, horizon: int = MPC_HORIZON) -> jax.Array:
    """The env's own QoE of every plan of ``bitrate_plans(num_bitrates, horizon)`` (lexicographic
    order) over the next ``horizon`` chunks, each chunk downloaded through the env's step
    (``envs.abr.dynamics.transition``) on the true trace from where the episode is: RTT, payload
    share, waits at the cap, outages, every rule of the env. Chunks past the end of the video
    count nothing.

    The plans form a tree of ``num_bitrates ** j`` prefixes at depth ``j``, each one step from
    its parent, so the ``6 + 36 + ... + 6 ** 5 = 9,330`` steps of the tree stand for the
    ``5 * 6 ** 5`` of the plans stepped one by one; depth ``j``'s node ``p * num_bitrates + b``
    is its parent ``p`` followed by bitrate ``b``, so the leaves come out in the order of
    ``bitrate_plans``. A parent's request (its wait and the RTT, ``request_start``) is placed
    once for its children.
    """
    link, nb = state.link, params.num_bitrates
    request = jax.vmap(lambda pos, idle: request_start(link, params, pos, idle))
    deliver_all = jax.vmap(
        lambda start, buffer, last, bitrate, chunk: deliver(
            link, params, start, buffer, chunk, last, bitrate
        ),
        in_axes=(0, 0, 0, 0, None),
    )
    one = lambda x: jnp.asarray(x)[None]
    position = jax.tree.map(one, state.position)
    idle, buffer, last = one(state.idle_s), one(state.buffer_s), one(state.last_bitrate)
    value = jnp.zeros(1, jnp.float32)
    for j in range(horizon):
        start = request(position, idle)
        start, buffer, last, value = jax.tree.map(
            lambda x: jnp.repeat(x, nb, axis=0), (start, buffer, last, value)
        )
        bitrate = jnp.tile(jnp.arange(nb, dtype=jnp.int32), nb**j)
        chunk = state.chunk + j
        t = deliver_all(start, buffer, last, bitrate, chunk)
        value = value + jnp.where(chunk < params.num_chunks, t.reward, 0.0)
        position, idle, buffer, last = t.position, t.sleep_s, t.buffer_s, bitrate
    return value


def make_oracle_mpc(horizon: int = MPC_HORIZON):
    """The oracle MPC: the first bitrate of the plan of ``oracle_plan_values`` with the highest
    true QoE over the next ``horizon`` chunks (the first in lexicographic order among equals).

    An ORACLE, not a policy a client could run: it reads the trace's future from the env state
    (``state.link``), which no observation carries. It knows exactly what each plan would
    download and rebuffer over its horizon, though not what lies beyond it, so it is an upper
    reference for the MPCs (of what a perfect throughput predictor would give them), not the
    optimum of the whole session. ``is_oracle`` marks it: result tables do not count it as the
    best heuristic.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"oracle MPC horizon must be an integer >= 1, got {horizon!r}")

    def oracle_mpc(key, obs, state, params) -> jax.Array:
        values = oracle_plan_values(state, params, horizon)
        return (jnp.argmax(values) // params.num_bitrates ** (horizon - 1)).astype(jnp.int32)

    oracle_mpc.oracle = True
    return oracle_mpc


oracle_mpc = make_oracle_mpc()


HEURISTICS = {
    "buffer_based": buffer_based,
    "bola": bola,
    "rate_based": rate_based,
    "fast_mpc": fast_mpc,
    "robust_mpc": robust_mpc,
    "oracle_mpc": oracle_mpc,
}
