"""The paper-scale load-balancing comparison (figure 5 left): every baseline, several seeds,
optionally a sweep of the entropy schedule, each baseline as its own ``train.py`` process
(run side by side, so one GPU or many CPU cores stay busy), each writing a resumable run
folder.

    python benchmarks/reproduce_paper_scale.py --time-limit 540    # call again to continue
    python benchmarks/reproduce_paper_scale.py --env walker2d_wind --sweep --root runs/walker

Each run starts from its env's preset (``train.py --preset ENV``: ``idb_jax.presets``, which
for the walker is figure 4's TRPO); ``--train-args`` adds flags on top.

Runs that are not finished when ``--time-limit`` seconds have passed are stopped (their
last checkpoint stays); calling the script again resumes them from it (with a larger
``--iterations``, finished runs go on too; the entropy schedule keeps its end value), so a
long comparison fits into machines lent for minutes at a time. When every run is done (or at
the time limit), it writes ``ROOT/summary.json`` (final test reward per baseline and setting,
mean and standard deviation over seeds, the heuristics, each baseline's gain over ``state``,
and the same at the last test every baseline reached) and one learning-curve PNG per setting,
and prints the table; ``--json`` prints the summary last.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from idb_jax.figures import learning_curves
from idb_jax.run_logs import load_run

ROOT = Path(__file__).resolve().parents[1]


def command(args, baseline: str, run_dir: Path) -> list[str]:
    if (run_dir / "checkpoints").is_dir() and (run_dir / "config.json").is_file():
        return [sys.executable, str(ROOT / "train.py"), "--resume", str(run_dir),
                "--num-iterations", str(args.iterations), "--progress", "lines"]  # fmt: skip
    cmd = [
        sys.executable, str(ROOT / "train.py"),
        "--preset", args.env,
        "--env-kwargs", args.env_kwargs,
        "--baseline", baseline,
        "--num-seeds", str(args.seeds),
        "--num-iterations", str(args.iterations),
        "--eval-every", str(args.eval_every),
        "--run-dir", str(run_dir),
        "--checkpoint-every", "1",
        "--progress", "lines",
    ]  # fmt: skip
    cmd += shlex.split(args.train_args)
    if args.sweep:
        cmd += ["--sweep", *args.sweep]
    return cmd


def run_all(args) -> None:
    paths = [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
    if args.memory_fraction:
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = str(args.memory_fraction)
    procs = {}
    for baseline in args.baselines:
        run_dir = args.root / baseline
        if run_dir.is_dir() and _finished(run_dir, args.iterations):
            continue
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        log = open(args.root / f"{baseline}.log", "a")  # noqa: SIM115 (lives as long as the run)
        procs[baseline] = subprocess.Popen(
            command(args, baseline, run_dir), env=env, stdout=log, stderr=subprocess.STDOUT
        )
    deadline = time.time() + args.time_limit
    while procs and time.time() < deadline:
        for name, proc in list(procs.items()):
            if proc.poll() is not None:
                print(f"{name}: exited with {proc.returncode}", flush=True)
                del procs[name]
        time.sleep(2)
    for name, proc in procs.items():
        proc.kill()  # its last checkpoint stays; the next call resumes from it
        proc.wait()
        print(f"{name}: stopped at the time limit; run again to resume", flush=True)


def _finished(run_dir: Path, iterations: int) -> bool:
    try:
        run = load_run(run_dir)
    except (FileNotFoundError, ValueError):
        return False
    done = run["evaluations"]["iteration"]
    return len(done) > 0 and done[-1] >= iterations


def summarize(args) -> dict:
    out = {"env": args.env, "runs": {}, "heuristics": {}}
    curves: dict[str, dict] = {}
    for baseline in args.baselines:
        run_dir = args.root / baseline
        if not (run_dir / "evaluations.jsonl").exists():
            continue
        run = load_run(run_dir)
        cfg, ev = run["config"], run["evaluations"]
        out["heuristics"] = run["heuristics"]
        settings = run["sweep"] or [{}]
        per = ev["test_return"].reshape(len(settings), cfg.num_seeds, -1)
        for setting, y in zip(settings, per, strict=True):
            name = ", ".join(f"{k}={v:g}" for k, v in setting.items()) or "default"
            final = y[:, -1]
            out["runs"].setdefault(name, {})[baseline] = {
                "curve_env_steps": ev["env_steps"].tolist(),
                "curve_mean": y.mean(0).tolist(),
                "curve_per_seed": y.tolist(),
                "iteration": int(ev["iteration"][-1]),
                "env_steps": float(ev["env_steps"][-1]),
                "final_mean": float(final.mean()),
                "final_std_over_seeds": float(final.std()),
                "final_per_seed": final.tolist(),
                "best_mean": float(y.mean(0).max()),
            }
            curves.setdefault(name, {})[baseline] = (ev["env_steps"], y)
    for name, results in out["runs"].items():
        # Runs stopped at a time limit end at different step counts: compare them also at the
        # last test every baseline reached (the latest evaluation at or before that many steps).
        common = min(r["curve_env_steps"][-1] for r in results.values())
        for record in results.values():
            at = max(i for i, x in enumerate(record["curve_env_steps"]) if x <= common)
            record["common_env_steps"] = record["curve_env_steps"][at]
            record["mean_at_common_steps"] = record["curve_mean"][at]
            record["per_seed_at_common_steps"] = [seed[at] for seed in record["curve_per_seed"]]
        state = results.get("state")
        for record in results.values():
            if state:  # relative to |state|, so a gain is positive for costs and rewards alike
                gain = (record["final_mean"] - state["final_mean"]) / abs(state["final_mean"])
                record["gain_over_state"] = gain
                ref = state["mean_at_common_steps"]
                record["gain_over_state_at_common_steps"] = (
                    record["mean_at_common_steps"] - ref
                ) / abs(ref)
                # paired by seed (the same seed draws the same initial policy and inputs)
                pairs = zip(
                    record["per_seed_at_common_steps"],
                    state["per_seed_at_common_steps"],
                    strict=True,
                )
                record["gain_over_state_per_seed_at_common_steps"] = [
                    (x - ref_seed) / abs(ref_seed) for x, ref_seed in pairs
                ]
        tag = name.replace(", ", "_").replace("=", "")
        learning_curves(
            curves[name],
            out["heuristics"],
            args.root / f"{args.env}_{tag}.png",
            title=f"{args.env}: test reward on unseen inputs ({name})",
            zoom_past_first=True,
        )
    (args.root / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
    return out


def table(summary: dict) -> str:
    lines = []
    for name, results in summary["runs"].items():
        lines.append(f"{summary['env']}, {name}:")
        for baseline, r in sorted(results.items(), key=lambda kv: -kv[1]["final_mean"]):
            gain = (
                f"{100 * r['gain_over_state']:+6.1f} % vs state" if "gain_over_state" in r else ""
            )
            lines.append(
                f"  {baseline:6s} it {r['iteration']:6d}  {r['env_steps']:12,.0f} steps  "
                f"{r['final_mean']:14.1f} (+- {r['final_std_over_seeds']:10.1f} over seeds)  {gain}"
            )
        common = min(r["common_env_steps"] for r in results.values())
        lines.append(f"  at {common:,.0f} env steps (the last test every baseline reached):")
        for baseline, r in sorted(results.items(), key=lambda kv: -kv[1]["mean_at_common_steps"]):
            gain = r.get("gain_over_state_at_common_steps")
            gain = "" if gain is None else f"{100 * gain:+6.1f} % vs state"
            if baseline != "state" and "gain_over_state_per_seed_at_common_steps" in r:
                seeds = ", ".join(
                    f"{100 * g:+.0f} %" for g in r["gain_over_state_per_seed_at_common_steps"]
                )
                gain += f" (per seed: {seeds})"
            lines.append(f"  {baseline:6s} {r['mean_at_common_steps']:14.1f}  {gain}")
    lines += [f"  {k:36s} {v:14.1f}" for k, v in summary["heuristics"].items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--env", default="load_balance")
    p.add_argument("--env-kwargs", default="{}", help="JSON, as train.py --env-kwargs")
    p.add_argument(
        "--baselines",
        nargs="+",
        default=["state", "group", "group_residual", "multi", "meta", "meta_head", "lstm"],
    )
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--iterations", type=int, default=10_000)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--sweep", nargs="*", default=["entropy_start=1,0.1,0.01"],
                   help="train.py --sweep items (none: the paper's schedule alone)")  # fmt: skip
    p.add_argument("--train-args", default="",
                   help="more train.py flags for new runs, one string, e.g. "
                        "'--algo ppo --num-inputs 8'")  # fmt: skip
    p.add_argument("--root", type=Path, default=Path("runs/paper_scale"))
    p.add_argument("--time-limit", type=float, default=float("inf"), help="seconds")
    p.add_argument("--memory-fraction", type=float, default=None,
                   help="XLA_PYTHON_CLIENT_MEM_FRACTION per process (GPU)")  # fmt: skip
    p.add_argument("--summarize-only", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if not args.summarize_only:
        run_all(args)
    summary = summarize(args)
    print(table(summary))
    if args.json:
        print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
