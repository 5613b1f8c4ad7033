"""A plain-Python, float64 reference of ``envs.abr``, walking the trace sample by sample.

Written to be clear and obviously right rather than fast, the way Pensieve's simulator walks a
trace: a pointer to the current sample and the time already spent in it; a download takes bytes
from one sample after another at that sample's rate until the chunk is complete; idle time (the
RTT, the wait when the buffer is full) moves the pointer on without taking bytes. It shares no
code and no trick with the JAX env (which searches prefix sums over a period and counts whole
periods arithmetically), so agreement between the two is evidence that both are right.

Conventions, the same as the JAX env's (docs/ENVS.md, "`abr`"):

- Sample ``i`` lasts ``time_s[i + 1] - time_s[i]`` seconds, the last one 1 s; after the last
  sample the trace starts again from the first. The episode starts ``start_s`` seconds into it.
- A step: wait ``link_rtt_s``; download the chunk at ``bandwidth * packet_payload_portion``
  (a download that completes exactly at a sample's end ends there, before any following
  zero-bandwidth time); ``rebuffer = max(download - buffer, 0)``; ``buffer = max(buffer -
  download, 0) + chunk_duration_s``; above ``buffer_cap_s`` wait ``ceil(excess / q) * q``
  (exactly the excess when ``q = 0``) and drain the buffer by as much.
- Reward: ``bitrate_mbps - rebuffer_penalty * rebuffer - smoothness_penalty * |change|``, no
  change penalty on the first chunk; ``step`` after ``done`` returns reward 0 and changes
  nothing.

The heuristics at the bottom are plain-Python versions of ``envs.abr.HEURISTICS``; robustMPC
keeps Pensieve's lists of past estimates and errors and enumerates the plans one by one with
``itertools.product``, as fastMPC does at the plain harmonic mean; BOLA is dash.js's
``BolaRule`` written out; the oracle MPC replays every plan in a copy of the simulator.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Sequence

BYTES_PER_MBIT = 125_000.0


class ReferenceABR:
    def __init__(
        self,
        time_s: Sequence[float],
        bandwidth_mbps: Sequence[float],
        start_s: float,
        chunk_bytes: Sequence[Sequence[float]],
        bitrates_kbps: Sequence[float],
        *,
        chunk_duration_s: float = 4.0,
        buffer_cap_s: float = 40.0,
        drain_quantum_s: float = 0.5,
        link_rtt_s: float = 0.08,
        packet_payload_portion: float = 0.95,
        rebuffer_penalty: float = 4.3,
        smoothness_penalty: float = 1.0,
    ):
        self.bandwidth = [float(b) for b in bandwidth_mbps]
        times = [float(t) for t in time_s]
        self.duration = [times[i + 1] - times[i] for i in range(len(times) - 1)] + [1.0]
        self.chunk_bytes = [[float(b) for b in row] for row in chunk_bytes]
        self.bitrates_mbps = [float(k) / 1000.0 for k in bitrates_kbps]
        self.num_chunks = len(self.chunk_bytes[0])
        self.chunk_duration = chunk_duration_s
        self.buffer_cap = buffer_cap_s
        self.drain_quantum = drain_quantum_s
        self.rtt = link_rtt_s
        self.payload = packet_payload_portion
        self.rebuffer_penalty = rebuffer_penalty
        self.smoothness_penalty = smoothness_penalty

        self.sample = 0  # the sample the trace clock is in
        self.into = 0.0  # seconds already spent in it
        self._idle(float(start_s) % sum(self.duration))
        self.wall_time = 0.0
        self.chunk = 0
        self.buffer = 0.0
        self.last_bitrate: int | None = None
        self.throughputs: list[float] = []
        self.download_times: list[float] = []
        self.done = False

    # --- the trace clock --------------------------------------------------------------------
    def _next_sample(self) -> None:
        self.sample = (self.sample + 1) % len(self.duration)
        self.into = 0.0

    def _idle(self, seconds: float) -> None:
        """Let ``seconds`` pass without downloading."""
        while seconds >= self.duration[self.sample] - self.into:
            seconds -= self.duration[self.sample] - self.into
            self._next_sample()
        self.into += seconds

    def _download(self, nbytes: float) -> float:
        """Take ``nbytes`` from the link; returns the seconds it took."""
        elapsed = 0.0
        while True:
            rate = self.bandwidth[self.sample] * BYTES_PER_MBIT * self.payload
            left = self.duration[self.sample] - self.into
            if rate > 0 and rate * left >= nbytes:
                seconds = nbytes / rate
                self.into += seconds
                return elapsed + seconds
            nbytes -= rate * left
            elapsed += left
            self._next_sample()

    def clone(self) -> ReferenceABR:
        """An independent copy of the session as it is now (the trace and the video shared)."""
        other = copy.copy(self)
        other.throughputs = list(self.throughputs)
        other.download_times = list(self.download_times)
        return other

    # --- one decision ------------------------------------------------------------------------
    def step(self, action: int) -> dict[str, float]:
        if self.done:
            return {"reward": 0.0, "done": True}
        nbytes = self.chunk_bytes[action][self.chunk]
        self._idle(self.rtt)
        download = self.rtt + self._download(nbytes)
        rebuffer = max(download - self.buffer, 0.0)
        self.buffer = max(self.buffer - download, 0.0) + self.chunk_duration
        sleep = 0.0
        if self.buffer > self.buffer_cap:
            excess = self.buffer - self.buffer_cap
            q = self.drain_quantum
            sleep = math.ceil(excess / q) * q if q > 0 else excess
            self.buffer -= sleep
            self._idle(sleep)
        self.wall_time += download + sleep

        bitrate = self.bitrates_mbps[action]
        change = 0.0
        if self.last_bitrate is not None:
            change = abs(bitrate - self.bitrates_mbps[self.last_bitrate])
        reward = bitrate - self.rebuffer_penalty * rebuffer - self.smoothness_penalty * change
        throughput = nbytes / BYTES_PER_MBIT / download
        self.throughputs.append(throughput)
        self.download_times.append(download)
        self.last_bitrate = action
        self.chunk += 1
        self.done = self.chunk >= self.num_chunks
        return {
            "reward": reward,
            "done": self.done,
            "bitrate_kbps": bitrate * 1000.0,
            "rebuffer_s": rebuffer,
            "buffer_s": self.buffer,
            "download_time_s": download,
            "throughput_mbps": throughput,
            "sleep_s": sleep,
            "wall_time_s": self.wall_time,
        }


def mean_bandwidth(
    time_s: Sequence[float], bandwidth_mbps: Sequence[float], start_s: float, seconds: float
) -> float:
    """Mean bandwidth of the trace over ``[start_s, start_s + seconds)``, walking samples."""
    times = [float(t) for t in time_s]
    duration = [times[i + 1] - times[i] for i in range(len(times) - 1)] + [1.0]
    t, i = float(start_s) % sum(duration), 0
    while t >= duration[i]:
        t -= duration[i]
        i += 1
    into, left, total = t, float(seconds), 0.0
    while left > 0:
        piece = min(duration[i] - into, left)
        total += float(bandwidth_mbps[i]) * piece
        left -= piece
        i, into = (i + 1) % len(duration), 0.0
    return total / seconds


# --- heuristics ------------------------------------------------------------------------------
def buffer_based(sim: ReferenceABR, reservoir_s: float = 5.0, cushion_s: float = 10.0) -> int:
    top = len(sim.bitrates_mbps) - 1
    if sim.buffer < reservoir_s:
        return 0
    if sim.buffer >= reservoir_s + cushion_s:
        return top
    return int(top * (sim.buffer - reservoir_s) / cushion_s)


def harmonic_mean(values: Sequence[float]) -> float:
    return len(values) / sum(1.0 / v for v in values)


def rate_based(sim: ReferenceABR) -> int:
    if not sim.throughputs:
        return 0
    estimate = harmonic_mean(sim.throughputs[-5:])
    fitting = [i for i, b in enumerate(sim.bitrates_mbps) if b <= estimate]
    return max(fitting) if fitting else 0


def robust_mpc_throughput(throughputs: Sequence[float]) -> float:
    """Pensieve's ``mpc.py`` bookkeeping, replayed decision by decision over the history."""
    estimates: list[float] = []
    errors: list[float] = []
    for j in range(1, len(throughputs) + 1):
        latest = throughputs[j - 1]
        errors.append(abs(estimates[-1] - latest) / latest if estimates else 0.0)
        estimates.append(harmonic_mean(throughputs[max(0, j - 5) : j]))
    return estimates[-1] / (1.0 + max(errors[-5:]))


