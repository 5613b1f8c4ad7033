"""``TrainConfig``: every hyperparameter of a run, validated on construction.

Defaults are the paper's (appendix K) for the discrete environments; docs/CONFIG.md says where
and why a default departs from it. The dataclass is also ``train.py``'s command line: each
field's docstring is its ``--help``; ``idb_jax.config_checks`` holds the checks of the values.
The two import nothing else of ``idb_jax``: the ``Literal`` choices of ``algo`` and
``baseline`` equal the registries' keys (a test keeps them so).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import envs  # the registry only; environments import lazily
from envs.typecheck import INT32
from envs.typecheck import check as check_type
from idb_jax.config_checks import SEEDS, validate

Algo = Literal["a2c", "ppo", "trpo"]
Baseline = Literal[
    "state", "group", "group_residual", "multi", "meta", "meta_head", "lstm", "future"
]
# One preset per environment, named after it (``idb_jax.presets`` holds their values).
Preset = Literal[
    "load_balance",
    "load_balance_2",
    "grid_world_1d",
    "abr",
    "walker2d_wind",
    "walker2d_wind_pomdp",
    "halfcheetah_tiles",
    "arm7dof_tracking",
]
PRESETS_NAMES: tuple[str, ...] = typing.get_args(Preset)
ALGOS: tuple[str, ...] = typing.get_args(Algo)  # in the registry's order
BASELINES: tuple[str, ...] = typing.get_args(Baseline)
# Checked as strings by type and against the choices by ``validate``, whose message names them.
_CHOICES = {"algo": str, "baseline": str, "preset": str | None}
# The seeds' range; every other integer field must fit int32 (``envs.typecheck.INT32``).
_INT_RANGES = {"seed": SEEDS, "test_seed": SEEDS}


@dataclass(frozen=True)
class TrainConfig:
    # --- what to train ---
    preset: Preset | None = None
    """Start from this environment's hyperparameters (sets --env too, which must then stay
    the preset's; idb_jax.presets); other flags override them. Recorded in config.json."""
    env: str = "load_balance"
    """Environment name (see envs.registered())."""
    algo: Algo = "a2c"
    """Policy-gradient algorithm: a2c, ppo or trpo."""
    baseline: Baseline = "state"
    """state V(s); group (mean of the other rollouts of an input); multi (N value networks, N
    fixed inputs); meta (Algorithm 1's MAML network); lstm V(s, z_{t:}); ours: meta_head,
    group_residual, future (V(s, z_{t:}) from summaries of the future inputs; docs/CONFIG.md)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Overrides of the environment's default parameters, as JSON on the command line, e.g.
    --env-kwargs '{"num_jobs": 100}'."""
    physics: Literal["auto", "c", "mjx"] = "auto"
    """MuJoCo envs: MuJoCo's C engine (c, CPU only), MJX (mjx) or auto (c when JAX computes on
    the CPU); config.json records the backend a run got."""
    physics_threads: int | None = None
    """MuJoCo envs with physics c: host threads that step the batch (None: the CPUs)."""
    seed: int = 0
    """Training seed (policy init, inputs, actions)."""
    num_seeds: int = 1
    """Train this many seeds (seed, seed+1, ...) in one vmapped program."""

    # --- how much ---
    num_iterations: int = 2000
    """Training iterations (policy updates)."""
    num_inputs: int = 4
    """n: input sequences drawn per iteration."""
    rollouts_per_input: int = 4
    """k: rollouts replaying each input sequence (n * k rollouts per iteration)."""

    # --- the policy update ---
    gamma: float = 0.995
    """Discount factor."""
    gae_lambda: float = 1.0
    """GAE lambda of the advantages; 1: G_t - b_t, the paper's setting (GAE off)."""
    learning_rate: float = 1e-3
    """Policy learning rate (Adam)."""
    entropy_start: float = 0.01
    """Entropy bonus weight at iteration 0 (the paper: 1; why 0.01: docs/CONFIG.md)."""
    entropy_end: float = 1e-3
    """Entropy bonus weight after entropy_decay_iterations (linear decay)."""
    entropy_decay_iterations: int = 10_000
    """Iterations over which the entropy weight decays."""
    hidden_sizes: tuple[int, ...] = (64, 32)
    """Hidden layer sizes of the policy and value networks."""
    policy_network: Literal["mlp", "pensieve"] = "mlp"
    """The policy: an MLP of hidden_sizes, or (abr only) Pensieve's network, 1-D convolutions
    over the 8-chunk histories."""
    reward_scale: float | None = None
    """Rewards are divided by this before computing returns; None: the env's typical reward
    (env.reward_scale) times the effective horizon 1 / (1 - gamma), so returns are O(1)."""
    normalize_observations: bool = True
    """Running mean/std normalization of observations for the policy and the baselines."""
    normalize_advantages: bool = False
    """Scale advantages to unit standard deviation over the batch before the policy step."""
    max_grad_norm: float | None = 10.0
    """Clip the policy gradient's global norm (None: no clipping)."""

    # --- ppo and trpo ---
    ppo_clip: float = 0.2
    """ppo: clip the probability ratio to [1 - ppo_clip, 1 + ppo_clip]."""
    ppo_epochs: int = 4
    """ppo: passes over each batch."""
    ppo_minibatches: int = 4
    """ppo: minibatches per pass (each gets an equal share of the valid steps)."""
    trpo_max_kl: float = 0.01
    """trpo: trust region, the bound on the mean KL(pi_old || pi_new) of a step."""
    trpo_cg_iterations: int = 10
    """trpo: conjugate-gradient iterations for the natural-gradient direction."""
    trpo_cg_damping: float = 0.1
    """trpo: damping added to the Fisher-vector products."""
    trpo_fisher_every: int = 5
    """trpo: the Fisher-vector products average over at most 1 in this many of the batch's step
    slots (every valid step while fewer are valid; OpenAI's trpo_mpi: every 5th step)."""
    trpo_chunk_steps: int | None = 1024
    """trpo: the update visits the batch's valid steps only, this many at a time, so that it
    costs the steps taken rather than the step slots (None: one pass over every slot, padding
    included; the same update up to floating-point rounding)."""
    trpo_backtrack_steps: int = 10
    """trpo: line-search tries, each shrinking the step by trpo_backtrack_ratio."""
    trpo_backtrack_ratio: float = 0.5
    """trpo: line-search shrink factor, in (0, 1)."""

    # --- baselines ---
    value_learning_rate: float = 1e-3
    """Learning rate of the state, multi, lstm and future value networks (Adam)."""
    value_time_frequencies: int = 8
    """state, multi, meta(_head), lstm, future: value networks also read t / T and sin, cos of
    it at this many frequencies (0: the observation alone)."""
    value_huber_delta: float | None = 1.0
    """state, multi, meta(_head), lstm, future: fit value networks with Huber's loss of this
    width, in scaled return units (None: squared error)."""
    value_epochs: int = 1
    """state, multi, lstm, future: Adam steps on each batch."""
    num_value_networks: int = 10
    """multi: N, the size of the input pool (the input sequences fixed before training) and so
    the number of value networks."""
    inner_steps: int = 5
    """meta, meta_head: plain SGD steps of the MAML inner loop."""
    inner_learning_rate: float = 1e-2
    """meta(_head): inner-loop SGD learning rate on the mean loss (the paper: 1e-4 on a summed loss;
    docs/CONFIG.md)."""
    meta_learning_rate: float = 1e-3
    """meta, meta_head: learning rate of the meta value network (Adam)."""
    inner_max_grad_norm: float | None = 10.0
    """meta(_head): clip each inner SGD step's gradient to this global norm (None: no clipping)."""
    first_order: bool = False
    """meta, meta_head: first-order MAML (no second derivatives) instead of full MAML."""
    inner_sample_steps: int | None = 128
    """meta(_head): fit the inner SGD steps on this many randomly chosen valid steps per rollout
    (None: all of them); the outer loss and the baseline values always use every step."""
    meta_head_strength: float = 0.1
    """meta_head: the per-step bias's initial ridge strength, in rollouts' worth of evidence for
    the meta-learned profile (meta-learned from there)."""
    lstm_size: int = 32
    """lstm: hidden size of the LSTM that reads the future input sequence."""
    lstm_future_decays: tuple[float, ...] = (0.5, 0.9, 0.98, 0.995)
    """lstm: also feed the value MLP the discounted means of the input features from t on, at
    these decays (horizons of about 1 / (1 - decay) steps); empty: the LSTM's state alone."""
    future_horizons: tuple[int, ...] = (1, 4, 16, 64)
    """future: feed the value network the mean of every input feature over the next h steps,
    for each of these h (load balancing: the work arriving within the next h jobs)."""
    future_decays: tuple[float, ...] = (0.9, 0.98, 0.995)
    """future: and the discounted means of the input features from t on, at these decays."""
    future_conv_channels: int = 8
    """future: channels of a learned 1-D convolution over z_{t:} that looks only forward
    (0: none, the fixed summaries alone)."""
    future_conv_dilations: tuple[int, ...] = (1, 4, 16)
    """future: one convolution layer (kernel 4) per dilation; the output at t reads inputs t to
    t + 3 * sum(dilations)."""

    # --- evaluation ---
    num_test_inputs: int = 100
    """Unseen input sequences of the test set."""
    test_seed: int = 12345
    """Seed of the test inputs; training never draws from its stream."""
    eval_every: int = 100
    """Evaluate on the test inputs every this many iterations."""
    eval_mode: Literal["sample", "greedy"] = "sample"
    """Test with actions sampled from the policy or with its most likely action (greedy)."""
    heuristics: Literal["all", "deployable", "none"] = "all"
    """The env's heuristics tested beside the policy at the start of a run (heuristics.json,
    the figures' lines) and by evaluate: all; deployable (no oracle: abr's oracle_mpc, which
    reads the future trace, takes minutes on a CPU); or none."""

    # --- speed ---
    unroll: int = 1
    """lax.scan unroll of the rollout loop (larger can be faster on CPU)."""
    early_exit: bool | None = None
    """Stop stepping a batch once all its episodes have ended (None: on where episodes can end
    early, the walker)."""

    def __post_init__(self) -> None:
        for name, value in conform_fields(self).items():
            object.__setattr__(self, name, value)  # e.g. a JSON list as the declared tuple
        validate(self)
        env_kwargs = _explicit_test_sessions(self.env, self.env_kwargs, "per_trace")
        if env_kwargs is not self.env_kwargs:
            object.__setattr__(self, "env_kwargs", env_kwargs)

    @property
    def rollouts_per_iteration(self) -> int:
        return self.num_inputs * self.rollouts_per_input

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def make_env(self) -> envs.InputDrivenEnv:
        """``envs.make`` of this config's env, its ``env_kwargs`` and, for a MuJoCo env, its
        ``physics`` and ``physics_threads`` (``env_kwargs`` may give them too, consistently)."""
        kwargs = dict(self.env_kwargs)
        if envs.has_physics(self.env):
            if self.physics != "auto":
                kwargs["physics"] = self.physics
            if self.physics_threads is not None:
                kwargs["physics_threads"] = self.physics_threads
        return envs.make(self.env, **kwargs)

    # --- files ---
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values, every field (so a saved file documents the whole run)."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        """The inverse of ``to_dict``; missing fields take their defaults, unknown ones are an
        error (a typo in a config file must not be silently ignored)."""
        values = migrated(values)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(
                f"unknown TrainConfig field(s) {', '.join(unknown)}; the fields are: "
                f"{', '.join(sorted(names))}"
            )
        return cls(**values)  # each value checked against its annotation in __post_init__

    def to_json(self) -> str:
        """The text of a config file (``load`` reads it; ``idb_jax.runs.save_config`` writes it)."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file {path} does not exist")
        try:
            values = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"config file {path} is not valid JSON: {e}") from None
        if not isinstance(values, dict):
            raise ValueError(f"config file {path} must hold a JSON object of TrainConfig fields")
        try:
            return cls.from_dict(values)
        except ValueError as e:
            raise ValueError(f"config file {path}: {e}") from None

    def differences(self, other: TrainConfig) -> dict[str, tuple[Any, Any]]:
        """``{field: (self's value, other's value)}`` for the fields that differ."""
        a, b = self.to_dict(), other.to_dict()
        return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


