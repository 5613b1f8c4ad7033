"""Environment steps per second of whole training iterations, for every baseline side by side.

One iteration is everything ``idb_jax.Trainer.iteration`` does: draw n input sequences, roll
each out k times with the policy, compute returns, the baseline (MAML inner loops included)
and advantages, and update the policy and the baseline. The benchmark compiles
``lax.scan`` over ``--iterations`` iterations (vmapped over ``--num-seeds`` seeds); env steps
counted are the valid steps of all rollouts. All baselines run in the same process. Every
baseline is compiled (and run once) first; then each of ``--repeats`` rounds times one run
of every baseline (the order rotating from round to round), and a baseline's cost against
``state`` is the median over rounds of its time over ``state``'s in the same round: a paired
ratio that a machine's load, shifting over minutes, moves far less than it moves the absolute
rates. Every config starts from the env's preset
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
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from benchmarks.options import parse_assignments
from benchmarks.timing import compile_then_time
from idb_jax import TrainConfig, Trainer, from_preset
from idb_jax.config import BASELINES
from idb_jax.keys import seed_keys


class Prepared(NamedTuple):
    run: Callable  # jitted: state -> (state, metrics) after ``iterations`` iterations
    state: Any  # the state the next timed run starts from
    compile_s: float  # the first call: compiling, plus one run
    env_steps: float  # valid env steps of one run
    physics: str | None


def prepare(cfg: TrainConfig, iterations: int) -> Prepared:
    """Compile ``iterations`` training iterations of ``cfg`` (vmapped over its seeds) and run
    them once."""
    trainer = Trainer(cfg)

    def run(state):
        return jax.lax.scan(lambda s, _: trainer.iteration(s), state, None, length=iterations)

    run = jax.jit(jax.vmap(run))
    state = jax.jit(jax.vmap(trainer.init))(seed_keys(cfg))
    first = compile_then_time(run, state, repeats=0)
    state, metrics = first.first
    steps = float(np.sum(metrics["env_steps"]))
    return Prepared(run, state, first.compile_s, steps, getattr(trainer.env, "physics", None))


def time_once(p: Prepared) -> tuple[Prepared, float]:
    """One timed run, continuing from the state the last one reached."""
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(p.run(p.state))
    return p._replace(state=state), time.perf_counter() - t0


def measure_rounds(prepared: dict[str, Prepared], repeats: int) -> dict[str, list[float]]:
    """``repeats`` rounds, each timing one run of every baseline; the order rotates so that no
    baseline always runs first (or right after a slow one)."""
    names = list(prepared)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        k = r % len(names)
        for name in names[k:] + names[:k]:
            prepared[name], seconds = time_once(prepared[name])
            times[name].append(seconds)
    return times


def summarize(
    prepared: dict[str, Prepared], times: dict[str, list[float]], iterations: int
) -> dict:
    reference = "state" if "state" in times else next(iter(times))
    results = {}
    for name, p in prepared.items():
        seconds = statistics.median(times[name])
        ratios = [t / t_ref for t, t_ref in zip(times[name], times[reference], strict=True)]
        results[name] = {
            "steps_per_s": p.env_steps / seconds,
            "seconds_per_iteration": seconds / iterations,
            "seconds_per_run": times[name],
            "compile_and_first_run_s": p.compile_s,
            "env_steps_per_iteration": p.env_steps / iterations,
            "physics": p.physics,
            "cost_relative_to_state": statistics.median(ratios),
            "cost_relative_to_state_range": [min(ratios), max(ratios)],
        }
    return results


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

    prepared = {}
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
        prepared[baseline] = prepare(cfg, args.iterations)
        print(f"  compiled {baseline}", file=sys.stderr, flush=True)
    times = measure_rounds(prepared, args.repeats)
    results = summarize(prepared, times, args.iterations)

    device = jax.devices()[0]
    physics = next(iter(results.values()))["physics"]
    print(
        f"{args.algo} on {args.env}: {args.num_seeds} seed(s) x {args.num_inputs} inputs x "
        f"{args.rollouts_per_input} rollouts per iteration, device {device.device_kind}"
        + (f", physics {physics}" if physics else "")
    )
    print(
        f"  {'baseline':14} {'env steps/s':>12} {'ms/iteration':>13} {'cost vs state':>14}"
        f"  (median of {args.repeats} paired rounds [min, max])"
    )
    for name, r in results.items():
        lo, hi = r["cost_relative_to_state_range"]
        print(
            f"  {name:14} {r['steps_per_s']:12,.0f} {1e3 * r['seconds_per_iteration']:13.2f} "
            f"{r['cost_relative_to_state']:14.2f}  [{lo:.2f}, {hi:.2f}]"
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