def mpc_plan_values(
    sim: ReferenceABR, throughput_mbps: float, horizon: int = 5
) -> dict[tuple[int, ...], float]:
    """QoE of every plan over the next ``min(horizon, chunks left)`` chunks."""
    steps = min(horizon, sim.num_chunks - sim.chunk)
    values = {}
    for plan in itertools.product(range(len(sim.bitrates_mbps)), repeat=steps):
        buffer, rebuffer, bitrate_sum, changes = sim.buffer, 0.0, 0.0, 0.0
        last = sim.last_bitrate
        for position, quality in enumerate(plan):
            download = sim.chunk_bytes[quality][sim.chunk + position] / BYTES_PER_MBIT
            download /= throughput_mbps
            if buffer < download:
                rebuffer += download - buffer
                buffer = 0.0
            else:
                buffer -= download
            buffer = min(buffer + sim.chunk_duration, sim.buffer_cap)
            bitrate_sum += sim.bitrates_mbps[quality]
            if last is not None:
                changes += abs(sim.bitrates_mbps[quality] - sim.bitrates_mbps[last])
            last = quality
        values[plan] = (
            bitrate_sum - sim.rebuffer_penalty * rebuffer - sim.smoothness_penalty * changes
        )
    return values


def best_first_bitrate(values: dict[tuple[int, ...], float]) -> int:
    """The first bitrate of the best plan, the first best one in ``values``' (``product``)
    order."""
    best_plan, best = None, -math.inf
    for plan, value in values.items():
        if value > best:
            best_plan, best = plan, value
    return best_plan[0]


