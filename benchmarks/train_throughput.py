"""Environment steps per second of whole training iterations, for every baseline side by side.

One iteration is everything ``idb_jax.Trainer.iteration`` does: draw n input sequences, roll
each out k times with the policy, compute returns, the baseline (MAML inner loops included)
and advantages, and update the policy and the baseline. The benchmark compiles
``lax.scan`` over ``--iterations`` iterations (vmapped over ``--num-seeds`` seeds), runs it once
to warm up, then times ``--repeats`` runs; env steps counted are the valid steps of all
rollouts. All baselines run in the same process, one after the other, so their ratios to
``state`` compare like with like. Every config starts from the env's preset
(``idb_jax.presets``: for the MuJoCo envs the paper's TRPO and PPO settings).

    python benchmarks/train_throughput.py                       # load_balance, all baselines
    python benchmarks/train_throughput.py --baselines state meta --num-seeds 8 --json
    python benchmarks/train_throughput.py --baselines state meta meta_head --set inner_steps=2
    python benchmarks/train_throughput.py --env walker2d_wind --algo ppo --baselines state meta \
        --num-seeds 3 --num-inputs 8 --set physics=c
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from benchmarks.options import parse_assignments
from benchmarks.timing import compile_then_time
from idb_jax import TrainConfig, Trainer, from_preset
from idb_jax.config import BASELINES
from idb_jax.keys import seed_keys


def measure(cfg: TrainConfig, iterations: int, repeats: int) -> dict:
    trainer = Trainer(cfg)

    def run(state):
        return jax.lax.scan(lambda s, _: trainer.iteration(s), state, None, length=iterations)

    run = jax.jit(jax.vmap(run))
    state = jax.jit(jax.vmap(trainer.init))(seed_keys(cfg))
    # each timed run continues from the state the last one reached
    timing = compile_then_time(run, state, repeats=repeats, carry=lambda out: (out[0],))
    steps = float(np.sum(timing.first[1]["env_steps"]))
    seconds = timing.median
    return {
        "steps_per_s": steps / seconds,
        "seconds_per_iteration": seconds / iterations,
        "compile_and_first_run_s": timing.compile_s,
        "env_steps_per_iteration": steps / iterations,
        "physics": getattr(trainer.env, "physics", None),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--env", default="load_balance")
    parser.add_argument("--algo", default="a2c")
    parser.add_argument("--baselines", nargs="+", default=list(BASELINES), choices=BASELINES)
    parser.add_argument("--iterations", type=int, default=50, help="iterations per timed run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--num-seeds", type=int, default=1)
    parser.add_argument("--num-inputs", type=int, default=4)
    parser.add_argument("--rollouts-per-input", type=int, default=4)
    parser.add_argument("--unroll", type=int, default=1)
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="TrainConfig fields for every baseline, VALUE as JSON, e.g. inner_steps=2 "
        "inner_sample_steps=64 (state, measured alongside, gets them too)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    overrides = parse_assignments(args.set, parser)

    results = {}
    for baseline in args.baselines:
        cfg = from_preset(
            args.env,
            algo=args.algo,
            baseline=baseline,
            num_seeds=args.num_seeds,
            num_inputs=args.num_inputs,
            rollouts_per_input=args.rollouts_per_input,
            unroll=args.unroll,
            **overrides,
        )
        results[baseline] = measure(cfg, args.iterations, args.repeats)
        print(f"  measured {baseline}", file=sys.stderr, flush=True)
    reference = results.get("state", next(iter(results.values())))["seconds_per_iteration"]
    for r in results.values():
        r["cost_relative_to_state"] = r["seconds_per_iteration"] / reference

    device = jax.devices()[0]
    physics = next(iter(results.values()))["physics"]
    print(
        f"{args.algo} on {args.env}: {args.num_seeds} seed(s) x {args.num_inputs} inputs x "
        f"{args.rollouts_per_input} rollouts per iteration, device {device.device_kind}"
        + (f", physics {physics}" if physics else "")
    )
    print(f"  {'baseline':10} {'env steps/s':>14} {'ms/iteration':>13} {'cost vs state':>14}")
    for name, r in results.items():
        print(
            f"  {name:10} {r['steps_per_s']:14,.0f} {1e3 * r['seconds_per_iteration']:13.2f} "
            f"{r['cost_relative_to_state']:14.2f}"
        )
    out = {
        "env": args.env,
        "algo": args.algo,
        "device": device.device_kind,
        "num_seeds": args.num_seeds,
        "rollouts_per_iteration": args.num_inputs * args.rollouts_per_input,
        "overrides": overrides,
        "baselines": results,
    }
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
