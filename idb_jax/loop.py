"""The host loop of a run: ``train`` drives the compiled chunks of ``idb_jax.trainer``.

``train`` lays out the members (seeds, times the settings of a sweep: ``idb_jax.sweep``) and
their placement on the devices (``idb_jax.sharding``), tests the heuristics once, then runs
chunk after chunk of ``eval_every`` iterations, dispatching the next chunk before it logs,
checkpoints and checks the last one, so the device never waits for the host. Between chunks it
guards the run: a NaN or inf in a metric or a learned parameter stops it with
``TrainingDiverged`` (``History`` holds what was measured up to then, and the run folder its
last good checkpoint), and a policy gradient stuck at exactly zero warns with
``PolicyStalledWarning``. It draws no figures: ``python -m idb_jax.plot RUN`` (or
``train.py``, after each run) does.
"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from idb_jax import sharding
from idb_jax.config import TrainConfig
from idb_jax.evaluate import heuristic_test_returns
from idb_jax.sweep import Sweep, check_sweep, make_sweep
from idb_jax.trainer import STATE_PARTS, Trainer, TrainState, check_trainable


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


def _env_hint(trainer: Trainer) -> str:
    """``_ENV_HINT``, after the env's own reason for NaN rewards if it has one."""
    cause = trainer.env.nan_reward_cause(trainer.env_params)
    return (
        _ENV_HINT
        if cause is None
        else f"Perhaps {cause}. Else: {_ENV_HINT[0].lower()}{_ENV_HINT[1:]}"
    )


class TrainResult(NamedTuple):
    params: Any  # policy parameters and observation statistics (a leading seed axis if >1)
    metrics: dict[str, np.ndarray]  # per iteration: [num_iterations] or [num_seeds, num_iterations]
    evaluations: dict[str, np.ndarray]  # "iteration": [E], "test_return": [(S,) E, num_test]
    heuristics: dict[str, np.ndarray]  # heuristic name -> test returns [num_test_inputs]
    state: TrainState
    run_dir: Path | None = None  # the run folder, when the run wrote one
    sweep: Any = None  # the Sweep whose members are the leading axis, when sweeping


class History:
    """What a run has measured so far, per seed: the per-iteration metrics and the test
    returns of every evaluation. It is saved with each checkpoint, so a resumed run returns
    the whole history."""

    def __init__(self, arrays: dict[str, np.ndarray] | None = None):
        arrays = arrays or {}
        self.metrics = {
            k.removeprefix("metrics/"): [v] for k, v in arrays.items() if k.startswith("metrics/")
        }
        self.eval_iteration = [int(i) for i in arrays.get("eval_iteration", [])]
        self.test_return = list(np.moveaxis(arrays["test_return"], 1, 0)) if arrays else []

    @property
    def iterations(self) -> int:
        return self.eval_iteration[-1] if self.eval_iteration else 0

    def add_metrics(self, metrics: dict[str, np.ndarray]) -> None:
        for k, v in metrics.items():
            self.metrics.setdefault(k, []).append(v)

    def add_evaluation(self, iteration: int, test_return: np.ndarray) -> None:
        self.eval_iteration.append(iteration)
        self.test_return.append(test_return)

    def metric_arrays(self, num_iterations: int) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v, 1)[:, :num_iterations] for k, v in self.metrics.items()}

    def arrays(self) -> dict[str, np.ndarray]:
        out = {f"metrics/{k}": v for k, v in self.metric_arrays(self.iterations).items()}
        out["eval_iteration"] = np.asarray(self.eval_iteration)
        out["test_return"] = np.stack(self.test_return, axis=1)
        return out


def _first_bad(metrics: dict[str, np.ndarray], finite: dict[str, np.ndarray]) -> tuple | None:
    """``(iteration offset in the chunk, seed, quantity)`` of the first non-finite value."""
    bad = []
    for name, values in metrics.items():
        seeds, iters = np.nonzero(~np.isfinite(values))
        bad += [(int(i), int(s), name) for s, i in zip(seeds, iters, strict=True)]
    for name, ok in finite.items():
        seeds, iters = np.nonzero(~ok)
        bad += [(int(i), int(s), name) for s, i in zip(seeds, iters, strict=True)]
    return min(bad) if bad else None


