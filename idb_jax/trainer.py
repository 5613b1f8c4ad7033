"""The compiled training step and the loop around it.

One iteration, all inside one jitted function: draw ``n`` input sequences (fresh ones, or
from the fixed pool of the multi-value baseline), roll each out ``k`` times with the current
policy (vmapped), compute discounted returns, the baseline and the advantages, update the
policy (the algorithm) and the baseline, and merge the new observations into the running
normalization. ``lax.scan`` runs ``eval_every`` iterations per call and then evaluates on the
test inputs, so the host only wakes up between chunks (for progress and logging) and the
chunk compiles once for the whole run. Many seeds are one program: the chunk is vmapped over
a leading seed axis of the train state.
"""

from __future__ import annotations

import copy
import functools
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
from idb_jax.algos import PolicyBatch, make_algorithm
from idb_jax.baselines import BaselineBatch, EnvSpec, make_baseline
from idb_jax.baselines.base import (
    explained_variance,
    input_explained_variance,
    within_input_explained_variance,
)
from idb_jax.config import TrainConfig
from idb_jax.networks import make_policy
from idb_jax.normalization import Identity, RunningStats
from idb_jax.ops import masked_mean, normalize
from idb_jax.returns import discounted_returns, gae
from idb_jax.rollout import Trajectory, episode_returns, rollout_batch, rollout_inputs
from idb_jax.sharding import Plan

# Independent streams for training and testing, whatever the seeds: training keys all derive
# from fold_in(key(seed), TRAIN_STREAM), test inputs from fold_in(key(test_seed), TEST_STREAM).
TRAIN_STREAM, TEST_STREAM = 0, 1


@struct.dataclass
class TrainState:
    policy_params: Any
    algo_state: Any
    obs_stats: Any
    baseline_state: Any
    input_pool: Any  # the N fixed input sequences of the multi baseline, else None
    iteration: jax.Array
    key: jax.Array


def test_key(test_seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(test_seed), TEST_STREAM)


def train_key(seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), TRAIN_STREAM)


