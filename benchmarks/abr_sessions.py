"""The per-session table of trained ABR runs next to the heuristics, on the same test sessions:
QoE, mean bitrate, rebuffer seconds and bitrate switches per session (``envs.abr.sessions``),
each learned policy tested greedy and sampled, mean +- std over its seeds.

Each run folder (``train.py`` or ``benchmarks/reproduce_paper_scale.py``) is restored from its
last checkpoint, every seed of it. The test sessions are the runs' own (``num_test_inputs``
draws of (held-out trace, offset) from ``test_seed``) or, with ``--test-trace-dir``, one session
from the start of each trace of another folder (e.g. a public trace set the policies never
trained on; ``--test-trace-sample``: ``num_test_inputs`` draws of (trace, offset) from it
instead, as before one session per trace was the default); the heuristics see the same
sessions with the same keys, so every row is paired with every other.

    python benchmarks/abr_sessions.py runs/abr_preset_cpu/state runs/abr_preset_cpu/meta
    python benchmarks/abr_sessions.py runs/abr_preset_cpu/* --test-trace-dir traces/fcc --json
    python benchmarks/abr_sessions.py runs/abr_preset_cpu/* --test-trace-dir traces/fcc \
        --test-trace-sample   # 100 draws (trace, offset), as docs/RESULTS.md's FCC table
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

import envs.heuristics
from envs.abr.sessions import SESSION_COLUMNS, session_stats
from idb_jax import Trainer
from idb_jax.plot import restore_members
from idb_jax.run_logs import load_run


def heuristic_sessions(trainer: Trainer, heuristic, test_inputs) -> dict[str, np.ndarray]:
    """``session_stats`` of one rollout per test input, as the test rollouts of training
    (``Trainer.test_trajectories``: the same keys for every policy)."""
    run = jax.jit(lambda z: trainer.test_trajectories(trainer.heuristic_policy(heuristic), z))
    traj = run(test_inputs)
    return session_stats(trainer.env_params, traj.action, traj.reward, traj.mask)


def member_sessions(trainer: Trainer, params, mode: str, test_inputs) -> list[dict]:
    """``session_stats`` of every member of ``params`` (``(policy_params, obs_stats)`` with a
    leading member axis) on the test inputs, in one program: the members vmapped."""

    def rollouts(policy_params, obs_stats, z):
        policy = trainer.policy(policy_params, obs_stats, mode)
        return trainer.test_trajectories(policy, z)

    traj = jax.jit(jax.vmap(rollouts, in_axes=(0, 0, None)))(*params, test_inputs)
    stats = session_stats(trainer.env_params, traj.action, traj.reward, traj.mask)
    members = jax.tree.leaves(params)[0].shape[0]
    return [{k: v[m] for k, v in stats.items()} for m in range(members)]


def summarize(per_member: list[dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Per column: the mean over sessions of each member, then mean and std over members."""
    out = {}
    for column in (*SESSION_COLUMNS, "bitrate_share"):
        values = np.stack([np.mean(m[column], axis=0) for m in per_member])
        out[column] = {"mean": values.mean(0).tolist(), "std": values.std(0).tolist()}
    return out | {"members": len(per_member)}


def add_wins_vs_robust_mpc(rows: dict[str, dict], qoe: dict[str, np.ndarray]) -> None:
    """Give each row but robustMPC's its paired wins against robustMPC: ``qoe[name]`` holds
    per-session QoE on the same sessions and keys (any leading member axes), compared with
    robustMPC's one row."""
    if "robust_mpc" not in qoe or not np.size(qoe["robust_mpc"]):
        return
    mpc = np.asarray(qoe["robust_mpc"]).reshape(-1, np.shape(qoe["robust_mpc"])[-1])[0]
    for name, q in qoe.items():
        if name != "robust_mpc":  # paired: the same sessions and keys
            diff = np.asarray(q) - mpc
            rows[name]["wins_vs_robust_mpc"] = {
                "wins": int((diff > 0).sum()), "pairs": int(diff.size),
                "median": float(np.median(diff)),
            }  # fmt: skip


def write_record(record: dict, out, as_json: bool) -> dict:
    """Write ``record`` as JSON to ``out`` (a path, or None) and print it with ``as_json``."""
    if out is not None:
        out.write_text(json.dumps(record))
    if as_json:
        print(json.dumps(record))
    return record


