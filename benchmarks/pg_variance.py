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
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from envs import grid_world
from envs.heuristics import coin_flip
from idb_jax import TrainConfig, Trainer, config
from idb_jax.baselines import make_baseline
from idb_jax.baselines.base import (
    explained_variance,
    input_explained_variance,
    within_input_explained_variance,
)
from idb_jax.keys import train_key
from idb_jax.ops import masked_mean
from idb_jax.returns import discounted_returns
from idb_jax.rollout import rollout
from idb_jax.trainer import TrainState

BASELINES = ("none", *config.BASELINES)
MEASURE_STREAM = 7  # measured batches: fold_in(key(seed), MEASURE_STREAM), apart from training
TRIM_PERCENT = 1  # the trimmed trace drops the top 1 % of the batches (trim_count)
PARTS = ("between", "within")  # the decomposition of the per-rollout gradient's variance


class ProbeState(NamedTuple):
    train: TrainState  # the policy, its statistics and the driver's baseline
    pool: Any  # the N fixed input sequences (multi's)
    baselines: dict[str, Any]  # every fitted baseline's own state


class Probe:
    """Every baseline fitted side by side on the batches of one policy, and measured on common
    batches. ``cfg`` sets the env, the sizes and every baseline's hyperparameters; its
    ``baseline`` field is ignored.

    Each baseline fits where it would in training: ``multi`` on batches drawn from the N fixed
    inputs (the pool), every other one on batches of fresh inputs; both streams use the same
    keys, so their rollouts share their random numbers. (Fitting ``state`` on the pool instead
    lets it memorize 10 input sequences through the job sizes it observes, which no real
    training run allows.) Measured batches come in two sets with the same keys: drawn from the
    pool, which every baseline can be measured on, and fresh, which all but ``multi`` can.
    """

    def __init__(self, cfg: TrainConfig, baselines: list[str], driver: str = "state"):
        self.names = list(baselines)
        self.driver = Trainer(cfg.replace(baseline=driver))
        self.members = {
            b: make_baseline(cfg.replace(baseline=b)) for b in self.names if b != "none"
        }
        self.pool_size = cfg.num_value_networks
        self.driver_on_pool = driver == "multi"

    def init(self, key: jax.Array) -> ProbeState:
        k_driver, k_pool, k_base = jax.random.split(key, 3)
        state = self.driver.init(k_driver)
        pool = self.driver._sample_inputs(k_pool, self.pool_size)
        if self.driver_on_pool:  # its own pool; the probe's (the shadow multi's) is apart
            pool = state.input_pool
        spec = self.driver.spec
        bases = {
            name: m.init(jax.random.fold_in(k_base, i), spec)
            for i, (name, m) in enumerate(self.members.items())
        }
        return ProbeState(state, pool, bases)

    def collect(self, ps: ProbeState, key: jax.Array, on_pool: bool):
        """The trajectories ``Trainer.iteration`` collects with ``key`` as its collect key, from
        the pool's inputs or fresh ones, and the batch its baseline fits."""
        state = ps.train.replace(input_pool=ps.pool if on_pool else None)
        traj, _, batch = self.driver.collect_batch(state, key)
        return traj, batch

    def fit(self, ps: ProbeState, train_policy: bool) -> ProbeState:
        """One iteration: collect the two streams' batches, update every baseline on its own,
        and, when training, the policy (with the driver's baseline, on the driver's stream)
        and the observation statistics."""
        key, k_collect = jax.random.split(ps.train.key)
        streams = {on_pool: self.collect(ps, k_collect, on_pool) for on_pool in (False, True)}
        bases = {}
        for name, member in self.members.items():
            _, batch = streams[name == "multi"]
            _, bases[name], _ = member.fit(ps.baselines[name], batch)
        train = ps.train.replace(key=key)
        if train_policy:  # the driver's own iteration, on its own stream (the same batch)
            own = ps.train.replace(input_pool=ps.pool if self.driver_on_pool else None)
            train = self.driver.iteration(own)[0].replace(input_pool=ps.train.input_pool)
        return ProbeState(train, ps.pool, bases)

    def measure(
        self, ps: ProbeState, key: jax.Array, batches: int, on_pool: bool
    ) -> dict[str, jax.Array]:
        """Per measured batch and baseline: the squared deviation of the gradient estimate from
        its mean over the batches, and the explained variances; ``[batches, baselines]``
        (``multi`` is left out of fresh batches: NaN)."""
        trainer = self.driver

        def one(k):
            traj, batch = self.collect(ps, k, on_pool)
            rollouts = batch.returns.shape[0] * batch.returns.shape[1]
            grads, stats = [], []
            for name in self.names:
                if name == "none":
                    values = jnp.zeros_like(batch.returns)
                elif name == "multi" and not on_pool:
                    values = jnp.full_like(batch.returns, jnp.nan)
                else:
                    values = self.members[name].values(ps.baselines[name], batch)
                advantage = (batch.returns - values) * batch.mask

                def rollout_sum(params, obs, action, advantage):
                    log_prob = trainer.dist.log_prob(trainer.policy_net.apply(params, obs), action)
                    return jnp.sum(log_prob * advantage)

                def rollout_grad(obs, action, advantage):
                    grad = jax.grad(rollout_sum)(ps.train.policy_params, obs, action, advantage)
                    return ravel_pytree(grad)[0]

                # per-rollout gradients g_ij [n, k, P], scaled so that their mean over the
                # n k rollouts is the batch's estimate grad masked_mean(log pi * advantage)
                per_rollout = jax.vmap(jax.vmap(rollout_grad))(batch.obs, traj.action, advantage)
                grads.append(per_rollout * (rollouts / jnp.maximum(jnp.sum(batch.mask), 1.0)))
                args = (batch.returns, values, batch.mask)
                stats.append(
                    jnp.stack(
                        [
                            explained_variance(*args),
                            input_explained_variance(*args),
                            within_input_explained_variance(*args),
                        ]
                    )
                )
            spread = masked_mean(
                (batch.returns - masked_mean(batch.returns, batch.mask)) ** 2, batch.mask
            )
            return jnp.stack(grads), jnp.stack(stats), spread

        def reduce(k):  # one batch's estimate and its decomposition, per baseline
            per_rollout, stats, spread = one(k)  # [baselines, n, k, P]
            between, within = decompose(per_rollout)
            return jnp.mean(per_rollout, axis=(1, 2)), stats, spread, between, within

        grads, stats, spread, between, within = jax.lax.map(reduce, jax.random.split(key, batches))
        mean = jnp.mean(grads, axis=0)  # [baselines, P]
        deviation = jnp.sum((grads - mean) ** 2, axis=-1) * batches / (batches - 1)
        return {
            "deviation": deviation,  # [B, baselines]
            "between": between,  # [B, baselines]: tr Var_z E[g_ij | z], one batch's estimate
            "within": within,  # [B, baselines]: E_z tr Var(g_ij | z), one batch's estimate
            "mean_sq": jnp.sum(mean**2, axis=-1),  # [baselines]
            "explained_variance": stats[..., 0],
            "input_explained_variance": stats[..., 1],
            "within_input_explained_variance": stats[..., 2],
            "return_variance": spread,  # [B]
        }


