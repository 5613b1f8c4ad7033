"""Variance of the policy-gradient estimate under each baseline, at the same policy parameters.

Figure 2b (left) of the paper, and Theorem 2's measure: the trace of the covariance of the
gradient estimate ``g = grad_theta mean_t[log pi(a_t | s_t) (G_t - b_t)]`` of one batch (n
input sequences x k rollouts). For every baseline the policy is the same (same seed, same
initialization, frozen); the baseline is first fitted for ``--fit-iterations`` iterations on
batches from that policy (its own update rule: Adam for state/lstm/multi, the MAML meta update
for meta; group needs none), then ``--batches`` independent batches give
``tr Cov(g) = E||g||^2 - ||E g||^2``. ``none`` is the estimate without a baseline.

On ``grid_world_1d`` the script also prints appendix A's closed form for its scalar policy
(theta = 0) next to a Monte Carlo estimate (``envs.grid_world.pg_variance``).

    python benchmarks/pg_variance.py                 # load_balance_2 and grid_world_1d
    python benchmarks/pg_variance.py --quick --json  # last line: {env: {baseline: variance}}
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from envs import grid_world  # noqa: E402
from idb_jax import TrainConfig, Trainer  # noqa: E402
from idb_jax.baselines.base import masked_mean  # noqa: E402
from idb_jax.trainer import train_key  # noqa: E402

BASELINES = ("none", "state", "group", "multi", "meta", "lstm")


def gradient_variance(
    cfg: TrainConfig, baseline_name: str, fit_iterations: int, batches: int
) -> dict:
    """``cfg.baseline`` is fitted; ``baseline_name="none"`` then ignores it in the estimate."""
    trainer = Trainer(cfg)
    baseline = trainer.baseline

    def fit(state, _):
        key, k = jax.random.split(state.key)
        traj, batch = trainer.collect(state, k)
        _, base_state, metrics = baseline.values_and_update(state.baseline_state, batch)
        stats = state.obs_stats.update(traj.obs, traj.mask)
        return state.replace(baseline_state=base_state, obs_stats=stats, key=key), metrics.get(
            "value_loss", jnp.zeros(())
        )

    def gradient(state, key):
        traj, batch = trainer.collect(state, key)
        if baseline_name == "none":
            values = jnp.zeros_like(batch.returns)
        else:
            values = baseline.values(state.baseline_state, batch)
        advantage = (batch.returns - values) * batch.mask

        def surrogate(params):
            out = trainer.policy_net.apply(params, batch.obs)
            log_prob = trainer.dist.log_prob(out, traj.action)
            return masked_mean(log_prob * advantage, batch.mask)

        return ravel_pytree(jax.grad(surrogate)(state.policy_params))[0]

    @jax.jit
    def run(key):
        state = trainer.init(key)
        state, losses = jax.lax.scan(fit, state, None, length=fit_iterations)
        grads = jax.lax.map(lambda k: gradient(state, k), jax.random.split(state.key, batches))
        mean = jnp.mean(grads, axis=0)
        variance = jnp.mean(jnp.sum((grads - mean) ** 2, axis=1)) * batches / (batches - 1)
        return variance, jnp.sum(mean**2), losses[-10:].mean()

    t0 = time.perf_counter()
    variance, mean_sq, value_loss = jax.device_get(run(train_key(cfg.seed)))
    return {
        "variance": float(variance),
        "squared_norm_of_mean": float(mean_sq),
        "final_value_loss": float(value_loss),
        "seconds": time.perf_counter() - t0,
    }


def appendix_a(horizon: int, gamma: float, episodes: int) -> dict:
    closed = grid_world.pg_variance(horizon, gamma)
    samples = grid_world.monte_carlo_pg_variance(jax.random.key(0), horizon, gamma, episodes)
    return {
        "closed_form": {"state": closed["state"], "input": closed["input"]},
        "monte_carlo": {k: float(v.var()) for k, v in samples.items()},
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--envs", nargs="+", default=["load_balance_2", "grid_world_1d"])
    parser.add_argument("--baselines", nargs="+", default=list(BASELINES), choices=BASELINES)
    parser.add_argument("--fit-iterations", type=int, default=500)
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--num-inputs", type=int, default=4)
    parser.add_argument("--rollouts-per-input", type=int, default=4)
    parser.add_argument("--num-jobs", type=int, default=None, help="load_balance episode length")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="short episodes, few batches")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    if args.quick:
        args.fit_iterations, args.batches = min(args.fit_iterations, 100), min(args.batches, 50)
        args.num_jobs = args.num_jobs or 100

    results, details = {}, {}
    for env in args.envs:
        env_kwargs = (
            {"num_jobs": args.num_jobs} if env.startswith("load_balance") and args.num_jobs else {}
        )
        results[env], details[env] = {}, {}
        for baseline in args.baselines:
            cfg = TrainConfig(
                env=env,
                env_kwargs=env_kwargs,
                baseline="state" if baseline == "none" else baseline,
                seed=args.seed,
                num_inputs=args.num_inputs,
                rollouts_per_input=args.rollouts_per_input,
            )
            r = gradient_variance(cfg, baseline, args.fit_iterations, args.batches)
            results[env][baseline] = r["variance"]
            details[env][baseline] = r
            print(
                f"  {env} {baseline}: {r['variance']:.4g} ({r['seconds']:.0f} s)", file=sys.stderr
            )
        if env == "grid_world_1d":
            details[env]["appendix_a"] = appendix_a(12, 0.9, 20_000)

    for env, rows in results.items():
        ref = rows.get("state")
        print(
            f"{env}: trace of Cov(policy gradient) over {args.batches} batches "
            f"of {args.num_inputs} x {args.rollouts_per_input} rollouts"
        )
        for name, v in rows.items():
            ratio = f"{ref / v:8.1f}x lower than state" if ref and name != "state" else ""
            print(f"  {name:6} {v:12.4g}  {ratio}")
        if "appendix_a" in details[env]:
            a = details[env]["appendix_a"]
            print("  appendix A, scalar policy at theta = 0, horizon 12, gamma 0.9:")
            for k in ("state", "input"):
                print(
                    f"    {k:6} closed form {a['closed_form'][k]:.4f}  Monte Carlo "
                    f"{a['monte_carlo'][k]:.4f}"
                )
    if args.json:
        print(json.dumps({"details": details}))
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
