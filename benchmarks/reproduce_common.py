"""What the paper-reproduction scripts share: one vmapped multi-seed run per baseline."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from idb_jax import TrainConfig, Trainer, TrainResult, from_preset, train


def baseline_config(env: str, env_kwargs: dict, baseline: str, args: Any) -> TrainConfig:
    """The env's preset (``idb_jax.presets``) for one baseline: ``args.seeds`` seeds, tested on
    100 unseen inputs every ``args.eval_every`` iterations; ``args.entropy_start``,
    ``args.entropy_decay_iterations`` and ``args.eval_mode`` override the preset's where given
    (not None)."""
    overrides = {
        name: getattr(args, name)
        for name in ("entropy_start", "entropy_decay_iterations", "eval_mode")
        if getattr(args, name, None) is not None
    }
    return from_preset(
        env,
        env_kwargs=env_kwargs,
        baseline=baseline,
        seed=args.seed,
        num_seeds=args.seeds,
        num_iterations=args.iterations,
        eval_every=args.eval_every,
        num_test_inputs=100,
        **overrides,
    )


def train_baseline(cfg: TrainConfig) -> tuple[dict, dict[str, np.ndarray], Trainer, TrainResult]:
    """One vmapped multi-seed run: its record for the JSON, the heuristics' test returns on the
    same test inputs (``[num_test_inputs]`` each), the trainer and the ``TrainResult``."""
    trainer = Trainer(cfg)
    t0 = time.perf_counter()
    result = train(cfg, trainer=trainer)
    seconds = time.perf_counter() - t0
    iterations = result.evaluations["iteration"]
    # [S, E, inputs], also when num_seeds == 1 (where train() drops the seed axis)
    test = np.asarray(result.evaluations["test_return"]).reshape(
        cfg.num_seeds, len(iterations), -1
    )  # -1: num_test_inputs, or one session per trace (abr's test_sessions="per_trace")
    per_seed = test.mean(-1)
    final = per_seed[:, -1]
    record = {
        "iteration": iterations.tolist(),
        "env_steps": (iterations * trainer.steps_per_iteration).tolist(),
        "test_return_per_seed": per_seed.tolist(),
        "final_test_return_per_input": test[:, -1].tolist(),
        "final_mean": float(final.mean()),
        "final_std_over_seeds": float(final.std()),
        "best_mean": float(per_seed.mean(0).max()),
        "seconds": seconds,
    }
    return record, result.heuristics, trainer, result
