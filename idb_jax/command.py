"""train.py's command: ``main`` checks every run of a command line (``idb_jax.cli.parse``),
trains them, and prints their test reward next to the heuristics' (``report``, and
``sweep_report`` for a sweep).
"""

from __future__ import annotations

import contextlib
import math
import shlex
import sys
import textwrap
import warnings

import numpy as np

from idb_jax.cli import compared_configs, parse, parse_sweep
from idb_jax.config import TrainConfig


def report(
    cfg: TrainConfig,
    results: dict,
    caption: str = "total reward (higher is better)",
    test_set: str | None = None,
) -> str:
    """The final test reward of every trained baseline (``{baseline: result}``) and every
    heuristic on the same unseen inputs, best first, each relative to the best heuristic (an
    oracle, ``envs.heuristics.is_oracle``, is labelled and never the best heuristic); with two
    baselines or more, paired comparisons of each against the first. ``test_set`` names the
    test inputs (``InputDrivenEnv.describe_test_set``)."""
    from envs.heuristics import oracles
    from idb_jax.evaluate import gap

    finals = {
        b: np.asarray(r.evaluations["test_return"])[..., -1, :] for b, r in results.items()
    }  # [seeds, inputs] or [inputs]
    heuristics = next(iter(results.values())).heuristics
    # std over inputs (of the mean over seeds); with seeds, also std over seeds (of the mean
    # over inputs): how much the run itself varies
    rows = [
        (f"policy ({cfg.algo}, {b})", f.mean(), f.reshape(-1, f.shape[-1]).mean(0).std(),
         f.mean(-1).std() if f.ndim > 1 else None)
        for b, f in finals.items()
    ]  # fmt: skip
    same: dict[str, list[str]] = {}  # heuristics that score alike on every input share a row
    for name, r in heuristics.items():
        twin = next((n for n in same if np.array_equal(heuristics[n], r)), name)
        same.setdefault(twin, []).append(name)
    oracle = oracles(cfg.env)
    label = lambda names: " = ".join(f"{n} (oracle)" if n in oracle else n for n in names)
    rows += [
        (label(names), heuristics[n].mean(), heuristics[n].std(), None) for n, names in same.items()
    ]
    rows.sort(key=lambda r: -r[1])
    best = max((r.mean() for n, r in heuristics.items() if n not in oracle), default=None)
    width = max(len(r[0]) for r in rows)
    seeds = f", {cfg.num_seeds} seeds" if cfg.num_seeds > 1 else ""
    num = next(iter(finals.values())).shape[-1]
    lines = [f"test reward on {num} unseen input sequences of {cfg.env}{seeds}:"]
    if test_set:
        lines += textwrap.wrap(test_set, 96, initial_indent="  ", subsequent_indent="   ")
    lines += textwrap.wrap(f"({caption})", 96, initial_indent="  ", subsequent_indent="   ")
    if oracle & set(heuristics):
        lines += ["  (oracle: a heuristic that reads the future inputs, an upper reference; the"]
        lines += ["   best heuristic is the best of the others)"]
    seed_column = f"  {'std over seeds':>14}" if seeds else ""
    lines += [
        f"  {'':{width}}  {'mean':>14}  {'std over inputs':>15}{seed_column}  "
        f"{'vs best heuristic':>17}"
    ]
    for name, mean, std, seed_std in rows:
        line = f"  {name:{width}}  {mean:14.1f}  {std:15.1f}"
        if seeds:
            line += f"  {seed_std:14.1f}" if seed_std is not None else f"  {'':14}"
        lines.append(line + f"  {gap(mean, best):>17}")
    first, *others = finals
    for b in others:
        # paired: the same test inputs (and seeds) for both, so compare input by input
        mine, theirs = finals[first].reshape(-1), finals[b].reshape(-1)
        wins = int((mine > theirs).sum())
        lines += [
            f"  {first} vs {b}: {gap(mine.mean(), theirs.mean())} mean test reward, "
            f"better on {wins} of {mine.size} (seed, input) pairs, median difference "
            f"{np.median(mine - theirs):+.1f}"
        ]
    return "\n".join(lines)