class Trainer:
    """Pure functions of a run's configuration; ``train`` drives them."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.env = envs.make(cfg.env, **cfg.env_kwargs)
        self.env_params = self.env.default_params
        early = self.env.may_end_early if cfg.early_exit is None else cfg.early_exit
        self.early_exit = bool(early)
        self.policy_net, self.dist = make_policy(self.env, self.env_params, cfg.hidden_sizes)
        self.algo = make_algorithm(cfg, self.policy_net, self.dist)
        self.baseline = make_baseline(cfg)
        horizon = 1.0 / max(1.0 - cfg.gamma, 1.0 / self.env.episode_length(self.env_params))
        self.reward_scale = float(
            cfg.reward_scale or self.env.reward_scale(self.env_params) * horizon
        )
        self.spec = EnvSpec(
            obs_size=self.env.observation_size(self.env_params),
            input_feature_size=self.env.input_feature_size(self.env_params),
            episode_length=self.env.episode_length(self.env_params),
        )
        self.steps_per_iteration = cfg.rollouts_per_iteration * self.spec.episode_length
        self.traces = 0  # how many times the training chunk was traced (compiled)
        self.placement = Plan(None, None)  # set by train() to spread the rollouts over devices

    def with_swept(self, values: dict[str, jax.Array]) -> Trainer:
        """This trainer with the swept fields (``SWEEPABLE``) set to traced ``values``: the
        algorithm and the baseline are rebuilt, the env and networks are shared."""
        swept = copy.copy(self)
        swept.cfg = _with_values(self.cfg, values)
        swept.algo = make_algorithm(swept.cfg, self.policy_net, self.dist)
        swept.baseline = make_baseline(swept.cfg)
        return swept

    # --- state ----------------------------------------------------------------------------
    def init(self, key: jax.Array) -> TrainState:
        k_policy, k_base, k_pool, k_warm, key = jax.random.split(key, 5)
        obs = jnp.zeros((self.spec.obs_size,))
        policy_params = self.policy_net.init(k_policy, obs)
        n_fixed = self.baseline.num_fixed_inputs
        pool = None if n_fixed is None else self._sample_inputs(k_pool, n_fixed)
        stats = (
            RunningStats.create(self.spec.obs_size)
            if self.cfg.normalize_observations
            else Identity()
        )
        state = TrainState(
            policy_params=policy_params,
            algo_state=self.algo.init(policy_params),
            obs_stats=stats,
            baseline_state=self.baseline.init(k_base, self.spec),
            input_pool=pool,
            iteration=jnp.int32(0),
            key=key,
        )
        if self.cfg.normalize_observations:
            # Start the statistics from one batch of the initial policy, so that the first
            # iteration does not feed raw observations (job sizes in the hundreds) to the
            # networks.
            traj, _ = self.collect(state, k_warm)
            state = state.replace(obs_stats=stats.update(traj.obs, traj.mask))
        return state

    def _sample_inputs(self, key: jax.Array, num: int) -> Any:
        sample = lambda k: self.env.sample_inputs(k, self.env_params)
        return jax.vmap(sample)(jax.random.split(key, num))

    def training_inputs(self, state: TrainState, key: jax.Array) -> tuple[Any, jax.Array]:
        """``n`` input sequences for one iteration and their index in the fixed pool."""
        n = self.cfg.num_inputs
        if state.input_pool is None:
            return self._sample_inputs(key, n), jnp.zeros(n, jnp.int32)
        pool_size = jax.tree.leaves(state.input_pool)[0].shape[0]
        index = jax.random.choice(key, pool_size, (n,), replace=False).astype(jnp.int32)
        return jax.tree.map(lambda x: x[index], state.input_pool), index

    # --- policies -----------------------------------------------------------------------------
    def policy(self, params: Any, obs_stats: Any, mode: str = "sample") -> Callable:
        """The learned policy as a rollout policy ``(key, obs, env_state) -> (action, logp)``."""

        def act(key, obs, env_state):
            out = self.policy_net.apply(params, obs_stats.normalize(obs))
            action = self.dist.sample(key, out) if mode == "sample" else self.dist.mode(out)
            return action, self.dist.log_prob(out, action)

        return act

    def heuristic_policy(self, heuristic: Callable) -> Callable:
        def act(key, obs, env_state):
            return heuristic(key, obs, env_state, self.env_params), jnp.zeros(())

        return act

    # --- one iteration ----------------------------------------------------------------------
    def collect(self, state: TrainState, key: jax.Array) -> tuple[Trajectory, BaselineBatch]:
        """Roll out ``n`` input sequences ``k`` times each with the current policy; the
        trajectories and what a baseline sees of them."""
        cfg = self.cfg
        k_inputs, k_roll, k_base = jax.random.split(key, 3)
        inputs, index = self.training_inputs(state, k_inputs)
        inputs = self.placement.constrain_inputs(inputs)
        behaviour = self.policy(state.policy_params, state.obs_stats)
        traj = rollout_inputs(
            self.env,
            self.env_params,
            behaviour,
            inputs,
            k_roll,
            cfg.rollouts_per_input,
            unroll=cfg.unroll,
            early_exit=self.early_exit,
        )
        obs = state.obs_stats.normalize(traj.obs)
        returns = jax.vmap(jax.vmap(discounted_returns, (0, 0, None)), (0, 0, None))(
            traj.reward / self.reward_scale, traj.mask, cfg.gamma
        )
        features = jax.vmap(lambda z: self.env.input_features(z, self.env_params))(inputs)
        return traj, BaselineBatch(obs, returns, traj.mask, features, index, k_base)

    def iteration(self, state: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        key, k_collect = jax.random.split(state.key)
        traj, batch = self.collect(state, k_collect)
        new_state, metrics = self.learn(state, traj, batch)
        return new_state.replace(key=key), metrics

    def learn(
        self, state: TrainState, traj: Trajectory, batch: BaselineBatch
    ) -> tuple[TrainState, dict[str, jax.Array]]:
        """Everything an iteration does with a collected batch: the baseline's values and
        update, the policy update and the new observation statistics (the key is the
        caller's)."""
        cfg = self.cfg
        obs, returns = batch.obs, batch.returns
        values, baseline_state, base_metrics = self.baseline.values_and_update(
            state.baseline_state, batch
        )
        values = jax.lax.stop_gradient(values)
        # lambda = 1 (GAE off, the paper's setting) is G_t - b_t; gae() matches it to rounding.
        if cfg.gae_lambda == 1.0:
            advantage = (returns - values) * traj.mask
        else:
            advantage = jax.vmap(jax.vmap(gae, (0, 0, 0, None, None)), (0, 0, 0, None, None))(
                traj.reward / self.reward_scale, values, traj.mask, cfg.gamma, cfg.gae_lambda
            )
        policy_advantage = (
            normalize(advantage, traj.mask) if cfg.normalize_advantages else advantage
        )
        policy_params, algo_state, algo_metrics = self.algo.update(
            state.policy_params,
            state.algo_state,
            PolicyBatch(obs, traj.action, traj.log_prob, policy_advantage, traj.mask),
            state.iteration,
        )
        new_state = TrainState(
            policy_params=policy_params,
            algo_state=algo_state,
            obs_stats=state.obs_stats.update(traj.obs, traj.mask),
            baseline_state=baseline_state,
            input_pool=state.input_pool,
            iteration=state.iteration + 1,
            key=state.key,
        )
        metrics = {
            "train_return": jnp.mean(episode_returns(traj)),
            "env_steps": jnp.sum(traj.mask),
            "advantage_rms": jnp.sqrt(masked_mean(advantage**2, traj.mask)),
            "explained_variance": explained_variance(returns, values, traj.mask),
            "input_explained_variance": input_explained_variance(returns, values, traj.mask),
            "within_input_explained_variance": within_input_explained_variance(
                returns, values, traj.mask
            ),
            **algo_metrics,
            **base_metrics,
        }
        if "grad_norm" in algo_metrics:
            # Exactly zero: no step of any algorithm can move the policy (a saturated softmax
            # after too large a learning rate gives this from one iteration to the next); a
            # small but nonzero norm is ordinary convergence and is not flagged.
            metrics["policy_stalled"] = (algo_metrics["grad_norm"] == 0).astype(jnp.float32)
        return new_state, metrics

    # --- evaluation -------------------------------------------------------------------------
    def test_inputs(self) -> Any:
        return self.env.test_inputs(
            test_key(self.cfg.test_seed), self.env_params, self.cfg.num_test_inputs
        )

    def evaluate_policy(self, policy: Callable, test_inputs: Any) -> jax.Array:
        """Undiscounted return of one rollout per test input, ``[num_test_inputs]``."""
        num = jax.tree.leaves(test_inputs)[0].shape[0]
        keys = jax.random.split(jax.random.fold_in(test_key(self.cfg.test_seed), 1), num)

        traj = rollout_batch(
            self.env, self.env_params, policy, test_inputs, keys, None, self.cfg.unroll,
            self.early_exit,
        )  # fmt: skip
        return episode_returns(traj)

    def evaluate(self, state: TrainState, test_inputs: Any) -> jax.Array:
        policy = self.policy(state.policy_params, state.obs_stats, self.cfg.eval_mode)
        return self.evaluate_policy(policy, test_inputs)

    # --- chunks of iterations -----------------------------------------------------------------
    def chunk(
        self, state: TrainState, test_inputs: Any
    ) -> tuple[TrainState, dict, jax.Array, dict]:
        """``eval_every`` iterations (those past ``num_iterations`` are skipped), then a test.
        Also returns, per iteration, whether each part of the new state is finite (the
        divergence guard of ``train``)."""
        self.traces += 1
        total = self.cfg.num_iterations

        def body(state, _):
            new, metrics = self.iteration(state)
            keep = state.iteration < total
            new = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, state)
            return new, (metrics, finite_parts(new))

        state, (metrics, finite) = jax.lax.scan(body, state, None, length=self.cfg.eval_every)
        return state, metrics, self.evaluate(state, test_inputs), finite


