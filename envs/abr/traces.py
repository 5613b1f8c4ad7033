"""Bandwidth traces: the ``Inputs`` of ``abr``, reading them from files, and the trace sets.

A trace is piecewise constant and read exactly as written, at any sampling rate (no
resampling); every fifth trace of a folder is held out for testing unless other folders are
given. The file format, the limits on samples, the training and test sets and
``input_source``: docs/ABR_TRACES.md.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# The bundled data lives in ``envs/data/abr``, one folder above this package.
DATA_DIR = Path(__file__).parent.parent / "data" / "abr"
NORWAY_TRACE_DIR = DATA_DIR / "traces" / "norway_hsdpa"
VIDEO_CHUNK_BYTES = DATA_DIR / "video" / "envivio_dash3_chunk_bytes.csv"

MAX_TRACE_LEN = 512  # default padded length of a trace; the longest Norway trace has 267 samples
TEST_EVERY = 5  # every fifth trace (in file-name order) is held out for testing

BYTES_PER_MBIT = 125_000.0
MIN_BANDWIDTH_MBPS = 1e-6  # 1 bit/s: the smallest positive sample (0 is an outage)
# 100 bit: at the video's top bitrate a session then needs ~1e8 repeats of the trace, well
# within the trace clock's int32 count of periods, and one chunk ~3e5, which float32 counts
# exactly.
MIN_MBIT_PER_PERIOD = 1e-4


@struct.dataclass
class Inputs:
    """One exogenous input sequence: a bandwidth trace and where the episode starts in it.

    ``time_s`` and ``bandwidth_mbps`` hold ``length`` samples then padding (times at the end of
    the period, bandwidth 0), so that inputs of different traces batch. ``from_trace`` builds
    one from arrays (validating them, and shifting times so the first sample is at 0, which
    keeps float32 precision for traces recorded at large absolute times).
    """

    time_s: jax.Array  # f32[max_len], sample start times (increasing), then the period end
    bandwidth_mbps: jax.Array  # f32[max_len], >= 0, 0 in the padding
    length: jax.Array  # i32, the number of real samples
    start_s: jax.Array  # f32, offset of the episode's start into the trace, in [0, period)

    @classmethod
    def from_trace(
        cls,
        time_s: Any,
        bandwidth_mbps: Any,
        start: float = 0.0,
        max_len: int = MAX_TRACE_LEN,
    ) -> Inputs:
        """A trace from arrays; ``start`` (seconds into the trace) is taken modulo its period.

        To batch with the env's own inputs, ``max_len`` must be its ``params.max_trace_len``
        (``MAX_TRACE_LEN`` unless a ``trace_dir`` holds longer traces).
        """
        time, bw, length, start_s = _pad_trace(
            np.asarray(time_s, np.float64), np.asarray(bandwidth_mbps, np.float64), start, max_len
        )
        return cls(
            jnp.asarray(time, jnp.float32),
            jnp.asarray(bw, jnp.float32),
            jnp.int32(length),
            jnp.float32(start_s),
        )

    @property
    def max_len(self) -> int:
        return int(self.time_s.shape[-1])


def check_trace(time_s: np.ndarray, bandwidth_mbps: np.ndarray) -> None:
    if time_s.ndim != 1 or bandwidth_mbps.ndim != 1:
        raise ValueError(
            f"trace: time_s and bandwidth_mbps must be 1-D, got shapes {time_s.shape} and "
            f"{bandwidth_mbps.shape}"
        )
    if time_s.shape != bandwidth_mbps.shape:
        raise ValueError(
            f"trace: time_s and bandwidth_mbps must have the same length, got {time_s.shape[0]} "
            f"and {bandwidth_mbps.shape[0]}"
        )
    if time_s.shape[0] < 1:
        raise ValueError("trace: need at least one sample")
    for name, x in (("time_s", time_s), ("bandwidth_mbps", bandwidth_mbps)):
        if not np.all(np.isfinite(x)):
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            raise ValueError(f"trace: {name}[{i}] is {x[i]}; values must be finite")
    if np.any(np.diff(time_s) <= 0):
        i = int(np.flatnonzero(np.diff(time_s) <= 0)[0]) + 1
        raise ValueError(
            f"trace: time_s must be strictly increasing, but time_s[{i}] = {time_s[i]} <= "
            f"time_s[{i - 1}] = {time_s[i - 1]}"
        )
    if np.any(bandwidth_mbps < 0):
        i = int(np.flatnonzero(bandwidth_mbps < 0)[0])
        raise ValueError(f"trace: bandwidth_mbps[{i}] = {bandwidth_mbps[i]} is negative")
    if not np.any(bandwidth_mbps > 0):
        raise ValueError(
            "trace: bandwidth_mbps has no positive sample, so no chunk would ever download"
        )
    tiny = (bandwidth_mbps > 0) & (bandwidth_mbps < MIN_BANDWIDTH_MBPS)
    if np.any(tiny):
        i = int(np.flatnonzero(tiny)[0])
        raise ValueError(
            f"trace: bandwidth_mbps[{i}] = {bandwidth_mbps[i]:g} is below {MIN_BANDWIDTH_MBPS:g} "
            f"Mbps; a sample is 0 (an outage) or at least {MIN_BANDWIDTH_MBPS:g} Mbps (slower "
            f"ones overflow the trace clock, or vanish in float32)"
        )
    # the last sample holds for 1 s, then the trace repeats
    period = time_s[-1] - time_s[0] + 1.0
    mbit = float(np.sum(bandwidth_mbps * np.append(np.diff(time_s), 1.0)))
    if mbit < MIN_MBIT_PER_PERIOD:
        raise ValueError(
            f"trace: one period of the trace ({period:g} s, after which it repeats) delivers "
            f"{mbit:.3g} Mbit; it must deliver at least {MIN_MBIT_PER_PERIOD:g} Mbit (a mean "
            f"of {MIN_MBIT_PER_PERIOD / period:.3g} Mbps over this period), or a video would "
            f"take more repeats of the trace to download than the trace clock counts"
        )


def _pad_trace(
    time_s: np.ndarray, bandwidth_mbps: np.ndarray, start: float, max_len: int
) -> tuple[np.ndarray, np.ndarray, int, float]:
    check_trace(time_s, bandwidth_mbps)
    n = time_s.shape[0]
    if n > max_len:
        raise ValueError(
            f"trace: {n} samples exceed max_len = {max_len}; pass a larger max_len (or make the "
            f"env with max_trace_len >= {n})"
        )
    if not math.isfinite(float(start)):
        raise ValueError(f"trace: start must be finite, got {start!r}")
    relative = time_s - time_s[0]
    period = relative[-1] + 1.0
    time = np.concatenate([relative, np.full(max_len - n, period)])
    bw = np.concatenate([bandwidth_mbps, np.zeros(max_len - n)])
    return time, bw, n, float(start) % period


def load_trace(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a trace in Pensieve's text format: ``time_seconds throughput_mbps`` per line.

    Blank lines are skipped. Returns float64 ``(time_s, bandwidth_mbps)``; a malformed line or
    an invalid trace raises ``ValueError`` naming the file (and the line).
    """
    path = Path(path)
    times, bandwidths = [], []
    try:
        with path.open(encoding="utf-8") as f:
            for lineno, line in enumerate(f, start=1):
                fields = line.split()
                if not fields:
                    continue
                try:
                    if len(fields) != 2:
                        raise ValueError
                    t, bw = float(fields[0]), float(fields[1])
                    if not (math.isfinite(t) and math.isfinite(bw)):
                        raise ValueError
                except ValueError:
                    raise ValueError(
                        f"{path}, line {lineno}: expected 'time_seconds throughput_mbps' (two "
                        f"finite numbers), got {line.rstrip()!r}"
                    ) from None
                times.append(t)
                bandwidths.append(bw)
    except UnicodeDecodeError as e:
        raise ValueError(
            f"{path}: not a trace file: it is not text (byte {e.object[e.start]:#04x} at offset "
            f"{e.start} is not UTF-8); a trace file holds one 'time_seconds throughput_mbps' "
            f"line per sample (Pensieve's text format), and every non-hidden file of a trace "
            f"folder is read as one"
        ) from None
    time_s, bandwidth_mbps = np.array(times), np.array(bandwidths)
    try:
        check_trace(time_s, bandwidth_mbps)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return time_s, bandwidth_mbps