def table(rows: dict[str, dict], sessions: int, where: str) -> str:
    lines = [
        f"abr: {sessions} test sessions ({where}); learned policies: mean +- std over seeds",
        "",
        "| policy | QoE | vs robust_mpc | wins vs robust_mpc | bitrate (kbps) | rebuffer (s) "
        "| switches |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    mpc = rows.get("robust_mpc", {}).get("qoe", {}).get("mean")
    for name, r in rows.items():
        cells = []
        for column in SESSION_COLUMNS:
            mean, std = r[column]["mean"], r[column]["std"]
            digits = 0 if column == "bitrate_kbps" else 1
            spread = f" +- {std:.{digits}f}" if r["members"] > 1 else ""
            cells.append(f"{mean:.{digits}f}{spread}")
        gain = f"{100 * (r['qoe']['mean'] - mpc) / abs(mpc):+.1f} %" if mpc else "-"
        wins = r.get("wins_vs_robust_mpc")
        won = f"{wins['wins']} of {wins['pairs']} (median {wins['median']:+.1f})" if wins else ""
        lines.append(f"| {name} | {cells[0]} | {gain} | {won} | " + " | ".join(cells[1:]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of abr runs")
    parser.add_argument("--test-trace-dir", type=Path, default=None)
    parser.add_argument(
        "--test-trace-sample", action="store_true",
        help="with --test-trace-dir: num_test_inputs draws (trace, offset), not one per trace",
    )  # fmt: skip
    parser.add_argument("--num-test-inputs", type=int, default=None, help="default: the runs'")
    parser.add_argument("--modes", nargs="+", default=["greedy", "sample"])
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    if args.test_trace_sample and args.test_trace_dir is None:
        parser.error("--test-trace-sample applies to --test-trace-dir")
    rows: dict[str, dict] = {}
    per_session: dict[str, list] = {}
    heuristic_rows = None
    for path in args.runs:
        cfg = load_run(path)["config"]
        if cfg.env != "abr":
            parser.error(f"{path} is a run of {cfg.env}, not abr")
        changes = {}
        if args.test_trace_dir is not None:
            changes["env_kwargs"] = {
                **cfg.env_kwargs,
                "test_trace_dir": str(args.test_trace_dir),
                "test_sessions": "sample" if args.test_trace_sample else "per_trace",
            }
        if args.num_test_inputs is not None:
            changes["num_test_inputs"] = args.num_test_inputs
        cfg = cfg.replace(**changes)
        trainer, params, _ = restore_members(path, cfg)
        test_inputs = trainer.test_inputs()
        num = int(jax.tree.leaves(test_inputs)[0].shape[0])
        for mode in args.modes:
            stats = member_sessions(trainer, params, mode, test_inputs)
            name = f"{cfg.algo} + {cfg.baseline} ({mode})"
            rows[name] = summarize(stats)
            per_session[name] = [s["qoe"].tolist() for s in stats]
            print(f"  {name}: QoE {rows[name]['qoe']['mean']:.1f}", file=sys.stderr, flush=True)
        if heuristic_rows is None:  # the same sessions for every run: the first run's
            heuristic_rows = {}
            for name, h in envs.heuristics.for_env("abr").items():
                stats = heuristic_sessions(trainer, h, test_inputs)
                heuristic_rows[name] = summarize([stats])
                per_session[name] = [stats["qoe"].tolist()]
            sessions, first_cfg = num, cfg
            where = trainer.env.describe_test_set(trainer.env_params, num)
        elif (cfg.test_seed, num) != (first_cfg.test_seed, sessions):
            parser.error(f"{path} tests on other sessions than {args.runs[0]}")
    rows |= heuristic_rows
    add_wins_vs_robust_mpc(rows, {name: np.asarray(q) for name, q in per_session.items()})
    rows = dict(sorted(rows.items(), key=lambda kv: -kv[1]["qoe"]["mean"]))
    print(table(rows, sessions, where))
    record = {"where": where, "sessions": sessions, "rows": rows, "per_session_qoe": per_session}
    return write_record(record, args.out, args.json)


if __name__ == "__main__":
    main()