STATE_PARTS = ("policy_params", "algo_state", "obs_stats", "baseline_state")


def finite_parts(state: TrainState) -> dict[str, jax.Array]:
    """``{part: all its floating-point values are finite}`` for the learned parts of a state."""

    def finite(tree):
        leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves] or [jnp.array(True)]))

    return {name: finite(getattr(state, name)) for name in STATE_PARTS}


class TrainingDiverged(FloatingPointError):
    """A metric or a learned parameter became NaN or infinite."""


class PolicyStalledWarning(RuntimeWarning):
    """The policy gradient has been exactly zero for ``STALL_ITERATIONS`` iterations in a row:
    the policy no longer learns (collapsed to a deterministic policy, or dead gradients)."""


STALL_ITERATIONS = 5  # consecutive iterations of policy_stalled before the warning
COLLAPSED_ENTROPY = 1e-3  # nats per step: below it (discrete actions), "collapsed"


class StallTracker:
    """Per member, how many iterations in a row (up to now) the metric ``policy_stalled``
    was 1; ``warning()`` describes the worst member once that reaches ``STALL_ITERATIONS``."""

    def __init__(self, members: int, discrete: bool, describe: Callable[[int], str]):
        self.run = np.zeros(members, np.int64)
        self.entropy = np.full(members, np.nan)
        self.discrete, self.describe = discrete, describe
        self.warned = False

    def add(self, metrics: dict[str, np.ndarray]) -> None:
        """``metrics``: ``[members, iterations]`` arrays of consecutive iterations."""
        stalled = metrics.get("policy_stalled")
        if stalled is None:
            return
        for i in range(stalled.shape[1]):
            self.run = np.where(stalled[:, i] > 0, self.run + 1, 0)
        if "entropy" in metrics:
            self.entropy = metrics["entropy"][:, -1]

    def warning(self) -> str | None:
        if self.run.max(initial=0) < STALL_ITERATIONS:
            return None
        m = int(np.argmax(self.run))
        count = int((self.run >= STALL_ITERATIONS).sum())
        others = f" and {count - 1} other member(s)" if count > 1 else ""
        collapsed = self.discrete and self.entropy[m] < COLLAPSED_ENTROPY
        what = (
            f"policy collapsed (entropy {self.entropy[m]:.2g})"
            if collapsed
            else "policy gradient vanished"
        )
        return (
            f"{what}: the policy gradient has been exactly 0 for the last {int(self.run[m])} "
            f"iterations ({self.describe(m)}{others}), so the policy no longer learns; lower "
            f"the learning rate or raise the entropy bonus"
        )


