"""The compiled training step: ``Trainer`` and its ``TrainState``.

``Trainer.iteration`` is one iteration of the paper's loop; ``Trainer.chunk`` runs
``eval_every`` of them in one ``lax.scan``, then tests the policy (``idb_jax.loop`` calls it).
To follow one iteration, read in order: this file (``Trainer.iteration``); ``rollout.py``
(``rollout_inputs``); ``returns.py``; the baseline's ``fit`` (``baselines/state.py``, the
contract in ``baselines/base.py``); the algorithm's ``update`` (``algos/a2c.py``).
docs/DESIGN.md, "``idb_jax/trainer.py``", says more.
"""

from __future__ import annotations

import copy
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.heuristics import HeuristicPolicy
from idb_jax.algos import PolicyBatch, make_algorithm
from idb_jax.baselines import BaselineBatch, EnvSpec, make_baseline
from idb_jax.baselines.base import (
    explained_variance,
    input_explained_variance,
    within_input_explained_variance,
)
from idb_jax.config import TrainConfig
from idb_jax.keys import test_key, test_rollout_key
from idb_jax.networks import make_policy_network
from idb_jax.normalization import Identity, RunningStats
from idb_jax.ops import masked_mean, normalize
from idb_jax.returns import advantages, batch_returns
from idb_jax.rollout import (
    RolloutPolicy,
    Trajectory,
    episode_returns,
    rollout_inputs,
    rollout_test_inputs,
)
from idb_jax.sharding import Placement
from idb_jax.sweep import with_values


@struct.dataclass
class TrainState:
    policy_params: Any
    algo_state: Any
    obs_stats: Any
    baseline_state: Any
    input_pool: Any  # the input pool: the multi baseline's N fixed input sequences, else None
    iteration: jax.Array
    key: jax.Array


