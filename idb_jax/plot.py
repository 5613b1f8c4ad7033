"""Plots from run folders: ``python -m idb_jax.plot RUN [RUN ...] [--out DIR]``.

Each run's learning curve in RUN/plots/; with several runs, comparison figures in a folder of
their own (never inside a run folder); a policy heatmap (load_balance_2) or a session timeline
(abr) from the last checkpoint, and explained-variance curves where the baseline logs them.
A run with no evaluation yet is named on stderr (exit status 1). This module reads the run
folders; ``idb_jax.figures`` draws. Every figure: docs/TUTORIAL.md, section 4.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

import envs
from idb_jax import figures
from idb_jax.run_logs import load_run
from idb_jax.runs import CONFIG, EVALUATIONS


class NothingToPlot(ValueError):
    """A run folder holds no evaluation yet, so it has no learning curve to draw."""


def _plottable(path: str | Path) -> dict[str, Any]:
    """``load_run(path)``, with its ``plots/`` folder made; ``NothingToPlot`` when it has no
    evaluation yet."""
    run = load_run(path)
    if run["evaluations"]["iteration"].size == 0:
        raise NothingToPlot(
            f"{path} has no evaluation to plot yet ({EVALUATIONS} is missing or empty): the run "
            f"may not have reached its first evaluation (the untrained policy's test, after the "
            f"first compiles), or it stopped before it; plot it once it has"
        )
    (Path(path) / "plots").mkdir(exist_ok=True)
    return run


def _has_checkpoint(path: Path) -> bool:
    from idb_jax.checkpoint import Checkpointer

    if not (path / "checkpoints").is_dir():
        return False
    checkpoints = Checkpointer(path / "checkpoints")
    try:
        return checkpoints.latest() is not None
    finally:
        checkpoints.close()


def _label(run: dict[str, Any], all_runs: list[dict[str, Any]]) -> str:
    cfg = run["config"]
    algos = {r["config"].algo for r in all_runs}
    return cfg.baseline if len(algos) == 1 else f"{cfg.algo} {cfg.baseline}"


def reward_axis(env: str) -> str:
    """The y label of ``env``'s reward curves, with the reward's unit."""
    return figures.reward_label(envs.reward_description(env))


def plot_run(path: str | Path) -> Path:
    """The learning curve of one run folder, written to ``RUN/plots/learning_curve.png``
    (``NothingToPlot`` when it has no evaluation yet)."""
    run = _plottable(path)
    cfg, ev = run["config"], run["evaluations"]
    seeds = f"{cfg.num_seeds} seed{'s' if cfg.num_seeds > 1 else ''}"
    curves = {cfg.baseline: (ev["env_steps"], ev["test_return"])}
    if run["sweep"]:
        per_setting = ev["test_return"].reshape(len(run["sweep"]), cfg.num_seeds, -1)
        curves = {
            ", ".join(f"{k}={v:g}" for k, v in setting.items()): (ev["env_steps"], y)
            for setting, y in zip(run["sweep"], per_setting, strict=True)
        }
    return figures.learning_curves(
        curves,
        run["heuristics"],
        Path(path) / "plots" / "learning_curve.png",
        title=f"{cfg.env}: {cfg.algo} + {cfg.baseline} ({seeds})",
        ylabel=reward_axis(cfg.env),
    )


def _explained(runs: list[tuple[str, dict[str, Any]]]) -> dict[str, dict[str, tuple]]:
    """``{quantity: {label: (iteration, values)}}`` of the runs that logged it."""
    out: dict[str, dict[str, tuple]] = {}
    for label, run in runs:
        m = run["metrics"]
        for quantity in figures.EXPLAINED:
            if quantity in m and "setting" not in m:
                out.setdefault(quantity, {})[label] = (m["iteration"], m[quantity])
    return out


def plot_explained_variance(path: str | Path) -> Path | None:
    """``RUN/plots/explained_variance.png``, or None when the run logged none."""
    run = load_run(path)
    (Path(path) / "plots").mkdir(exist_ok=True)
    cfg = run["config"]
    curves = _explained([(cfg.baseline, run)])
    if not curves:
        return None
    return figures.explained_variance_curves(
        curves,
        Path(path) / "plots" / "explained_variance.png",
        title=f"{cfg.env}: {cfg.algo} + {cfg.baseline}",
    )


def compare_runs(paths: list[Path], out: Path) -> list[Path]:
    """One learning-curve figure per group of comparable runs: the same environment, with the
    same parameters, tested on the same inputs (so the heuristics' lines hold for all)."""
    runs = [dict(load_run(p), path=p) for p in paths]
    by_env = defaultdict(list)
    for run in runs:
        c = run["config"]
        test_set = (c.env, json.dumps(c.env_kwargs, sort_keys=True), c.num_test_inputs, c.test_seed)
        by_env[test_set].append(run)
    written = []
    names = [key[0] for key in by_env]
    for (env, kwargs, _, _), group in by_env.items():
        title = env if kwargs == "{}" else f"{env} {kwargs}"
        if names.count(env) > 1:  # several parameter sets of one env: name the files apart
            env = f"{env}_{len(written)}"
        curves = {}
        for run in group:
            label = _label(run, group)
            if label in curves:
                label = f"{label} ({run['path'].name})"
            curves[label] = (run["evaluations"]["env_steps"], run["evaluations"]["test_return"])
        written.append(
            figures.learning_curves(
                curves,
                group[0]["heuristics"],
                out / f"{env}_learning_curves.png",
                title=title,
                ylabel=reward_axis(group[0]["config"].env),
            )
        )
        explained = _explained([(_label(run, group), run) for run in group])
        if explained:
            written.append(
                figures.explained_variance_curves(
                    explained, out / f"{env}_explained_variance.png", title=title
                )
            )
    return written


def comparison_folder(paths: list[Path]) -> Path:
    """Where the comparison of the runs ``paths`` goes: ``compare_<their names>`` next to the
    first (``compare_<first>_and_<n>_more`` when the names run long); made if absent."""
    names = [Path(p).resolve().name for p in paths]
    name = "compare_" + "_".join(names)
    if len(name) > 120:
        name = f"compare_{names[0]}_and_{len(names) - 1}_more"
    folder = Path(paths[0]).parent / name
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def restore_members(path: Path, cfg: Any = None) -> tuple[Any, tuple[Any, Any], int]:
    """A run folder's trainer (for ``cfg``, default the run's config: e.g. the same run with
    other test inputs), every member's ``(policy_params, obs_stats)`` at its last checkpoint
    (a leading member axis: sweep settings x seeds) and the number of members."""
    import jax

    from idb_jax.checkpoint import Checkpointer
    from idb_jax.sweep import make_sweep
    from idb_jax.trainer import Trainer

    run = load_run(path)
    cfg = run["config"] if cfg is None else cfg
    trainer = Trainer(cfg)
    sweep = run["sweep"]
    members = make_sweep(cfg, {k: [s[k] for s in sweep] for k in sweep[0]} if sweep else None)
    init = jax.vmap(lambda v, key: (trainer.with_swept(v) if v else trainer).init(key))
    values = {k: jax.numpy.asarray(v) for k, v in members.values.items()}
    template = jax.eval_shape(init, values, members.keys)
    checkpoints = Checkpointer(Path(path) / "checkpoints")
    try:
        state, _ = checkpoints.restore(template)
    finally:
        checkpoints.close()
    return trainer, (state.policy_params, state.obs_stats), members.size


def checkpoint_iteration(path: Path) -> int | None:
    """The iteration of a run folder's latest checkpoint (what ``restore_members`` reads)."""
    from idb_jax.checkpoint import Checkpointer

    checkpoints = Checkpointer(Path(path) / "checkpoints")
    try:
        return checkpoints.latest()
    finally:
        checkpoints.close()


def restore_policy(path: Path) -> tuple[Any, Any]:
    """The trainer of a run folder and its first member's ``(policy_params, obs_stats)`` at
    its last checkpoint."""
    import jax

    trainer, params, _ = restore_members(path)
    return trainer, jax.tree.map(lambda x: x[0], params)


def heatmap(path: Path) -> Path:
    trainer, params = restore_policy(path)
    grid, extent = figures.policy_grid(trainer, params)
    cfg = trainer.cfg
    return figures.policy_heatmaps(
        {cfg.baseline: grid},
        extent,
        path / "plots" / "policy_heatmap.png",
        title=f"{cfg.env}: P(server 1) at the mean job size, seed {cfg.seed}, iteration "
        f"{checkpoint_iteration(path)}",
    )


def abr_session(path: Path, test_index: int = 0) -> Path:
    """Roll the run's policy (seed 0, its evaluation mode) over one test trace."""
    import jax

    trainer, (policy_params, obs_stats) = restore_policy(path)
    env, params = trainer.env, trainer.env_params
    z = jax.tree.map(lambda x: x[test_index], trainer.test_inputs())
    act = trainer.policy(policy_params, obs_stats, trainer.cfg.eval_mode)

    @jax.jit
    def session(key):
        obs, state = env.reset(key, params, z)

        def step(carry, key):
            obs, state = carry
            k_act, k_env = jax.random.split(key)
            action, _ = act(k_act, obs, state)
            obs, state, _, _, info = env.step(k_env, state, action, params)
            return (obs, state), info

        keys = jax.random.split(key, env.episode_length(params))
        return jax.lax.scan(step, (obs, state), keys)[1]

    info = jax.device_get(session(jax.random.key(0)))
    live = np.asarray(info["wall_time_s"]) > 0
    info = {k: np.asarray(v)[live] for k, v in info.items()}
    # The bandwidth the session saw: the trace from its start offset, unrolled over the session.
    period = float(z.time_s[int(z.length)])
    times = np.asarray(z.time_s[: int(z.length)])
    bw = np.asarray(z.bandwidth_mbps[: int(z.length)])
    end = float(info["wall_time_s"].max()) if info["wall_time_s"].size else period
    laps = int(np.ceil((end + float(z.start_s)) / period)) + 1
    t = np.concatenate([times + lap * period for lap in range(laps)]) - float(z.start_s)
    b = np.tile(bw, laps)
    keep = (t >= -1e-6) & (t <= end)
    cfg = trainer.cfg
    title = (
        f"{cfg.algo} + {cfg.baseline}, seed {cfg.seed}, iteration {checkpoint_iteration(path)} "
        f"({cfg.eval_mode} actions), on test input {test_index}: trace "
        f"{test_trace_name(trainer, z)} from {float(z.start_s):.0f} s"
    )
    return figures.abr_timeline(
        info, (t[keep], b[keep]), path / "plots" / "abr_timeline.png", title=title
    )


def test_trace_name(trainer: Any, z: Any) -> str:
    """The name of the held-out trace (its file) that the test input ``z`` replays."""
    bank, names = trainer.env_params.test_traces, trainer.env_params.test_names
    n = int(z.length)
    for i, name in enumerate(names):
        if int(bank.length[i]) == n and np.array_equal(
            np.asarray(bank.bandwidth_mbps[i][:n]), np.asarray(z.bandwidth_mbps[:n])
        ):
            return name
    return "?"


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(
        prog="python -m idb_jax.plot",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("runs", nargs="*", type=Path, help="run folders (see idb_jax.runs)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="where comparison figures (and --pg-variance's) go (default: with several runs, "
        "a folder compare_<run names> next to the first; with one, its plots/)",
    )
    parser.add_argument(
        "--pg-variance",
        type=Path,
        default=None,
        help="a JSON file of benchmarks/pg_variance.py --json output",
    )
    args = parser.parse_args(argv)
    if not args.runs and args.pg_variance is None:
        parser.error("give at least one run folder or --pg-variance FILE")
    for run in args.runs:
        if not (run / CONFIG).is_file():
            parser.error(f"{run} is not a run folder (no {CONFIG})")
    written, plotted, empty = [], [], []
    for run in args.runs:
        try:
            written.append(plot_run(run))
        except NothingToPlot as e:
            print(f"{parser.prog}: {e}", file=sys.stderr)
            empty.append(run)
            continue
        plotted.append(run)
        explained = plot_explained_variance(run)
        if explained is not None:
            written.append(explained)
        env = load_run(run)["config"].env
        figure = {"load_balance_2": heatmap, "abr": abr_session}.get(env)
        if figure is not None and _has_checkpoint(run):
            written.append(figure(run))
        elif figure is not None:
            print(
                f"{parser.prog}: {run} has no complete checkpoint yet, so no figure of its "
                f"policy ({figure.__name__})",
                file=sys.stderr,
            )
    if args.out is not None:
        out = args.out
    elif len(plotted) > 1:
        out = comparison_folder(plotted)
    else:
        out = plotted[0] / "plots" if plotted else Path(".")
    if len(plotted) > 1:
        out.mkdir(parents=True, exist_ok=True)
        written += compare_runs(plotted, out)
    if args.pg_variance is not None:
        out.mkdir(parents=True, exist_ok=True)
        lines = args.pg_variance.read_text().strip().splitlines()
        written.append(figures.pg_variance_bars(json.loads(lines[-1]), out / "pg_variance.png"))
        details = json.loads(lines[-2])["details"] if len(lines) > 1 else {}
        if details and all("checkpoints" in d for d in details.values()):
            written.append(figures.pg_variance_curves(details, out / "pg_variance_curves.png"))
    for path in written:
        print(path)
    if len(plotted) > 1:
        print(f"the comparison of the {len(plotted)} runs is in {out}")
    if empty:
        raise SystemExit(1)
    return written


if __name__ == "__main__":
    main(sys.argv[1:])
