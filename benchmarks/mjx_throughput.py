"""Training env-steps per second of our PPO on ``walker2d_wind`` next to Brax's own PPO on
Brax's standard ``walker2d`` (MJX backend): same number of parallel envs, same run, same device.

Ours: ``TrainConfig(algo="ppo", env="walker2d_wind")`` with ``--baselines`` (default ``state``
and ``meta``), ``num_inputs x rollouts_per_input = --num-envs`` rollouts of whole episodes per
iteration (``--episode-length`` decisions, 1000 by default), trained by ``idb_jax.train``; its
``progress_fn`` fires after every chunk of ``--iterations-per-chunk`` iterations, and the rate is
taken between the first call (whose chunk includes the compile) and the last. Brax: ``brax.
training.agents.ppo.train`` with ``num_envs = --num-envs``, ``run_evals=False`` (no evaluation
rollouts in the timed loop), timed the same way from its ``progress_fn``.

Two counts of our steps. *Valid*: the steps before each episode ended, the training data
(``env_steps`` of our metrics); Brax auto-resets, so every step it simulates is valid, and
valid steps are what the two sides are compared on. *Simulated* (``--early-exit off`` only):
every step of the n x k x T rollouts, as the hardware runs them when a walker that falls keeps
being stepped, masked out, until the episode's T steps are done. By default (``auto``) the
walker's rollouts stop once every episode of the batch has ended (``TrainConfig.early_exit``),
so the simulated count is not n x k x T and is not reported. With ``--no-termination`` both
sides never end an episode early (ours: healthy ranges wide open; Brax:
``terminate_when_unhealthy=False``), and the two counts agree.

Like with like: our PPO does ``--ppo-epochs`` passes over each batch in ``--ppo-minibatches``
minibatches (defaults 8 and 32, as Brax's ``num_updates_per_batch`` and ``num_minibatches``);
both sides use 128-64 policy and value networks (``--brax-networks brax``: Brax's defaults,
(32,)*4 and (256,)*5). Our chunks also test the policy on ``--num-test-inputs`` (default 1)
inputs, inside the timed interval; ``--measure-eval`` times that evaluation alone and reports
the rate without it too.

JAX >= 0.10 dropped ``jax.device_put_replicated`` (and ``device_put_sharded``), which Brax
0.14.2's trainers call; ``patch_jax_for_brax`` defines stand-ins before Brax is imported.

    python benchmarks/mjx_throughput.py --quick                # CPU, tiny sizes
    python benchmarks/mjx_throughput.py --baselines meta --json
    python benchmarks/mjx_throughput.py --no-termination --json
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from benchmarks.timing import compile_then_time
from idb_jax import TrainConfig, Trainer, train
from idb_jax.config import BASELINES

# Brax's trainers pmap over an axis of this name; the stand-ins shard over a mesh axis of the
# same name, so that the arrays they make carry the sharding the pmapped training epoch returns
# and its second call does not recompile.
BRAX_PMAP_AXIS = "i"
WIDE_OPEN = (-1e6, 1e6)


# --- JAX APIs that Brax 0.14.2 needs ---------------------------------------------------------
def _has(module: Any, name: str) -> bool:
    try:
        getattr(module, name)
    except AttributeError:  # removed, or a deprecation stub that raises on access
        return False
    return True


def _stacked_sharding(devices: list) -> jax.sharding.NamedSharding:
    mesh = jax.sharding.Mesh(np.array(devices), (BRAX_PMAP_AXIS,))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(BRAX_PMAP_AXIS))


def device_put_replicated(value: Any, devices: Any) -> Any:
    """Each leaf of ``value`` stacked ``len(devices)`` times along a new leading axis, slice i
    on ``devices[i]`` (the removed ``jax.device_put_replicated``)."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs a non-empty sequence of devices")
    sharding = _stacked_sharding(devices)

    def put(x):
        x = jnp.asarray(x)
        return jax.device_put(jnp.broadcast_to(x[None], (len(devices), *x.shape)), sharding)

    return jax.tree_util.tree_map(put, value)