class Trainer:
    """Pure functions of a run's configuration; ``idb_jax.train`` drives them.

    ``placement`` (an ``idb_jax.sharding.Placement``) says where the rollouts of an iteration run:
    by default on one device; ``train`` gives its trainer the plan of its devices through
    ``with_placement``.
    """

    def __init__(self, cfg: TrainConfig, placement: Placement | None = None):
        self.cfg = cfg
        self.placement = Placement(None, None) if placement is None else placement
        self.env = cfg.make_env()
        self.env_params = self.env.default_params
        early = self.env.may_end_early if cfg.early_exit is None else cfg.early_exit
        self.early_exit = bool(early)
        self.policy_net, self.dist = make_policy_network(
            self.env, self.env_params, cfg.hidden_sizes, cfg.policy_network
        )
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
        self._traces = [0]  # shared with this trainer's copies (with_swept, with_placement)

    @property
    def traces(self) -> int:
        """How many times the training chunk was traced (compiled), by this trainer or the
        copies made from it."""
        return self._traces[0]

    def with_placement(self, placement: Placement) -> Trainer:
        """This trainer with its rollouts placed by ``placement``; itself if they already are."""
        if placement == self.placement:
            return self
        placed = copy.copy(self)
        placed.placement = placement
        return placed

    def with_swept(self, values: dict[str, jax.Array]) -> Trainer:
        """This trainer with the swept fields (``SWEEPABLE``) set to traced ``values``: the
        algorithm and the baseline are rebuilt, the env and networks are shared."""
        swept = copy.copy(self)
        swept.cfg = with_values(self.cfg, values)
        swept.algo = make_algorithm(swept.cfg, self.policy_net, self.dist)
        swept.baseline = make_baseline(swept.cfg)
        return swept

    # --- state ----------------------------------------------------------------------------
    def init(self, key: jax.Array) -> TrainState:
        k_policy, k_base, k_pool, k_warm, key = jax.random.split(key, 5)
        obs = jnp.zeros((self.spec.obs_size,))
        policy_params = self.policy_net.init(k_policy, obs)
        pool_size = self.baseline.num_value_networks
        pool = None if pool_size is None else self._sample_inputs(k_pool, pool_size)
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
            k_inputs, k_roll, _ = jax.random.split(k_warm, 3)  # as an iteration draws them
            traj = self.collect(state, self.training_inputs(state, k_inputs)[0], k_roll)
            state = state.replace(obs_stats=stats.update(traj.obs, traj.mask))
        return state

    def _sample_inputs(self, key: jax.Array, num: int) -> Any:
        sample = lambda k: self.env.sample_inputs(k, self.env_params)
        return jax.vmap(sample)(jax.random.split(key, num))

    def training_inputs(self, state: TrainState, key: jax.Array) -> tuple[Any, jax.Array]:
        """``n`` input sequences for one iteration and their index in the input pool."""
        n = self.cfg.num_inputs
        if state.input_pool is None:
            return self._sample_inputs(key, n), jnp.zeros(n, jnp.int32)
        pool_size = jax.tree.leaves(state.input_pool)[0].shape[0]
        index = jax.random.choice(key, pool_size, (n,), replace=False).astype(jnp.int32)
        return jax.tree.map(lambda x: x[index], state.input_pool), index

    # --- policies -----------------------------------------------------------------------------
    def policy(self, params: Any, obs_stats: Any, mode: str = "sample") -> RolloutPolicy:
        """The learned policy as a rollout policy ``(key, obs, env_state) -> (action, logp)``."""

        def act(key, obs, env_state):
            out = self.policy_net.apply(params, obs_stats.normalize(obs))
            action = self.dist.sample(key, out) if mode == "sample" else self.dist.mode(out)
            return action, self.dist.log_prob(out, action)

        return act

    def heuristic_policy(self, heuristic: HeuristicPolicy) -> RolloutPolicy:
        """A heuristic of ``envs.heuristics`` as a rollout policy (log-probabilities 0)."""

        def act(key, obs, env_state):
            return heuristic(key, obs, env_state, self.env_params), jnp.zeros(())

        return act

    # --- one iteration ----------------------------------------------------------------------
    def collect(self, state: TrainState, inputs: Any, key: jax.Array) -> Trajectory:
        """``k`` rollouts of each of the ``n`` input sequences ``inputs`` with the current
        policy, ``Trajectory [n, k, T]``."""
        return rollout_inputs(
            self.env,
            self.env_params,
            self.policy(state.policy_params, state.obs_stats),
            self.placement.constrain_inputs(inputs),
            key,
            self.cfg.rollouts_per_input,
            unroll=self.cfg.unroll,
            early_exit=self.early_exit,
        )

    def input_features(self, inputs: Any) -> jax.Array:
        """``env.input_features`` of each input sequence, ``[n, T, F]``."""
        return jax.vmap(lambda z: self.env.input_features(z, self.env_params))(inputs)

    def collect_batch(
        self, state: TrainState, key: jax.Array
    ) -> tuple[Trajectory, jax.Array, BaselineBatch]:
        """What one iteration collects with ``key`` (its collect key): the trajectories, their
        rewards scaled once (for the returns and GAE), and the batch the baseline fits."""
        k_inputs, k_roll, k_fit = jax.random.split(key, 3)
        inputs, index = self.training_inputs(state, k_inputs)
        traj = self.collect(state, inputs, k_roll)
        reward = traj.reward / self.reward_scale
        returns = batch_returns(reward, traj.mask, self.cfg.gamma)
        obs = state.obs_stats.normalize(traj.obs)
        features = self.input_features(inputs)
        return traj, reward, BaselineBatch(obs, returns, traj.mask, features, index, k_fit)

    def iteration(self, state: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        """One iteration of the paper's loop (Algorithm 1, lines 3-10, for ``n`` input sequences
        at once): collect, returns, baseline fit, advantages, policy update, metrics. The values
        are those of the baseline's state before this batch (Theorem 1's order)."""
        cfg = self.cfg
        key, k_collect = jax.random.split(state.key)
        traj, reward, batch = self.collect_batch(state, k_collect)
        obs, returns = batch.obs, batch.returns
        values, baseline_state, baseline_metrics = self.baseline.fit(state.baseline_state, batch)
        values = jax.lax.stop_gradient(values)  # the one stop-gradient: b_t is a constant
        advantage = advantages(reward, returns, values, traj.mask, cfg.gamma, cfg.gae_lambda)
        if cfg.normalize_advantages:  # the policy's, not the metrics'
            policy_advantage = normalize(advantage, traj.mask)
        else:
            policy_advantage = advantage
        policy_params, algo_state, algo_metrics = self.algo.update(
            state.policy_params,
            state.algo_state,
            PolicyBatch(obs, traj.action, traj.log_prob, policy_advantage, traj.mask),
            state.iteration,
        )
        new_state = state.replace(
            policy_params=policy_params,
            algo_state=algo_state,
            obs_stats=state.obs_stats.update(traj.obs, traj.mask),
            baseline_state=baseline_state,
            iteration=state.iteration + 1,
            key=key,
        )
        metrics = iteration_metrics(
            traj, returns, values, advantage, algo_metrics, baseline_metrics
        )
        return new_state, metrics

    # --- testing ------------------------------------------------------------------------------
    def test_inputs(self) -> Any:
        """The ``num_test_inputs`` test input sequences (the test stream of ``test_seed``)."""
        return self.env.test_inputs(
            test_key(self.cfg.test_seed), self.env_params, self.cfg.num_test_inputs
        )

    def test_trajectories(self, policy: RolloutPolicy, test_inputs: Any) -> Trajectory:
        """One rollout of ``policy`` per test input, ``Trajectory [num_test_inputs, T]``, with
        the keys of the test stream: the same for every policy, so the scores are paired."""
        return rollout_test_inputs(
            self.env,
            self.env_params,
            policy,
            test_inputs,
            test_rollout_key(self.cfg.test_seed),
            unroll=self.cfg.unroll,
            early_exit=self.early_exit,
        )

    def test_returns(self, state: TrainState, test_inputs: Any) -> jax.Array:
        """The learned policy's (in ``eval_mode``) test return on each test input."""
        policy = self.policy(state.policy_params, state.obs_stats, self.cfg.eval_mode)
        return episode_returns(self.test_trajectories(policy, test_inputs))

    # --- chunks of iterations -----------------------------------------------------------------
    def chunk(
        self, state: TrainState, test_inputs: Any
    ) -> tuple[TrainState, dict, jax.Array, dict]:
        """``eval_every`` iterations (those past ``num_iterations`` are skipped), then a test.
        Also returns, per iteration, whether each part of the new state is finite (the
        divergence guard of ``idb_jax.loop.train``)."""
        self._traces[0] += 1
        total = self.cfg.num_iterations

        def body(state, _):
            new, metrics = self.iteration(state)
            keep = state.iteration < total
            new = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, state)
            return new, (metrics, finite_parts(new))

        state, (metrics, finite) = jax.lax.scan(body, state, None, length=self.cfg.eval_every)
        return state, metrics, self.test_returns(state, test_inputs), finite