def _explicit_test_sessions(env: Any, env_kwargs: Any, default: str) -> Any:
    """``env_kwargs`` of an ``abr`` config with a ``test_trace_dir`` but no ``test_sessions``,
    with ``test_sessions=default`` added (a new dict); any other ``env_kwargs`` as it is.

    Every config built now says how it tests on a ``test_trace_dir`` (``"per_trace"``, the
    env's default there, unless given), so that a saved config keeps its test set whatever
    the default, and a file without the field is one written before it existed."""
    if (
        env == "abr"
        and isinstance(env_kwargs, dict)
        and env_kwargs.get("test_trace_dir") is not None
        and "test_sessions" not in env_kwargs
    ):
        return {**env_kwargs, "test_sessions": default}
    return env_kwargs


def migrated(values: dict[str, Any]) -> dict[str, Any]:
    """Config files of older versions, as today's fields:

    - before 2026-12-18 they had ``meta_step_head`` (default true): ``meta`` with it on is
      today's ``meta_head``; with it off, ``meta`` (Algorithm 1) as before;
    - an ``abr`` run with a ``test_trace_dir`` in ``env_kwargs`` and no ``test_sessions`` tested
      on ``num_test_inputs`` draws (trace, offset) from its traces, before one session per
      trace became the default: it keeps ``test_sessions="sample"``, so that it resumes, and
      runs again, on the test set it had."""
    values = dict(values)
    if values.pop("meta_step_head", False) and values.get("baseline", "state") == "meta":
        values["baseline"] = "meta_head"
    if "env_kwargs" in values:
        values["env_kwargs"] = _explicit_test_sessions(
            values.get("env"), values["env_kwargs"], "sample"
        )
    return values


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value


@functools.cache
def field_types() -> dict[str, Any]:
    """``TrainConfig``'s fields and their annotations (resolved; ``Annotated`` extras off)."""
    hints = typing.get_type_hints(TrainConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(TrainConfig)}


def conform_fields(cfg: TrainConfig) -> dict[str, Any]:
    """Check every field against its annotation (``envs.typecheck``: Literal choices, bool vs
    int, numbers in strings, lists of ints, ``X | None``, floats finite in float32, integers in
    int32, seeds in ``SEEDS``); returns the fields whose value must be stored in its declared
    type (an int for a float, a list for a tuple). Raises one ``ValueError`` line naming the
    field, what it allows and the value."""
    changed = {}
    for name, hint in field_types().items():
        value = getattr(cfg, name)
        hint = _CHOICES.get(name, hint)
        conformed = check_type("", name, value, hint, _INT_RANGES.get(name, INT32))
        if type(conformed) is not type(value) or conformed != value:
            changed[name] = conformed
    return changed
