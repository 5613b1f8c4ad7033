"""Train a policy from the shell: ``python train.py --env load_balance --baseline meta``.

Every field of ``idb_jax.TrainConfig`` is a flag (``--help`` lists them with defaults), plus
the run options below. Each run writes a run folder (config, metrics as JSONL and CSV,
evaluations, checkpoints, plots; see ``idb_jax.runs``) and prints where it is; at the end it
prints the test reward of the learned policy next to the heuristics' on the same unseen inputs.

    python train.py --env load_balance_2 --baseline group --num-seeds 3
    python train.py --save-config my.json --baseline meta      # write a config, run nothing
    python train.py --config my.json --seed 7                  # run it, overriding a field
    python train.py --resume runs/load_balance-a2c-meta-...    # continue a stopped run
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from idb_jax import TrainConfig


@dataclass(frozen=True)
class RunOptions:
    config: Path | None = None
    """Start from the TrainConfig in this JSON file (e.g. a run's config.json); flags given
    alongside override its fields."""
    save_config: Path | None = None
    """Write the config (after the flags) to this JSON file and exit without training."""
    resume: Path | None = None
    """Continue the run in this folder from its last checkpoint, with its config.json; the
    only flag that may change is --num-iterations (to extend the run; never below the
    iterations it has done)."""
    run_dir: Path | None = None
    """The run folder (default: RUNS_ROOT/ENV-ALGO-BASELINE-DATE-TIME)."""
    runs_root: Path = Path("runs")
    """Where new run folders go when --run-dir is not given."""
    checkpoint_every: int = 1
    """Checkpoint every this many evaluations (each eval_every iterations); the last
    iteration is always checkpointed."""
    tensorboard: bool = False
    """Also log to RUN/tensorboard (needs pip install -e '.[tensorboard]')."""
    progress: Literal["auto", "bar", "lines", "none"] = "auto"
    """auto: a progress bar on a terminal, one line per evaluation otherwise."""
    sweep: tuple[str, ...] = ()
    """FIELD=V1,V2,... (repeatable): train every combination of these values x --num-seeds
    seeds in one program, e.g. --sweep entropy_start=1,0.1 learning_rate=1e-3,3e-4. Fields:
    learning rates, entropy_start/end, ppo_clip, trpo_max_kl, trpo_cg_damping."""


@dataclass(frozen=True)
class Command:
    cfg: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=TrainConfig)
    run: Annotated[RunOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=RunOptions)


def report(cfg: TrainConfig, result) -> str:
    final = np.asarray(result.evaluations["test_return"])[..., -1, :]
    rows = [("policy (" + f"{cfg.algo}, {cfg.baseline})", final.mean(), final.std())]
    rows += [(name, r.mean(), r.std()) for name, r in result.heuristics.items()]
    rows.sort(key=lambda r: -r[1])
    width = max(len(r[0]) for r in rows)
    seeds = f", {cfg.num_seeds} seeds" if cfg.num_seeds > 1 else ""
    lines = [f"test reward on {cfg.num_test_inputs} unseen input sequences of {cfg.env}{seeds}:"]
    lines += [f"  {'':{width}}  {'mean':>14}  {'std':>12}"]
    lines += [f"  {name:{width}}  {mean:14.1f}  {std:12.1f}" for name, mean, std in rows]
    if cfg.num_seeds > 1:
        per_seed = final.mean(-1)
        lines += [
            f"  policy mean over seeds {per_seed.mean():.1f}, std over seeds {per_seed.std():.1f}"
        ]
    return "\n".join(lines)


def sweep_report(cfg: TrainConfig, result) -> str:
    final = np.asarray(result.evaluations["test_return"])[:, -1, :].mean(-1)
    per_setting = final.reshape(len(result.sweep.settings), cfg.num_seeds)
    lines = [f"final test reward on {cfg.num_test_inputs} unseen inputs, mean (std) over seeds:"]
    for setting, scores in zip(result.sweep.settings, per_setting, strict=True):
        name = ", ".join(f"{k}={v:g}" for k, v in setting.items())
        lines.append(f"  {name:40s} {scores.mean():14.1f} ({scores.std():.1f})")
    lines += [f"  {n:40s} {r.mean():14.1f}" for n, r in result.heuristics.items()]
    return "\n".join(lines)


def parse_sweep(items: tuple[str, ...]) -> dict[str, list[float]]:
    sweep = {}
    for item in items:
        name, sep, values = item.partition("=")
        try:
            if not sep:
                raise ValueError
            sweep[name.strip().replace("-", "_")] = [float(v) for v in values.split(",")]
        except ValueError:
            raise ValueError(
                f"--sweep takes FIELD=V1,V2,... with numbers, e.g. entropy_start=1,0.1; "
                f"got {item!r}"
            ) from None
    return sweep


def parse(argv: list[str]) -> tuple[TrainConfig, RunOptions]:
    """Flags over a config file (or a resumed run's config) over the defaults; checks that
    a resume changes nothing but ``num_iterations``."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=Path)
    pre.add_argument("--resume", type=Path)
    known, _ = pre.parse_known_args(argv)
    base = TrainConfig()
    if known.resume is not None:
        config = known.resume / "config.json"
        if not config.is_file():
            raise FileNotFoundError(f"cannot resume {known.resume}: it has no config.json")
        base = TrainConfig.load(config)
    elif known.config is not None:
        base = TrainConfig.load(known.config)
    cmd = tyro.cli(Command, args=argv, default=Command(cfg=base), description=__doc__)
    cfg, run = cmd.cfg, cmd.run
    if run.resume is not None:
        changed = {k: v for k, v in base.differences(cfg).items() if k != "num_iterations"}
        if changed:
            listed = ", ".join(f"{k} ({a!r} -> {b!r})" for k, (a, b) in changed.items())
            raise ValueError(
                f"--resume continues {run.resume} with its own config; only --num-iterations "
                f"may change, but these differ: {listed}"
            )
        if run.config is not None or run.run_dir is not None or run.sweep:
            raise ValueError(
                "--resume takes the run's folder, config and sweep; drop --config, --run-dir "
                "and --sweep"
            )
    if run.checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {run.checkpoint_every}")
    return cfg, run


def main(argv: list[str] | None = None) -> int:
    import envs
    from idb_jax import train
    from idb_jax.checkpoint import CheckpointMismatch
    from idb_jax.progress import Progress
    from idb_jax.runs import (
        check_resume,
        check_writable,
        default_run_dir,
        read_sweep,
        sweep_from_settings,
    )
    from idb_jax.sharding import maybe_initialize_distributed
    from idb_jax.trainer import TrainingDiverged, check_sweep

    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg, run = parse(argv)
        if run.save_config is not None:
            print(f"config written to {cfg.save(run.save_config)}")
            return 0
        if run.resume is not None:
            sweep = sweep_from_settings(read_sweep(run.resume))
        else:
            sweep = parse_sweep(run.sweep)
        check_sweep(cfg, sweep)  # the fields and values, before any work
        envs.make(cfg.env, **cfg.env_kwargs)  # and the environment's parameters
        if run.resume is not None:
            check_resume(run.resume, cfg.num_iterations)  # not fewer iterations than done
        # A new run's folder is created here, atomically (its own, among runs started at once).
        run_dir = run.resume or run.run_dir or default_run_dir(cfg, run.runs_root)
        check_writable(run_dir)  # and its checkpoints/
    except (ValueError, FileNotFoundError, PermissionError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    maybe_initialize_distributed()
    verb = "resuming" if run.resume else "run folder"
    print(f"{verb}: {run_dir}", flush=True)
    progress = Progress(cfg.num_iterations, run.progress)
    try:
        result = train(
            cfg,
            progress_fn=progress,
            run_dir=run_dir,
            resume=run.resume is not None,
            checkpoint_every=run.checkpoint_every,
            tensorboard=run.tensorboard,
            sweep=sweep,
        )
    except (
        CheckpointMismatch,
        FileNotFoundError,
        PermissionError,
        ValueError,
        TrainingDiverged,
    ) as e:
        progress.close()
        print(f"train.py: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        progress.close()
        hint = shlex.join(["python", "train.py", "--resume", str(run_dir)])
        print(f"\ninterrupted; continue with: {hint}", file=sys.stderr)
        return 130
    progress.close()
    print(report(cfg, result) if not sweep else sweep_report(cfg, result))
    plots = shlex.join(["python", "-m", "idb_jax.plot", str(run_dir)])
    print(f"run folder: {run_dir} (plots: {plots})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
