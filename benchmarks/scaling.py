"""Scaling over the devices of one host: the same seed sweep on one device and on all of
them, in one process: env steps per second, per-device efficiency and equality of results.

    python benchmarks/scaling.py                        # every local device (GPUs, or CPU)
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python benchmarks/scaling.py --quick

Per-device efficiency = (rate on D devices / D) / (rate on one device); the seeds are
independent programs, so the seed axis shards with no communication and the efficiency is
what the hardware gives (target on GPUs: >= 0.85). The learned metrics of both runs must
agree to float rounding. On a CPU with forced host devices the devices share the same cores,
so this checks the code path and the equality, not speed.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from idb_jax import TrainConfig, Trainer, train

WORKLOADS = {
    "load_balance_meta": dict(env="load_balance", baseline="meta"),
    "walker2d_wind_ppo_meta": dict(
        env="walker2d_wind",
        algo="ppo",
        baseline="meta",
        gamma=0.99,
        hidden_sizes=(128, 64),
        learning_rate=3e-4,
        entropy_start=0.0,
        entropy_end=0.0,
    ),
}


def measure(cfg: TrainConfig, devices: list) -> tuple[float, dict]:
    """Env steps per second over every chunk after the first (which compiles)."""
    trainer = Trainer(cfg)
    marks = []
    result = train(
        cfg,
        trainer=trainer,
        devices=devices,
        progress_fn=lambda it, info: marks.append((time.perf_counter(), info["env_steps"])),
    )
    (t0, s0), (t1, s1) = marks[0], marks[-1]
    rate = (s1 - s0) * cfg.num_seeds / max(t1 - t0, 1e-9)
    return rate, result.metrics


def run(name: str, args) -> dict:
    changes = dict(WORKLOADS[name])
    if args.quick:
        kwargs = {"num_jobs": 50} if changes["env"] == "load_balance" else {"episode_length": 32}
        changes.update(env_kwargs=kwargs, num_test_inputs=4, hidden_sizes=(16, 8))
    cfg = TrainConfig(
        **changes,
        num_seeds=args.seeds,
        num_iterations=args.chunks * args.eval_every,
        eval_every=args.eval_every,
    )
    devices = jax.devices()
    one_rate, one = measure(cfg, devices[:1])
    all_rate, every = measure(cfg, devices)
    worst = max(float(np.max(np.abs(every[k] - v) / (np.abs(v) + 1e-6))) for k, v in one.items())
    return {
        "devices": len(devices),
        "device_kind": devices[0].device_kind,
        "seeds": args.seeds,
        "steps_per_s_one_device": one_rate,
        "steps_per_s_all_devices": all_rate,
        "per_device_efficiency": all_rate / len(devices) / one_rate,
        "max_relative_metric_difference": worst,
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--workloads", nargs="+", default=["load_balance_meta"], choices=WORKLOADS)
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--chunks", type=int, default=4, help="timed: all but the first")
    p.add_argument("--eval-every", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="small shapes (CPU)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    out = {name: run(name, args) for name in args.workloads}
    for name, r in out.items():
        print(
            f"{name}: {r['devices']} x {r['device_kind']}, {r['seeds']} seeds: "
            f"{r['steps_per_s_one_device']:,.0f} env steps/s on one device, "
            f"{r['steps_per_s_all_devices']:,.0f} on all; per-device efficiency "
            f"{r['per_device_efficiency']:.2f}; results differ by at most "
            f"{r['max_relative_metric_difference']:.1e} (relative)"
        )
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