STATE_PARTS = ("policy_params", "algo_state", "obs_stats", "baseline_state")


def iteration_metrics(
    traj: Trajectory,
    returns: jax.Array,
    values: jax.Array,
    advantage: jax.Array,
    algo_metrics: dict[str, jax.Array],
    baseline_metrics: dict[str, jax.Array],
) -> dict[str, jax.Array]:
    """An iteration's scalar metrics: the batch's, how well the baseline's values explain its
    returns, and the algorithm's and the baseline's own."""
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
        **baseline_metrics,
    }
    if "grad_norm" in algo_metrics:
        # Exactly zero: no step of any algorithm can move the policy (a saturated softmax
        # after too large a learning rate gives this from one iteration to the next); a
        # small but nonzero norm is ordinary convergence and is not flagged.
        metrics["policy_stalled"] = (algo_metrics["grad_norm"] == 0).astype(jnp.float32)
    return metrics


def check_trainable(cfg: TrainConfig, env: Any, params: Any) -> None:
    """Refuse, with a ``ValueError`` and before any work, a run that no training can learn:
    a discrete env with one action (every policy is the same policy: its gradient is exactly
    0), or rewards scaled by the env's hint (``reward_scale=None``) where the hint is off
    (``env.reward_scale_problem``)."""
    if env.discrete and env.num_actions(params) < 2:
        raise ValueError(
            f"{cfg.env} with env_kwargs {cfg.env_kwargs} has a single action, so every policy "
            f"is the same policy and there is nothing to learn (its policy gradient is exactly "
            f"0); give it at least 2 actions in env_kwargs (load_balance: num_servers >= 2). "
            f"The env itself runs with one (envs.make, its heuristics)"
        )
    problem = env.reward_scale_problem(params) if cfg.reward_scale is None else None
    if problem is not None:
        raise ValueError(
            f"{cfg.env}: reward_scale=None divides the rewards by the env's hint of a step's "
            f"reward ({env.reward_scale(params):.3g}), but {problem}. Change env_kwargs, or set "
            f"reward_scale (the size of a step's reward times the horizon 1 / (1 - gamma)), "
            f"which is used as given"
        )


def finite_parts(state: TrainState) -> dict[str, jax.Array]:
    """``{part: all its floating-point values are finite}`` for the learned parts of a state."""

    def finite(tree):
        leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves] or [jnp.array(True)]))

    return {name: finite(getattr(state, name)) for name in STATE_PARTS}


__all__ = [
    "STATE_PARTS",
    "TrainState",
    "Trainer",
    "check_trainable",
    "finite_parts",
    "iteration_metrics",
]