def device_put_sharded(shards: Any, devices: Any) -> Any:
    """``shards[i]`` (pytrees of one structure) stacked along a new leading axis, slice i on
    ``devices[i]`` (the removed ``jax.device_put_sharded``)."""
    devices, shards = list(devices), list(shards)
    if len(shards) != len(devices) or not devices:
        raise ValueError(f"device_put_sharded: {len(shards)} shards for {len(devices)} devices")
    sharding = _stacked_sharding(devices)
    stack = lambda *xs: jax.device_put(jnp.stack([jnp.asarray(x) for x in xs]), sharding)
    return jax.tree_util.tree_map(stack, *shards)


def patch_jax_for_brax() -> list[str]:
    """Define on the ``jax`` module what Brax 0.14.2 calls and this JAX lacks; the names set.

    Brax's PPO path calls ``jax.device_put_replicated`` (``ppo/train.py`` and
    ``training/pmap.py``); its other JAX calls (``jax.tree_util.*``, ``jax.pmap``,
    ``jax.device_get``, ``jax.local_devices``...) exist in JAX 0.10 and 0.11. The old
    top-level tree functions are covered too, in case a Brax module still uses them.
    """
    patched = []
    stand_ins = {
        "device_put_replicated": device_put_replicated,
        "device_put_sharded": device_put_sharded,
        "tree_map": jax.tree_util.tree_map,
        "tree_leaves": jax.tree_util.tree_leaves,
        "tree_flatten": jax.tree_util.tree_flatten,
        "tree_unflatten": jax.tree_util.tree_unflatten,
        "tree_structure": jax.tree_util.tree_structure,
        "tree_reduce": jax.tree_util.tree_reduce,
    }
    for name, fn in stand_ins.items():
        if not _has(jax, name):
            setattr(jax, name, fn)
            patched.append(name)
    return patched


# --- timing from progress callbacks ----------------------------------------------------------
def rate_after_first(calls: list[dict], key: str = "steps") -> dict:
    """Steps per second between the first progress call and the last (the first interval, which
    holds the compile, is left out), and the rate of every later interval on its own."""
    if len(calls) < 2:
        return {"steps_per_s": math.nan, "interval_steps_per_s": [], "timed_s": 0.0}
    rates = [
        (b[key] - a[key]) / max(b["time"] - a["time"], 1e-12)
        for a, b in zip(calls[:-1], calls[1:], strict=True)
    ]
    seconds = calls[-1]["time"] - calls[0]["time"]
    return {
        "steps_per_s": (calls[-1][key] - calls[0][key]) / max(seconds, 1e-12),
        "interval_steps_per_s": rates,
        "timed_s": seconds,
    }


def _steady(rates: list[float]) -> bool:
    """Whether the timed intervals agree within 1.5x (a recompile would show as a slow one)."""
    return len(rates) < 2 or max(rates) <= 1.5 * min(rates)


# --- ours ------------------------------------------------------------------------------------
def ours_config(baseline: str, args) -> TrainConfig:
    k = args.rollouts_per_input
    env_kwargs: dict[str, Any] = {"episode_length": args.episode_length}
    if args.no_termination:
        env_kwargs.update(healthy_z_range=WIDE_OPEN, healthy_angle_range=WIDE_OPEN)
    return TrainConfig(
        env="walker2d_wind",
        env_kwargs=env_kwargs,
        algo="ppo",
        baseline=baseline,
        num_inputs=args.num_envs // k,
        rollouts_per_input=k,
        num_iterations=args.chunks * args.iterations_per_chunk,
        eval_every=args.iterations_per_chunk,
        num_test_inputs=args.num_test_inputs,
        hidden_sizes=tuple(args.hidden),
        gamma=0.99,
        learning_rate=3e-4,
        entropy_start=0.0,
        entropy_end=0.0,
        normalize_advantages=True,
        ppo_epochs=args.ppo_epochs,
        ppo_minibatches=args.ppo_minibatches,
        unroll=args.unroll,
        early_exit={"auto": None, "on": True, "off": False}[args.early_exit],
    )


