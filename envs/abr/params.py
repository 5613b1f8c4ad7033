"""The ``abr`` environment's parameters and state (``ABRParams``, ``ABRState``), and the
constants of its video, observation and test sets."""

from __future__ import annotations

import jax
from flax import struct

from envs.abr.clock import Link, TracePosition
from envs.abr.synthetic import Randomization, SyntheticModel
from envs.abr.traces import MAX_TRACE_LEN, Inputs

BITRATES_KBPS = (300.0, 750.0, 1200.0, 1850.0, 2850.0, 4300.0)
NUM_CHUNKS = 490
MIN_DRAIN_QUANTUM_S = 1e-6  # smaller ticks overflow ceil(excess / tick) in float32
HISTORY_LEN = 8  # chunks of throughput / download-time history in the observation
# robustMPC's estimate at decision t uses chunks t-5..t-1 and its error bound the errors of the
# last 5 estimates, so the state keeps the last 10 throughputs (the observation shows 8).
MPC_WINDOW = 5
THROUGHPUT_MEMORY = 2 * MPC_WINDOW


INPUT_SOURCES = ("train", "test", "synthetic")
TEST_SESSIONS = ("per_trace", "sample")
"""``test_sessions``: what ``ABR.test_inputs`` gives. ``"per_trace"``: one session per test
trace, each from the trace's start (as many sessions as traces, whatever ``num``); the default
with a ``test_trace_dir``. ``"sample"``: ``num`` draws of (test trace, uniform offset), with
repeats; the default for the held-out Norway traces, and what a ``test_trace_dir`` gave
before ``test_sessions`` existed."""


@struct.dataclass
class ABRParams:
    """What ``make_params`` builds: the video, the client's and link's constants, the QoE
    weights, and the trace banks.

    The trace banks (``train_traces`` and ``test_traces``, batched ``Inputs`` padded to
    ``max_trace_len``, 512 by default, about 0.3 MB for the Norway set) live here, so that
    ``sample_inputs`` stays a pure function of ``(key, params)``, a jitted program takes the
    bank as an argument rather than baking it in as a constant, and ``envs.make("abr",
    trace_dir=...)`` changes the data with no change to the env object. Every ``Inputs`` of one
    env has the same padded length, so inputs of any source batch and vmap together.
    """

    bitrates_kbps: jax.Array  # f32[num_bitrates], increasing
    chunk_bytes: jax.Array  # f32[num_bitrates, num_chunks]
    chunk_duration_s: jax.Array  # seconds of video per chunk
    buffer_cap_s: jax.Array
    drain_quantum_s: jax.Array  # the client waits in ticks of this long (0: exactly)
    link_rtt_s: jax.Array
    packet_payload_portion: jax.Array  # payload share of the link's bandwidth
    rebuffer_penalty: jax.Array  # per second of rebuffering
    smoothness_penalty: jax.Array  # per Mbps of bitrate change
    train_traces: Inputs  # batched [num_train, max_trace_len], start 0
    test_traces: Inputs  # batched [num_test, max_trace_len], start 0
    synthetic: SyntheticModel
    # log-probability of drawing each training trace (train_trace_weights); None: uniform
    train_log_probs: jax.Array | None = None
    num_chunks: int = struct.field(pytree_node=False, default=NUM_CHUNKS)
    num_bitrates: int = struct.field(pytree_node=False, default=len(BITRATES_KBPS))
    max_trace_len: int = struct.field(pytree_node=False, default=MAX_TRACE_LEN)
    input_source: str = struct.field(pytree_node=False, default="train")
    # with input_source "train": the share of training draws that are synthetic traces
    synthetic_fraction: float = struct.field(pytree_node=False, default=0.0)
    # the random changes of each synthetic trace (envs.abr.synthetic.Randomization)
    randomization: Randomization = struct.field(pytree_node=False, default=Randomization())
    test_sessions: str = struct.field(pytree_node=False, default="sample")  # TEST_SESSIONS
    train_names: tuple[str, ...] = struct.field(pytree_node=False, default=())
    test_names: tuple[str, ...] = struct.field(pytree_node=False, default=())
    # (parameter, folder as given or "bundled: NAME", sha256 of its traces): ABR.input_data
    trace_folders: tuple[tuple[str, str, str], ...] = struct.field(pytree_node=False, default=())

    @property
    def bitrates_mbps(self) -> jax.Array:
        return self.bitrates_kbps / 1000.0


@struct.dataclass
class ABRState:
    """The input trace, its ``Link`` and the trace clock, the buffer and the chunk history."""

    inputs: Inputs
    link: Link
    start: TracePosition  # where the episode began
    position: TracePosition  # the trace clock at the end of the last download
    idle_s: jax.Array  # f32: trace time still to pass before the next request (the last wait)
    chunk: jax.Array  # i32: the next chunk to download (= chunks downloaded)
    buffer_s: jax.Array  # f32
    last_bitrate: jax.Array  # i32: the last chunk's bitrate index (0 before the first)
    throughput_mbps: jax.Array  # f32[THROUGHPUT_MEMORY]: the last chunks', most recent last
    download_time_s: jax.Array  # f32[HISTORY_LEN]: likewise
    done: jax.Array  # bool
