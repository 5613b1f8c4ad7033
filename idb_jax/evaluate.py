"""Test reward on unseen input sequences, for a learned policy and every heuristic.

The test inputs come from ``cfg.test_seed`` through a stream that training never draws from
(``trainer.test_key``), or from the environment's held-out set where it has one; each test
input is rolled out once, with the same keys for every policy, so the scores are paired.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from idb_jax.config import TrainConfig
from idb_jax.trainer import Trainer, evaluate_heuristics, test_key


def evaluate(
    cfg: TrainConfig,
    params: Any,
    num_inputs: int | None = None,
    heuristics: bool = True,
) -> dict[str, dict[str, float]]:
    """Mean and standard deviation of the test return of ``params`` and of the heuristics.

    ``params`` is ``TrainResult.params`` of a single-seed run: ``(policy_params, obs_stats)``.
    Returns ``{"policy": {"mean": ..., "std": ..., "returns": [...]}, heuristic: {...}}``.
    """
    cfg = cfg if num_inputs is None else cfg.replace(num_test_inputs=num_inputs)
    trainer = Trainer(cfg)
    test_inputs = trainer.test_inputs()
    policy_params, obs_stats = params
    run = jax.jit(lambda p, s, z: trainer.evaluate_policy(trainer.policy(p, s, cfg.eval_mode), z))
    scores = {"policy": np.asarray(run(policy_params, obs_stats, test_inputs))}
    if heuristics:
        scores.update(evaluate_heuristics(trainer, test_inputs))
    return {
        name: {"mean": float(r.mean()), "std": float(r.std()), "returns": r.tolist()}
        for name, r in scores.items()
    }


__all__ = ["evaluate", "test_key"]