def run_ours(baseline: str, args) -> dict:
    cfg = ours_config(baseline, args)
    trainer = Trainer(cfg)
    calls: list[dict] = []

    def progress(iteration: int, info: dict) -> None:
        calls.append(
            {
                "time": time.perf_counter(),
                "iteration": int(iteration),
                "simulated": float(iteration * trainer.steps_per_iteration),
                "valid": float(info["env_steps"]),
            }
        )
        print(
            f"  ours/{baseline}: iteration {iteration}, {info['env_steps']:,.0f} valid steps",
            file=sys.stderr,
            flush=True,
        )

    t0 = time.perf_counter()
    result = train(cfg, progress, trainer)
    total_s = time.perf_counter() - t0
    simulated = rate_after_first(calls, "simulated")
    valid = rate_after_first(calls, "valid")
    if trainer.early_exit:  # not n x k x T: the while loop stops when the batch is done
        simulated = dict(simulated, steps_per_s=math.nan)
        simulated["interval_steps_per_s"] = [math.nan for _ in simulated["interval_steps_per_s"]]
    out = {
        "config": {
            "num_inputs": cfg.num_inputs,
            "rollouts_per_input": cfg.rollouts_per_input,
            "episode_length": trainer.spec.episode_length,
            "ppo_epochs": cfg.ppo_epochs,
            "ppo_minibatches": cfg.ppo_minibatches,
            "hidden_sizes": list(cfg.hidden_sizes),
            "iterations_per_chunk": cfg.eval_every,
            "num_test_inputs": cfg.num_test_inputs,
            "early_exit": trainer.early_exit,
        },
        "simulated_steps_per_s": simulated["steps_per_s"],
        "valid_steps_per_s": valid["steps_per_s"],
        "interval_simulated_steps_per_s": simulated["interval_steps_per_s"],
        "valid_fraction": (valid["steps_per_s"] / simulated["steps_per_s"])
        if simulated["steps_per_s"] > 0
        else math.nan,
        "timed_s": simulated["timed_s"],
        "compile_and_first_chunk_s": calls[0]["time"] - t0 if calls else math.nan,
        "total_s": total_s,
        "traces": trainer.traces,
        "steady": _steady(valid["interval_steps_per_s"]),
    }
    if args.measure_eval and len(calls) >= 2:
        test_returns = jax.jit(jax.vmap(trainer.test_returns, in_axes=(0, None)))
        test_inputs = trainer.test_inputs()
        eval_s = compile_then_time(test_returns, result.state, test_inputs, repeats=1).best
        timed_chunks = len(calls) - 1
        train_s = max(simulated["timed_s"] - timed_chunks * eval_s, 1e-12)
        steps = calls[-1]["simulated"] - calls[0]["simulated"]
        out["eval_s_per_chunk"] = eval_s
        out["simulated_steps_per_s_excluding_eval"] = steps / train_s
        out["valid_steps_per_s_excluding_eval"] = (calls[-1]["valid"] - calls[0]["valid"]) / train_s
    return out


# --- Brax ------------------------------------------------------------------------------------
def brax_steps_per_training_step(args) -> int:
    return args.brax_batch_size * args.brax_num_minibatches * args.brax_unroll_length


