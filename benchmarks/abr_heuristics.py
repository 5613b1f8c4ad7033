"""Every ABR heuristic on the same test sessions, no training: the per-session table (QoE, gap
and paired wins against robustMPC, mean bitrate, rebuffer seconds, switches;
``envs.abr.session_stats``) and each heuristic's wall time.

The sessions are those a run of the ``abr`` preset tests on (``Trainer.test_inputs``: by default
the 100 draws (held-out Norway trace, offset) of ``test_seed``; with ``--test-trace-dir``, one
session per trace of that folder, or ``--test-trace-sample`` draws), each rolled out once with
the keys every policy gets, so every row is paired with every other. The oracle MPC reads the
future trace: an upper reference, marked "(oracle)".

    python benchmarks/abr_heuristics.py                          # the Norway test sessions
    python benchmarks/abr_heuristics.py --test-trace-dir traces/fcc --json
    python benchmarks/abr_heuristics.py --num-chunks 48 --num-test-inputs 8   # a quick look
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

import envs.heuristics
from benchmarks.abr_sessions import (
    add_wins_vs_robust_mpc,
    heuristic_sessions,
    summarize,
    table,
    write_record,
)
from idb_jax import Trainer, from_preset


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--test-trace-dir", type=Path, default=None)
    parser.add_argument(
        "--test-trace-sample", action="store_true",
        help="with --test-trace-dir: --num-test-inputs draws (trace, offset), not one per trace",
    )  # fmt: skip
    parser.add_argument("--num-test-inputs", type=int, default=100)
    parser.add_argument("--num-chunks", type=int, default=None, help="video length (490)")
    parser.add_argument("--heuristics", nargs="*", default=None, help="default: all of them")
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    if args.test_trace_sample and args.test_trace_dir is None:
        parser.error("--test-trace-sample applies to --test-trace-dir")
    env_kwargs = {} if args.num_chunks is None else {"num_chunks": args.num_chunks}
    if args.test_trace_dir is not None:
        env_kwargs["test_trace_dir"] = str(args.test_trace_dir.resolve())
        env_kwargs["test_sessions"] = "sample" if args.test_trace_sample else "per_trace"
    cfg = from_preset("abr", env_kwargs=env_kwargs, num_test_inputs=args.num_test_inputs)
    trainer = Trainer(cfg)
    test_inputs = trainer.test_inputs()
    sessions = int(jax.tree.leaves(test_inputs)[0].shape[0])
    where = trainer.env.describe_test_set(trainer.env_params, sessions)
    available = envs.heuristics.for_env("abr")
    names = list(available) if args.heuristics is None else args.heuristics
    unknown = sorted(set(names) - set(available))
    if unknown:
        parser.error(f"unknown heuristics {unknown}; choose from {sorted(available)}")
    oracles = envs.heuristics.oracles("abr")
    rows, qoe, seconds = {}, {}, {}
    for name in names:
        t0 = time.perf_counter()
        stats = heuristic_sessions(trainer, available[name], test_inputs)
        seconds[name] = time.perf_counter() - t0  # compile and run
        label = f"{name} (oracle)" if name in oracles else name
        rows[label], qoe[label] = summarize([stats]), stats["qoe"]
        print(f"  {label}: QoE {qoe[label].mean():.1f} ({seconds[name]:.0f} s)", file=sys.stderr)
    add_wins_vs_robust_mpc(rows, qoe)
    rows = dict(sorted(rows.items(), key=lambda kv: -kv[1]["qoe"]["mean"]))
    print(table(rows, sessions, where))
    record = {
        "where": where,
        "sessions": sessions,
        "device": jax.devices()[0].device_kind,
        "seconds": seconds,
        "rows": rows,
        "per_session_qoe": {k: v.tolist() for k, v in qoe.items()},
    }
    return write_record(record, args.out, args.json)


if __name__ == "__main__":
    main()