_ENV_HINT = (
    "The environment's observations or rewards are NaN or overflow float32 before any "
    "learning: check env_kwargs (e.g. a size or scale near float32's limit) and the inputs"
)


class TrainResult(NamedTuple):
    params: Any  # policy parameters and observation statistics (a leading seed axis if >1)
    metrics: dict[str, np.ndarray]  # per iteration: [num_iterations] or [num_seeds, num_iterations]
    evaluations: dict[str, np.ndarray]  # "iteration": [E], "test_return": [(S,) E, num_test]
    heuristics: dict[str, np.ndarray]  # heuristic name -> test returns [num_test_inputs]
    state: TrainState
    run_dir: Path | None = None  # the run folder, when the run wrote one
    sweep: Any = None  # the Sweep whose members are the leading axis, when sweeping


def seed_keys(cfg: TrainConfig) -> jax.Array:
    return jnp.stack([train_key(cfg.seed + i) for i in range(cfg.num_seeds)])


# Fields a sweep may vary inside one program: every use of them is arithmetic on the traced
# value (optimizer step sizes, schedule ends, clip ranges), so no shape or Python branch
# depends on them.
SWEEPABLE = (
    "learning_rate",
    "value_learning_rate",
    "meta_learning_rate",
    "inner_learning_rate",
    "entropy_start",
    "entropy_end",
    "ppo_clip",
    "trpo_max_kl",
    "trpo_cg_damping",
)


class Sweep(NamedTuple):
    """The members of one program: every combination of the swept values, ``num_seeds``
    seeds each. Member ``m`` runs ``settings[m // num_seeds]`` with seed
    ``cfg.seed + m % num_seeds``."""

    settings: list[dict[str, float]]
    values: dict[str, np.ndarray]  # field -> [members], float32
    keys: jax.Array  # [members] training keys

    @property
    def size(self) -> int:
        return int(self.keys.shape[0])


