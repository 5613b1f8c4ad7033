"""The per-session table of trained ABR runs next to the heuristics, on the same test sessions:
QoE, mean bitrate, rebuffer seconds and bitrate switches per session (``envs.abr.sessions``),
each learned policy tested greedy and sampled, mean +- std over its seeds.

Each run folder (``train.py`` or ``benchmarks/reproduce_paper_scale.py``) is restored from its
last checkpoint, every seed of it. The test sessions are the runs' own (``num_test_inputs``
draws of (held-out trace, offset) from ``test_seed``) or, with ``--test-trace-dir``, draws from
every trace of another folder (e.g. a public trace set the policies never trained on); the
heuristics see the same sessions with the same keys, so every row is paired with every other.

    python benchmarks/abr_sessions.py runs/abr_preset_cpu/state runs/abr_preset_cpu/meta
    python benchmarks/abr_sessions.py runs/abr_preset_cpu/* --test-trace-dir traces/fcc --json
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
from idb_jax import TrainConfig, Trainer
from idb_jax.checkpoint import Checkpointer
from idb_jax.evaluate import test_trajectories
from idb_jax.runs import load_run
from idb_jax.sweep import make_sweep


def test_sessions(trainer: Trainer, policy, test_inputs) -> dict[str, np.ndarray]:
    """``session_stats`` of one rollout per test input, as the test rollouts of training
    (``idb_jax.evaluate.test_trajectories``: the same keys for every policy)."""
    traj = jax.jit(lambda z: test_trajectories(trainer, policy, z))(test_inputs)
    return session_stats(trainer.env_params, traj.action, traj.reward, traj.mask)


def restore_members(path: Path, cfg: TrainConfig) -> tuple[Trainer, tuple, int]:
    """The trainer of ``cfg`` and every member's ``(policy_params, obs_stats)`` at the run's
    last checkpoint (a leading member axis: sweep settings x seeds)."""
    trainer = Trainer(cfg)
    sweep = load_run(path)["sweep"]
    members = make_sweep(cfg, {k: [s[k] for s in sweep] for k in sweep[0]} if sweep else None)
    values = {k: jax.numpy.asarray(v) for k, v in members.values.items()}
    init = jax.vmap(lambda v, key: (trainer.with_swept(v) if v else trainer).init(key))
    template = jax.eval_shape(init, values, members.keys)
    checkpoints = Checkpointer(path / "checkpoints")
    try:
        state, _ = checkpoints.restore(template)
    finally:
        checkpoints.close()
    return trainer, (state.policy_params, state.obs_stats), members.size


def summarize(per_member: list[dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Per column: the mean over sessions of each member, then mean and std over members."""
    out = {}
    for column in (*SESSION_COLUMNS, "bitrate_share"):
        values = np.stack([np.mean(m[column], axis=0) for m in per_member])
        out[column] = {"mean": values.mean(0).tolist(), "std": values.std(0).tolist()}
    return out | {"members": len(per_member)}


def table(rows: dict[str, dict], sessions: int, where: str) -> str:
    lines = [
        f"abr: {sessions} test sessions ({where}); learned policies: mean +- std over seeds",
        "",
        "| policy | QoE | vs robust_mpc | bitrate (kbps) | rebuffer (s) | switches |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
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
        lines.append(f"| {name} | {cells[0]} | {gain} | " + " | ".join(cells[1:]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of abr runs")
    parser.add_argument("--test-trace-dir", type=Path, default=None)
    parser.add_argument("--num-test-inputs", type=int, default=None, help="default: the runs'")
    parser.add_argument("--modes", nargs="+", default=["greedy", "sample"])
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    rows: dict[str, dict] = {}
    per_session: dict[str, list] = {}
    heuristic_rows = None
    for path in args.runs:
        cfg = load_run(path)["config"]
        if cfg.env != "abr":
            parser.error(f"{path} is a run of {cfg.env}, not abr")
        changes = {}
        if args.test_trace_dir is not None:
            changes["env_kwargs"] = {**cfg.env_kwargs, "test_trace_dir": str(args.test_trace_dir)}
        if args.num_test_inputs is not None:
            changes["num_test_inputs"] = args.num_test_inputs
        cfg = cfg.replace(**changes)
        trainer, params, members = restore_members(path, cfg)
        test_inputs = trainer.test_inputs()
        for mode in args.modes:
            stats = []
            for m in range(members):
                p, s = jax.tree.map(lambda x, m=m: x[m], params)
                stats.append(test_sessions(trainer, trainer.policy(p, s, mode), test_inputs))
            name = f"{cfg.algo} + {cfg.baseline} ({mode})"
            rows[name] = summarize(stats)
            per_session[name] = [s["qoe"].tolist() for s in stats]
            print(f"  {name}: QoE {rows[name]['qoe']['mean']:.1f}", file=sys.stderr, flush=True)
        if heuristic_rows is None:  # the same sessions for every run: the first run's
            heuristic_rows = {}
            for name, h in envs.heuristics.for_env("abr").items():
                stats = test_sessions(trainer, trainer.heuristic_policy(h), test_inputs)
                heuristic_rows[name] = summarize([stats])
                per_session[name] = [stats["qoe"].tolist()]
            sessions, first_cfg = cfg.num_test_inputs, cfg
        elif (cfg.test_seed, cfg.num_test_inputs) != (first_cfg.test_seed, sessions):
            parser.error(f"{path} tests on other sessions than {args.runs[0]}")
    rows |= heuristic_rows
    rows = dict(sorted(rows.items(), key=lambda kv: -kv[1]["qoe"]["mean"]))
    where = f"traces of {args.test_trace_dir}" if args.test_trace_dir else "held-out Norway traces"
    print(table(rows, sessions, where))
    record = {"where": where, "sessions": sessions, "rows": rows, "per_session_qoe": per_session}
    if args.out is not None:
        args.out.write_text(json.dumps(record))
    if args.json:
        print(json.dumps(record))
    return record


if __name__ == "__main__":
    main()
