"""Environment steps per second: the JAX env, batched, against its plain-Python reference.

The JAX side runs whole episodes, ``jit(vmap(reset + lax.scan(policy + env.step)))`` over a
batch of input sequences sampled beforehand, with a hand-written policy from
``envs.heuristics`` choosing the actions. It is compiled and run once before timing; then
each of ``--repeats`` runs is timed to ``block_until_ready``. Steps counted:
``batch * episode_length``. The reference (``tests/reference/``) runs single episodes under the
same heuristic in Python for at least ``--reference-seconds``. The ratio is JAX steps/s over
reference steps/s. For deterministic policies the benchmark also checks that the JAX returns
match the reference's on the same input sequences (the ``max_return_rel_diff`` column).

Each batch larger than ``--chunk-size`` (64) is also run in chunks: ``lax.map`` over
``batch / chunk`` blocks of ``vmap`` over ``chunk`` envs, one compiled call for the whole
batch. On a CPU that keeps each step's arrays (``[chunk, ...]``, every one read and written by
a few dozen kernels a step) in the core's caches instead of streaming ``[batch, ...]`` arrays
through memory at every kernel. ``--against FILE`` times another implementation of the env
class too (say an older ``envs/load_balance.py``, from ``git show``), side by side on the same
inputs. The bytes of one env's state (input sequence not counted) come from the env's
``reset``.

    python benchmarks/env_throughput.py             # load_balance, earliest finish, 1..16384
    python benchmarks/env_throughput.py --env load_balance_2 --policy join_shortest_queue
    python benchmarks/env_throughput.py --quick --json        # small batches, few repeats
    python benchmarks/env_throughput.py --env abr --quick     # ABR, buffer-based, 490 chunks
    git show main:envs/load_balance.py > /tmp/lb_main.py      # before and after, one run
    python benchmarks/env_throughput.py --against /tmp/lb_main.py --max-batch 1024

Runs unchanged on whatever ``jax.devices()[0]`` is (CPU or GPU). Another env joins by adding
an ``EnvBench`` (its JAX policies and a reference runner) to ``BENCHES``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import inspect
import json
import math
import random
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

import envs
from benchmarks.timing import compile_then_time
from envs import _REGISTRY, heuristics

# (env, params, one input sequence as numpy arrays, policy name, seed) -> (return, steps)
ReferenceRunner = Callable[[Any, Any, Any, str, int], tuple[float, int]]


@dataclasses.dataclass(frozen=True)
class EnvBench:
    """What the benchmark needs of an env: its JAX policies and a reference runner."""

    # env name -> {name: policy}
    jax_policies: Callable[[str], dict[str, heuristics.HeuristicPolicy]]
    reference: ReferenceRunner
    default_policy: str
    random_policies: tuple[str, ...] = ("uniform_random",)  # no return cross-check for these
    length_param: str = "num_jobs"  # the env parameter that --episode-length overrides


def run_load_balance_reference(env, params, inputs, policy: str, seed: int) -> tuple[float, int]:
    from tests.reference import load_balance as ref

    rates = np.asarray(params.service_rates, np.float64).tolist()
    arrival = np.asarray(inputs.arrival_time, np.float64).tolist()
    size = np.asarray(inputs.job_size, np.float64).tolist()
    if policy == "uniform_random":
        rng = random.Random(seed)
        pick = lambda sim: rng.randrange(sim.num_servers)
    else:
        pick = ref.HEURISTICS[policy]
    rewards, _, _ = ref.rollout(rates, arrival, size, pick)
    return math.fsum(rewards), len(rewards)


def abr_uniform_random(key, obs, state, params) -> jax.Array:
    return jax.random.randint(key, (), 0, params.num_bitrates, dtype=jnp.int32)


def abr_policies(name: str) -> dict[str, heuristics.HeuristicPolicy]:
    return {**heuristics.for_env(name), "uniform_random": abr_uniform_random}


def run_abr_reference(env, params, inputs, policy: str, seed: int) -> tuple[float, int]:
    from tests.reference import abr as ref

    n = int(inputs.length)
    model = (
        "chunk_duration_s",
        "buffer_cap_s",
        "drain_quantum_s",
        "link_rtt_s",
        "packet_payload_portion",
        "rebuffer_penalty",
        "smoothness_penalty",
    )
    sim = ref.ReferenceABR(
        np.asarray(inputs.time_s, np.float64)[:n].tolist(),
        np.asarray(inputs.bandwidth_mbps, np.float64)[:n].tolist(),
        float(inputs.start_s),
        np.asarray(params.chunk_bytes, np.float64).tolist(),
        np.asarray(params.bitrates_kbps, np.float64).tolist(),
        **{name: float(getattr(params, name)) for name in model},
    )
    if policy == "uniform_random":
        rng = random.Random(seed)
        pick = lambda sim: rng.randrange(len(sim.bitrates_mbps))
    elif policy in ("robust_mpc", "fast_mpc", "oracle_mpc"):  # these also return plan values
        pick = lambda sim: getattr(ref, policy)(sim)[0]
    else:
        pick = ref.HEURISTICS[policy]
    rewards = []
    while not sim.done:
        rewards.append(sim.step(pick(sim))["reward"])
    return math.fsum(rewards), len(rewards)


BENCHES: dict[str, EnvBench] = {
    "load_balance": EnvBench(heuristics.for_env, run_load_balance_reference, "earliest_finish"),
    "load_balance_2": EnvBench(heuristics.for_env, run_load_balance_reference, "earliest_finish"),
    # robust_mpc works too (--policy robust_mpc; fast_mpc, bola and oracle_mpc likewise), but
    # its reference enumerates the 6**5 plans of every chunk in Python: ~15 ms a chunk, ~8 s a
    # 490-chunk episode (the oracle's replays them: ~1 s a chunk).
    "abr": EnvBench(abr_policies, run_abr_reference, "buffer_based", length_param="num_chunks"),
}

DEFAULT_BATCH_SIZES = tuple(4**i for i in range(8))  # 1, 4, ..., 16384
QUICK_BATCH_SIZES = (1, 4, 16, 64, 256)


def sample_batch(env, params, key: jax.Array, batch: int):
    """Input sequences ``fold_in(key, i)`` for i < batch: element i is the same at any batch."""
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.arange(batch))
    return jax.block_until_ready(jax.vmap(env.sample_inputs, in_axes=(0, None))(keys, params))


def make_rollout(env, params, policy: heuristics.HeuristicPolicy, chunk: int = 0) -> Callable:
    """``jit(vmap(episode))``: ``(keys[B], inputs[B]) -> returns[B]``; with ``chunk``, the
    batch runs as ``lax.map`` over blocks of ``vmap`` over ``chunk`` envs (``B % chunk == 0``).
    """
    length = env.episode_length(params)

    def episode(key, inputs):
        key, reset_key = jax.random.split(key)
        obs, state = env.reset(reset_key, params, inputs)

        def body(carry, step_key):
            obs, state, ret = carry
            policy_key, env_key = jax.random.split(step_key)
            action = policy(policy_key, obs, state, params)
            obs, state, reward, _, _ = env.step(env_key, state, action, params)
            return (obs, state, ret + reward), None

        init = (obs, state, jnp.zeros((), jnp.float32))
        (_, _, ret), _ = jax.lax.scan(body, init, jax.random.split(key, length))
        return ret

    if not chunk:
        return jax.jit(jax.vmap(episode))

    def in_chunks(keys, inputs):
        blocks = lambda x: x.reshape(x.shape[0] // chunk, chunk, *x.shape[1:])
        returns = jax.lax.map(
            lambda block: jax.vmap(episode)(*block), (blocks(keys), jax.tree.map(blocks, inputs))
        )
        return returns.reshape(-1)

    return jax.jit(in_chunks)


def state_bytes(env, params) -> int:
    """Bytes of one env's state from ``reset``, its ``inputs`` (read only) not counted."""
    inputs = jax.eval_shape(env.sample_inputs, jax.random.key(0), params)
    _, state = jax.eval_shape(env.reset, jax.random.key(0), params, inputs)
    total = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    held = getattr(state, "inputs", None)
    return total - sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(held))