def check_sweep(cfg: TrainConfig, sweep: dict[str, Any] | None) -> dict[str, list[float]]:
    """Validate a sweep ``{field: [values]}`` on the host, each value through
    ``TrainConfig``'s own checks; returns it with float values."""
    out = {}
    for name, values in dict(sweep or {}).items():
        if name not in SWEEPABLE:
            raise ValueError(
                f"cannot sweep {name!r} inside one program; sweepable fields: "
                f"{', '.join(SWEEPABLE)} (run other fields as separate runs)"
            )
        if len(values) < 1:
            raise ValueError(f"sweep over {name} needs at least one value")
        out[name] = [float(v) for v in values]
        for v in out[name]:
            cfg.replace(**{name: v})  # raises naming the field and what it allows
    return out


def make_sweep(cfg: TrainConfig, sweep: dict[str, Any] | None = None) -> Sweep:
    """Lay out the members of a (checked) sweep: settings in ``itertools.product`` order."""
    import itertools

    sweep = check_sweep(cfg, sweep)
    names = list(sweep)
    settings = [
        dict(zip(names, combo, strict=True)) for combo in itertools.product(*sweep.values())
    ]
    seeds = cfg.num_seeds
    values = {n: np.repeat([st[n] for st in settings], seeds).astype(np.float32) for n in names}
    keys = jnp.concatenate([seed_keys(cfg)] * len(settings))
    return Sweep(settings, values, keys)


def _with_values(cfg: TrainConfig, values: dict[str, jax.Array]) -> TrainConfig:
    """``cfg`` with swept fields holding traced values (validated in ``make_sweep``)."""
    out = copy.copy(cfg)
    for name, value in values.items():
        object.__setattr__(out, name, value)
    return out


def evaluate_heuristics(trainer: Trainer, test_inputs: Any) -> dict[str, np.ndarray]:
    out = {}
    for name, h in envs.heuristics.for_env(trainer.cfg.env).items():
        run = jax.jit(lambda z, h=h: trainer.evaluate_policy(trainer.heuristic_policy(h), z))
        out[name] = np.asarray(run(test_inputs))
    return out


class History:
    """What a run has measured so far, per seed: the per-iteration metrics and the test
    returns of every evaluation. It is saved with each checkpoint, so a resumed run returns
    the whole history."""

    def __init__(self, arrays: dict[str, np.ndarray] | None = None):
        arrays = arrays or {}
        self.metrics = {
            k.removeprefix("metrics/"): [v] for k, v in arrays.items() if k.startswith("metrics/")
        }
        self.eval_iteration = [int(i) for i in arrays.get("eval_iteration", [])]
        self.test_return = list(np.moveaxis(arrays["test_return"], 1, 0)) if arrays else []

    @property
    def iterations(self) -> int:
        return self.eval_iteration[-1] if self.eval_iteration else 0

    def add_metrics(self, metrics: dict[str, np.ndarray]) -> None:
        for k, v in metrics.items():
            self.metrics.setdefault(k, []).append(v)

    def add_evaluation(self, iteration: int, test_return: np.ndarray) -> None:
        self.eval_iteration.append(iteration)
        self.test_return.append(test_return)

    def metric_arrays(self, num_iterations: int) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v, 1)[:, :num_iterations] for k, v in self.metrics.items()}

    def arrays(self) -> dict[str, np.ndarray]:
        out = {f"metrics/{k}": v for k, v in self.metric_arrays(self.iterations).items()}
        out["eval_iteration"] = np.asarray(self.eval_iteration)
        out["test_return"] = np.stack(self.test_return, axis=1)
        return out


