"""Figure 2b (right) and figure 5 (left): A2C learning curves on load balancing per baseline.

For each environment (``load_balance_2``: the section-3 example; ``load_balance``: 10
heterogeneous servers) and each baseline, ``--seeds`` seeds train in one vmapped program
(``TrainConfig.num_seeds``); every ``--eval-every`` iterations the policy is tested on the same
100 unseen input sequences (the test stream, which training never draws from), and the
heuristics are scored on those inputs too. Writes ``<out>/load_balance.json`` with every
number, one PNG per figure, and for ``load_balance_2`` the policy heatmap of figure 2c
(P(server 1) over a grid of (q1, q2) at the mean job size, seed 0, for each baseline).

    python benchmarks/reproduce_load_balance.py --quick            # minutes on a laptop CPU
    python benchmarks/reproduce_load_balance.py                    # the paper's 10,000 iterations

The hyperparameters are each env's preset (``idb_jax.presets``); ``--entropy-start`` overrides
the preset's entropy weight at the start (the paper: 1, decayed to 0.001 over 10,000 iterations).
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

from benchmarks.reproduce_common import baseline_config, train_baseline
from idb_jax.config import BASELINES
from idb_jax.figures import learning_curves, policy_grid, policy_heatmaps

FIGURES = {"load_balance_2": "figure 2b (right)", "load_balance": "figure 5 (left)"}


def run_env(env: str, args) -> dict:
    env_kwargs = {"num_jobs": args.num_jobs} if args.num_jobs else {}
    out = {"baselines": {}, "heuristics": None, "figure": FIGURES.get(env, env)}
    grids = {}
    for baseline in args.baselines:
        cfg = baseline_config(env, env_kwargs, baseline, args)
        record, heuristics, trainer, result = train_baseline(cfg)
        out["baselines"][baseline] = record
        final_mean, final_std = record["final_mean"], record["final_std_over_seeds"]
        if out["heuristics"] is None:
            out["heuristics"] = {k: float(v.mean()) for k, v in heuristics.items()}
        if env == "load_balance_2":
            per_seed = []
            for s in range(cfg.num_seeds):
                params = result.params
                if cfg.num_seeds > 1:
                    params = jax.tree.map(lambda x, s=s: x[s], params)
                grid, extent = policy_grid(trainer, params)
                per_seed.append(grid)
            grids[baseline] = per_seed[0]
            # every seed's grid, so that runs of separate processes can be drawn together
            record["heatmap_grid_per_seed"] = np.asarray(per_seed).round(4).tolist()
            record["heatmap_extent"] = [float(v) for v in extent]
        print(
            f"  {env} {baseline:6} final test return {final_mean:12.1f} +- {final_std:9.1f}"
            f"  ({record['seconds']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    curves = {
        b: (np.asarray(r["env_steps"]), np.asarray(r["test_return_per_seed"]))
        for b, r in out["baselines"].items()
    }
    heuristic_lines = {k: v for k, v in out["heuristics"].items() if k != "uniform_random"}
    out["png"] = str(
        learning_curves(
            curves,
            heuristic_lines,
            args.out / f"{env}_learning_curves.png",
            f"A2C on {env}: test reward on 100 unseen inputs ({args.seeds} seeds)",
        )
    )
    if grids:
        out["heatmap_png"] = str(
            policy_heatmaps(
                grids,
                extent,
                args.out / f"{env}_policy_heatmap.png",
                "load_balance_2: P(server 1) at the mean job size (seed 0)",
            )
        )
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--envs", nargs="+", default=["load_balance_2", "load_balance"])
    parser.add_argument("--baselines", nargs="+", default=list(BASELINES), choices=BASELINES)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=10_000)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--num-jobs", type=int, default=None, help="episode length override")
    parser.add_argument("--eval-mode", choices=("sample", "greedy"), default=None)
    parser.add_argument(
        "--entropy-start", type=float, default=None, help="default: the preset's; paper: 1"
    )
    parser.add_argument(
        "--entropy-decay-iterations", type=int, default=None, help="default: the preset's"
    )
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--quick", action="store_true", help="300 iterations of 100-job episodes")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    if args.quick:
        args.iterations, args.eval_every, args.num_jobs = 300, 50, args.num_jobs or 100
    args.out.mkdir(parents=True, exist_ok=True)

    results = {
        "device": jax.devices()[0].device_kind,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    for env in args.envs:
        results[env] = run_env(env, args)
    (args.out / "load_balance.json").write_text(json.dumps(results, indent=1))

    for env in args.envs:
        r = results[env]
        print(f"{env} ({r['figure']}): final test return, mean +- std over {args.seeds} seeds")
        state = r["baselines"].get("state", {}).get("final_mean")
        for name, b in r["baselines"].items():
            gain = (
                f"  {100 * (b['final_mean'] - state) / abs(state):+6.1f} % vs state"
                if state
                else ""
            )
            print(f"  {name:6} {b['final_mean']:12.1f} +- {b['final_std_over_seeds']:9.1f}{gain}")
        for name, v in r["heuristics"].items():
            print(f"  {name:34} {v:12.1f}")
    if args.json:
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
