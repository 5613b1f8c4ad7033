"""Figure 5 (right): A2C learning curves on adaptive bitrate streaming (``abr``) per baseline.

For each baseline (state, group, multi, meta, lstm), ``--seeds`` seeds train in one vmapped
program (``TrainConfig.num_seeds``) on the Norway training traces; every ``--eval-every``
iterations the greedy policy is tested on the same 100 unseen inputs, (held-out Norway test
trace, random offset) draws of ``env.test_inputs``, which training never sees. The test
reward is the episode's QoE (the sum of the chunks' linear-QoE rewards). Every heuristic of
``envs.heuristics.for_env("abr")`` is scored on those same inputs; the gains are measured
against robustMPC, the paper's reference, and the oracle MPC (which reads the future trace) is
marked "(oracle)" as an upper reference. Writes
``<out>/abr.json`` with every number and ``<out>/abr_learning_curves.png``, and prints each
baseline's final test QoE with its gain over the state baseline and over robustMPC.

    python benchmarks/reproduce_abr.py --quick --seeds 2   # 200 iterations of 48-chunk videos
    python benchmarks/reproduce_abr.py                      # 10,000 iterations, 490 chunks

The hyperparameters are the ``abr`` preset's (``idb_jax.presets``); ``--entropy-start`` and
``--entropy-decay-iterations`` override its entropy schedule (the paper: from 1 to 0.001 over
10,000 iterations).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path

import jax
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

import envs.heuristics
from benchmarks.reproduce_common import baseline_config, train_baseline
from idb_jax.config import BASELINES
from idb_jax.figures import learning_curves

ENV = "abr"
FIGURE = "figure 5 (right)"
REFERENCE_HEURISTIC = "robust_mpc"  # the best heuristic, the one the paper's figure compares to


# --- env-agnostic pieces: reproduce_load_balance.py could share them ---------------------------
def percent_gain(value: float, reference: float | None) -> float | None:
    """``100 * (value - reference) / |reference|`` (None without a nonzero reference)."""
    if reference is None or reference == 0:
        return None
    return 100.0 * (value - reference) / abs(reference)


def curves_png(
    baselines: Mapping[str, dict], heuristics: Mapping[str, float], path: Path, title: str
) -> str:
    """The learning curves of ``baselines`` (records of ``train_baseline``), heuristics as
    horizontal lines."""
    curves = {
        name: (np.asarray(r["env_steps"]), np.asarray(r["test_return_per_seed"]))
        for name, r in baselines.items()
    }
    return str(learning_curves(curves, heuristics, path, title, ylabel="test QoE (episode)"))


# --- ABR -------------------------------------------------------------------------------------
def run(args) -> dict:
    env_kwargs = {"input_source": args.input_source}
    if args.num_chunks is not None:
        env_kwargs["num_chunks"] = args.num_chunks
    out: dict = {"figure": FIGURE, "env_kwargs": env_kwargs, "baselines": {}, "heuristics": None}
    for baseline in args.baselines:
        cfg = baseline_config(ENV, env_kwargs, baseline, args)
        record, heuristics, trainer, _ = train_baseline(cfg)
        out["baselines"][baseline] = record
        if out["heuristics"] is None:  # the same test inputs in every run: keep the first
            out["num_chunks"] = trainer.spec.episode_length
            out["heuristics"] = {
                name: {
                    "mean": float(v.mean()),
                    "std_over_inputs": float(v.std()),
                    "per_input": v.tolist(),
                }
                for name, v in heuristics.items()
            }
        print(
            f"  {ENV} {baseline:6} final test QoE {record['final_mean']:9.1f} "
            f"+- {record['final_std_over_seeds']:7.1f}  ({record['seconds']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    heuristic_means = {k: v["mean"] for k, v in out["heuristics"].items()}
    out["png"] = curves_png(
        out["baselines"],
        heuristic_means,
        args.out / f"{ENV}_learning_curves.png",
        f"A2C on {ENV} ({out['num_chunks']} chunks): test QoE on 100 unseen inputs "
        f"({args.seeds} seeds)",
    )
    state = out["baselines"].get("state", {}).get("final_mean")
    mpc = heuristic_means.get(REFERENCE_HEURISTIC)
    finals = {b: r["final_mean"] for b, r in out["baselines"].items()} | heuristic_means
    out["gains_percent"] = {
        name: {
            "vs_state": percent_gain(v, state),
            f"vs_{REFERENCE_HEURISTIC}": percent_gain(v, mpc),
        }
        for name, v in finals.items()
    }
    return out


def print_summary(r: dict, seeds: int) -> None:
    n = r["num_chunks"]
    print(
        f"{ENV} ({r['figure']}): final test QoE on 100 unseen inputs, {n} chunks; baselines: "
        f"mean +- std over {seeds} seeds"
    )
    print(f"  {'':19} {'QoE':>9} {'+- std':>8} {'per chunk':>9} {'vs state':>9} {'vs MPC':>9}")
    fmt = lambda g: "-" if g is None else f"{g:+.1f} %"
    rows = [
        (b, x["final_mean"], f"{x['final_std_over_seeds']:8.1f}") for b, x in r["baselines"].items()
    ]
    rows += [(h, x["mean"], f"{'':8}") for h, x in r["heuristics"].items()]
    oracles = envs.heuristics.oracles(ENV)
    for name, value, std in rows:
        gains = r["gains_percent"][name]
        label = f"{name} (oracle)" if name in oracles else name
        print(
            f"  {label:19} {value:9.1f} {std} {value / n:9.3f} {fmt(gains['vs_state']):>9} "
            f"{fmt(gains[f'vs_{REFERENCE_HEURISTIC}']):>9}"
        )
    print(f"  learning curves: {r['png']}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--baselines", nargs="+", default=list(BASELINES), choices=BASELINES)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=None, help="10,000 (quick: 200)")
    parser.add_argument("--eval-every", type=int, default=None, help="250 (quick: 50)")
    parser.add_argument(
        "--num-chunks", type=int, default=None, help="video length (490; quick: 48)"
    )
    parser.add_argument(
        "--input-source", default="train", choices=("train", "synthetic"), help="training inputs"
    )
    parser.add_argument(
        "--entropy-start", type=float, default=None,
        help="entropy weight at the start (default: the preset's; paper: 1)",
    )  # fmt: skip
    parser.add_argument(
        "--entropy-decay-iterations", type=int, default=None,
        help="iterations of the entropy's linear decay (default: the preset's)",
    )  # fmt: skip
    parser.add_argument(
        "--eval-mode", choices=("sample", "greedy"), default=None, help="default: the preset's"
    )
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--quick", action="store_true", help="200 iterations of 48-chunk videos")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    if args.iterations is None:
        args.iterations = 200 if args.quick else 10_000
    if args.eval_every is None:
        args.eval_every = 50 if args.quick else 250
    if args.num_chunks is None and args.quick:
        args.num_chunks = 48
    args.out.mkdir(parents=True, exist_ok=True)

    results = {
        "device": jax.devices()[0].device_kind,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        ENV: run(args),
    }
    path = args.out / f"{ENV}.json"
    path.write_text(json.dumps(results, indent=1))
    print_summary(results[ENV], args.seeds)
    print(f"  numbers: {path}")
    if args.json:
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
