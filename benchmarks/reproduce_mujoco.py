"""Figure 4 (TRPO) and figure 8 (PPO): learning curves per baseline on the MuJoCo environments.

For one environment (``--env``: ``walker2d_wind``, the figures' left panel, by default;
``halfcheetah_tiles`` the middle one, ``arm7dof_tracking`` the right one, ``walker2d_wind_pomdp``
the POMDP walker of appendix H) and one algorithm (``--algo trpo``: figure 4, ``--algo ppo``:
figure 8), each baseline (``state``, ``group``, ``multi``, ``meta``) trains ``--seeds`` seeds
in one vmapped program (``TrainConfig.num_seeds``). Every ``--eval-every`` iterations each
seed's policy is tested on the same ``--num-test-inputs`` (100) unseen input sequences, drawn
from the test stream that training never draws from. Writes ``<out>/mujoco_<algo>_<env>.json``
with every number and ``<out>/mujoco_<algo>_<env>.png`` (mean over seeds, one standard
deviation shaded; no heuristics: the MuJoCo tasks have none).

Hyperparameters: the env's preset (``idb_jax.presets``), from the paper's experiment details
(appendix K): gamma 0.99, GAE off
(lambda = 1), a 128-64 ReLU policy (and value networks of the same shape), value learning rate
1e-3, TRPO's KL bound 0.01, the meta baseline as for the discrete environments (5 inner SGD
steps; ``TrainConfig``'s inner learning rate, see its field). As in OpenAI baselines' TRPO and
PPO, on which the paper builds: advantages standardized per batch and no entropy bonus; PPO
clips at 0.2 with Adam at 3e-4 over ``--ppo-epochs`` (10) passes of ``--ppo-minibatches`` (32).
One iteration rolls out ``--num-inputs`` input sequences ``--rollouts-per-input`` times each
(4 x 4 by default; the multi baseline keeps its 10 fixed sequences). The x axis counts every
step of those n x k rollouts of ``T`` steps (``n k T`` per iteration, as the other reproduction
scripts do); the JSON also has the valid steps (before each episode ended) of every seed.

Rerunning with other ``--baselines`` and the same settings adds them to the existing JSON
(``--fresh`` starts over), and the PNG shows every baseline there, so the baselines can run one
command at a time; each record has the time until its first test (the compiles) and of a
steady chunk of ``--eval-every`` iterations, to size longer runs by.

    python benchmarks/reproduce_mujoco.py --quick                  # minutes on a CPU
    python benchmarks/reproduce_mujoco.py --algo trpo --baselines state meta
    python benchmarks/reproduce_mujoco.py --algo ppo --env halfcheetah_tiles
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

from idb_jax import TrainConfig, Trainer, config, from_preset, train
from idb_jax.figures import learning_curves

ENVS = ("walker2d_wind", "halfcheetah_tiles", "arm7dof_tracking", "walker2d_wind_pomdp")
# figure 4 and 8's baselines (and ours); any of config.BASELINES may be asked for
BASELINES = ("state", "group", "group_residual", "multi", "meta", "meta_head")
FIGURES = {"trpo": "figure 4", "ppo": "figure 8"}
PANELS = {
    "walker2d_wind": "left",
    "halfcheetah_tiles": "middle",
    "arm7dof_tracking": "right",
    "walker2d_wind_pomdp": "the POMDP walker, appendix H",
}
# What decides the numbers of a run; a JSON is extended only by runs that agree on all of these.
SETTINGS = (
    "env",
    "algo",
    "seeds",
    "seed",
    "iterations",
    "eval_every",
    "num_inputs",
    "rollouts_per_input",
    "episode_length",
    "num_test_inputs",
    "ppo_epochs",
    "ppo_minibatches",
    "ppo_learning_rate",
    "hidden",
    "unroll",
)


# What benchmarks/reproduce_paper_scale.py sets for each run itself (it starts each run from the
# env's preset); --print-train-args gives every other field that mujoco_config sets away from
# the preset's values as train.py flags. benchmarks/mujoco_figures.sh takes its flags from
# there, so the two entry points share the preset's copy of the paper's settings.
PER_RUN_FIELDS = (
    "preset", "env", "env_kwargs", "baseline", "num_seeds", "num_iterations", "eval_every"
)  # fmt: skip


def train_flags(cfg: TrainConfig) -> list[str]:
    """The fields of ``cfg`` that differ from its preset's (``TrainConfig()``'s without one),
    but for ``PER_RUN_FIELDS``, as train.py flags (``--field-name value``; a sequence as
    several values; a bool as ``--field`` or ``--no-field``)."""
    base = from_preset(cfg.preset) if cfg.preset else TrainConfig()
    flags: list[str] = []
    for name, (_, value) in base.differences(cfg).items():
        if name in PER_RUN_FIELDS:
            continue
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, tuple | list):
            flags += [flag, *map(str, value)]
        else:
            flags += [flag, repr(value) if isinstance(value, float) else str(value)]
    return flags


# command-line options that override the preset's field of the same meaning where given
PRESET_OVERRIDES = {
    "ppo_epochs": "ppo_epochs",
    "ppo_minibatches": "ppo_minibatches",
    "ppo_learning_rate": "learning_rate",
    "hidden": "hidden_sizes",
}


def figure_of(args) -> str:
    """The paper's figure of this run: the POMDP walker is figure 7 (TRPO there)."""
    return "figure 7" if args.env == "walker2d_wind_pomdp" else FIGURES[args.algo]


