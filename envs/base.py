"""The input-driven environment interface: what every environment of ``envs`` implements.

A pure, stateless gymnax-style environment whose exogenous input sequence ``z`` is explicit
data: ``sample_inputs`` draws one and ``reset(key, params, inputs)`` replays it, so the same
``z`` can drive any number of rollouts. ``step`` never auto-resets: after ``done`` it keeps
returning ``done=True``, a zero reward and the final observation. The full contract, method
by method: docs/ENVS.md, "The contract".
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

PyTree = Any


class InputDrivenEnv(abc.ABC):
    """Base class of every environment in ``envs``.

    Subclasses set ``name`` and ``discrete`` and implement the abstract methods. Everything
    that takes ``params`` is pure and traceable; ``make_params`` and ``validate_inputs`` run on
    the host and raise ``ValueError`` for bad values before any compiled work starts.
    """

    name: ClassVar[str]
    discrete: ClassVar[bool]
    reward_description: ClassVar[str] = "total reward per episode (higher is better)"
    """What an episode's total reward measures, with its unit: the caption of result tables."""

    def __init__(self, **overrides: Any):
        self._default_params = self.make_params(**overrides)

    # --- parameters and inputs -------------------------------------------------------------
    @property
    def default_params(self) -> PyTree:
        """The environment's parameters, with the overrides given to ``envs.make``."""
        return self._default_params

    @abc.abstractmethod
    def make_params(self, **overrides: Any) -> PyTree:
        """Build validated parameters; raises ``ValueError`` naming a bad field."""

    @abc.abstractmethod
    def sample_inputs(self, key: jax.Array, params: PyTree) -> PyTree:
        """Draw ONE exogenous input sequence (a pytree whose leading axis is time)."""

    def validate_inputs(self, inputs: PyTree, params: PyTree) -> None:  # noqa: B027
        """Check a user-given input sequence on the host; raises ``ValueError``."""

    def test_inputs(self, key: jax.Array, params: PyTree, num: int) -> PyTree:
        """``num`` input sequences for testing, batched on a leading axis.

        By default fresh draws from ``key`` (which training never uses); environments with a
        held-out data set (``abr``'s test traces) override this.
        """
        return jax.vmap(lambda k: self.sample_inputs(k, params))(jax.random.split(key, num))

    def describe_test_set(self, params: PyTree, num: int) -> str | None:
        """What ``num`` test inputs of ``test_inputs`` are, in words, for a result table's
        caption (None: fresh draws of ``sample_inputs``, nothing to say beyond their number)."""
        return None

    def input_data(self, params: PyTree) -> dict[str, dict[str, str]]:
        """The files the inputs come from, ``{parameter: {"path": ..., "sha256": ...}}``: what
        a run records of its data (none by default: inputs drawn from a model)."""
        return {}

    may_end_early: ClassVar[bool] = False
    """Whether an episode can end before ``episode_length`` (a walker that falls): training then
    stops each batch of rollouts once all its episodes have ended (``TrainConfig.early_exit``)."""

    # --- dynamics ---------------------------------------------------------------------------
    @abc.abstractmethod
    def reset(self, key: jax.Array, params: PyTree, inputs: PyTree) -> tuple[jax.Array, PyTree]:
        """Start an episode that replays ``inputs``; returns ``(obs, state)``."""

    @abc.abstractmethod
    def step(
        self, key: jax.Array, state: PyTree, action: jax.Array, params: PyTree
    ) -> tuple[jax.Array, PyTree, jax.Array, jax.Array, dict[str, jax.Array]]:
        """Advance one decision; returns ``(obs, state, reward, done, info)``."""

    # --- sizes ------------------------------------------------------------------------------
    @abc.abstractmethod
    def observation_size(self, params: PyTree) -> int:
        """Length of the flat float32 observation vector."""

    def num_actions(self, params: PyTree) -> int:
        """Number of discrete actions (discrete environments only)."""
        raise TypeError(f"{self.name} has a continuous action space: use action_size")

    def action_size(self, params: PyTree) -> int:
        """Dimension of the continuous action (continuous environments only)."""
        raise TypeError(f"{self.name} has a discrete action space: use num_actions")

    @abc.abstractmethod
    def episode_length(self, params: PyTree) -> int:
        """The most decisions an episode can take (a static int): rollouts scan this long."""

    # --- what input-dependent baselines may see ----------------------------------------------
    @abc.abstractmethod
    def input_features(self, inputs: PyTree, params: PyTree) -> jax.Array:
        """Per-decision features of the input sequence, ``f32[episode_length, F]``.

        Row ``t`` describes the exogenous input that drives decision ``t``; a baseline that
        sees ``z_{t:}`` reads rows ``t`` onwards (the LSTM baseline of appendix G). The policy
        never sees these.
        """

    def input_feature_size(self, params: PyTree) -> int:
        # the key is made inside the traced function: a key made outside compiles its seeding
        inputs = jax.eval_shape(lambda: self.sample_inputs(jax.random.key(0), params))
        shape = jax.eval_shape(lambda z: self.input_features(z, params), inputs).shape
        return int(shape[-1])

    def reward_scale(self, params: PyTree) -> float:
        """A typical magnitude of one reward, so that agents can scale returns to O(1).

        Only a hint for agents (``TrainConfig.reward_scale`` defaults to it); the env's own
        rewards are never scaled.
        """
        return 1.0

    def nan_reward_cause(self, params: PyTree) -> str | None:
        """Why this env's rewards can be NaN by design (an episode outgrew a fixed capacity),
        for the trainer to say when it stops on a NaN return; None: they never are."""
        return None

    def reward_scale_problem(self, params: PyTree) -> str | None:
        """Why ``reward_scale(params)`` is no typical reward for these parameters, naming them
        (None, by default: it is one). Training by that hint (``TrainConfig.reward_scale=None``)
        is then refused before any work; a ``reward_scale`` given is used as given."""
        return None

    def __repr__(self) -> str:
        return f"envs.make({self.name!r})"


def where_done(done: jax.Array, old: PyTree, new: PyTree) -> PyTree:
    """Keep ``old`` where the episode had already ended (``step`` after ``done``)."""
    return jax.tree.map(lambda o, n: jnp.where(done, o, n), old, new)
