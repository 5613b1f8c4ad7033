"""The host loop of a run: ``train`` checks the run (``preflight``), then drives the compiled
chunks of ``idb_jax.trainer``, ``eval_every`` iterations each.

It lays out the members (seeds, times the settings of a sweep: ``idb_jax.sweep``) and their
placement on the devices (``idb_jax.sharding``) and tests the heuristics once. Each next chunk
is dispatched before the host logs, checkpoints and checks the last one (``idb_jax.guards``),
so the device never waits for the host. Figures are drawn by ``python -m idb_jax.plot RUN``.
"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from idb_jax import sharding
from idb_jax.config import TrainConfig
from idb_jax.evaluate import heuristic_test_returns
from idb_jax.guards import (
    PolicyStalledWarning,
    StallTracker,
    TrainingDiverged,
    env_hint,
    finite_members,
    first_bad,
)
from idb_jax.history import History, chunk_rows, evaluation_row, history_logs
from idb_jax.sweep import check_sweep, make_sweep
from idb_jax.trainer import STATE_PARTS, Trainer, TrainState, check_trainable


class TrainResult(NamedTuple):
    params: Any  # policy parameters and observation statistics (a leading seed axis if >1)
    metrics: dict[str, np.ndarray]  # per iteration: [num_iterations] or [num_seeds, num_iterations]
    evaluations: dict[str, np.ndarray]  # "iteration": [E], "test_return": [(S,) E, num_test]
    heuristics: dict[str, np.ndarray]  # heuristic name -> test returns [num_test_inputs]
    state: TrainState
    run_dir: Path | None = None  # the run folder, when the run wrote one
    sweep: Any = None  # the Sweep whose members are the leading axis, when sweeping


class Preflight(NamedTuple):
    """A run that passed ``preflight``: its arguments, checked, and what the checks found."""

    cfg: TrainConfig
    trainer: Trainer  # of cfg, on one device (train places it on the devices)
    run_dir: Path | None
    resume: bool
    checkpoint_every: int
    sweep: dict[str, list[float]]
    allow_config_change: bool
    recorded: TrainConfig  # cfg as its run folder records it (the physics "auto" chose)
    changes: dict[str, tuple[Any, Any]]  # what a resume changes (allow_config_change)


@contextlib.contextmanager
def preflight(
    cfg: TrainConfig,
    trainer: Trainer | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    checkpoint_every: int = 1,
    sweep: dict[str, Any] | None = None,
    allow_config_change: bool = False,
    runs_root: str | Path | None = None,
) -> Iterator[Preflight]:
    """Every check of a run before any work (nothing compiles): the arguments, the sweep, the
    environment (``check_trainable``) and the run folder, which it holds locked for the block.

    The arguments are ``train``'s. ``runs_root``, with no ``run_dir``: create a new run folder
    there (``idb_jax.runs.default_run_dir``), once everything else passed. ``train`` runs this
    itself; ``train.py`` runs it for every run of a command before the first one trains."""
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
    sweep = check_sweep(cfg, sweep)
    trainer = Trainer(cfg) if trainer is None else trainer  # envs.make checks the env's params
    check_trainable(cfg, trainer.env, trainer.env_params)
    # config.json records the physics backend that "auto" chose (a resume elsewhere then
    # refuses "c" without a CPU instead of silently switching engines).
    physics = getattr(trainer.env, "physics", None)
    recorded = cfg.replace(physics=physics) if cfg.physics == "auto" and physics else cfg
    if run_dir is None and runs_root is None:
        yield Preflight(
            cfg, trainer, None, resume, checkpoint_every, sweep, allow_config_change, recorded, {}
        )
        return
    from idb_jax.resume import check_resume, resume_changes
    from idb_jax.runs import check_new_run_dir, check_writable, default_run_dir, lock_run

    if not sharding.is_primary():
        # Process 0 of a multi-process run alone makes, locks and writes the run folder; the
        # others write nothing, and read a resumed run's checkpoint (the folder must be on a
        # filesystem they see too).
        changes = {}
        if resume:
            run_dir = Path(run_dir)
            check_resume(run_dir, cfg.num_iterations)
            input_data = trainer.env.input_data(trainer.env_params)
            changes = resume_changes(run_dir, recorded, input_data, allow_config_change)
        yield Preflight(
            cfg, trainer, run_dir if resume else None, resume, checkpoint_every, sweep,
            allow_config_change, recorded, changes,
        )  # fmt: skip
        return
    if resume:
        run_dir = Path(run_dir)
        with lock_run(run_dir):  # first: a second run of the folder stops here
            check_resume(run_dir, cfg.num_iterations)  # never fewer iterations than done
            check_writable(run_dir)  # and its checkpoints/
            input_data = trainer.env.input_data(trainer.env_params)
            changes = resume_changes(run_dir, recorded, input_data, allow_config_change)
            yield Preflight(
                cfg, trainer, run_dir, resume, checkpoint_every, sweep, allow_config_change,
                recorded, changes,
            )  # fmt: skip
        return
    if run_dir is None:  # a new folder, made atomically: this run's alone
        run_dir = default_run_dir(cfg, runs_root, sweep=bool(sweep))
    run_dir = Path(run_dir)
    check_new_run_dir(run_dir)  # never overwrite a run
    check_writable(run_dir)  # and its checkpoints/
    with lock_run(run_dir):
        check_new_run_dir(run_dir)  # again, under the lock: no other run can claim it meanwhile
        yield Preflight(
            cfg, trainer, run_dir, resume, checkpoint_every, sweep, allow_config_change,
            recorded, {},
        )  # fmt: skip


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
    checked: Preflight | None = None,
) -> TrainResult:
    """Train ``cfg.num_seeds`` seeds in one program, every check first (``preflight``).

    - ``progress_fn(iteration, info)``: called after every chunk of ``eval_every`` iterations;
      ``info`` holds the chunk's metrics (means over the chunk and the seeds), ``test_return``
      (the latest test), ``env_steps`` (per seed, so far), ``seconds`` (since the start) and
      ``steps_per_second`` (per seed, this chunk's own run, compiles and set-up left out); the
      first call adds ``compile_seconds`` (the training chunk's) and ``setup_seconds``,
      ``{what: seconds}`` of the work before it (the initial state, the heuristics' and the
      untrained policy's tests). A ``starting(what)`` method, if any, is told of each of these
      as it starts (``idb_jax.progress.Progress`` prints it).
    - ``sweep={"entropy_start": [1.0, 0.1], ...}``: every combination of the values (fields in
      ``SWEEPABLE``) times ``num_seeds`` seeds, in the same program; the results' leading axis
      is then the members of ``result.sweep`` (``Sweep``).
    - ``run_dir``: write a run folder there (``idb_jax.runs``), holding its lock, with a
      checkpoint every ``checkpoint_every`` chunks; ``resume=True`` continues the run there to
      where an uninterrupted run ends; a changed config or input data is refused unless
      ``allow_config_change`` (recorded; ``idb_jax.resume.resume_changes``).
    - ``devices``: spread the seeds (or the input sequences) over these (default: all;
      ``idb_jax.sharding``). ``trainer``: a ``Trainer`` of ``cfg`` to run (a subclass, say),
      placed with ``trainer.with_placement`` (itself on one device). ``checked``: this
      run's ``preflight``, made already, in place of trainer, run_dir, resume,
      checkpoint_every, sweep and allow_config_change.

    Raises ``TrainingDiverged`` at a NaN or inf (the last good checkpoint kept) and
    ``idb_jax.runs.DiskFull`` on a full disk; docs/RELIABILITY.md has both, the resume and the
    lock in full. Draws no figures (``idb_jax.plot.plot_run(run_dir)`` does).
    """
    with contextlib.ExitStack() as stack:
        if checked is None:
            checked = stack.enter_context(
                preflight(
                    cfg, trainer, run_dir, resume, checkpoint_every, sweep, allow_config_change
                )
            )
        elif checked.cfg != cfg or (
            (trainer, run_dir, resume, checkpoint_every, sweep, allow_config_change)
            != (None, None, False, 1, None, False)
        ):
            raise ValueError(
                "train(cfg, checked=...) runs the run that preflight checked: cfg must be its "
                "config, and the run's other arguments are preflight's"
            )
        if checked.run_dir is None:
            return _run(checked, progress_fn, tensorboard, devices)
        from idb_jax.runs import DiskFull, disk_full, is_disk_full, quiet_disk_full_logs

        quiet_disk_full_logs()  # a full disk is one DiskFull below, not orbax's dozens of logs
        try:
            return _run(checked, progress_fn, tensorboard, devices)
        except Exception as e:
            if isinstance(e, DiskFull) or not is_disk_full(e):
                raise
            raise disk_full(checked.run_dir, e) from e


def _run(
    checked: Preflight,
    progress_fn: Callable[[int, dict[str, Any]], None] | None,
    tensorboard: bool,
    devices: list | None,
) -> TrainResult:
    """``train``'s run, checked (and its run folder, if any, locked)."""
    cfg, run_dir, resume = checked.cfg, checked.run_dir, checked.resume
    checkpoint_every, swept = checked.checkpoint_every, bool(checked.sweep)
    start_time = time.perf_counter()
    members = make_sweep(cfg, checked.sweep)
    placement = sharding.placement(cfg, devices, members.size)
    trainer = checked.trainer.with_placement(placement)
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

    # With several processes the seed axis spans them: every array the host reads is gathered
    # whole on every process (a collective), so each checks, logs and reports the same
    # metrics; process 0 alone writes the run folder, checkpoints of the gathered state.
    fetch = sharding.to_host
    primary = sharding.is_primary()
    saving = bool(sharding.broadcast(np.int32(run_dir is not None and primary)))
    writer = checkpoints = record = None
    if run_dir is not None:
        from idb_jax.checkpoint import Checkpointer  # orbax loads only for runs that save
        from idb_jax.resume import run_record
        from idb_jax.run_logs import RunWriter

        if primary:
            record = run_record(checked.recorded, trainer.env.input_data(trainer.env_params))
            writer = RunWriter(run_dir, checked.recorded, tensorboard, members.settings)
        checkpoints = Checkpointer(run_dir / "checkpoints")  # the others: to read a resume's
    saved = [None]  # the iteration of the latest checkpoint, the same on every process

    def save(iteration: int, state: TrainState) -> None:
        """Checkpoint ``state``: gathered by every process, written by process 0."""
        host = fetch(state) if jax.process_count() > 1 else state
        if writer is not None:
            checkpoints.save(iteration, host, history.arrays(), record)
        saved[0] = iteration

    test_inputs = placement.replicate(trainer.test_inputs())
    values = {k: jnp.asarray(v) for k, v in members.values.items()}
    init = jax.vmap(lambda v, key: member(v).init(key))
    if resume:
        template = jax.eval_shape(init, values, members.keys)
        latest = checkpoints.latest()
        step = int(sharding.broadcast(np.int64(-1 if latest is None else latest)))  # process 0's
        state, arrays = checkpoints.restore(template, None if step < 0 else step)
        state, history = placement.place_state(state), History(arrays)
        saved[0] = history.iterations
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
        ok = {k: finite_members(v, members.size)[:, None] for k, v in parts.items()}
        bad = first_bad({}, ok)
        if bad is not None:
            raise TrainingDiverged(
                f"training diverged at iteration 0 ({which(bad[1])}), before any update: the "
                f"initial {bad[2]} is NaN or infinite. {env_hint(trainer)}"
            )
    with phase(
        "compiling and running the heuristics' tests (one program each)", "heuristics' tests"
    ):
        heuristics = heuristic_test_returns(trainer, test_inputs)
    for name, returns in heuristics.items():
        if not np.all(np.isfinite(returns)):
            raise TrainingDiverged(
                f"the heuristic {name!r} scores NaN or infinite test returns on {cfg.env}, so "
                f"the environment itself is not finite. {env_hint(trainer)}"
            )

    chunk = jax.jit(jax.vmap(lambda v, s, z: member(v).chunk(s, z), in_axes=(0, 0, None)))
    chunk = functools.partial(chunk, values)
    if not resume:
        with phase("compiling and running the untrained policy's test", "untrained policy's test"):
            first_test = jax.jit(
                jax.vmap(lambda v, s, z: member(v).test_returns(s, z), in_axes=(0, 0, None))
            )(values, state, test_inputs)
            first_test = np.asarray(fetch(first_test))
        ok = finite_members(first_test, members.size)
        if not ok.all():
            raise TrainingDiverged(
                f"training diverged at iteration 0 ({which(int(np.argmin(ok)))}), before any "
                f"update: the untrained policy's test return is NaN or infinite. "
                f"{env_hint(trainer)}"
            )
        history.add_evaluation(0, first_test)
    env_steps = 0.0
    if resume:
        rows, evaluations = history_logs(history, len(members.settings))
        env_steps = rows[-1]["env_steps"] if rows else 0.0  # as the logs go on from it
    if writer is not None:
        if resume:
            writer.start(heuristics, (history.iterations, rows, evaluations), checked.changes)
        else:
            writer.start(heuristics)
            writer.log([], evaluation_row(0, 0.0, history.test_return[-1], len(members.settings)))
    if saving and not resume:
        save(0, state)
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
            tested = finite_members(test_returns, members.size)[:, None]  # after the chunk
            finite["test_return"] = np.concatenate(
                [np.ones((members.size, span - 1), bool), tested], axis=1
            )
            bad = first_bad({k: v[:, :span] for k, v in metrics.items()}, finite)
            if bad is not None:
                offset, index, quantity = bad
                where = ""
                if saving:
                    if saved[0] != first:
                        save(first, state)
                    folder = run_dir if run_dir is not None else "process 0's run folder"
                    where = f"; the last good checkpoint (iteration {first}) is in {folder}"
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
            rows, env_steps = chunk_rows(metrics, first, env_steps, total, len(members.settings))
            if writer is not None:
                writer.log(
                    rows, evaluation_row(done, env_steps, test_returns, len(members.settings))
                )
            if saving and (-(-done // cfg.eval_every) % checkpoint_every == 0 or done == total):
                save(done, new_state)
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
        if checkpoints is not None:
            checkpoints.close()

    metrics = history.metric_arrays(cfg.num_iterations)
    evaluations = {
        "iteration": np.asarray(history.eval_iteration),
        "test_return": np.stack(history.test_return, axis=1),
    }
    if jax.process_count() > 1:  # the result whole on every process, as with one
        state = fetch(state)
    params = (state.policy_params, state.obs_stats)
    if members.size == 1:
        metrics = {k: v[0] for k, v in metrics.items()}
        evaluations["test_return"] = evaluations["test_return"][0]
        params = jax.tree.map(lambda x: x[0], params)
    return TrainResult(
        params, metrics, evaluations, heuristics, state, run_dir, members if swept else None
    )