def mujoco_config(baseline: str, args) -> TrainConfig:
    """The env's preset (``idb_jax.presets``: the paper's TRPO, and PPO for figure 8) for one
    baseline, with this script's sizes."""
    env_kwargs = {} if args.episode_length is None else {"episode_length": args.episode_length}
    overrides = {
        field: tuple(value) if isinstance(value, list) else value
        for option, field in PRESET_OVERRIDES.items()
        if (value := getattr(args, option)) is not None
    }
    return from_preset(
        args.env,
        env_kwargs=env_kwargs,
        algo=args.algo,
        baseline=baseline,
        seed=args.seed,
        num_seeds=args.seeds,
        num_iterations=args.iterations,
        eval_every=args.eval_every,
        num_inputs=args.num_inputs,
        rollouts_per_input=args.rollouts_per_input,
        num_value_networks=10,
        num_test_inputs=args.num_test_inputs,
        unroll=args.unroll,
        **overrides,
    )


def train_curves(cfg: TrainConfig) -> dict:
    """Train ``cfg.num_seeds`` seeds in one program (``idb_jax.train``); the baseline's record
    for the JSON, with the time of every chunk (the first one holds the compile)."""
    trainer = Trainer(cfg)
    t0 = time.perf_counter()
    stamps = [t0]

    def progress(iteration: int, info: dict) -> None:
        stamps.append(time.perf_counter())
        print(
            f"  {cfg.algo}/{cfg.baseline}: iteration {iteration}/{cfg.num_iterations}, test "
            f"return {info['test_return']:10.2f}  ({stamps[-1] - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    result = train(cfg, progress, trainer)
    seconds = time.perf_counter() - t0
    iterations = np.asarray(result.evaluations["iteration"])
    # [S, E, inputs] and [S, iterations], also when num_seeds == 1 (train() drops the seed axis)
    test = np.asarray(result.evaluations["test_return"]).reshape(
        cfg.num_seeds, len(iterations), cfg.num_test_inputs
    )
    per_iteration = {
        k: np.asarray(result.metrics[k]).reshape(cfg.num_seeds, -1)
        for k in ("env_steps", "train_return")
    }
    valid = np.concatenate(
        [np.zeros((cfg.num_seeds, 1)), np.cumsum(per_iteration["env_steps"], axis=1)], axis=1
    )[:, iterations]
    per_seed = test.mean(-1)
    final = per_seed[:, -1]
    chunk_s = np.diff(stamps)
    return {
        "iteration": iterations.tolist(),
        "env_steps": (iterations * trainer.steps_per_iteration).tolist(),
        "valid_env_steps_per_seed": valid.tolist(),
        "test_return_per_seed": per_seed.tolist(),
        "train_return_per_seed_per_iteration": per_iteration["train_return"].tolist(),
        "final_test_return_per_input": test[:, -1].tolist(),
        "final_mean": float(final.mean()),
        "final_std_over_seeds": float(final.std()),
        "best_mean": float(per_seed.mean(0).max()),
        "steps_per_iteration": trainer.steps_per_iteration,
        "seconds": seconds,
        "until_first_chunk_s": float(chunk_s[0]) if len(chunk_s) else None,
        "steady_chunk_s": float(np.median(chunk_s[1:])) if len(chunk_s) > 1 else None,
        "traces": trainer.traces,
    }


def settings_of(args) -> dict[str, Any]:
    return {k: getattr(args, k) for k in SETTINGS}


def load_previous(path: Path, settings: dict, fresh: bool) -> dict[str, dict]:
    """Baseline records of an earlier run with the same settings, to extend; else none."""
    if fresh or not path.exists():
        return {}
    try:
        previous = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if previous.get("settings") != json.loads(json.dumps(settings)):
        print(
            f"  {path}: its settings differ from this run's; starting a new file",
            file=sys.stderr,
            flush=True,
        )
        return {}
    return dict(previous.get("baselines", {}))


def ordered(records: dict[str, dict]) -> dict[str, dict]:
    names = [b for b in BASELINES if b in records] + [b for b in records if b not in BASELINES]
    return {b: records[b] for b in names}


def plot(results: dict, path: Path) -> Path:
    curves = {
        b: (np.asarray(r["env_steps"]), np.asarray(r["test_return_per_seed"]))
        for b, r in results["baselines"].items()
    }
    s = results["settings"]
    title = (
        f"{s['algo'].upper()} on {s['env']}, {results['figure']}\n"
        f"test reward on {s['num_test_inputs']} unseen inputs, {s['seeds']} seeds"
    )
    return learning_curves(curves, {}, path, title, xlabel="environment steps (n k T per iter.)")


# --quick: sizes for a CPU (30-step episodes, 4 iterations of 2 x 2 rollouts, 4 test inputs);
# each replaces its option's default only, so options given on the command line still count.
QUICK = {
    "iterations": 4,
    "eval_every": 2,
    "num_inputs": 2,
    "rollouts_per_input": 2,
    "episode_length": 30,
    "num_test_inputs": 4,
    "ppo_epochs": 2,
    "ppo_minibatches": 2,
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--env", choices=ENVS, default="walker2d_wind")
    parser.add_argument("--algo", choices=tuple(FIGURES), default="trpo")
    parser.add_argument("--baselines", nargs="+", default=list(BASELINES), choices=config.BASELINES)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--eval-every", type=int, default=10)
    parser.add_argument("--num-inputs", type=int, default=4, help="n: inputs per iteration")
    parser.add_argument("--rollouts-per-input", type=int, default=4, help="k: rollouts each")
    parser.add_argument("--episode-length", type=int, default=None, help="env default: 1000")
    parser.add_argument("--num-test-inputs", type=int, default=100)
    # None: the preset's (10, 32, 3e-4 and 128 64)
    parser.add_argument("--ppo-epochs", type=int, default=None)
    parser.add_argument("--ppo-minibatches", type=int, default=None)
    parser.add_argument("--ppo-learning-rate", type=float, default=None)
    parser.add_argument("--hidden", type=int, nargs="+", default=None)
    parser.add_argument("--unroll", type=int, default=1, help="lax.scan unroll of rollouts")
    parser.add_argument("--fresh", action="store_true", help="do not extend an earlier JSON")
    parser.add_argument(
        "--compilation-cache",
        type=Path,
        default=None,
        help="JAX's persistent compilation cache in this folder: programs that recur (the test\n"
        "rollout of every baseline, a rerun's) load instead of compiling again",
    )
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--quick", action="store_true", help="tiny sizes for a CPU")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    parser.add_argument(
        "--print-train-args",
        action="store_true",
        help="print this setup's hyperparameters as train.py flags and exit (what\n"
        "benchmarks/mujoco_figures.sh passes to its runs)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        for name, value in QUICK.items():
            if getattr(args, name) == parser.get_default(name):
                setattr(args, name, value)
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if args.print_train_args:
        flags = train_flags(mujoco_config(BASELINES[0], args))
        print(shlex.join(flags))
        return {"train_args": flags}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.compilation_cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(args.compilation_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    stem = f"mujoco_{args.algo}_{args.env}"
    json_path, png_path = args.out / f"{stem}.json", args.out / f"{stem}.png"
    settings = settings_of(args)
    results: dict[str, Any] = {
        "device": jax.devices()[0].device_kind,
        "figure": f"{figure_of(args)} ({PANELS[args.env]})",
        "settings": settings,
        "baselines": load_previous(json_path, settings, args.fresh),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    for baseline in args.baselines:
        cfg = mujoco_config(baseline, args)
        record = train_curves(cfg)
        record["device"] = results["device"]
        results["baselines"][baseline] = record
        results["baselines"] = ordered(results["baselines"])
        json_path.write_text(json.dumps(results, indent=1))  # after each baseline
        print(
            f"  {args.env} {args.algo} {baseline:6} final test return {record['final_mean']:10.2f}"
            f" +- {record['final_std_over_seeds']:8.2f}  ({record['seconds']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    results["png"] = str(plot(results, png_path))
    json_path.write_text(json.dumps(results, indent=1))

    print(
        f"{args.algo.upper()} on {args.env} ({results['figure']}): final test return on "
        f"{args.num_test_inputs} unseen inputs, mean +- std over {args.seeds} seeds"
    )
    state = results["baselines"].get("state", {}).get("final_mean")
    for name, b in results["baselines"].items():
        gain = ""
        if state is not None and name != "state" and state != 0 and math.isfinite(state):
            gain = f"  {100 * (b['final_mean'] - state) / abs(state):+7.1f} % vs state"
        steps = b["env_steps"][-1]
        print(
            f"  {name:6} {b['final_mean']:10.2f} +- {b['final_std_over_seeds']:8.2f}"
            f"  after {b['iteration'][-1]} iterations ({steps:,} env steps){gain}"
        )
    print(f"  wrote {json_path} and {png_path}")
    if args.json:
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
