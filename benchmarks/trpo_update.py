"""Seconds per TRPO update, over every step slot or over the valid steps alone, side by side.

Early in a walker's training most of a batch is padding: 32 rollouts of 1,000 step slots, of
which a walker that falls after 20-100 steps fills a few percent. This times
``TRPO.update`` alone (the policy step: gradient, conjugate gradient, line search) on a batch
shaped like the walker preset's (``--rollouts`` x ``--steps`` slots, 17 observations, 6
actions, the 128-64 policy), with every rollout valid for its first ``fraction x steps``
steps, once with ``trpo_chunk_steps=None`` (one pass over every slot) and once per
``--chunk-steps``, in one process. Each cell is compiled afresh; the last row gives each
setting's compile time (its first call less one timed call, the median over the fractions).

    python benchmarks/trpo_update.py
    python benchmarks/trpo_update.py --fractions 0.05 1 --chunk-steps 2048 8192 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import statistics

import jax
import jax.numpy as jnp

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from benchmarks.timing import compile_then_time
from idb_jax import from_preset
from idb_jax.algos import PolicyBatch
from idb_jax.algos.trpo import TRPO
from idb_jax.networks import DiagonalGaussian, GaussianPolicy


def batch_for(params, net, dist, rollouts: int, steps: int, fraction: float) -> PolicyBatch:
    keys = jax.random.split(jax.random.key(0), 3)
    obs = jax.random.normal(keys[0], (rollouts, steps, 17))
    action = jax.random.normal(keys[1], (rollouts, steps, 6))
    mask = (jnp.arange(steps) < max(1, round(fraction * steps))).astype(jnp.float32)
    mask = jnp.broadcast_to(mask, (rollouts, steps))
    log_prob = dist.log_prob(net.apply(params, obs), action)
    return PolicyBatch(obs, action, log_prob, jax.random.normal(keys[2], mask.shape) * mask, mask)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rollouts", type=int, default=32)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--fractions", type=float, nargs="+", default=[0.02, 0.1, 0.5, 1.0])
    p.add_argument("--chunk-steps", type=int, nargs="+", default=[1024])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    cfg = from_preset("walker2d_wind", algo="trpo")
    net, dist = GaussianPolicy(tuple(cfg.hidden_sizes), 6), DiagonalGaussian()
    params = net.init(jax.random.key(1), jnp.zeros(17))
    variants = [None, *args.chunk_steps]
    out = {"rollouts": args.rollouts, "steps": args.steps, "seconds": {}, "compile_s": {}}
    compile_s: dict[str, list[float]] = {str(c): [] for c in variants}
    print(f"TRPO update, {args.rollouts} x {args.steps} step slots, median of {args.repeats}:")
    print(f"  {'valid':>6}" + "".join(f"  {f'chunks {c}':>14}" for c in variants))
    for fraction in args.fractions:
        batch = batch_for(params, net, dist, args.rollouts, args.steps, fraction)
        row = {}
        for chunk in variants:
            trpo = TRPO(net, dist, cfg.replace(trpo_chunk_steps=chunk))
            update = jax.jit(trpo.update)
            timing = compile_then_time(update, params, None, batch, 0, repeats=args.repeats)
            row[str(chunk)] = timing.median
            compile_s[str(chunk)].append(timing.compile_s - timing.median)
        out["seconds"][str(fraction)] = row
        cells = "".join(f"  {row[str(c)]:12.3f} s" for c in variants)
        print(f"  {fraction:6.0%}{cells}", flush=True)
    out["compile_s"] = {c: statistics.median(t) for c, t in compile_s.items()}
    print(f"  {'compile':>6}" + "".join(f"  {out['compile_s'][str(c)]:12.3f} s" for c in variants))
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