def load_against(path: str, env_name: str, overrides: dict):
    """The env of ``env_name``'s registered class, from the module in file ``path``, with the
    overrides its ``make_params`` takes (an older version may not know newer ones)."""
    module, cls, defaults = _REGISTRY[env_name]
    spec = importlib.util.spec_from_file_location(f"against_{module.replace('.', '_')}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    env_cls = getattr(mod, cls)
    known = inspect.signature(env_cls.make_params).parameters
    return env_cls(**{k: v for k, v in {**defaults, **overrides}.items() if k in known})


def bench_reference(bench: EnvBench, env, params, policy: str, seconds: float, seed: int):
    """Episodes of the reference until ``seconds`` have passed: (steps/s, {episode: return})."""
    key = jax.random.key(seed)
    returns: dict[int, float] = {}
    steps, elapsed, i = 0, 0.0, 0
    while elapsed < seconds or i == 0:
        inputs = jax.device_get(env.sample_inputs(jax.random.fold_in(key, i), params))
        t0 = time.perf_counter()
        ret, n = bench.reference(env, params, inputs, policy, seed + i)
        elapsed += time.perf_counter() - t0
        returns[i] = ret
        steps += n
        i += 1
    return steps / elapsed, returns


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="load_balance", choices=sorted(BENCHES))
    p.add_argument("--policy", default=None, help="a heuristic of envs.heuristics for the env")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=None)
    p.add_argument("--max-batch", type=int, default=None, help="drop larger batch sizes")
    p.add_argument(
        "--episode-length",
        "--num-jobs",
        "--num-chunks",
        dest="episode_length",
        type=int,
        default=None,
        help="episode length override (load_balance: num_jobs, abr: num_chunks)",
    )
    p.add_argument(
        "--env-kwargs",
        type=json.loads,
        default={},
        help="more env overrides, JSON: '{\"window\": 64}'",
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=64,
        help="also run each larger batch as lax.map over vmaps of this many envs (0: never)",
    )
    p.add_argument(
        "--abr-window",
        type=int,
        default=None,
        help="abr: samples the trace clock reads from its cursor before it searches "
        "(envs.abr.clock.WINDOW; 0: the binary searches alone)",
    )
    p.add_argument("--against", default=None, help="another module file of the env's class")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per batch size")
    p.add_argument("--max-seconds", type=float, default=20.0, help="timed runs stop after this")
    p.add_argument("--reference-seconds", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="small batches, few repeats")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = p.parse_args(argv)

    if args.abr_window is not None:
        if args.env != "abr":
            p.error(f"--abr-window is for --env abr, not --env {args.env}")
        if args.abr_window < 0:
            p.error(f"--abr-window is a count of samples, >= 0; got {args.abr_window}")
        from envs.abr import clock

        clock.WINDOW = args.abr_window  # read when the rollouts are traced, below
    bench = BENCHES[args.env]
    overrides = {} if args.episode_length is None else {bench.length_param: args.episode_length}
    overrides |= args.env_kwargs
    env = envs.make(args.env, **overrides)
    params = env.default_params
    policies = bench.jax_policies(args.env)
    policy = args.policy or bench.default_policy
    if policy not in policies:
        p.error(f"--policy {policy!r} unknown for {args.env}; choose from {sorted(policies)}")
    batch_sizes = args.batch_sizes or (QUICK_BATCH_SIZES if args.quick else DEFAULT_BATCH_SIZES)
    if args.max_batch is not None:
        batch_sizes = [b for b in batch_sizes if b <= args.max_batch]
    repeats = min(args.repeats, 3) if args.quick else args.repeats
    ref_seconds = min(args.reference_seconds, 0.5) if args.quick else args.reference_seconds
    length = env.episode_length(params)
    device = str(jax.devices()[0])

    ref_steps_per_s, ref_returns = bench_reference(
        bench, env, params, policy, ref_seconds, args.seed
    )
    sides = {"": env}  # column prefix -> env
    if args.against:
        sides["against "] = load_against(args.against, args.env, overrides)
    check = policy not in bench.random_policies

    print(f"env {args.env}, policy {policy}, {length} steps per episode, device {device}")
    for prefix, side in sides.items():
        name = "this env" if not prefix else f"--against {args.against}"
        print(f"state of one env ({name}): {state_bytes(side, side.default_params):,} bytes")
    print(f"reference (plain Python, float64): {ref_steps_per_s:,.0f} steps/s")
    head = ("run", "batch", "steps/s", "best steps/s", "x reference", "s/run", "compile s")
    print("{:>22} {:>7} {:>14} {:>14} {:>12} {:>9} {:>10} {:>9}".format(*head, "ret diff"))
    results: dict[str, dict] = {}
    for batch in batch_sizes:
        inputs = sample_batch(env, params, jax.random.key(args.seed), batch)
        keys = jax.random.split(jax.random.key(args.seed + 1), batch)
        chunked = args.chunk_size and batch > args.chunk_size and batch % args.chunk_size == 0
        row: dict[str, dict] = {}
        for prefix, side in sides.items():
            for chunk in (0, args.chunk_size) if chunked else (0,):
                rollout = make_rollout(side, side.default_params, policies[policy], chunk)
                run = f"{prefix}{f'chunks of {chunk}' if chunk else 'vmap'}"
                try:
                    timing = compile_then_time(
                        rollout, keys, inputs, repeats=repeats, max_seconds=args.max_seconds
                    )
                except jax.errors.JaxRuntimeError as e:
                    if "RESOURCE_EXHAUSTED" not in str(e):
                        raise
                    # a batch too large for the device's memory: say so, go on (chunks may fit)
                    row[run] = {"out_of_memory": True}
                    print(f"{run:>22} {batch:>7} {'out of memory':>14}", flush=True)
                    continue
                returns = np.asarray(timing.first, np.float64)
                steps, median = batch * length, statistics.median(timing.times)
                # Same inputs as the reference's episodes (fold_in(key(seed), i)): same returns.
                diffs = [
                    abs(returns[i] - r) / max(abs(r), 1e-12)
                    for i, r in ref_returns.items()
                    if i < batch
                ]
                r = {
                    "steps_per_s": steps / median,
                    "best_steps_per_s": steps / min(timing.times),
                    "ratio": steps / median / ref_steps_per_s,
                    "median_s": median,
                    "repeats": len(timing.times),
                    "compile_s": timing.compile_s,
                    "max_return_rel_diff": max(diffs) if check and diffs else None,
                }
                row[run] = r
                diff = r["max_return_rel_diff"]
                print(
                    f"{run:>22} {batch:>7} {r['steps_per_s']:>14,.0f} "
                    f"{r['best_steps_per_s']:>14,.0f} {r['ratio']:>12,.1f} {median:>9.4f} "
                    f"{r['compile_s']:>10.2f} {'-' if diff is None else f'{diff:.1e}':>9}",
                    flush=True,
                )
        # the plain vmap of this env keeps the keys of earlier versions of this output
        results[str(batch)] = {**row["vmap"], "runs": row}  # out_of_memory where it was
    out = {
        "env": args.env,
        "policy": policy,
        "episode_length": length,
        "device": device,
        "env_overrides": overrides,
        "state_bytes": {
            (prefix.strip() or "this"): state_bytes(side, side.default_params)
            for prefix, side in sides.items()
        },
        "reference_steps_per_s": ref_steps_per_s,
        "reference_episodes": len(ref_returns),
        "jax": results,
    }
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