def _first_bad(metrics: dict[str, np.ndarray], finite: dict[str, np.ndarray]) -> tuple | None:
    """``(iteration offset in the chunk, seed, quantity)`` of the first non-finite value."""
    bad = []
    for name, values in metrics.items():
        seeds, iters = np.nonzero(~np.isfinite(values))
        bad += [(int(i), int(s), name) for s, i in zip(seeds, iters, strict=True)]
    for name, ok in finite.items():
        seeds, iters = np.nonzero(~ok)
        bad += [(int(i), int(s), name) for s, i in zip(seeds, iters, strict=True)]
    return min(bad) if bad else None


def _finite_members(tree: Any, members: int) -> np.ndarray:
    """``[members]``: whether each member's floating-point values in ``tree`` (leaves with a
    leading member axis, already on the host) are all finite."""
    ok = np.ones(members, bool)
    for leaf in jax.tree.leaves(tree):
        value = np.asarray(leaf)
        if np.issubdtype(value.dtype, np.inexact):
            ok &= np.isfinite(value.reshape(members, -1)).all(1)
    return ok


def _chunk_rows(
    metrics: dict[str, np.ndarray],
    first: int,
    env_steps: float,
    num_iterations: int,
    settings: int,
) -> tuple[list[dict], float]:
    """Per-iteration log rows (means over seeds) of a chunk that starts after ``first``
    iterations and ``env_steps`` steps per seed; a sweep gets one row per iteration and
    setting (a ``setting`` column indexes the run folder's sweep.json)."""
    rows = []
    length = min(next(iter(metrics.values())).shape[1], num_iterations - first)
    grouped = {k: v.reshape(settings, -1, v.shape[1]) for k, v in metrics.items()}
    for i in range(length):
        env_steps += float(np.mean(metrics["env_steps"][:, i]))
        for g in range(settings):
            row = {"iteration": first + i + 1, "env_steps": env_steps}
            if settings > 1:
                row["setting"] = g
            row.update(
                {k: float(np.mean(v[g, :, i])) for k, v in grouped.items() if k != "env_steps"}
            )
            rows.append(row)
    return rows, env_steps