def robust_mpc(sim: ReferenceABR) -> tuple[int, dict[tuple[int, ...], float]]:
    """The first bitrate of the best plan (the first best one in ``product`` order), and the
    values of all plans (empty before the first chunk, where the choice is the lowest)."""
    if not sim.throughputs:
        return 0, {}
    values = mpc_plan_values(sim, robust_mpc_throughput(sim.throughputs))
    return best_first_bitrate(values), values


def fast_mpc(sim: ReferenceABR) -> tuple[int, dict[tuple[int, ...], float]]:
    """``robust_mpc`` at the harmonic mean of the last 5 throughputs, undivided."""
    if not sim.throughputs:
        return 0, {}
    values = mpc_plan_values(sim, harmonic_mean(sim.throughputs[-5:]))
    return best_first_bitrate(values), values


def bola(sim: ReferenceABR, stable_buffer_s: float | None = None) -> int:
    """dash.js's ``BolaRule`` (BOLA-BASIC): its ``calculateBolaParameters`` and
    ``getQualityFromBufferLevel``, with the buffer target ``stable_buffer_s`` (by default the
    cap less one chunk)."""
    minimum_buffer_s, per_level_s = 10.0, 2.0
    bitrates = sim.bitrates_mbps
    utilities = [math.log(b) for b in bitrates]
    utilities = [u - utilities[0] + 1.0 for u in utilities]  # normalized: the lowest is 1
    if stable_buffer_s is None:
        stable_buffer_s = sim.buffer_cap - sim.chunk_duration
    buffer_time = max(stable_buffer_s, minimum_buffer_s + per_level_s * len(bitrates))
    gp = (utilities[-1] - 1.0) / (buffer_time / minimum_buffer_s - 1.0)
    vp = minimum_buffer_s / gp
    quality, score = 0, None
    for i, bitrate in enumerate(bitrates):
        s = (vp * (utilities[i] + gp) - sim.buffer) / bitrate
        if score is None or s >= score:
            quality, score = i, s
    return quality


def oracle_plan_values(sim: ReferenceABR, horizon: int = 5) -> dict[tuple[int, ...], float]:
    """The true QoE of every plan over the next ``min(horizon, chunks left)`` chunks: each
    plan played in its own copy of the session."""
    steps = min(horizon, sim.num_chunks - sim.chunk)
    values = {}
    for plan in itertools.product(range(len(sim.bitrates_mbps)), repeat=steps):
        trial = sim.clone()
        values[plan] = sum(trial.step(quality)["reward"] for quality in plan)
    return values


def oracle_mpc(sim: ReferenceABR, horizon: int = 5) -> tuple[int, dict[tuple[int, ...], float]]:
    """The first bitrate of the plan with the best true QoE over the horizon, and every
    plan's value."""
    values = oracle_plan_values(sim, horizon)
    return best_first_bitrate(values), values


HEURISTICS = {"buffer_based": buffer_based, "bola": bola, "rate_based": rate_based}


def randomized_bandwidth(
    bandwidth: Sequence[float],
    scale: float,
    volatility: float,
    outage_starts: Sequence[bool],
    outage_s: float,
    sample_s: float,
    outage_mbps: float,
) -> list[float]:
    """A synthetic trace's bandwidth after its random changes (``envs.abr.synthetic``): each
    sample's log-bandwidth moved ``volatility`` times as far from the trace's mean
    log-bandwidth, times ``scale``; ``outage_mbps`` instead at any sample that an outage
    started at most ``ceil(outage_s / sample_s) - 1`` samples before."""
    logs = [math.log(b) for b in bandwidth]
    mean = sum(logs) / len(logs)
    covered = max(1, math.ceil(outage_s / sample_s - 1e-9))
    out = []
    for t, log_b in enumerate(logs):
        in_outage = any(outage_starts[s] for s in range(max(0, t - covered + 1), t + 1))
        changed = math.exp(mean + volatility * (log_b - mean)) * scale
        out.append(outage_mbps if in_outage else changed)
    return out
