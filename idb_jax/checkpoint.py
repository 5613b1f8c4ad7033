"""Checkpoints of a training run with orbax: the train state of every seed and the history
of metrics and evaluations so far, so that a resumed run continues the same RNG stream and
ends with the same ``TrainResult`` an uninterrupted run would.

A checkpoint is a flat dict of arrays (the train state's leaves in tree order, PRNG keys as
their raw key data); the structure comes back from the run's own config (``Trainer.init``
traced abstractly), so a checkpoint from another config is detected leaf by leaf. Orbax
writes each step into a temporary folder and renames it when complete, so a crash mid-write
leaves the previous checkpoint as the latest one. Each checkpoint also records, as JSON metadata
(``record``), the run that wrote it: its config and the fingerprints of its input data, which
a resume is checked against (``idb_jax.resume.check_resume``). A checkpoint whose files were
truncated or corrupted since is refused with ``DamagedCheckpoint``, which names the intact
checkpoints left and how to resume from the latest of them.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from idb_jax.ops import first_nonfinite
from idb_jax.ops import is_prng_key as _is_key


class CheckpointMismatch(ValueError):
    """The checkpoint on disk was written by a run with other shapes (another config)."""


class DamagedCheckpoint(ValueError):
    """A checkpoint on disk cannot be read: a file of it was truncated or corrupted (the
    original error is chained)."""


class NonFiniteCheckpoint(ValueError):
    """A state to checkpoint, or a checkpoint on disk, holds NaN or inf: it is no state to
    resume from, so it is never written, and never restored."""


def _flatten_state(state: Any) -> dict[str, np.ndarray]:
    leaves = jax.tree.leaves(state)
    return {
        f"{i:05d}": np.asarray(jax.random.key_data(x) if _is_key(x) else x)
        for i, x in enumerate(leaves)
    }


def _unflatten_state(flat: dict[str, Any], template: Any, where: Path) -> Any:
    leaves, treedef = jax.tree.flatten(template)
    if len(flat) != len(leaves):
        raise CheckpointMismatch(
            f"the checkpoint in {where} holds {len(flat)} arrays but this config's train state "
            f"has {len(leaves)}: it was written by a run with another algorithm, baseline or "
            f"environment; resume it with its own config.json"
        )
    out = []
    for i, like in enumerate(leaves):
        value = np.asarray(flat[f"{i:05d}"])
        want = jax.eval_shape(jax.random.key_data, like) if _is_key(like) else like
        if value.shape != want.shape or value.dtype != want.dtype:
            raise CheckpointMismatch(
                f"the checkpoint in {where} does not match this config: array {i} has shape "
                f"{value.shape} {value.dtype}, this config needs {want.shape} {want.dtype} "
                f"(another network size, number of seeds, environment size or baseline?)"
            )
        out.append(jax.random.wrap_key_data(value) if _is_key(like) else jnp.asarray(value))
    return jax.tree.unflatten(treedef, out)


class Checkpointer:
    """Save and restore ``(state, history)`` in ``folder``; keeps the latest ``keep``."""

    def __init__(self, folder: str | Path, keep: int = 2):
        self.folder = Path(folder).absolute()
        # Of a multi-process run, process 0 alone writes (the state gathered whole) and the
        # others only read: each process's manager is its own, with no barrier between them.
        alone = {}
        if jax.process_count() > 1:
            me = jax.process_index()
            alone["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
                primary_host=me, active_processes={me}
            )
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False, **alone
        )
        # The handler named up front: reading a step's metadata then needs no restore first.
        self.manager = ocp.CheckpointManager(
            self.folder, options=options, item_handlers=ocp.StandardCheckpointHandler()
        )

    def latest(self) -> int | None:
        """Iterations done at the latest complete checkpoint (None: there is none)."""
        return self.manager.latest_step()

    def save(
        self,
        iteration: int,
        state: Any,
        history: dict[str, np.ndarray],
        record: dict[str, Any] | None = None,
    ) -> None:
        """Write a checkpoint, with ``record`` (JSON: what wrote it) as its metadata; refuses
        (``NonFiniteCheckpoint``) one that holds NaN or inf."""
        item = {"state": _flatten_state(state), "history": dict(history)}  # on the host
        bad = first_nonfinite(item)
        if bad:
            part, key = bad.removeprefix("['").removesuffix("']").split("']['", 1)
            if part == "state":  # name the leaf of the state, not its index
                path = jax.tree_util.tree_flatten_with_path(state)[0][int(key)][0]
                key = jax.tree_util.keystr(path).lstrip(".")
            bad = f"{part} {key}"
            raise NonFiniteCheckpoint(
                f"refusing to checkpoint iteration {iteration} in {self.folder}: {bad} holds "
                f"NaN or inf, and a checkpoint must be a good state to resume from"
            )
        metadata = None if record is None else {"run": record}
        self.manager.save(
            iteration, args=ocp.args.StandardSave(item), force=True, custom_metadata=metadata
        )
        self.manager.wait_until_finished()

    def record(self, iteration: int | None = None) -> dict[str, Any] | None:
        """The ``record`` saved with the checkpoint at ``iteration`` (default: the latest),
        read without restoring any array; None for a checkpoint written without one (by a
        version before records)."""
        step = self.latest() if iteration is None else iteration
        if step is None:
            return None
        try:
            metadata = self.manager.metadata(step)
        except Exception as e:
            raise self._damaged(step, e) from e
        return metadata.custom_metadata.get("run")

    def restore(self, template: Any, iteration: int | None = None) -> tuple[Any, dict]:
        """The state (structured like ``template``, e.g. ``jax.eval_shape`` of the init) and
        the history of the checkpoint at ``iteration`` (default: the latest)."""
        step = self.latest() if iteration is None else iteration
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {self.folder}")
        if step not in self.manager.all_steps():
            raise FileNotFoundError(f"no checkpoint of iteration {step} in {self.folder}")
        try:
            item = self.manager.restore(step, args=ocp.args.StandardRestore())
        except Exception as e:
            raise self._damaged(step, e) from e
        bad = first_nonfinite(dict(item))
        if bad:
            raise NonFiniteCheckpoint(
                f"the checkpoint of iteration {step} in {self.folder} holds NaN or inf ({bad}): "
                f"it is no state to resume from; delete {self.folder / str(step)} to resume "
                f"from the one before"
            )
        state = _unflatten_state(dict(item["state"]), template, self.folder)
        history = {k: np.asarray(v) for k, v in item["history"].items()}
        return state, history

    def _readable(self, step: int) -> bool:
        """Whether the checkpoint of ``step`` reads back whole (its metadata and arrays)."""
        try:
            self.manager.metadata(step)
            self.manager.restore(step, args=ocp.args.StandardRestore())
        except Exception:
            return False
        return True

    def _damaged(self, step: int, error: Exception) -> DamagedCheckpoint:
        """The error for the checkpoint of ``step``, which failed to read with ``error``: which
        other checkpoints are intact (each read back whole) and how to resume from one."""
        lines = str(error).strip().splitlines() or [type(error).__name__]
        reason = lines[0] if len(lines[0]) <= 200 else lines[0][:200] + "..."
        folder, run = self.folder / str(step), self.folder.parent
        intact = [s for s in self.manager.all_steps() if s != step and self._readable(s)]
        earlier = [s for s in intact if s < step]
        if earlier:
            others = ", ".join(map(str, sorted(intact)))
            move = shlex.join(["mv", str(folder), f"{folder}.damaged"])
            resume = shlex.join(["python", "train.py", "--resume", str(run)])
            advice = (
                f"The checkpoint{'s' if len(intact) > 1 else ''} of iteration {others} "
                f"{'are' if len(intact) > 1 else 'is'} intact: to resume from iteration "
                f"{max(earlier)}, move the damaged one aside ({move}; a folder not named by an "
                f"iteration is ignored) and run {resume} again, which trains the iterations "
                f"after {max(earlier)} again, to the same result"
            )
        else:
            config = shlex.join(["python", "train.py", "--config", str(run / "config.json")])
            advice = (
                "No earlier checkpoint of this run is intact, so there is nothing to resume "
                f"from: start the run again in a new folder ({config})"
            )
        return DamagedCheckpoint(
            f"the checkpoint of iteration {step} in {self.folder} is damaged (a file of it is "
            f"truncated or corrupted) and cannot be read: {type(error).__name__}: {reason}. "
            f"{advice}"
        )

    def close(self) -> None:
        self.manager.close()