def _finite_members(tree: Any, members: int) -> np.ndarray:
    """``[members]``: whether each member's floating-point values in ``tree`` (leaves with a
    leading member axis, already on the host) are all finite."""
    ok = np.ones(members, bool)
    for leaf in jax.tree.leaves(tree):
        value = np.asarray(leaf)
        if np.issubdtype(value.dtype, np.inexact):
            ok &= np.isfinite(value.reshape(members, -1)).all(1)
    return ok


def _chunk_rows(
    metrics: dict[str, np.ndarray],
    first: int,
    env_steps: float,
    num_iterations: int,
    settings: int,
) -> tuple[list[dict], float]:
    """Per-iteration log rows (means over seeds) of a chunk that starts after ``first``
    iterations and ``env_steps`` steps per seed; a sweep gets one row per iteration and
    setting (a ``setting`` column indexes the run folder's sweep.json)."""
    rows = []
    length = min(next(iter(metrics.values())).shape[1], num_iterations - first)
    grouped = {k: v.reshape(settings, -1, v.shape[1]) for k, v in metrics.items()}
    for i in range(length):
        env_steps += float(np.mean(metrics["env_steps"][:, i]))
        for g in range(settings):
            row = {"iteration": first + i + 1, "env_steps": env_steps}
            if settings > 1:
                row["setting"] = g
            row.update(
                {k: float(np.mean(v[g, :, i])) for k, v in grouped.items() if k != "env_steps"}
            )
            rows.append(row)
    return rows, env_steps


def _history_logs(history: History, settings: int) -> tuple[list[dict], list[dict]]:
    """The metric rows and evaluation rows of everything ``history`` holds, as the run logged
    them chunk by chunk (the same sums in the same order, so the same bytes)."""
    metrics = history.metric_arrays(history.iterations)
    rows = _chunk_rows(metrics, 0, 0.0, history.iterations, settings)[0] if metrics else []
    env_steps = {r["iteration"]: r["env_steps"] for r in rows}
    evaluations = [
        _evaluation_row(i, env_steps.get(i, 0.0), test_return, settings)
        for i, test_return in zip(history.eval_iteration, history.test_return, strict=True)
    ]
    return rows, evaluations


