"""Train a policy from the shell: ``python train.py --env load_balance --baseline meta``.

Every field of ``idb_jax.TrainConfig`` is a flag (``--help`` lists them with defaults). At the
end it prints the test reward of the learned policy next to the heuristics' on the same unseen
inputs.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import tyro

from idb_jax import TrainConfig, train


def report(cfg: TrainConfig, result) -> str:
    final = np.asarray(result.evaluations["test_return"])[..., -1, :]
    rows = [("policy (" + f"{cfg.algo}, {cfg.baseline})", final.mean(), final.std())]
    rows += [(name, r.mean(), r.std()) for name, r in result.heuristics.items()]
    rows.sort(key=lambda r: -r[1])
    width = max(len(r[0]) for r in rows)
    lines = [f"test reward on {cfg.num_test_inputs} unseen input sequences of {cfg.env}:"]
    lines += [f"  {'':{width}}  {'mean':>14}  {'std':>12}"]
    lines += [f"  {name:{width}}  {mean:14.1f}  {std:12.1f}" for name, mean, std in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    cfg = tyro.cli(TrainConfig, args=argv, description=__doc__)
    start = time.time()

    def progress(iteration: int, info: dict) -> None:
        rate = info["env_steps"] / max(time.time() - start, 1e-9)
        print(
            f"iteration {iteration:6d}/{cfg.num_iterations}  train return "
            f"{info['train_return']:12.1f}  test return {info['test_return']:12.1f}  "
            f"{rate:10.0f} env steps/s",
            flush=True,
        )

    result = train(cfg, progress_fn=progress)
    print(report(cfg, result))


if __name__ == "__main__":
    main(sys.argv[1:])
