"""A multi-process run on one machine: ``train.py`` started N times, joined by ``jax.distributed``
over CPU collectives (gloo), each process with its own CPU devices; its run folder compared
with one process's.

    python benchmarks/distributed.py                          # 2 processes x 1 device, 4 seeds
    python benchmarks/distributed.py --devices-per-process 2 --json
    python benchmarks/distributed.py -- --env load_balance_2 --num-seeds 4 --num-iterations 20

Four runs of the same ``train.py`` flags (after ``--``; default: a small grid-world sweep of 4
seeds), each into its own run folder:

- ``split``: N processes (``JAX_COORDINATOR_ADDRESS=127.0.0.1:PORT``, ``JAX_NUM_PROCESSES=N``,
  ``JAX_PROCESS_ID=0..N-1``), D forced CPU devices each: the seeds spread over the N x D
  devices; process 0 writes the folder.
- ``resumed``: the same N processes to half the iterations, then ``--resume``d by N processes.
- ``one_device``: one process, one device (the 4 seeds vmapped together).
- ``one_process``: one process with N x D forced devices: the same programs per device as
  ``split``, in one process.

Each of ``split`` and ``resumed`` is compared with both references: ``metrics.jsonl``,
``evaluations.jsonl`` and the arrays of the last checkpoint (the train state and history),
bit for bit, and else the largest difference relative to each field's largest magnitude. On
one device the seeds are computed as one batch of four, on N x D devices as batches of fewer,
so XLA may round differently: agreement to float rounding (about 1e-7 relative) is expected
there, bit for bit with ``one_process``. The last line with ``--json`` is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FLAGS = (
    "--preset grid_world_1d --num-seeds 4 --num-iterations 6 --eval-every 2 --num-inputs 2 "
    "--rollouts-per-input 2 --num-test-inputs 4 --hidden-sizes 8 --progress lines"
)
LOGS = ("metrics.jsonl", "evaluations.jsonl")


def free_port() -> int:
    """A TCP port nobody listens on now (the coordinator binds it a moment later)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_env(devices: int, **variables: str) -> dict[str, str]:
    """This environment on the CPU with ``devices`` forced host devices, plus ``variables``."""
    flags = re.sub(
        r"--xla_force_host_platform_device_count=\S+", "", os.environ.get("XLA_FLAGS", "")
    )
    flags = f"{flags} --xla_force_host_platform_device_count={devices}".strip()
    pythonpath = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    return dict(
        os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", PYTHONPATH=pythonpath, **variables
    )


