"""What stops or flags a run between its chunks: a NaN or inf (``TrainingDiverged``), and a
policy gradient stuck at exactly 0 (``PolicyStalledWarning``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np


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


def env_hint(trainer: Any) -> str:
    """``_ENV_HINT``, after the env's own reason for NaN rewards if it has one."""
    cause = trainer.env.nan_reward_cause(trainer.env_params)
    return (
        _ENV_HINT
        if cause is None
        else f"Perhaps {cause}. Else: {_ENV_HINT[0].lower()}{_ENV_HINT[1:]}"
    )


def first_bad(metrics: dict[str, np.ndarray], finite: dict[str, np.ndarray]) -> tuple | None:
    """``(iteration offset in the chunk, seed, quantity)`` of the first non-finite value."""
    bad = []
    for name, values in metrics.items():
        seeds, iters = np.nonzero(~np.isfinite(values))
        bad += [(int(i), int(s), name) for s, i in zip(seeds, iters, strict=True)]
    for name, ok in finite.items():
        seeds, iters = np.nonzero(~ok)
        bad += [(int(i), int(s), name) for s, i in zip(seeds, iters, strict=True)]
    return min(bad) if bad else None


def finite_members(tree: Any, members: int) -> np.ndarray:
    """``[members]``: whether each member's floating-point values in ``tree`` (leaves with a
    leading member axis, already on the host) are all finite."""
    ok = np.ones(members, bool)
    for leaf in jax.tree.leaves(tree):
        value = np.asarray(leaf)
        if np.issubdtype(value.dtype, np.inexact):
            ok &= np.isfinite(value.reshape(members, -1)).all(1)
    return ok