def train(
    cfg: TrainConfig,
    progress_fn: Callable[[int, dict[str, Any]], None] | None = None,
    trainer: Trainer | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    checkpoint_every: int = 1,
    tensorboard: bool = False,
    devices: list | None = None,
    sweep: dict[str, Any] | None = None,
    allow_config_change: bool = False,
) -> TrainResult:
    """Train ``cfg.num_seeds`` seeds in one program.

    ``sweep={"entropy_start": [1.0, 0.1], ...}`` trains every combination of the values (of
    fields in ``SWEEPABLE``) times ``num_seeds`` seeds, all in the same program; the results'
    leading axis is then the members of ``result.sweep`` (see ``Sweep``).

    ``progress_fn(iteration, info)`` is called after every chunk of ``eval_every`` iterations
    with that chunk's metrics (means over the chunk and the seeds), ``test_return`` (the
    latest test), ``env_steps`` (per seed, so far), ``seconds`` (since the start) and
    ``steps_per_second`` (env steps per seed over this chunk's own run: the compiles and the
    set-up before the first chunk are left out); the first call also gets ``compile_seconds``,
    the time spent compiling the training chunk, and ``setup_seconds``, ``{what: seconds}`` of
    the work before it (the initial state, the heuristics' and the untrained policy's tests,
    each compiled and run). A ``progress_fn`` with a ``starting(what)`` method is told of each
    of these as it starts (``idb_jax.progress.Progress`` prints it), so that the wait before the
    first chunk says what it waits for.
    ``run_dir``: write a run folder there (``idb_jax.runs``), with a checkpoint every
    ``checkpoint_every`` chunks; ``resume=True`` continues the run in ``run_dir`` from its last
    checkpoint and ends where an uninterrupted run would (its logs rebuilt from the
    checkpoint's history where they are damaged). A resume with a config (or input data) other
    than the checkpoint's is refused unless ``allow_config_change`` (the changes are then
    recorded in the run folder; ``idb_jax.runs.resume_changes``); without ``resume``,
    ``run_dir`` must not hold a run. The run holds the folder's lock while it runs
    (``idb_jax.runs.lock_run``): a second run of the same folder fails at once. ``devices``:
    spread the seeds (or the input sequences) over these devices (default: all;
    ``idb_jax.sharding``). ``trainer``: a ``Trainer`` of ``cfg`` to run (a subclass, say);
    train runs ``trainer.with_placement(plan)`` for the devices' plan, which is the trainer
    itself on one device. A NaN or inf in a metric or a parameter stops the run with
    ``TrainingDiverged``, naming the iteration and the quantity; the run folder keeps the last
    good checkpoint. A full disk stops it with ``idb_jax.runs.DiskFull``, which names the
    intact checkpoint a resume continues from once space is free. No figures are drawn:
    ``idb_jax.plot.plot_run(run_dir)`` draws the learning curve of the folder.
    """
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be >= 1 (chunks), got {checkpoint_every}")
    if resume and run_dir is None:
        raise ValueError("resume=True needs run_dir, the folder of the run to continue")
    if resume and not Path(run_dir).is_dir():
        what = "it is not a folder" if Path(run_dir).exists() else "that folder does not exist"
        raise FileNotFoundError(f"cannot resume {run_dir}: {what}")
    if resume and not (Path(run_dir) / "checkpoints").is_dir():
        raise FileNotFoundError(
            f"cannot resume {run_dir}: it has no checkpoints/ folder (is it a run folder?)"
        )
    check_sweep(cfg, sweep)  # before any JAX work
    if resume:
        from idb_jax.runs import check_resume

        check_resume(Path(run_dir), cfg.num_iterations)  # never fewer iterations than done
    elif run_dir is not None:
        from idb_jax.runs import check_new_run_dir

        check_new_run_dir(Path(run_dir))  # before anything touches it (again under the lock)
    start_time = time.perf_counter()
    members = make_sweep(cfg, sweep)
    placement = sharding.plan(cfg, devices, members.size)
    # A new trainer checks the environment's parameters here.
    trainer = Trainer(cfg, placement) if trainer is None else trainer.with_placement(placement)
    check_trainable(cfg, trainer.env, trainer.env_params)  # before the program compiles
    if run_dir is None:
        return _train(
            cfg, trainer, placement, members, start_time, progress_fn, run_dir, resume,
            checkpoint_every, tensorboard, allow_config_change, bool(sweep),
        )  # fmt: skip
    from idb_jax.runs import (
        DiskFull,
        check_writable,
        disk_full,
        is_disk_full,
        lock_run,
        quiet_disk_full_logs,
    )

    run_dir = Path(run_dir)
    check_writable(run_dir)  # and its checkpoints/, before the program compiles
    quiet_disk_full_logs()  # a full disk is one DiskFull below, not orbax's dozens of logs
    try:
        with lock_run(run_dir):
            return _train(
                cfg, trainer, placement, members, start_time, progress_fn, run_dir, resume,
                checkpoint_every, tensorboard, allow_config_change, bool(sweep),
            )  # fmt: skip
    except Exception as e:
        if isinstance(e, DiskFull) or not is_disk_full(e):
            raise
        raise disk_full(run_dir, e) from e


