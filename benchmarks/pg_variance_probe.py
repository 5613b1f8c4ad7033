"""The probe of ``benchmarks/pg_variance.py``, on the device: every baseline fitted side by side
on the batches of one policy (``Probe``), measured on common batches, every seed in one vmapped
program (``run_probe``), and the per-batch split of the per-rollout gradient's variance into
its between-input and within-input parts (``decompose``). The script's docstring says what is
measured and why."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from idb_jax import TrainConfig, Trainer, config
from idb_jax.baselines import make_baseline
from idb_jax.baselines.base import (
    explained_variance,
    input_explained_variance,
    within_input_explained_variance,
)
from idb_jax.keys import train_key
from idb_jax.ops import masked_mean
from idb_jax.trainer import TrainState

BASELINES = ("none", *config.BASELINES)
MEASURE_STREAM = 7  # measured batches: fold_in(key(seed), MEASURE_STREAM), apart from training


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