def run_brax(args) -> dict:
    patched = patch_jax_for_brax()
    from brax import envs as brax_envs
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    if (args.brax_batch_size * args.brax_num_minibatches) % args.num_envs:
        raise ValueError(
            "Brax PPO needs brax_batch_size * brax_num_minibatches to be a multiple of num_envs, "
            f"got {args.brax_batch_size} * {args.brax_num_minibatches} and {args.num_envs}"
        )
    env = brax_envs.get_environment(
        "walker2d", backend="mjx", terminate_when_unhealthy=not args.no_termination
    )
    hidden = tuple(args.hidden)
    if args.brax_networks == "match":
        network_factory = functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=hidden,
            value_hidden_layer_sizes=hidden,
        )
    else:
        network_factory = ppo_networks.make_ppo_networks
    per_step = brax_steps_per_training_step(args)
    calls: list[dict] = []

    def progress(step: int, metrics: dict) -> None:
        calls.append(
            {
                "time": time.perf_counter(),
                "steps": float(step),
                "sps": float(metrics.get("training/sps", math.nan)),
            }
        )
        print(f"  brax: {int(step):,} env steps", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    ppo.train(
        environment=env,
        num_timesteps=args.brax_calls * args.brax_training_steps_per_call * per_step,
        num_evals=args.brax_calls + 1,  # num_evals - 1 progress calls, each after training
        run_evals=False,
        num_envs=args.num_envs,
        episode_length=args.episode_length,
        unroll_length=args.brax_unroll_length,
        batch_size=args.brax_batch_size,
        num_minibatches=args.brax_num_minibatches,
        num_updates_per_batch=args.brax_updates_per_batch,
        normalize_observations=True,
        discounting=0.99,
        learning_rate=3e-4,
        entropy_cost=1e-3,
        network_factory=network_factory,
        seed=0,
        progress_fn=progress,
    )
    total_s = time.perf_counter() - t0
    rate = rate_after_first(calls, "steps")
    return {
        "config": {
            "num_envs": args.num_envs,
            "episode_length": args.episode_length,
            "unroll_length": args.brax_unroll_length,
            "batch_size": args.brax_batch_size,
            "num_minibatches": args.brax_num_minibatches,
            "num_updates_per_batch": args.brax_updates_per_batch,
            "env_steps_per_training_step": per_step,
            "training_steps_per_progress_call": args.brax_training_steps_per_call,
            "networks": args.brax_networks,
        },
        "steps_per_s": rate["steps_per_s"],
        "interval_steps_per_s": rate["interval_steps_per_s"],
        # Brax's own figure: env steps over the time of the pmapped epoch call alone
        "training_sps_reported": [c["sps"] for c in calls[1:]],
        "timed_s": rate["timed_s"],
        "compile_and_first_call_s": calls[0]["time"] - t0 if calls else math.nan,
        "total_s": total_s,
        "steady": _steady(rate["interval_steps_per_s"]),
        "jax_patched": patched,
    }


# --- the run ---------------------------------------------------------------------------------
# --quick: sizes that run on a CPU in minutes (the compiles dominate); each replaces its
# option's default only, so options given on the command line still count.
QUICK = {
    "num_envs": 8,
    "episode_length": 40,
    "ppo_epochs": 2,
    "ppo_minibatches": 2,
    "brax_unroll_length": 5,
    "brax_batch_size": 8,
    "brax_num_minibatches": 2,
    "brax_updates_per_batch": 2,
    "brax_training_steps_per_call": 1,
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--baselines", nargs="+", default=["state", "meta"], choices=BASELINES)
    parser.add_argument("--num-envs", type=int, default=2048, help="parallel envs, both sides")
    parser.add_argument("--rollouts-per-input", type=int, default=4, help="ours: k")
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--no-termination", action="store_true", help="no early episode ends")
    parser.add_argument("--chunks", type=int, default=3, help="ours: progress calls (>= 2)")
    parser.add_argument("--iterations-per-chunk", type=int, default=1)
    parser.add_argument("--num-test-inputs", type=int, default=1, help="ours: tested per chunk")
    parser.add_argument("--measure-eval", action="store_true", help="time our test alone")
    parser.add_argument("--ppo-epochs", type=int, default=8)
    parser.add_argument("--ppo-minibatches", type=int, default=32)
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 64])
    parser.add_argument("--unroll", type=int, default=1, help="ours: lax.scan unroll")
    parser.add_argument("--early-exit", choices=("auto", "on", "off"), default="auto",
                        help="ours: stop rollouts once all episodes ended")  # fmt: skip
    parser.add_argument("--brax-unroll-length", type=int, default=20)
    parser.add_argument("--brax-batch-size", type=int, default=512)
    parser.add_argument("--brax-num-minibatches", type=int, default=32)
    parser.add_argument("--brax-updates-per-batch", type=int, default=8)
    parser.add_argument("--brax-calls", type=int, default=3, help="progress calls (>= 2)")
    parser.add_argument("--brax-training-steps-per-call", type=int, default=4)
    parser.add_argument("--brax-networks", choices=("match", "brax"), default="match")
    parser.add_argument("--skip-brax", action="store_true")
    parser.add_argument("--skip-ours", action="store_true")
    parser.add_argument("--quick", action="store_true", help="tiny sizes for a CPU")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    parser.add_argument("--out", type=Path, default=None,
                        help="also write the JSON here, after each measured side")  # fmt: skip
    args = parser.parse_args(argv)
    if args.quick:
        for name, value in QUICK.items():
            if getattr(args, name) == parser.get_default(name):
                setattr(args, name, value)
    if args.num_envs % args.rollouts_per_input:
        parser.error("--num-envs must be a multiple of --rollouts-per-input")
    if args.chunks < 2 or args.brax_calls < 2:
        parser.error("--chunks and --brax-calls must be >= 2 (the first interval is compile)")
    return args


