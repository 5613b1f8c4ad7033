"""Adaptive bitrate (ABR) video streaming (paper appendix J, after Pensieve, Mao et al. 2017).

A client streams a video of ``num_chunks`` chunks (the 490 four-second chunks of Envivio-Dash3),
each encoded at 6 bitrates (300, 750, 1200, 1850, 2850, 4300 kbps). The episode ends after the
last chunk (``episode_length = num_chunks``).

Action: the bitrate index (0 to 5) of the next chunk; one step downloads one chunk.

Input (the exogenous sequence): the network bandwidth, a trace ``Inputs(time_s, bandwidth_mbps,
length, start_s)`` in seconds and Mbps: piecewise constant, sample ``i`` holding for
``time_s[i + 1] - time_s[i]`` seconds (the last one for 1 s), the episode starting ``start_s``
seconds into the trace and wrapping around at its end (its period is ``time_s[length - 1] -
time_s[0] + 1``). Zero-bandwidth samples are allowed (time passes, no byte flows); a trace with
no positive sample is rejected, and so are a positive sample below 1e-6 Mbps and a trace whose
period delivers under 1e-4 Mbit (``traces.py``: the trace clock would overflow). Trace files
hold ``time_seconds throughput_mbps`` lines, sampled at any rate (read exactly, no resampling;
docs/ABR_TRACES.md). ``sample_inputs`` draws a training, test or synthetic trace
(``input_source``; ``traces.py``, ``synthetic.py``; the training traces may come from several
folders, ``train_trace_dirs``, weighted); ``test_inputs`` gives the held-out ones:
``num_test_inputs`` draws of (test trace, offset), or, with ``test_sessions="per_trace"`` (the
default with a ``test_trace_dir``), one session from the start of each test trace
(``TEST_SESSIONS``).

Dynamics and reward (linear QoE, Pensieve section 5.1), step by step: ``envs.abr.dynamics``.
The episode is a deterministic function of the input sequence and the actions.

Observation, ``f32[25]`` (Pensieve's state, flattened; entries before the first chunk are 0):

==========  =================================================================================
``[0:8]``   measured throughput of the last 8 chunks, oldest first, in MB/s (Mbps / 8), each
            measured as chunk bytes over its whole download time (RTT included), as Pensieve
``[8:16]``  download time of the last 8 chunks, in units of 10 s
``[16]``    buffer level, in units of 10 s
``[17]``    chunks left / ``num_chunks``
``[18]``    the last chunk's bitrate / the top bitrate (0 before the first chunk)
``[19:25]`` the next chunk's size at each bitrate, in MB (0 after the last chunk)
==========  =================================================================================

``info``: ``chunk``, ``bitrate_kbps``, ``rebuffer_s``, ``buffer_s`` (after the step),
``download_time_s``, ``throughput_mbps``, ``sleep_s`` and ``wall_time_s`` (since the episode's
start, the end of this step's wait); all 0 for a step after ``done``.

Heuristics (``heuristics.py``): ``HEURISTICS``, buffer-based (BBA), BOLA (BOLA-BASIC as in
dash.js), rate-based (RB), fastMPC, robustMPC and ``oracle_mpc``, an MPC that plans with the
true future trace: an oracle, an upper reference that result tables keep out of "the best
heuristic" (``envs.heuristics.is_oracle``). Where a download ends in the trace, exactly and in
O(log trace length): ``clock.py``.
"""

from envs.abr.clock import Link, TracePosition
from envs.abr.env import ABR
from envs.abr.heuristics import (
    HEURISTICS,
    MPC_HORIZON,
    bola,
    bola_parameters,
    buffer_based,
    fast_mpc,
    harmonic_mean_throughput,
    make_bola,
    make_buffer_based,
    make_oracle_mpc,
    mpc_choice,
    mpc_plan_values,
    oracle_mpc,
    oracle_plan_values,
    rate_based,
    robust_mpc,
    robust_mpc_throughput,
)
from envs.abr.params import (
    BITRATES_KBPS,
    HISTORY_LEN,
    INPUT_SOURCES,
    MIN_DRAIN_QUANTUM_S,
    MPC_WINDOW,
    NUM_CHUNKS,
    TEST_SESSIONS,
    THROUGHPUT_MEMORY,
    ABRParams,
    ABRState,
)
from envs.abr.synthetic import (
    Randomization,
    SyntheticModel,
    fit_synthetic,
    sample_randomized,
    sample_synthetic,
)
from envs.abr.traces import (
    DATA_DIR,
    MAX_TRACE_LEN,
    NORWAY_TRACE_DIR,
    TEST_EVERY,
    VIDEO_CHUNK_BYTES,
    Inputs,
    hold_last_sample,
    load_chunk_bytes,
    load_trace,
    load_trace_dir,
    resample_trace,
    split_train_test,
    window_means,
)

__all__ = [
    "ABR",
    "BITRATES_KBPS",
    "DATA_DIR",
    "HEURISTICS",
    "HISTORY_LEN",
    "INPUT_SOURCES",
    "MAX_TRACE_LEN",
    "MIN_DRAIN_QUANTUM_S",
    "MPC_HORIZON",
    "MPC_WINDOW",
    "NORWAY_TRACE_DIR",
    "NUM_CHUNKS",
    "TEST_EVERY",
    "TEST_SESSIONS",
    "THROUGHPUT_MEMORY",
    "VIDEO_CHUNK_BYTES",
    "ABRParams",
    "ABRState",
    "Inputs",
    "Link",
    "Randomization",
    "SyntheticModel",
    "TracePosition",
    "bola",
    "bola_parameters",
    "buffer_based",
    "fast_mpc",
    "fit_synthetic",
    "harmonic_mean_throughput",
    "hold_last_sample",
    "load_chunk_bytes",
    "load_trace",
    "load_trace_dir",
    "make_bola",
    "make_buffer_based",
    "make_oracle_mpc",
    "mpc_choice",
    "mpc_plan_values",
    "oracle_mpc",
    "oracle_plan_values",
    "rate_based",
    "robust_mpc",
    "resample_trace",
    "robust_mpc_throughput",
    "sample_randomized",
    "sample_synthetic",
    "split_train_test",
    "window_means",
]