class TraceFolderWarning(UserWarning):
    """A trace folder holds something that is not read as a trace (a subfolder)."""


def _trace_files(trace_dir: str | Path, warn: bool = True) -> list[Path]:
    """The trace files of ``trace_dir``: its non-hidden files, sorted by name. A subfolder is
    not read (a folder's traces are its own files), with a ``TraceFolderWarning`` naming it
    (when ``warn``; ``envs.make`` warns once, as it takes the folder's ``trace_folder``)."""
    directory = Path(trace_dir)
    if not directory.is_dir():
        raise ValueError(f"trace_dir {str(directory)!r} does not exist or is not a folder")
    entries = [p for p in directory.iterdir() if not p.name.startswith(".")]
    subfolders = sorted(p.name for p in entries if p.is_dir())
    if subfolders and warn:
        plural = "s" if len(subfolders) > 1 else ""
        warnings.warn(
            f"trace_dir {str(directory)!r}: skipping the subfolder{plural} "
            f"{', '.join(map(repr, subfolders))}; a trace folder's traces are its own files, and "
            f"a subfolder's are not read (give it as trace_dir or test_trace_dir to use them)",
            TraceFolderWarning,
            stacklevel=3,
        )
    files = sorted(p for p in entries if p.is_file())
    if not files:
        raise ValueError(f"trace_dir {str(directory)!r} holds no trace files")
    return files