def _fmt(x: float | None, spec: str = "14,.0f") -> str:
    width = int(spec.split(",")[0].split(".")[0])
    return f"{'-':>{width}}" if x is None or not math.isfinite(x) else format(x, spec)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    device = jax.devices()[0]
    out: dict[str, Any] = {
        "device": device.device_kind,
        "platform": device.platform,
        "jax": jax.__version__,
        "num_envs": args.num_envs,
        "episode_length": args.episode_length,
        "early_termination": not args.no_termination,
        "ours": {},
        "brax": None,
        "ratio": {},
        "args": vars(args),
    }

    def save() -> None:
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(out, default=str) + "\n")

    if not args.skip_ours:
        for baseline in args.baselines:
            out["ours"][baseline] = run_ours(baseline, args)
            save()
    if not args.skip_brax:
        try:
            out["brax"] = run_brax(args)
        except Exception as error:  # a missing wheel or an API break: still report ours
            traceback.print_exc()
            out["brax"] = {"error": f"{type(error).__name__}: {error}"}
    brax_rate = (out["brax"] or {}).get("steps_per_s")
    for name, r in out["ours"].items():
        if brax_rate:
            out["ratio"][name] = {
                "simulated": r["simulated_steps_per_s"] / brax_rate,
                "valid": r["valid_steps_per_s"] / brax_rate,
            }
    if "meta" in out["ratio"]:
        out["target"] = {
            "meta_over_brax_at_least": 0.8,
            "met_valid": out["ratio"]["meta"]["valid"] >= 0.8,
        }

    termination = "no early termination" if args.no_termination else "early termination on"
    print(
        f"PPO training throughput on {device.device_kind}: {args.num_envs} parallel envs, "
        f"episodes of {args.episode_length} steps, {termination}"
    )
    print(f"  {'':22} {'simulated/s':>14} {'valid/s':>14} {'x Brax (sim)':>13} {'(valid)':>8}")
    for name, r in out["ours"].items():
        ratio = out["ratio"].get(name, {})
        print(
            f"  {'ours ppo+' + name:22} {_fmt(r['simulated_steps_per_s'])} "
            f"{_fmt(r['valid_steps_per_s'])} {_fmt(ratio.get('simulated'), '13.2f')} "
            f"{_fmt(ratio.get('valid'), '8.2f')}"
        )
    if out["brax"] is not None:
        if "error" in out["brax"]:
            print(f"  brax ppo: failed: {out['brax']['error']}")
        else:
            print(f"  {'brax ppo (walker2d)':22} {_fmt(brax_rate)} {_fmt(brax_rate)}")
    for name, r in [*out["ours"].items(), ("brax", out["brax"] or {})]:
        if r and "steady" in r and not r["steady"]:
            print(f"  warning: {name}'s timed intervals differ by more than 1.5x (a recompile?)")
    save()
    if args.json:
        print(json.dumps(out, default=str))
    return out


if __name__ == "__main__":
    main()