def _train(
    cfg: TrainConfig,
    trainer: Trainer,
    placement: sharding.Plan,
    members: Sweep,
    start_time: float,
    progress_fn: Callable[[int, dict[str, Any]], None] | None,
    run_dir: Path | None,
    resume: bool,
    checkpoint_every: int,
    tensorboard: bool,
    allow_config_change: bool,
    swept: bool,
) -> TrainResult:
    """``train``'s run, its arguments checked and its run folder (if any) locked."""
    setup_seconds: dict[str, float] = {}
    announce = getattr(progress_fn, "starting", None)

    @contextlib.contextmanager
    def phase(what: str, name: str):
        """Tell the progress what starts (``what``) and time it as ``setup_seconds[name]``."""
        if announce is not None:
            announce(what)
        begin = time.perf_counter()
        yield
        setup_seconds[name] = time.perf_counter() - begin

    def member(values: dict[str, jax.Array]) -> Trainer:
        return trainer.with_swept(values) if values else trainer

    def which(index: int) -> str:
        """Member ``index`` in words: its seed (and sweep setting)."""
        setting = members.settings[index // cfg.num_seeds]
        return f"seed {cfg.seed + index % cfg.num_seeds}" + (f", {setting}" if setting else "")

    # On several hosts the seed axis spans processes: gather it everywhere to log it.
    fetch = jax.device_get if jax.process_count() == 1 else _process_allgather

    writer = checkpoints = record = None
    changes: dict[str, tuple[Any, Any]] = {}
    if run_dir is not None:
        from idb_jax.checkpoint import Checkpointer  # orbax loads only for runs that save
        from idb_jax.runs import RunWriter, check_new_run_dir, resume_changes, run_record

        # config.json records the physics backend that "auto" chose (a resume elsewhere then
        # refuses "c" without a CPU instead of silently switching engines).
        physics = getattr(trainer.env, "physics", None)
        recorded = cfg.replace(physics=physics) if cfg.physics == "auto" and physics else cfg
        input_data = trainer.env.input_data(trainer.env_params)
        if resume:  # under the lock: the checkpoint it reads cannot change meanwhile
            changes = resume_changes(run_dir, recorded, input_data, allow_config_change)
        else:  # again, under the lock: no other run can claim it meanwhile
            check_new_run_dir(run_dir)
        record = run_record(recorded, input_data)
        writer = RunWriter(run_dir, recorded, tensorboard=tensorboard, sweep=members.settings)
        checkpoints = Checkpointer(run_dir / "checkpoints")

    test_inputs = placement.replicate(trainer.test_inputs())
    values = {k: jnp.asarray(v) for k, v in members.values.items()}
    init = jax.vmap(lambda v, key: member(v).init(key))
    if resume:
        template = jax.eval_shape(init, values, members.keys)
        state, arrays = checkpoints.restore(template)
        state, history = placement.place_state(state), History(arrays)
    else:
        what = "the initial state"
        if cfg.normalize_observations:
            what += " (its observation statistics: a batch of the untrained policy)"
        with phase(f"compiling and running {what}", "initial state"):
            state = placement.place_state(jax.jit(init)(values, members.keys))
            jax.block_until_ready(state)
        history = History()
        # The initial state (its observation statistics come from a batch of the untrained
        # policy) and the first test below are checked like every chunk, before anything is
        # written: a NaN at iteration 0 must not become the "last good" checkpoint.
        parts = fetch({k: getattr(state, k) for k in STATE_PARTS})
        ok = {k: _finite_members(v, members.size)[:, None] for k, v in parts.items()}
        bad = _first_bad({}, ok)
        if bad is not None:
            raise TrainingDiverged(
                f"training diverged at iteration 0 ({which(bad[1])}), before any update: the "
                f"initial {bad[2]} is NaN or infinite. {_env_hint(trainer)}"
            )
    with phase(
        "compiling and running the heuristics' tests (one program each)", "heuristics' tests"
    ):
        heuristics = heuristic_test_returns(trainer, test_inputs)
    for name, returns in heuristics.items():
        if not np.all(np.isfinite(returns)):
            raise TrainingDiverged(
                f"the heuristic {name!r} scores NaN or infinite test returns on {cfg.env}, so "
                f"the environment itself is not finite. {_env_hint(trainer)}"
            )

    chunk = jax.jit(jax.vmap(lambda v, s, z: member(v).chunk(s, z), in_axes=(0, 0, None)))
    chunk = functools.partial(chunk, values)
    if not resume:
        with phase("compiling and running the untrained policy's test", "untrained policy's test"):
            first_test = jax.jit(
                jax.vmap(lambda v, s, z: member(v).test_returns(s, z), in_axes=(0, 0, None))
            )(values, state, test_inputs)
            first_test = np.asarray(fetch(first_test))
        ok = _finite_members(first_test, members.size)
        if not ok.all():
            raise TrainingDiverged(
                f"training diverged at iteration 0 ({which(int(np.argmin(ok)))}), before any "
                f"update: the untrained policy's test return is NaN or infinite. "
                f"{_env_hint(trainer)}"
            )
        history.add_evaluation(0, first_test)
    env_steps = 0.0
    if writer is not None:
        if resume:
            rows, evaluations = _history_logs(history, len(members.settings))
            writer.start(heuristics, (history.iterations, rows, evaluations), changes)
            env_steps = rows[-1]["env_steps"] if rows else 0.0  # as the logs go on from it
        else:
            writer.start(heuristics)
            writer.log([], _evaluation_row(0, 0.0, history.test_return[-1], len(members.settings)))
            checkpoints.save(0, state, history.arrays(), record)
    total = cfg.num_iterations
    stalls = StallTracker(members.size, trainer.env.discrete, which)
    stalls.add(history.metric_arrays(history.iterations) if history.iterations else {})
    # jit compiles on the first call, before it dispatches: this call's time is the compile
    if announce is not None and history.iterations < total:
        announce("compiling the training step")
    compile_start = time.perf_counter()
    pending = chunk(state, test_inputs) if history.iterations < total else None
    compile_seconds: float | None = time.perf_counter() - compile_start
    # Steps per second count each chunk's run from here: no compile, no set-up.
    rate_from = (env_steps, time.perf_counter())
    try:
        while pending is not None:
            new_state, metrics, test_returns, finite = pending
            first = history.iterations
            done = min(first + cfg.eval_every, total)
            # Dispatch the next chunk before the host work on this one (logging, checkpoint),
            # so the device never waits for the host.
            pending = chunk(new_state, test_inputs) if done < total else None
            metrics, test_returns, finite = fetch((metrics, test_returns, finite))
            span = done - first
            finite = {k: v[:, :span] for k, v in finite.items()}
            tested = _finite_members(test_returns, members.size)[:, None]  # after the chunk
            finite["test_return"] = np.concatenate(
                [np.ones((members.size, span - 1), bool), tested], axis=1
            )
            bad = _first_bad({k: v[:, :span] for k, v in metrics.items()}, finite)
            if bad is not None:
                offset, index, quantity = bad
                where = ""
                if checkpoints is not None:
                    if checkpoints.latest() != first:
                        checkpoints.save(first, state, history.arrays(), record)
                    where = f"; the last good checkpoint (iteration {first}) is in {run_dir}"
                advice = "Lower the learning rates, set max_grad_norm, or check the inputs for NaN"
                cause = trainer.env.nan_reward_cause(trainer.env_params)
                if cause is not None and quantity in ("train_return", "test_return"):
                    advice = f"Perhaps {cause}. Else: {advice[0].lower()}{advice[1:]}"
                raise TrainingDiverged(
                    f"training diverged at iteration {first + offset + 1} ({which(index)}): "
                    f"{quantity} became NaN or infinite{where}. {advice}"
                )
            history.add_metrics(metrics)
            history.add_evaluation(done, test_returns)
            stalls.add({k: v[:, :span] for k, v in metrics.items()})
            stalled = stalls.warning()
            if stalled is not None and not stalls.warned:
                warnings.warn(stalled, PolicyStalledWarning, stacklevel=3)  # train()'s caller
                stalls.warned = True
            rows, env_steps = _chunk_rows(metrics, first, env_steps, total, len(members.settings))
            if writer is not None:
                writer.log(
                    rows, _evaluation_row(done, env_steps, test_returns, len(members.settings))
                )
                if -(-done // cfg.eval_every) % checkpoint_every == 0 or done == total:
                    checkpoints.save(done, new_state, history.arrays(), record)
            state = new_state
            if progress_fn is not None:
                summary = {k: float(np.mean(v[:, : done - first])) for k, v in metrics.items()}
                summary["test_return"] = float(np.mean(test_returns))
                summary["env_steps"] = env_steps
                now = time.perf_counter()
                summary["seconds"] = now - start_time
                summary["steps_per_second"] = (env_steps - rate_from[0]) / max(
                    now - rate_from[1], 1e-9
                )
                rate_from = (env_steps, now)
                if stalled is not None:
                    summary["warning"] = stalled
                if compile_seconds is not None:  # the first call only
                    summary["compile_seconds"], compile_seconds = compile_seconds, None
                    summary["setup_seconds"] = setup_seconds
                progress_fn(done, summary)
    finally:
        if writer is not None:
            writer.close()
            checkpoints.close()

    metrics = history.metric_arrays(cfg.num_iterations)
    evaluations = {
        "iteration": np.asarray(history.eval_iteration),
        "test_return": np.stack(history.test_return, axis=1),
    }
    params = (state.policy_params, state.obs_stats)
    if members.size == 1:
        metrics = {k: v[0] for k, v in metrics.items()}
        evaluations["test_return"] = evaluations["test_return"][0]
        params = jax.tree.map(lambda x: x[0], params)
    return TrainResult(
        params, metrics, evaluations, heuristics, state, run_dir, members if swept else None
    )


def _process_allgather(tree: Any) -> Any:
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def _evaluation_row(
    iteration: int, env_steps: float, test_returns: np.ndarray, settings: int = 1
) -> dict:
    """Mean test return of each member (seed, or setting x seed of a sweep), and over them."""
    per_seed = np.asarray(test_returns).mean(-1)
    row = {
        "iteration": iteration,
        "env_steps": env_steps,
        "test_return_mean": float(per_seed.mean()),
        "test_return_std": float(per_seed.std()),
        "test_return_per_seed": per_seed.tolist(),
    }
    if settings > 1:
        row["test_return_per_setting"] = per_seed.reshape(settings, -1).mean(1).tolist()
    return row