def load_trace_dir(trace_dir: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every non-hidden file of ``trace_dir`` as a trace, ``{file name: (time_s, bw)}``, sorted."""
    return _read_traces(trace_dir)


def _read_traces(trace_dir: str | Path, warn: bool = True) -> dict[str, Any]:
    return {p.name: load_trace(p) for p in _trace_files(trace_dir, warn)}


class TraceFolder(NamedTuple):
    """A trace folder as it is now: its resolved path and the sha256 of its traces."""

    path: str
    sha256: str


def trace_folder(trace_dir: str | Path) -> TraceFolder:
    """``trace_dir``'s ``TraceFolder``: the sha256 runs over its trace files in name order,
    each file's name, size and bytes, so that any edit, addition or removal changes it (a
    ``ValueError`` when the folder is gone or empty, as ``load_trace_dir``)."""
    digest = hashlib.sha256()
    for file in _trace_files(trace_dir):
        data = file.read_bytes()
        digest.update(f"{file.name}\0{len(data)}\0".encode())
        digest.update(data)
    return TraceFolder(str(Path(trace_dir).resolve()), digest.hexdigest())


def split_train_test(names: list[str]) -> tuple[list[int], list[int]]:
    """Indices of the training and test traces: every fifth name in sorted order is held out."""
    order = sorted(range(len(names)), key=lambda i: names[i])
    test = [i for rank, i in enumerate(order) if rank % TEST_EVERY == TEST_EVERY - 1]
    train = [i for i in order if i not in test]
    return (train, train) if not test else (train, test)


def load_chunk_bytes(path: str | Path = VIDEO_CHUNK_BYTES) -> np.ndarray:
    """The video's chunk sizes, ``[num_bitrates, num_chunks]`` bytes ('#' lines are comments)."""
    rows = [
        [float(x) for x in line.split(",")]
        for line in Path(path).read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    return np.array(rows)


# --- trace sets --------------------------------------------------------------------------------
def _last_hold_s(time_s: np.ndarray, last_sample_s: float | str, minimum: float) -> float:
    """``last_sample_s`` in seconds (``"interval"``: the median sampling interval, at least
    ``minimum``), checked to be finite and at least ``minimum``."""
    if isinstance(last_sample_s, str):
        if last_sample_s != "interval":
            raise ValueError(
                f"last_sample_s must be a number of seconds >= {minimum:g} or 'interval', got "
                f"{last_sample_s!r}"
            )
        median = float(np.median(np.diff(time_s))) if len(time_s) > 1 else 1.0
        return max(median, minimum)
    value = float(last_sample_s)
    if isinstance(last_sample_s, bool) or not (math.isfinite(value) and value >= minimum > 0):
        raise ValueError(
            f"last_sample_s must be a number of seconds >= {minimum:g} or 'interval', got "
            f"{last_sample_s!r}"
        )
    return value


def hold_last_sample(
    time_s: np.ndarray, bandwidth_mbps: np.ndarray, last_sample_s: float | str = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The trace with its last sample holding ``last_sample_s`` seconds instead of the 1 s of
    the ``Inputs`` convention: a copy of the last sample appended ``last_sample_s - 1`` seconds
    after it (the same piecewise-constant bandwidth, one sample longer). ``"interval"``: the
    trace's median sampling interval, at least 1 s (a trace sampled every 5 s then ends on a
    5 s sample and repeats every ``5 * samples`` seconds). A hold of 1 s (or a median interval
    of at most 1 s) leaves the trace as it is; a hold below 1 s cannot be expressed in
    ``Inputs`` and is refused (``resample_trace`` takes one, for traces sampled more densely).
    """
    hold = _last_hold_s(time_s, last_sample_s, 1.0)
    if hold == 1.0:
        return time_s, bandwidth_mbps
    return (
        np.append(time_s, time_s[-1] + hold - 1.0),
        np.append(bandwidth_mbps, bandwidth_mbps[-1]),
    )


def resample_trace(
    time_s: np.ndarray,
    bandwidth_mbps: np.ndarray,
    sample_s: float,
    last_sample_s: float | str = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The trace on a regular grid of ``sample_s`` seconds from its start: each new sample the
    mean bandwidth over its window, so that every window delivers the bytes it delivered
    before (the piecewise-constant trace integrated exactly; the partial window at the end of
    the period is dropped). The last sample holds ``last_sample_s`` seconds, here any positive
    number (``"interval"``: the median sampling interval, 1 ms for a trace of a sample a
    millisecond).

    The env needs no resampling (it integrates any sampling exactly); this is for traces far
    denser than the decisions (a sample a millisecond), which would otherwise pad every trace
    of the banks to their length, and whose last sample would hold a whole second. Load the
    result with ``last_sample_s=sample_s`` (or ``"interval"``) so that its last sample holds a
    whole window too."""
    time_s = np.asarray(time_s, np.float64)
    bandwidth_mbps = np.asarray(bandwidth_mbps, np.float64)
    check_trace(time_s, bandwidth_mbps)
    hold = _last_hold_s(time_s, last_sample_s, 1e-9)
    sample_s = float(sample_s)
    if not (math.isfinite(sample_s) and sample_s > 0):
        raise ValueError(f"resample_trace: sample_s must be finite and > 0, got {sample_s!r}")
    means = window_means(time_s, bandwidth_mbps, sample_s, hold)
    if means.size == 0:
        raise ValueError(
            f"resample_trace: the trace's period ({time_s[-1] - time_s[0] + hold:g} s) is "
            f"shorter than one window of {sample_s:g} s"
        )
    return np.arange(means.size) * sample_s, means


def window_means(
    time_s: np.ndarray, bandwidth_mbps: np.ndarray, window_s: float, last_sample_s: float = 1.0
) -> np.ndarray:
    """Mean bandwidth over successive ``window_s`` windows of one period of a trace whose last
    sample holds ``last_sample_s`` (float64; the piecewise-constant trace integrated exactly,
    a partial last window dropped)."""
    relative = time_s - time_s[0]
    period = relative[-1] + last_sample_s
    knots = np.append(relative, period)
    cum = np.concatenate([[0.0], np.cumsum(bandwidth_mbps * np.diff(knots))])
    edges = np.arange(int(period // window_s) + 1) * window_s
    return np.diff(np.interp(edges, knots, cum)) / window_s


def load_trace_banks(
    trace_dir: str,
    max_len: int | None,
    test_dir: str | None = None,
    train_dirs: tuple[str, ...] | None = None,
    train_weights: tuple[float, ...] | None = None,
    last_sample_s: float | str = 1.0,
) -> tuple[dict[str, Any], list[tuple[np.ndarray, np.ndarray]]]:
    """Load, split and pad a folder's traces: the numpy banks and names, and the training traces
    as loaded (for fitting the synthetic model). ``test_dir``: every trace of that folder is the
    test set instead of ``trace_dir``'s held-out fifth (whose traces then stay unused).
    ``train_dirs``: the training set is every trace of these folders instead of ``trace_dir``'s
    training four fifths, but for ``trace_dir`` itself while its held-out fifth is the test set,
    which gives its training traces only (the test traces never train); a draw picks a folder
    by ``train_weights`` (default: the folders' numbers of traces, i.e. every trace alike),
    then a trace of it uniformly (``sets["train_log_probs"]``, one per trace; None for a single
    uniform bank). ``last_sample_s``: ``hold_last_sample`` of every trace.
    ``max_len=None``: ``MAX_TRACE_LEN`` or the longest trace of any folder, whichever is
    longer, so that any folder's traces fit."""
    traces = _read_traces(trace_dir, warn=False)  # trace_folder warned of its subfolders
    names = list(traces)
    train, test = split_train_test(names)
    if test_dir is None:
        test_set = [(names[i], traces[names[i]]) for i in test]
    else:
        test_set = list(_read_traces(test_dir, warn=False).items())
    log_probs = None
    if train_dirs is None:
        train_set = [(names[i], traces[names[i]]) for i in train]
        train_folders = [trace_dir] * len(train_set)
    else:
        train_set, train_folders, counts = [], [], []
        own = Path(trace_dir).resolve()
        for folder in train_dirs:
            if test_dir is not None and Path(folder).resolve() == Path(test_dir).resolve():
                raise ValueError(
                    f"train_trace_dirs includes {folder!r}, the test_trace_dir: the policy "
                    f"would be tested on the traces it trained on"
                )
            if test_dir is None and Path(folder).resolve() == own:
                group = [(names[i], traces[names[i]]) for i in train]  # its test fifth held out
            else:
                group = list(_read_traces(folder, warn=False).items())
            label = Path(folder).name
            train_set += [(f"{label}/{name}", trace) for name, trace in group]
            train_folders += [folder] * len(group)
            counts.append(len(group))
        weights = np.asarray(counts if train_weights is None else train_weights, np.float64)
        per_trace = np.repeat(weights / weights.sum() / np.asarray(counts), counts)
        log_probs = np.log(per_trace)
    train_set = [(name, hold_last_sample(*trace, last_sample_s)) for name, trace in train_set]
    test_set = [(name, hold_last_sample(*trace, last_sample_s)) for name, trace in test_set]
    test_folders = [test_dir or trace_dir] * len(test_set)
    longest, where = max(
        (len(t), folder)
        for group, folders in ((train_set, train_folders), (test_set, test_folders))
        for (_, (t, _)), folder in zip(group, folders, strict=True)
    )
    if max_len is None:
        max_len = max(MAX_TRACE_LEN, longest)
    elif longest > max_len:
        raise ValueError(
            f"max_trace_len = {max_len} is shorter than the longest trace in {where!r} "
            f"({longest} samples); leave max_trace_len unset to fit every trace"
        )

    def bank(group):
        padded = [_pad_trace(*trace, 0.0, max_len) for _, trace in group]
        return {
            "time_s": np.stack([p[0] for p in padded]),
            "bandwidth_mbps": np.stack([p[1] for p in padded]),
            "length": np.array([p[2] for p in padded]),
            "start_s": np.zeros(len(padded)),
        }

    sets = {
        "max_len": max_len,
        "train": bank(train_set),
        "test": bank(test_set),
        "train_names": tuple(name for name, _ in train_set),
        "test_names": tuple(name for name, _ in test_set),
        "train_log_probs": log_probs,
    }
    return sets, [trace for _, trace in train_set]


def as_inputs(bank: dict[str, np.ndarray]) -> Inputs:
    return Inputs(
        time_s=jnp.asarray(bank["time_s"], jnp.float32),
        bandwidth_mbps=jnp.asarray(bank["bandwidth_mbps"], jnp.float32),
        length=jnp.asarray(bank["length"], jnp.int32),
        start_s=jnp.asarray(bank["start_s"], jnp.float32),
    )


def sample_from_bank(key: jax.Array, bank: Inputs, log_probs: jax.Array | None = None) -> Inputs:
    """A trace of the bank, drawn uniformly (or with the log-probabilities ``log_probs``, one per
    trace), from a uniform offset into it."""
    k_trace, k_start = jax.random.split(key)
    if log_probs is None:
        i = jax.random.randint(k_trace, (), 0, bank.length.shape[0])
    else:
        i = jax.random.categorical(k_trace, log_probs)
    trace = jax.tree.map(lambda x: x[i], bank)
    period = trace.time_s[trace.length - 1] - trace.time_s[0] + 1.0
    return trace.replace(start_s=jax.random.uniform(k_start) * period)
