"""The ``abr`` environment: ``make_params``, the input traces, ``reset`` and ``step`` (the
contract: docs/ENVS.md, "``abr``"; one step's dynamics and reward: ``envs.abr.dynamics``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.abr import clock
from envs.abr.dynamics import transition
from envs.abr.params import (
    BITRATES_KBPS,
    HISTORY_LEN,
    INPUT_SOURCES,
    MIN_DRAIN_QUANTUM_S,
    NUM_CHUNKS,
    TEST_SESSIONS,
    THROUGHPUT_MEMORY,
    ABRParams,
    ABRState,
)
from envs.abr.synthetic import (
    SyntheticModel,
    check_randomization,
    fit_synthetic,
    sample_randomized,
)
from envs.abr.traces import (
    BYTES_PER_MBIT,
    NORWAY_TRACE_DIR,
    Inputs,
    TraceFolder,
    as_inputs,
    check_trace,
    hold_last_sample,
    load_chunk_bytes,
    load_trace_banks,
    sample_from_bank,
    trace_folder,
)
from envs.base import InputDrivenEnv, where_done


@functools.lru_cache(maxsize=8)
def _trace_sets(
    folder: TraceFolder,
    max_len: int | None,
    num_states: int,
    test: TraceFolder | None = None,
    train: tuple[TraceFolder, ...] | None = None,
    train_weights: tuple[float, ...] | None = None,
    last_sample_s: float | str = 1.0,
) -> dict[str, Any]:
    """Load, split, pad and fit once per (folders, weights, length, states, last sample):
    numpy arrays and names. A folder is keyed by its path and the fingerprint of its files, so
    one edited since is read again."""
    sets, loaded = load_trace_banks(
        folder.path,
        max_len,
        None if test is None else test.path,
        None if train is None else tuple(t.path for t in train),
        train_weights,
        last_sample_s,
    )
    return {**sets, "synthetic": fit_synthetic(loaded, num_states)}


def _train_folders(
    train_trace_dirs: Any, train_trace_weights: Any
) -> tuple[tuple[TraceFolder, ...] | None, tuple[float, ...] | None]:
    """``train_trace_dirs`` and ``train_trace_weights`` checked (each folder there and holding
    trace files), as ``TraceFolder``s and floats; a bad value raises ``ValueError`` naming it."""
    if train_trace_dirs is None:
        if train_trace_weights is not None:
            raise ValueError("train_trace_weights needs train_trace_dirs (one weight a folder)")
        return None, None
    if isinstance(train_trace_dirs, str | Path) or not isinstance(train_trace_dirs, list | tuple):
        raise ValueError(
            f"train_trace_dirs must be a list of trace folders, got {train_trace_dirs!r}"
        )
    if not train_trace_dirs:
        raise ValueError("train_trace_dirs must name at least one folder (None: trace_dir's)")
    folders = []
    for i, path in enumerate(train_trace_dirs):
        try:
            folders.append(trace_folder(path))
        except ValueError as e:
            raise ValueError(f"train_trace_dirs[{i}]: {e}") from None
    paths = [f.path for f in folders]
    if len(set(paths)) < len(paths):
        again = next(p for p in paths if paths.count(p) > 1)
        raise ValueError(f"train_trace_dirs names {again!r} twice; weight it instead")
    if train_trace_weights is None:
        return tuple(folders), None
    if not isinstance(train_trace_weights, list | tuple) or len(train_trace_weights) != len(
        folders
    ):
        raise ValueError(
            f"train_trace_weights must be a list of {len(folders)} numbers, one for each of "
            f"train_trace_dirs, got {train_trace_weights!r}"
        )
    weights = []
    for w in train_trace_weights:
        ok = isinstance(w, int | float | np.number) and not isinstance(w, bool)
        if not (ok and math.isfinite(float(w)) and float(w) > 0):
            raise ValueError(
                f"train_trace_weights must be finite numbers > 0, got {train_trace_weights!r}"
            )
        weights.append(float(w))
    return tuple(folders), tuple(weights)


class ABR(InputDrivenEnv):
    """``abr``; its dynamics, observation and reward: docs/ENVS.md, "``abr``"."""

    discrete = True
    name = "abr"
    reward_description = "total QoE of a video session, linear QoE in Mbps (higher is better)"

    def make_params(
        self,
        trace_dir: str | Path | None = None,
        test_trace_dir: str | Path | None = None,
        train_trace_dirs: list[str | Path] | None = None,
        train_trace_weights: list[float] | None = None,
        last_sample_s: float | str = 1.0,
        input_source: str = "train",
        test_sessions: str | None = None,
        num_chunks: int = NUM_CHUNKS,
        max_trace_len: int | None = None,
        chunk_duration_s: float = 4.0,
        buffer_cap_s: float = 40.0,
        drain_quantum_s: float = 0.0,
        link_rtt_s: float = 0.08,
        packet_payload_portion: float = 0.95,
        rebuffer_penalty: float = 4.3,
        smoothness_penalty: float = 1.0,
        synthetic_states: int = 8,
        synthetic_fraction: float = 0.0,
        synthetic_scale: tuple[float, float] = (1.0, 1.0),
        synthetic_volatility: tuple[float, float] = (1.0, 1.0),
        synthetic_outage_rate: tuple[float, float] = (0.0, 0.0),
        synthetic_outage_s: float = 4.0,
        synthetic_outage_mbps: float = 0.05,
    ) -> ABRParams:
        if input_source not in INPUT_SOURCES:
            raise ValueError(f"input_source must be one of {INPUT_SOURCES}, got {input_source!r}")
        if (
            isinstance(synthetic_fraction, bool)
            or not isinstance(synthetic_fraction, int | float)
            or not 0.0 <= synthetic_fraction <= 1.0
        ):
            raise ValueError(
                f"abr parameter synthetic_fraction must be a number in [0, 1] (the share of "
                f"training draws that are synthetic traces), got {synthetic_fraction!r}"
            )
        if synthetic_fraction and input_source != "train":
            raise ValueError(
                f"abr parameter synthetic_fraction mixes synthetic traces into the training "
                f"traces' draws, so it needs input_source='train', got {input_source!r} "
                f"(input_source='synthetic' draws synthetic traces only)"
            )
        randomization = check_randomization(
            synthetic_scale,
            synthetic_volatility,
            synthetic_outage_rate,
            synthetic_outage_s,
            synthetic_outage_mbps,
            sample_s=1.0,  # checked here, before any load; the fitted model's below
        )
        if test_sessions is None:
            test_sessions = "sample" if test_trace_dir is None else "per_trace"
        if test_sessions not in TEST_SESSIONS:
            raise ValueError(
                f"test_sessions must be one of {TEST_SESSIONS} (or None: per_trace with a "
                f"test_trace_dir, sample without), got {test_sessions!r}"
            )
        chunk_bytes = load_chunk_bytes()
        if not isinstance(num_chunks, int | np.integer) or not 1 <= num_chunks <= len(
            chunk_bytes[0]
        ):
            raise ValueError(
                f"num_chunks must be an integer in [1, {len(chunk_bytes[0])}] (the video's "
                f"length), got {num_chunks!r}"
            )
        if max_trace_len is not None and (
            not isinstance(max_trace_len, int | np.integer) or max_trace_len < 1
        ):
            raise ValueError(f"max_trace_len must be an integer >= 1, got {max_trace_len!r}")
        if not isinstance(synthetic_states, int | np.integer) or synthetic_states < 1:
            raise ValueError(f"synthetic_states must be an integer >= 1, got {synthetic_states!r}")
        for name, v, low, strict in (
            ("chunk_duration_s", chunk_duration_s, 0.0, True),
            ("buffer_cap_s", buffer_cap_s, 0.0, True),
            ("drain_quantum_s", drain_quantum_s, 0.0, False),
            ("link_rtt_s", link_rtt_s, 0.0, False),
            ("packet_payload_portion", packet_payload_portion, 0.0, True),
            ("rebuffer_penalty", rebuffer_penalty, 0.0, False),
            ("smoothness_penalty", smoothness_penalty, 0.0, False),
        ):
            v = float(v)
            if not math.isfinite(v) or v < low or (strict and v == low):
                raise ValueError(
                    f"{name} must be finite and {'>' if strict else '>='} {low}, got {v!r}"
                )
        if packet_payload_portion > 1.0:
            raise ValueError(
                f"packet_payload_portion must be at most 1, got {packet_payload_portion!r}"
            )
        if 0.0 < drain_quantum_s < MIN_DRAIN_QUANTUM_S:
            raise ValueError(
                f"drain_quantum_s must be 0 (exact waits) or at least {MIN_DRAIN_QUANTUM_S} s, "
                f"got {drain_quantum_s!r}: a tinier tick overflows the count of ticks in float32"
            )
        if drain_quantum_s > buffer_cap_s:
            raise ValueError(
                f"drain_quantum_s ({drain_quantum_s}) must not exceed buffer_cap_s "
                f"({buffer_cap_s}): a wait could then empty the buffer"
            )
        if isinstance(last_sample_s, bool) or not isinstance(last_sample_s, int | float | str):
            raise ValueError(
                f"abr parameter last_sample_s must be a number of seconds >= 1 or 'interval', "
                f"got {last_sample_s!r}"
            )
        try:  # the value, before any load
            hold_last_sample(np.zeros(1), np.ones(1), last_sample_s)
        except ValueError as e:
            raise ValueError(f"abr parameter {e}") from None
        train, weights = _train_folders(train_trace_dirs, train_trace_weights)
        folder = trace_folder(NORWAY_TRACE_DIR if trace_dir is None else trace_dir)
        test = None if test_trace_dir is None else trace_folder(test_trace_dir)
        sets = _trace_sets(
            folder, max_trace_len, int(synthetic_states), test, train, weights, last_sample_s
        )
        # the bundled traces by name: their path is where this copy of envs is installed
        shown = f"bundled: {NORWAY_TRACE_DIR.name}" if trace_dir is None else folder.path
        folders = (("trace_dir", shown, folder.sha256),)
        if test is not None:
            folders += (("test_trace_dir", test.path, test.sha256),)
        for i, t in enumerate(train or ()):
            folders += ((f"train_trace_dirs[{i}]", t.path, t.sha256),)
        log_probs = sets["train_log_probs"]
        sample_s = float(sets["synthetic"]["sample_s"])
        randomization = dataclasses.replace(randomization, sample_s=sample_s)
        f32 = jnp.float32
        return ABRParams(
            bitrates_kbps=jnp.asarray(BITRATES_KBPS, f32),
            chunk_bytes=jnp.asarray(chunk_bytes[:, :num_chunks], f32),
            chunk_duration_s=f32(chunk_duration_s),
            buffer_cap_s=f32(buffer_cap_s),
            drain_quantum_s=f32(drain_quantum_s),
            link_rtt_s=f32(link_rtt_s),
            packet_payload_portion=f32(packet_payload_portion),
            rebuffer_penalty=f32(rebuffer_penalty),
            smoothness_penalty=f32(smoothness_penalty),
            train_traces=as_inputs(sets["train"]),
            test_traces=as_inputs(sets["test"]),
            synthetic=SyntheticModel(
                **{k: jnp.asarray(v, f32) for k, v in sets["synthetic"].items()}
            ),
            train_log_probs=None if log_probs is None else jnp.asarray(log_probs, f32),
            num_chunks=int(num_chunks),
            num_bitrates=len(BITRATES_KBPS),
            max_trace_len=int(sets["max_len"]),
            input_source=input_source,
            synthetic_fraction=float(synthetic_fraction),
            randomization=randomization,
            test_sessions=test_sessions,
            train_names=sets["train_names"],
            test_names=sets["test_names"],
            trace_folders=folders,
        )

    def input_data(self, params: ABRParams) -> dict[str, dict[str, str]]:
        """The trace folders the inputs come from: ``trace_dir`` (training unless
        ``train_trace_dirs`` are given, and testing unless ``test_trace_dir`` is),
        ``test_trace_dir`` and ``train_trace_dirs[i]``, each ``{"path", "sha256"}``."""
        return {name: {"path": path, "sha256": sha} for name, path, sha in params.trace_folders}

    # --- inputs ---------------------------------------------------------------------------------
    def sample_inputs(self, key: jax.Array, params: ABRParams) -> Inputs:
        """A trace of ``params.input_source`` (see ``envs.abr.traces``); with ``"train"`` and
        a ``synthetic_fraction``, a synthetic trace instead with that probability."""
        synthetic = lambda k: sample_randomized(
            k, params.synthetic, params.max_trace_len, params.randomization
        )
        if params.input_source == "synthetic":
            return synthetic(key)
        if params.input_source == "test":
            return sample_from_bank(key, params.test_traces)
        if not params.synthetic_fraction:
            return sample_from_bank(key, params.train_traces, params.train_log_probs)
        k_pick, k_synthetic, k_bank = jax.random.split(key, 3)
        pick = jax.random.uniform(k_pick) < params.synthetic_fraction
        real = sample_from_bank(k_bank, params.train_traces, params.train_log_probs)
        return jax.tree.map(lambda a, b: jnp.where(pick, a, b), synthetic(k_synthetic), real)

    def test_traces(self, params: ABRParams) -> Inputs:
        """The held-out traces, batched, each from its start."""
        return params.test_traces

    def test_inputs(self, key: jax.Array, params: ABRParams, num: int) -> Inputs:
        """The unseen test inputs (``params.test_sessions``, see ``TEST_SESSIONS``): with
        ``"sample"``, ``num`` random (held-out trace, offset) draws; with ``"per_trace"``, every
        test trace once from its start (``key`` and ``num`` unused)."""
        if num < 1:
            raise ValueError(f"test_inputs: num must be >= 1, got {num!r}")
        if params.test_sessions == "per_trace":
            return params.test_traces
        keys = jax.random.split(key, num)
        return jax.vmap(sample_from_bank, in_axes=(0, None))(keys, params.test_traces)

    def describe_test_set(self, params: ABRParams, num: int) -> str:
        """E.g. "one session from the start of each of the 88 traces of /data/fcc" or "100
        draws (trace, random offset) of the 16 traces held out of bundled: norway_hsdpa"."""
        folders = {name: path for name, path, _ in params.trace_folders}
        n = len(params.test_names)
        traces = f"{n} trace{'' if n == 1 else 's'}"
        if "test_trace_dir" in folders:
            where = f"the {traces} of {folders['test_trace_dir']}"
        else:
            where = f"the {traces} held out of {folders.get('trace_dir', 'trace_dir')}"
        if params.test_sessions == "per_trace":
            return f"one session from the start of each of {where}"
        return f"{num} draws (trace, random offset) of {where}"

    def validate_inputs(self, inputs: Inputs, params: ABRParams) -> None:
        time, bw = (
            np.asarray(inputs.time_s, np.float64),
            np.asarray(inputs.bandwidth_mbps, np.float64),
        )
        length, start = np.asarray(inputs.length), np.asarray(inputs.start_s, np.float64)
        if time.ndim != 1 or length.ndim != 0 or start.ndim != 0:
            raise ValueError(
                f"Inputs: expected one trace (time_s 1-D, length and start_s scalars), got shapes "
                f"{time.shape}, {length.shape}, {start.shape}"
            )
        n = int(length)
        if not 1 <= n <= time.shape[0]:
            raise ValueError(
                f"Inputs: length = {n} must be in [1, {time.shape[0]}] (time_s's size)"
            )
        check_trace(time[:n], bw[:n])
        period = time[n - 1] - time[0] + 1.0
        if not (np.isfinite(start) and 0.0 <= start < period + 1e-3):
            raise ValueError(f"Inputs: start_s = {float(start)} must be in [0, period = {period})")

    # --- dynamics -------------------------------------------------------------------------------
    def reset(
        self, key: jax.Array, params: ABRParams, inputs: Inputs
    ) -> tuple[jax.Array, ABRState]:
        chex.assert_rank([inputs.time_s, inputs.bandwidth_mbps], 1)
        link = clock.make_link(inputs, params.packet_payload_portion)
        # float32 inputs (``from_trace``) run in float32; float64 ones, under jax.enable_x64,
        # in float64 (which the tests use to check the algorithm apart from rounding).
        dtype = link.seg_start.dtype
        start = clock.start_position(inputs, link)
        state = ABRState(
            inputs=inputs,
            link=link,
            start=start,
            position=start,
            idle_s=jnp.zeros((), dtype),
            chunk=jnp.int32(0),
            buffer_s=jnp.zeros((), dtype),
            last_bitrate=jnp.int32(0),
            throughput_mbps=jnp.zeros(THROUGHPUT_MEMORY, dtype),
            download_time_s=jnp.zeros(HISTORY_LEN, dtype),
            done=jnp.bool_(False),
        )
        return self._observation(state, params), state

    def step(
        self, key: jax.Array, state: ABRState, action: jax.Array, params: ABRParams
    ) -> tuple[jax.Array, ABRState, jax.Array, jax.Array, dict[str, jax.Array]]:
        link, live, chunk = state.link, ~state.done, state.chunk
        bitrate = jnp.clip(jnp.asarray(action).astype(jnp.int32), 0, params.num_bitrates - 1)
        t = transition(
            link, params, state.position, state.idle_s, state.buffer_s, chunk,
            state.last_bitrate, bitrate,
        )  # fmt: skip
        new = ABRState(
            inputs=state.inputs,
            link=link,
            start=state.start,
            position=t.position,
            idle_s=t.sleep_s,
            chunk=chunk + 1,
            buffer_s=t.buffer_s,
            last_bitrate=bitrate,
            throughput_mbps=jnp.append(state.throughput_mbps[1:], t.throughput_mbps),
            download_time_s=jnp.append(state.download_time_s[1:], t.download_time_s),
            done=chunk + 1 >= params.num_chunks,
        )
        new = where_done(state.done, state, new)
        wall = clock.elapsed(link, state.start, t.position) + t.sleep_s
        zero_if_done = lambda x: jnp.where(live, x, jnp.zeros_like(x))
        info = {
            "chunk": chunk,
            "bitrate_kbps": zero_if_done(params.bitrates_kbps[bitrate]),
            "rebuffer_s": zero_if_done(t.rebuffer_s),
            "buffer_s": zero_if_done(t.buffer_s),
            "download_time_s": zero_if_done(t.download_time_s),
            "throughput_mbps": zero_if_done(t.throughput_mbps),
            "sleep_s": zero_if_done(t.sleep_s),
            "wall_time_s": zero_if_done(wall),
        }
        return self._observation(new, params), new, zero_if_done(t.reward), new.done, info

    def _observation(self, state: ABRState, params: ABRParams) -> jax.Array:
        chunk = state.chunk
        mbps = params.bitrates_mbps
        last = jnp.where(chunk > 0, mbps[state.last_bitrate] / mbps[-1], 0.0)
        next_sizes = jnp.where(
            chunk < params.num_chunks,
            params.chunk_bytes[:, jnp.minimum(chunk, params.num_chunks - 1)] / 1e6,
            0.0,
        )
        return jnp.concatenate(
            [
                state.throughput_mbps[-HISTORY_LEN:] / 8.0,
                state.download_time_s / 10.0,
                jnp.stack(
                    [
                        state.buffer_s / 10.0,
                        (params.num_chunks - chunk) / params.num_chunks,
                        last,
                    ]
                ),
                next_sizes,
            ]
        ).astype(jnp.float32)

    # --- sizes ----------------------------------------------------------------------------------
    def observation_size(self, params: ABRParams) -> int:
        return 2 * HISTORY_LEN + 3 + params.num_bitrates

    def num_actions(self, params: ABRParams) -> int:
        return params.num_bitrates

    def episode_length(self, params: ABRParams) -> int:
        return params.num_chunks

    # --- what input-dependent baselines may see -------------------------------------------------
    def input_features(self, inputs: Inputs, params: ABRParams) -> jax.Array:
        """Row t: the trace's mean bandwidth (Mbps) over ``[start + 4t, start + 4(t + 1))``.

        Chunk ``t`` is requested about ``t`` chunk durations into the episode once the buffer is
        full (and earlier during start-up), so successive chunk-long windows from the offset are
        a fixed, action-independent summary of the bandwidth each decision meets. Shape
        ``f32[num_chunks, 1]``.
        """
        link = clock.make_link(inputs, params.packet_payload_portion)
        cum_bytes = jnp.real(link.cum_bytes)
        t = jnp.mod(inputs.start_s, link.period_s) + params.chunk_duration_s * jnp.arange(
            params.num_chunks + 1, dtype=jnp.float32
        )
        whole = jnp.floor(t / link.period_s)
        within = t - whole * link.period_s
        last = link.rate.shape[0] - 1
        i = jnp.clip(jnp.searchsorted(link.seg_start, within, side="right") - 1, 0, last)
        delivered = (
            whole * cum_bytes[-1] + cum_bytes[i] + link.rate[i] * (within - link.seg_start[i])
        )
        scale = BYTES_PER_MBIT * params.packet_payload_portion * params.chunk_duration_s
        return (jnp.diff(delivered) / scale)[:, None]

    def reward_scale(self, params: ABRParams) -> float:
        """The penalty of one second of rebuffering (4.3), which equals the top bitrate in Mbps:
        the size of a good chunk's reward and of a bad one's."""
        return float(params.rebuffer_penalty)
