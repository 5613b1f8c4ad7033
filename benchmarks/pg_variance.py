"""Variance of the policy-gradient estimate under each baseline, on common random numbers.

Figure 2b (left) of the paper, and Theorem 2's measure: the trace of the covariance of the
estimate ``g = grad_theta mean_t[log pi(a_t | s_t) (G_t - b_t)]`` of one batch of n input
sequences x k rollouts.

Every baseline sees the same data. One policy (same seed, same initialization) collects one
stream of batches; every baseline is fitted on that stream, each with its own update rule
(Adam for state, lstm and multi, the MAML meta update for meta; group and none need none).
At each checkpoint the same ``--batches`` measured batches (same inputs, same rollouts, same
policy) go through every baseline, so baseline X's estimate ``g_b^X`` of batch ``b`` differs
from the state baseline's ``g_b^state`` only by the baseline. The inputs of both streams are
drawn from the N = ``num_value_networks`` sequences fixed before training, since ``multi``
has a value network only for those (``--inputs fresh`` draws new ones and leaves ``multi``
out).

Three statistics per baseline and checkpoint:

* the trace of the covariance, ``mean_b ||g_b - mean g||^2`` (times B / (B - 1));
* the trimmed trace: the same mean without the top 1 % of batches by that baseline's own
  squared deviation ``||g_b - mean g||^2`` (``mean g`` stays the mean of all B batches).
  With B batches (every seed's pooled) it drops ``ceil(B / 100)`` of them, so at least one,
  when ``B >= 20``, and none below that (``trim_count``); with the ratio state/X of the
  trimmed traces and its bootstrap 95 % interval;
* the median over batches of the per-batch ratio ``||g_b^state - mean g^state||^2 /
  ||g_b^X - mean g^X||^2`` (how many times smaller the deviation of X's estimate is on the
  same batch), with a bootstrap 95 % interval over batches. Pareto(1.5) job sizes have
  infinite variance, so the trace is dominated by a few batches; the median is not.

With k >= 2 rollouts per input (and n >= 2 inputs) the script also splits, per baseline, the
variance of one rollout's gradient ``g_ij`` (input i, rollout j; scaled so that the batch's
estimate is their mean) into two parts (``decompose``): ``between``, the trace of
``Var_z E[g | z]``, the spread of the per-input mean gradient from one input to the next,
which no baseline removes (an unbiased baseline leaves ``E[g | z]`` as it is; it is there even
with a perfect one), and ``within``, ``E_z tr Var(g | z)``, what the policy's own actions add
and the baseline does not explain. Per batch, ``within`` is the mean over the n inputs of the
k rollouts' sample variance (divided by k - 1) and ``between`` the sample variance of the n
per-input means (divided by n - 1) minus ``within / k``; the table prints their means over
batches with bootstrap intervals and ``between_share``, the part of a batch's variance
``(between + within / k) / n`` that is between inputs. The estimates are unbiased when the k
rollouts of an input are independent given the input: true for ``none``, ``state``,
``multi``, ``lstm`` and ``future``, not for ``group``, ``group_residual``, ``meta`` and
``meta_head``, whose baseline for one rollout reads the other rollouts of its input. For
those, a covariance c between two rollouts' gradients of one input moves c from ``within``
into ``between`` (``within`` estimates ``sigma^2 - c``, ``between`` the true part plus c).

With ``--train`` the policy also learns (the trainer's update with the ``--driver``
baseline, default ``state``) and the checkpoints are points along that training run, as in
figure 2b; without it the policy and the observation statistics stay frozen and the
checkpoints show how far each baseline gets with more fitting. Each checkpoint also reports,
per baseline, the explained variance of the return-to-go on the measured batches: in total,
of its input-driven part (between inputs, ``idb_jax.baselines.base.input_explained_variance``)
and of the differences between rollouts of one input (within).

On ``grid_world_1d`` the script also prints appendix A's closed form for its scalar policy
(theta = 0; ``envs.grid_world.pg_variance``) next to a Monte Carlo estimate from rollouts
(``monte_carlo_pg_variance``).

    python benchmarks/pg_variance.py                          # load_balance_2 and grid_world_1d
    python benchmarks/pg_variance.py --envs load_balance_2 --train --checkpoints 10 \\
        --fit-iterations 2000 --plot variance.png             # along training (figure 2b)
    python benchmarks/pg_variance.py --quick --json           # last line: {env: {baseline: var}}
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from benchmarks.pg_variance_probe import (
    BASELINES,
    MEASURE_STREAM,
    Probe,
    ProbeState,
    decompose,
    run_probe,
)
from benchmarks.pg_variance_stats import (
    PARTS,
    TRIM_PERCENT,
    bootstrap_interval,
    summarize,
    trim_count,
    trimmed_trace,
)
from envs import grid_world
from envs.heuristics import coin_flip
from idb_jax import TrainConfig
from idb_jax.returns import discounted_returns
from idb_jax.rollout import rollout

# the probe (pg_variance_probe) and its statistics (pg_variance_stats), importable from here
__all__ = [
    "BASELINES",
    "MEASURE_STREAM",
    "PARTS",
    "TRIM_PERCENT",
    "Probe",
    "ProbeState",
    "appendix_a",
    "bootstrap_interval",
    "decompose",
    "main",
    "monte_carlo_pg_variance",
    "print_table",
    "run_probe",
    "summarize",
    "trim_count",
    "trimmed_trace",
]


def monte_carlo_pg_variance(
    key: jax.Array, horizon: int, gamma: float, num_episodes: int
) -> dict[str, np.ndarray]:
    """Samples of the one-episode estimate ``g = sum_t (a_t / 2)(G_t - b_t)`` at theta = 0,
    under the state baseline (V = 0) and the input-dependent ``b_t = E[G_t | z]``, from
    rollouts of the env with ``idb_jax``'s rollout and returns (``discount="return"`` convention
    of ``envs.grid_world.pg_variance``)."""
    env = grid_world.GridWorld1D(horizon=horizon)
    params = env.default_params
    policy = lambda k, obs, s: (coin_flip(k, obs, s, params), jnp.zeros(()))

    def one(k):
        kz, kr = jax.random.split(k)
        z = env.sample_inputs(kz, params)
        traj = rollout(env, params, policy, z, kr)
        g = discounted_returns(traj.reward, traj.mask, gamma)
        conditional = discounted_returns(z.z, traj.mask, gamma)  # E[G_t | z] at theta = 0
        score = (2.0 * traj.action - 1.0) / 2.0
        return jnp.sum(score * g), jnp.sum(score * (g - conditional))

    g_state, g_input = jax.jit(jax.vmap(one))(jax.random.split(key, num_episodes))
    return {"state": np.asarray(g_state), "input": np.asarray(g_input)}


def appendix_a(horizon: int, gamma: float, episodes: int) -> dict:
    closed = grid_world.pg_variance(horizon, gamma)
    samples = monte_carlo_pg_variance(jax.random.key(0), horizon, gamma, episodes)
    return {
        "closed_form": {"state": closed["state"], "input": closed["input"]},
        "monte_carlo": {k: float(v.var()) for k, v in samples.items()},
    }


def print_table(env: str, summary: dict, iteration: int, header: str) -> None:
    print(f"{env}, {header}, after {iteration} iterations:")
    rows = summary["baselines"]
    trimmed = next(iter(rows.values()))["trimmed_batches"] if rows else 0
    print(
        f"  {'':14} {'tr Cov':>10} {'median ratio':>13} {'95 % interval':>17} "
        f"{'trace ratio':>12} {'trimmed tr':>10} {'trim ratio':>11} "
        f"{'EV':>6} {'input EV':>9} {'within EV':>10}"
    )
    for name, r in rows.items():
        med = r.get("median_ratio_to_state")
        lo, hi = r.get("median_ratio_interval", (None, None))
        cells = [
            f"{r['variance']:10.4g}",
            f"{med:12.1f}x" if med is not None else f"{'':13}",
            f"[{lo:6.1f}, {hi:6.1f}]" if lo is not None else f"{'':16}",
            f"{r['trace_ratio_to_state']:11.1f}x" if med is not None else f"{'':12}",
            f"{r['trimmed_variance']:10.4g}",
            f"{r['trimmed_trace_ratio_to_state']:10.1f}x" if med is not None else f"{'':11}",
        ]
        cells += [
            f"{r[s]:{w}.2f}" if s in r else f"{'':{w}}"
            for s, w in (
                ("explained_variance", 6),
                ("input_explained_variance", 9),
                ("within_input_explained_variance", 10),
            )
        ]
        print(f"  {name:14} " + " ".join(cells))
    print(f"  (trimmed: without each baseline's {trimmed} batch(es) of largest deviation)")
    if any("between" in r for r in rows.values()):
        print(
            "  per-rollout gradient variance, mean over batches [bootstrap 95 %]: between inputs "
            "tr Var E[g|z], within one input E tr Var(g|z), share of a batch's variance that is "
            "between inputs"
        )
        for name, r in rows.items():
            if "between" not in r:
                continue
            cells = [
                f"{r[p]:10.4g} [{r[f'{p}_interval'][0]:.3g}, {r[f'{p}_interval'][1]:.3g}]"
                for p in PARTS
            ]
            share = f"{r['between_share']:6.2f}" if "between_share" in r else ""
            print(f"  {name:14} between {cells[0]:30} within {cells[1]:30} share {share}")
    p = summary["return_variance_percentiles"]
    print(
        f"  per-batch return variance: median {p[50]:.3g}, 5-95 % [{p[5]:.3g}, {p[95]:.3g}], "
        f"max {p[100]:.3g}"
    )


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--envs", nargs="+", default=["load_balance_2", "grid_world_1d"])
    parser.add_argument("--baselines", nargs="+", default=list(BASELINES), choices=BASELINES)
    parser.add_argument("--fit-iterations", type=int, default=500)
    parser.add_argument("--checkpoints", type=int, default=1, help="measurements along the fit")
    parser.add_argument("--batches", type=int, default=200, help="measured batches per checkpoint")
    parser.add_argument("--num-inputs", type=int, default=4)
    parser.add_argument("--rollouts-per-input", type=int, default=4)
    parser.add_argument("--num-jobs", type=int, default=None, help="load_balance episode length")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--train", action="store_true", help="the policy learns (figure 2b)")
    parser.add_argument(
        "--driver",
        default="state",
        choices=BASELINES[1:],
        help="the baseline the policy trains with under --train",
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=JSON",
        help="TrainConfig overrides for every baseline, e.g. inner_steps=10",
    )
    parser.add_argument("--quick", action="store_true", help="short episodes, few batches")
    parser.add_argument("--plot", type=Path, default=None, help="variance along the checkpoints")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    if args.quick:
        args.fit_iterations = min(args.fit_iterations, 100)
        args.batches = min(args.batches, 50)
        args.num_jobs = args.num_jobs or 100
    overrides = {}
    for item in args.set:
        name, _, value = item.partition("=")
        overrides[name] = json.loads(value)

    results, details = {}, {}
    for env in args.envs:
        env_kwargs = (
            {"num_jobs": args.num_jobs} if env.startswith("load_balance") and args.num_jobs else {}
        )
        cfg = TrainConfig(
            env=env,
            env_kwargs=env_kwargs,
            num_inputs=args.num_inputs,
            rollouts_per_input=args.rollouts_per_input,
            **overrides,
        )
        probe = Probe(cfg, args.baselines, args.driver)
        t0 = time.perf_counter()
        out = run_probe(
            probe, args.seeds, args.checkpoints, args.fit_iterations, args.batches, args.train
        )
        seconds = time.perf_counter() - t0
        every = args.fit_iterations // args.checkpoints
        shape = (args.num_inputs, args.rollouts_per_input)
        iterations = [every * (c + 1) for c in range(args.checkpoints)]
        summaries = {
            where: [
                summarize(out[where], args.baselines, c, shape) for c in range(args.checkpoints)
            ]
            for where in ("pool", "fresh")
        }
        policy = f"policy training with {args.driver}" if args.train else "frozen policy"
        for where, label in (("pool", "inputs from the N fixed ones"), ("fresh", "fresh inputs")):
            header = (
                f"{len(args.seeds)} seed(s) x {args.batches} common batches of "
                f"{args.num_inputs} x {args.rollouts_per_input} rollouts, {label}, {policy}"
            )
            print_table(env, summaries[where][-1], iterations[-1], header)
        print(f"  ({seconds:.0f} s)", file=sys.stderr)
        results[env] = {n: r["variance"] for n, r in summaries["pool"][-1]["baselines"].items()}
        details[env] = {
            "iterations": iterations,
            "checkpoints": summaries,
            "seeds": args.seeds,
            "train": args.train,
            "driver": args.driver if args.train else None,
            "overrides": overrides,
            "seconds": seconds,
        }
        if env == "grid_world_1d":
            a = details[env]["appendix_a"] = appendix_a(12, 0.9, 20_000)
            print("  appendix A, scalar policy at theta = 0, horizon 12, gamma 0.9:")
            for k in ("state", "input"):
                print(
                    f"    {k:6} closed form {a['closed_form'][k]:.4f}  Monte Carlo "
                    f"{a['monte_carlo'][k]:.4f}"
                )
    if args.plot is not None:
        from idb_jax import figures

        print(f"wrote {figures.pg_variance_curves(details, args.plot)}")
    if args.json:
        print(json.dumps({"details": details}))
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