def decompose(per_rollout: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``[..., n, k, P]`` per-rollout gradients of one batch (n inputs x k rollouts) ->
    per-batch estimates ``(between, within)`` of the trace of ``Var_z E[g_ij | z]`` and of
    ``E_z tr Var(g_ij | z)``, shapes ``[...]``.

    ``within`` is the mean over the n inputs of the unbiased variance (divided by k - 1) of
    the k rollouts' gradients around their input's mean; ``between`` is the variance over the
    n inputs (divided by n - 1) of the per-input mean gradients minus ``within / k``, since the
    mean of k rollouts carries ``1/k`` of the within-input variance. Both are unbiased when
    the rollouts of one input are independent given the input; NaN for k < 2 or n < 2."""
    n, k = per_rollout.shape[-3], per_rollout.shape[-2]
    if n < 2 or k < 2:
        nan = jnp.full(per_rollout.shape[:-3], jnp.nan)
        return nan, nan
    per_input = jnp.mean(per_rollout, axis=-2)  # [..., n, P]
    within = jnp.sum((per_rollout - per_input[..., None, :]) ** 2, axis=(-2, -1)) / (k - 1)
    within = jnp.mean(within, axis=-1)
    spread = jnp.sum((per_input - jnp.mean(per_input, axis=-2, keepdims=True)) ** 2, (-2, -1))
    return spread / (n - 1) - within / k, within


def run_probe(
    probe: Probe,
    seeds: list[int],
    checkpoints: int,
    fit_iterations: int,
    batches: int,
    train_policy: bool,
) -> dict[str, np.ndarray]:
    """Fit (and train) ``fit_iterations`` iterations, measuring at ``checkpoints`` evenly
    spaced points; every seed in one vmapped program. Arrays ``[seeds, checkpoints, ...]``."""
    if fit_iterations % checkpoints:
        raise ValueError(
            f"--fit-iterations {fit_iterations} must be a multiple of --checkpoints {checkpoints}"
        )
    every = fit_iterations // checkpoints

    def one_seed(seed_key, measure_key):
        def segment(ps, c):
            ps, _ = jax.lax.scan(
                lambda s, _: (probe.fit(s, train_policy), None), ps, None, length=every
            )
            key = jax.random.fold_in(measure_key, c)
            return ps, {
                "pool": probe.measure(ps, key, batches, on_pool=True),
                "fresh": probe.measure(ps, key, batches, on_pool=False),
            }

        _, out = jax.lax.scan(segment, probe.init(seed_key), jnp.arange(checkpoints))
        return out

    keys = jnp.stack([train_key(s) for s in seeds])
    measure_keys = jnp.stack([jax.random.fold_in(jax.random.key(s), MEASURE_STREAM) for s in seeds])
    out = jax.jit(jax.vmap(one_seed))(keys, measure_keys)
    return jax.tree.map(np.asarray, jax.device_get(out))


# --- statistics on the host -------------------------------------------------------------------
def bootstrap_interval(
    stat, samples: np.ndarray, rng: np.random.Generator, resamples: int = 2000
) -> tuple[float, float]:
    """95 % percentile interval of ``stat`` over resamples of the rows of ``samples``."""
    index = rng.integers(0, samples.shape[0], (resamples, samples.shape[0]))
    values = np.array([stat(samples[i]) for i in index])
    return float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))


def trim_count(batches: int) -> int:
    """How many of B batches the trimmed trace drops: ``ceil(B / 100)`` (the top 1 %, at least
    one) for ``B >= 20``; none below (too few batches to call one an outlier)."""
    return -(-batches * TRIM_PERCENT // 100) if batches >= 20 else 0


def trimmed_trace(deviation: np.ndarray) -> float:
    """The trace of the covariance without the ``trim_count(B)`` batches of largest squared
    deviation ``||g_b - mean g||^2`` (each baseline's own; the mean stays that of all B)."""
    kept = np.sort(deviation)[: deviation.shape[0] - trim_count(deviation.shape[0])]
    return float(np.mean(kept))


def summarize(
    out: dict[str, np.ndarray],
    names: list[str],
    checkpoint: int,
    shape: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """The statistics of one checkpoint of one measured set, batches of every seed pooled
    (paired by batch); baselines measured as NaN (multi on fresh inputs) are left out.
    ``shape`` is (n, k), the inputs and rollouts per input of a batch, for the shares of the
    decomposition."""
    rng = np.random.default_rng(0)
    dev = out["deviation"][:, checkpoint].reshape(-1, len(names))  # [seeds * B, baselines]
    rows = {}
    ref = names.index("state") if "state" in names else None
    for j, name in enumerate(names):
        if np.all(np.isnan(dev[:, j])):
            continue
        row = {
            "variance": float(np.mean(dev[:, j])),
            "trimmed_variance": trimmed_trace(dev[:, j]),
            "trimmed_batches": trim_count(dev.shape[0]),
            "median_deviation": float(np.median(dev[:, j])),
        }
        if "between" in out and not np.all(np.isnan(out["between"][:, checkpoint][..., j])):
            parts = np.stack(
                [out[p][:, checkpoint].reshape(-1, len(names))[:, j] for p in PARTS], axis=-1
            )
            for i, part in enumerate(PARTS):
                row[part] = float(np.mean(parts[:, i]))
                row[f"{part}_interval"] = bootstrap_interval(
                    lambda p, i=i: float(np.mean(p[:, i])), parts, rng
                )
            if shape is not None:  # E tr Cov(batch) = (between + within / k) / n
                n, k = shape
                between, within = row["between"] / n, row["within"] / (n * k)
                row["between_share"] = between / (between + within)
        for stat in (
            "explained_variance",
            "input_explained_variance",
            "within_input_explained_variance",
        ):
            if name != "none":
                row[stat] = float(np.median(out[stat][:, checkpoint].reshape(-1, len(names))[:, j]))
        if ref is not None and name != "state":
            pair = dev[:, [ref, j]]
            ratio = lambda p: float(np.median(p[:, 0] / np.maximum(p[:, 1], 1e-30)))
            trace = lambda p: float(np.mean(p[:, 0]) / max(np.mean(p[:, 1]), 1e-30))
            row["median_ratio_to_state"] = ratio(pair)
            row["median_ratio_interval"] = bootstrap_interval(ratio, pair, rng)
            row["trace_ratio_to_state"] = trace(pair)
            row["trace_ratio_interval"] = bootstrap_interval(trace, pair, rng)
            trimmed = lambda p: trimmed_trace(p[:, 0]) / max(trimmed_trace(p[:, 1]), 1e-30)
            row["trimmed_trace_ratio_to_state"] = trimmed(pair)
            row["trimmed_trace_ratio_interval"] = bootstrap_interval(trimmed, pair, rng)
        rows[name] = row
    spread = out["return_variance"][:, checkpoint].reshape(-1)
    return {
        "baselines": rows,
        "return_variance_percentiles": {
            p: float(np.percentile(spread, p)) for p in (0, 5, 50, 95, 100)
        },
    }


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