def sweep_report(cfg: TrainConfig, result) -> str:
    final = np.asarray(result.evaluations["test_return"])[:, -1, :]
    num = final.shape[-1]
    per_setting = final.mean(-1).reshape(len(result.sweep.settings), cfg.num_seeds)
    lines = [f"final test reward on {num} unseen inputs, mean (std) over seeds:"]
    for setting, scores in zip(result.sweep.settings, per_setting, strict=True):
        name = ", ".join(f"{k}={v:g}" for k, v in setting.items())
        lines.append(f"  {name:40s} {scores.mean():14.1f} ({scores.std():.1f})")
    lines += [f"  {n:40s} {r.mean():14.1f}" for n, r in result.heuristics.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    with contextlib.ExitStack() as locks:  # the run folders' locks, held until the runs end
        return _main(sys.argv[1:] if argv is None else argv, locks)


def _main(argv: list[str], locks: contextlib.ExitStack) -> int:
    import jax

    from idb_jax import train
    from idb_jax.checkpoint import CheckpointMismatch
    from idb_jax.guards import TrainingDiverged
    from idb_jax.loop import preflight
    from idb_jax.plot import compare_runs, comparison_folder, plot_run
    from idb_jax.progress import Progress
    from idb_jax.resume import describe_changes
    from idb_jax.runs import (
        CONFIG_CHANGES,
        DiskFull,
        RunFolderInUse,
        read_sweep,
        save_config,
        sweep_from_settings,
    )
    from idb_jax.sharding import is_primary, maybe_initialize_distributed, placement

    try:
        cfg, run = parse(argv)
        if run.save_config is not None:
            print(f"config written to {save_config(cfg, run.save_config)}")
            return 0
        maybe_initialize_distributed()  # before any JAX work: it fixes the devices
        if run.resume is not None:
            sweep = sweep_from_settings(read_sweep(run.resume))  # --resume takes the run's sweep
        else:
            sweep = parse_sweep(run.sweep)
        configs = {cfg.baseline: cfg} | compared_configs(cfg, run)
        # train() checks its run itself (preflight), but a command checks every run it will
        # train before the first one starts (--compare trains several), so that an error is
        # one line with exit code 2 before any work, and no run folder is made for it.
        checked = {}
        for baseline, c in configs.items():
            run_dir = run.resume if run.resume is not None else run.run_dir
            if run.run_dir is not None and run.compare:
                run_dir = run.run_dir / baseline
            checked[baseline] = locks.enter_context(
                preflight(
                    c,
                    run_dir=run_dir,  # None: a new folder in runs_root
                    resume=run.resume is not None,
                    checkpoint_every=run.checkpoint_every,
                    sweep=sweep,
                    allow_config_change=run.allow_config_change,
                    runs_root=run.runs_root,
                )
            )
    except (
        ValueError, FileNotFoundError, FileExistsError, PermissionError, RunFolderInUse, DiskFull
    ) as e:  # fmt: skip
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    changes = checked[cfg.baseline].changes
    if changes:
        print(
            f"resuming with a changed config (--allow-config-change): {describe_changes(changes)}"
            f"; recorded in {run.resume / CONFIG_CHANGES}",
            flush=True,
        )
    if len(jax.devices()) > 1:  # say how the run is spread (train() warns if it cannot be)
        members = cfg.num_seeds * math.prod(len(v) for v in sweep.values())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            print(f"devices: {placement(cfg, members=members).describe(members, cfg.num_inputs)}")
    results = {}
    for baseline, c in configs.items():
        run_dir = checked[baseline].run_dir
        verb, shown = "resuming" if run.resume else "run folder", run_dir
        if not is_primary():  # process 0 of a multi-process run writes the run folder
            verb, shown = f"process {jax.process_index()}", "its run folder is process 0's"
        print(f"{verb}: {shown}" + (f" ({baseline})" if run.compare else ""), flush=True)
        progress = Progress(c.num_iterations, run.progress)
        try:
            results[baseline] = train(
                c, progress_fn=progress, tensorboard=run.tensorboard, checked=checked[baseline]
            )
        except (
            CheckpointMismatch,
            DiskFull,
            FileExistsError,
            FileNotFoundError,
            PermissionError,
            RunFolderInUse,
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
        if is_primary():
            plot_run(run_dir)
    if sweep:
        print(sweep_report(cfg, results[cfg.baseline]))
    else:
        num = np.asarray(results[cfg.baseline].evaluations["test_return"]).shape[-1]
        env = checked[cfg.baseline].trainer.env
        test_set = env.describe_test_set(env.default_params, num)
        print(report(cfg, results, env.reward_description, test_set))
    if not is_primary():
        return 0
    run_dirs = [c.run_dir for c in checked.values()]
    for run_dir in run_dirs:
        plots = shlex.join(["python", "-m", "idb_jax.plot", str(run_dir)])
        print(f"run folder: {run_dir} (plots: {plots})")
    if run.compare:  # the baselines' test-reward curves in one figure, in a folder of its own
        folders = run_dirs
        for path in compare_runs(folders, comparison_folder(folders)):
            print(f"comparison: {path}")
    return 0
