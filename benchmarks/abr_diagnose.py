"""Why ABR policies plateau: train, then test the policy greedy and sampled next to the
heuristics on the same unseen sessions, with what each does per session (QoE, mean bitrate,
rebuffer seconds, switches, share of chunks at each bitrate; ``envs.abr.session_stats``).

Every member (``--sweep`` settings x ``--seeds``) trains in one program (``idb_jax.train``);
``--set FIELD=VALUE`` changes any TrainConfig field for all of them. The test inputs are the
first ``--test-inputs`` of the env's held-out set (``TrainConfig.test_seed``), rolled out once
each with the same keys for every policy, so every row is paired with every other.

    python benchmarks/abr_diagnose.py --iterations 50 --test-inputs 8          # a quick look
    python benchmarks/abr_diagnose.py --iterations 2000 --sweep learning_rate=1e-3,1e-4 \
        --set value_learning_rate=1e-3 --out abr_lr.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

import envs.heuristics
from benchmarks.abr_sessions import heuristic_sessions, member_sessions
from benchmarks.options import parse_assignments
from envs.abr.sessions import session_table
from idb_jax import TrainConfig, Trainer, train
from train import parse_sweep


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--baseline", default="state")
    parser.add_argument("--algo", default="a2c")
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--test-inputs", type=int, default=100)
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE")
    parser.add_argument(
        "--sweep", nargs="*", default=[], metavar="FIELD=V1,V2", help="sweepable fields only"
    )
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    args = parser.parse_args(argv)
    overrides = parse_assignments(args.set, parser)
    try:
        sweep = parse_sweep((tuple(args.sweep),))
    except ValueError as e:
        parser.error(str(e))
    cfg = TrainConfig(
        env="abr",
        algo=args.algo,
        baseline=args.baseline,
        num_seeds=args.seeds,
        num_iterations=args.iterations,
        eval_every=max(1, args.iterations // 8),
        num_test_inputs=args.test_inputs,
        **overrides,
    )
    start = time.perf_counter()

    def progress(iteration: int, info: dict) -> None:
        print(f"  iteration {iteration:6d}  test QoE {np.mean(info['test_return']):8.1f}  "
              f"({info['seconds']:.0f} s)", file=sys.stderr, flush=True)  # fmt: skip

    result = train(cfg, progress, sweep=sweep or None)
    seconds = time.perf_counter() - start
    trainer = Trainer(cfg)
    test_inputs = trainer.test_inputs()
    members = result.sweep.size if result.sweep is not None else cfg.num_seeds
    params = result.params if members > 1 else jax.tree.map(lambda x: x[None], result.params)

    def labels(m: int) -> str:
        setting = result.sweep.settings[m // cfg.num_seeds] if result.sweep else {}
        text = ", ".join(f"{k}={v:g}" for k, v in setting.items())
        return f"seed {cfg.seed + m % cfg.num_seeds}" + (f", {text}" if text else "")

    rows: dict[str, dict[str, np.ndarray]] = {}
    for mode in ("greedy", "sample"):
        for m, stats in enumerate(member_sessions(trainer, params, mode, test_inputs)):
            rows[f"{args.baseline} {mode} ({labels(m)})"] = stats
    for name, h in envs.heuristics.for_env("abr").items():
        rows[name] = heuristic_sessions(trainer, h, test_inputs)
    rows = {k: {c: np.asarray(v) for c, v in r.items()} for k, r in rows.items()}
    title = (
        f"abr, {args.algo} + {args.baseline}, {args.iterations} iterations "
        f"({args.iterations * trainer.steps_per_iteration:.2g} steps per member), "
        f"{args.test_inputs} test sessions, {seconds:.0f} s"
    )
    print(session_table(rows, title))
    record = {
        "config": cfg.to_dict(),
        "sweep": sweep,
        "seconds": seconds,
        "rows": {k: {c: np.asarray(v).tolist() for c, v in r.items()} for k, r in rows.items()},
    }
    if args.out is not None:
        args.out.write_text(json.dumps(record))
    return record


if __name__ == "__main__":
    main()