def train(
    cfg: TrainConfig,
    progress_fn: Callable[[int, dict[str, Any]], None] | None = None,
    trainer: Trainer | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    checkpoint_every: int = 1,
    tensorboard: bool = False,
    devices: list | None = None,
    sweep: dict[str, Any] | None = None,
) -> TrainResult:
    """Train ``cfg.num_seeds`` seeds in one program.

    ``sweep={"entropy_start": [1.0, 0.1], ...}`` trains every combination of the values (of
    fields in ``SWEEPABLE``) times ``num_seeds`` seeds, all in the same program; the results'
    leading axis is then the members of ``result.sweep`` (see ``Sweep``).

    ``progress_fn(iteration, info)`` is called after every chunk of ``eval_every`` iterations
    with that chunk's metrics (means over the chunk and the seeds), ``test_return`` (the
    latest test), ``env_steps`` (per seed, so far) and ``seconds`` (since the start); the first
    call also gets ``compile_seconds``, the time spent compiling the training chunk.
    ``run_dir``: write a run folder there (``idb_jax.runs``), with a checkpoint every
    ``checkpoint_every`` chunks; ``resume=True`` continues the run in ``run_dir`` from its last
    checkpoint and ends where an uninterrupted run would. ``devices``: spread the seeds (or the
    input sequences) over these devices (default: all; ``idb_jax.sharding``). A NaN or inf in
    a metric or a parameter stops the run with ``TrainingDiverged``, naming the iteration and
    the quantity; the run folder keeps the last good checkpoint.
    """
    import envs.heuristics  # noqa: F401  (registers envs.heuristics for evaluate_heuristics)
    from idb_jax import sharding

    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be >= 1 (chunks), got {checkpoint_every}")
    if resume and run_dir is None:
        raise ValueError("resume=True needs run_dir, the folder of the run to continue")
    if resume and not (Path(run_dir) / "checkpoints").is_dir():
        raise FileNotFoundError(
            f"cannot resume {run_dir}: it has no checkpoints/ folder (is it a run folder?)"
        )
    check_sweep(cfg, sweep)  # before any JAX work
    if resume:
        from idb_jax.runs import check_resume

        check_resume(Path(run_dir), cfg.num_iterations)  # never fewer iterations than done
    start_time = time.perf_counter()
    trainer = trainer or Trainer(cfg)  # checks the environment's parameters
    if run_dir is not None:
        from idb_jax.runs import check_writable

        check_writable(Path(run_dir))  # and its checkpoints/, before the program compiles
    members = make_sweep(cfg, sweep)
    placement = sharding.plan(cfg, devices, members.size)
    trainer.placement = placement

    def member(values: dict[str, jax.Array]) -> Trainer:
        return trainer.with_swept(values) if values else trainer

    def which(index: int) -> str:
        """Member ``index`` in words: its seed (and sweep setting)."""
        setting = members.settings[index // cfg.num_seeds]
        return f"seed {cfg.seed + index % cfg.num_seeds}" + (f", {setting}" if setting else "")

    # On several hosts the seed axis spans processes: gather it everywhere to log it.
    fetch = jax.device_get if jax.process_count() == 1 else _process_allgather

    writer = checkpoints = None
    if run_dir is not None:
        from idb_jax.checkpoint import Checkpointer  # orbax loads only for runs that save
        from idb_jax.runs import RunWriter

        run_dir = Path(run_dir)
        writer = RunWriter(run_dir, cfg, tensorboard=tensorboard, sweep=members.settings)
        checkpoints = Checkpointer(run_dir / "checkpoints")

    test_inputs = placement.replicate(trainer.test_inputs())
    values = {k: jnp.asarray(v) for k, v in members.values.items()}
    init = jax.vmap(lambda v, key: member(v).init(key))
    if resume:
        template = jax.eval_shape(init, values, members.keys)
        state, arrays = checkpoints.restore(template)
        state, history = placement.place_state(state), History(arrays)
    else:
        state = placement.place_state(jax.jit(init)(values, members.keys))
        history = History()
        # The initial state (its observation statistics come from a batch of the untrained
        # policy) and the first test below are checked like every chunk, before anything is
        # written: a NaN at iteration 0 must not become the "last good" checkpoint.
        parts = fetch({k: getattr(state, k) for k in STATE_PARTS})
        ok = {k: _finite_members(v, members.size)[:, None] for k, v in parts.items()}
        bad = _first_bad({}, ok)
        if bad is not None:
            raise TrainingDiverged(
                f"training diverged at iteration 0 ({which(bad[1])}), before any update: the "
                f"initial {bad[2]} is NaN or infinite. {_ENV_HINT}"
            )
    heuristics = evaluate_heuristics(trainer, test_inputs)
    for name, returns in heuristics.items():
        if not np.all(np.isfinite(returns)):
            raise TrainingDiverged(
                f"the heuristic {name!r} scores NaN or infinite test returns on {cfg.env}, so "
                f"the environment itself is not finite. {_ENV_HINT}"
            )

    chunk = jax.jit(jax.vmap(lambda v, s, z: member(v).chunk(s, z), in_axes=(0, 0, None)))
    chunk = functools.partial(chunk, values)
    if not resume:
        first_test = jax.jit(
            jax.vmap(lambda v, s, z: member(v).evaluate(s, z), in_axes=(0, 0, None))
        )(values, state, test_inputs)
        first_test = np.asarray(fetch(first_test))
        ok = _finite_members(first_test, members.size)
        if not ok.all():
            raise TrainingDiverged(
                f"training diverged at iteration 0 ({which(int(np.argmin(ok)))}), before any "
                f"update: the untrained policy's test return is NaN or infinite. {_ENV_HINT}"
            )
        history.add_evaluation(0, first_test)
    if writer is not None:
        writer.start(heuristics, history.iterations if resume else None)
        if not resume:
            writer.log([], _evaluation_row(0, 0.0, history.test_return[-1], len(members.settings)))
            checkpoints.save(0, state, history.arrays())
    env_steps = sum(float(np.mean(v.sum(1))) for v in history.metrics.get("env_steps", []))
    total = cfg.num_iterations
    stalls = StallTracker(members.size, trainer.env.discrete, which)
    stalls.add(history.metric_arrays(history.iterations) if history.iterations else {})
    # jit compiles on the first call, before it dispatches: this call's time is the compile
    compile_start = time.perf_counter()
    pending = chunk(state, test_inputs) if history.iterations < total else None
    compile_seconds: float | None = time.perf_counter() - compile_start
    try:
        while pending is not None:
            new_state, metrics, test_returns, finite = pending
            first = history.iterations
            done = min(first + cfg.eval_every, total)
            # Dispatch the next chunk before the host work on this one (logging, checkpoint),
            # so the device never waits for the host.
            pending = chunk(new_state, test_inputs) if done < total else None
            metrics, test_returns, finite = fetch((metrics, test_returns, finite))
            span = done - first
            finite = {k: v[:, :span] for k, v in finite.items()}
            tested = _finite_members(test_returns, members.size)[:, None]  # after the chunk
            finite["test_return"] = np.concatenate(
                [np.ones((members.size, span - 1), bool), tested], axis=1
            )
            bad = _first_bad({k: v[:, :span] for k, v in metrics.items()}, finite)
            if bad is not None:
                offset, index, quantity = bad
                where = ""
                if checkpoints is not None:
                    if checkpoints.latest() != first:
                        checkpoints.save(first, state, history.arrays())
                    where = f"; the last good checkpoint (iteration {first}) is in {run_dir}"
                raise TrainingDiverged(
                    f"training diverged at iteration {first + offset + 1} ({which(index)}): "
                    f"{quantity} became NaN or infinite{where}. Lower the "
                    f"learning rates, set max_grad_norm, or check the inputs for NaN"
                )
            history.add_metrics(metrics)
            history.add_evaluation(done, test_returns)
            stalls.add({k: v[:, :span] for k, v in metrics.items()})
            stalled = stalls.warning()
            if stalled is not None and not stalls.warned:
                warnings.warn(stalled, PolicyStalledWarning, stacklevel=2)
                stalls.warned = True
            rows, env_steps = _chunk_rows(metrics, first, env_steps, total, len(members.settings))
            if writer is not None:
                writer.log(
                    rows, _evaluation_row(done, env_steps, test_returns, len(members.settings))
                )
                if -(-done // cfg.eval_every) % checkpoint_every == 0 or done == total:
                    checkpoints.save(done, new_state, history.arrays())
            state = new_state
            if progress_fn is not None:
                summary = {k: float(np.mean(v[:, : done - first])) for k, v in metrics.items()}
                summary["test_return"] = float(np.mean(test_returns))
                summary["env_steps"] = env_steps
                summary["seconds"] = time.perf_counter() - start_time
                if stalled is not None:
                    summary["warning"] = stalled
                if compile_seconds is not None:  # the first call only
                    summary["compile_seconds"], compile_seconds = compile_seconds, None
                progress_fn(done, summary)
    finally:
        if writer is not None:
            writer.close()
            checkpoints.close()

    metrics = history.metric_arrays(cfg.num_iterations)
    evaluations = {
        "iteration": np.asarray(history.eval_iteration),
        "test_return": np.stack(history.test_return, axis=1),
    }
    params = (state.policy_params, state.obs_stats)
    if members.size == 1:
        metrics = {k: v[0] for k, v in metrics.items()}
        evaluations["test_return"] = evaluations["test_return"][0]
        params = jax.tree.map(lambda x: x[0], params)
    if writer is not None:
        from idb_jax.plot import plot_run

        plot_run(run_dir)
    return TrainResult(
        params, metrics, evaluations, heuristics, state, run_dir, members if sweep else None
    )


def _process_allgather(tree: Any) -> Any:
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def _evaluation_row(
    iteration: int, env_steps: float, test_returns: np.ndarray, settings: int = 1
) -> dict:
    """Mean test return of each member (seed, or setting x seed of a sweep), and over them."""
    per_seed = np.asarray(test_returns).mean(-1)
    row = {
        "iteration": iteration,
        "env_steps": env_steps,
        "test_return_mean": float(per_seed.mean()),
        "test_return_std": float(per_seed.std()),
        "test_return_per_seed": per_seed.tolist(),
    }
    if settings > 1:
        row["test_return_per_setting"] = per_seed.reshape(settings, -1).mean(1).tolist()
    return row