def launch(
    flags: list[str], processes: int = 2, devices_per_process: int = 1, timeout: float = 1800
) -> list[subprocess.CompletedProcess]:
    """``python train.py FLAGS`` as ``processes`` processes of one run (a coordinator on a
    free local port), each with ``devices_per_process`` CPU devices; their outputs, in
    process order. Raises ``RuntimeError`` with the outputs when one fails."""
    address = f"127.0.0.1:{free_port()}"
    procs = [
        subprocess.Popen(
            [sys.executable, "train.py", *flags],
            cwd=ROOT,
            env=process_env(
                devices_per_process,
                JAX_COORDINATOR_ADDRESS=address,
                JAX_NUM_PROCESSES=str(processes),
                JAX_PROCESS_ID=str(i),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(processes)
    ]
    done = []
    try:
        for proc in procs:
            out, err = proc.communicate(timeout=timeout)
            done.append(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
    finally:
        for proc in procs:  # one failed or hung: the others would wait for it
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    failed = [(i, p) for i, p in enumerate(done) if p.returncode != 0]
    if failed:
        raise RuntimeError(
            "\n".join(f"process {i} exited {p.returncode}:\n{p.stderr[-3000:]}" for i, p in failed)
        )
    return done


def single(
    flags: list[str], devices: int = 1, timeout: float = 1800
) -> subprocess.CompletedProcess:
    """``python train.py FLAGS`` in one process with ``devices`` CPU devices."""
    proc = subprocess.run(
        [sys.executable, "train.py", *flags],
        cwd=ROOT,
        env=process_env(devices),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"one process exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def last_checkpoint(run_dir: Path) -> dict[str, np.ndarray]:
    """The arrays of the run's last checkpoint, flat: ``state/00000``, ``history/NAME``..."""
    import orbax.checkpoint as ocp

    from idb_jax.checkpoint import Checkpointer

    checkpoints = Checkpointer(run_dir / "checkpoints")
    try:
        step = checkpoints.latest()
        item = checkpoints.manager.restore(step, args=ocp.args.StandardRestore())
    finally:
        checkpoints.close()
    return {
        f"{part}/{key}": np.asarray(value)
        for part in ("state", "history")
        for key, value in item[part].items()
    } | {"iteration": np.asarray(step)}


def log_arrays(run_dir: Path) -> dict[str, np.ndarray]:
    """Every number of the run's JSONL logs, by file and field (one array per column)."""
    out: dict[str, list] = {}
    for name in LOGS:
        for row in map(json.loads, (run_dir / name).read_text().splitlines()):
            for key, value in row.items():
                out.setdefault(f"{name}/{key}", []).append(value)
    return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


def differences(x: dict[str, np.ndarray], y: dict[str, np.ndarray]) -> dict[str, float]:
    """Per field, the largest difference of ``x`` from ``y`` relative to the largest magnitude
    in ``y``'s field (an array's own scale: an Adam moment near 0 is no reason to fail)."""
    if x.keys() != y.keys():
        raise AssertionError(f"different fields: {sorted(x.keys() ^ y.keys())}")
    out = {}
    for name in x:
        a, b = x[name].astype(np.float64), y[name].astype(np.float64)
        if a.shape != b.shape:
            raise AssertionError(f"{name}: shape {a.shape} against {b.shape}")
        scale = max(float(np.max(np.abs(b), initial=0.0)), 1e-30)
        out[name] = float(np.max(np.abs(a - b), initial=0.0)) / scale
    return out


def compare(a: Path, b: Path) -> dict:
    """How run folder ``a``'s logs and last checkpoint agree with ``b``'s: bit for bit (the
    logs' bytes, the arrays' bytes), and the largest relative difference (``differences``)
    of the logs' numbers and of the checkpoint's arrays, with the field it is in."""
    logs = differences(log_arrays(a), log_arrays(b))
    arrays_a, arrays_b = last_checkpoint(a), last_checkpoint(b)
    arrays = differences(arrays_a, arrays_b)
    return {
        "logs_bitwise": all((a / n).read_bytes() == (b / n).read_bytes() for n in LOGS),
        "checkpoint_bitwise": all(arrays_a[k].tobytes() == arrays_b[k].tobytes() for k in arrays_a),
        "logs_max_relative_difference": max(logs.values()),
        "logs_worst": max(logs, key=logs.get),
        "checkpoint_max_relative_difference": max(arrays.values()),
        "checkpoint_worst": max(arrays, key=arrays.get),
    }


def half_iterations(flags: list[str]) -> tuple[int, int]:
    """``--num-iterations`` and ``--eval-every`` of ``flags`` (train.py's defaults if absent)."""

    def value(name: str, default: int) -> int:
        return int(flags[flags.index(name) + 1]) if name in flags else default

    return value("--num-iterations", 2000), value("--eval-every", 100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--devices-per-process", type=int, default=1)
    parser.add_argument("--keep", type=Path, default=None, help="write the run folders here")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("flags", nargs="*", help=f"train.py flags (default: {DEFAULT_FLAGS})")
    args = parser.parse_args()
    flags = args.flags or shlex.split(DEFAULT_FLAGS)
    n, d = args.processes, args.devices_per_process
    total, every = half_iterations(flags)
    half = max(every, (total // 2) // every * every)
    root = args.keep or Path(tempfile.mkdtemp(prefix="idb-jax-distributed-"))
    root.mkdir(parents=True, exist_ok=True)
    folders = {k: root / k for k in ("split", "resumed", "one_device", "one_process")}
    seconds = {}

    def timed(name, fn, *a, **kw):
        start = time.perf_counter()
        out = fn(*a, **kw)
        seconds[name] = round(time.perf_counter() - start, 1)
        print(f"{name}: {seconds[name]} s", file=sys.stderr, flush=True)
        return out

    outputs = timed("split", launch, [*flags, "--run-dir", str(folders["split"])], n, d)
    first = [*flags, "--run-dir", str(folders["resumed"]), "--num-iterations", str(half)]
    timed("resumed (first half)", launch, first, n, d)
    again = ["--resume", str(folders["resumed"]), "--num-iterations", str(total)]
    timed("resumed", launch, again, n, d)
    timed("one_device", single, [*flags, "--run-dir", str(folders["one_device"])], 1)
    timed("one_process", single, [*flags, "--run-dir", str(folders["one_process"])], n * d)
    others = [p.stdout for p in outputs[1:]]
    written = sorted(str(p.relative_to(root)) for p in root.iterdir())
    result = {
        "command": shlex.join(["python", "benchmarks/distributed.py", *sys.argv[1:]]),
        "processes": n,
        "devices_per_process": d,
        "flags": flags,
        "resumed_at": half,
        "folders_written": written,
        "others_wrote_no_folder": all("its run folder is process 0's" in o for o in others),
        "seconds": seconds,
        **{
            f"{run}_vs_{ref}": compare(folders[run], folders[ref])
            for run in ("split", "resumed")
            for ref in ("one_device", "one_process")
        },
    }
    for key in [k for k in result if "_vs_" in k]:
        r = result[key]
        print(
            f"{key}: logs {'bit for bit' if r['logs_bitwise'] else 'differ'} (largest relative "
            f"difference {r['logs_max_relative_difference']:.2g}, {r['logs_worst']}), last "
            f"checkpoint {'bit for bit' if r['checkpoint_bitwise'] else 'differs'} (largest "
            f"{r['checkpoint_max_relative_difference']:.2g}, {r['checkpoint_worst']})"
        )
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
