"""Resuming a run: what a resume may change, and the checks before it continues (the
iterations done, and what its checkpoint recorded of its config and input data)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

from idb_jax.config import TrainConfig, migrated
from idb_jax.runs import CONFIG, CONFIG_CHANGES

RESUME_MAY_CHANGE = (
    "num_iterations",
    "physics_threads",
    "unroll",
    "early_exit",
    "trpo_chunk_steps",
)
"""The fields a resume may change without ``allow_config_change``: ``num_iterations`` extends
the run (never below what is done), and the others set only how fast it runs (the C physics'
host threads, the rollout loop's unroll, stopping a batch once its episodes ended, TRPO's
passes over the valid steps alone), never what it computes (beyond floating-point order).
Every other field defines the experiment (``physics`` among them: it chooses the
simulator)."""


def run_record(cfg: TrainConfig, input_data: dict[str, Any]) -> dict[str, Any]:
    """What each checkpoint records of the run that wrote it (``Checkpointer.save``): the
    config (the physics backend resolved) and the fingerprints of the environment's input
    data (``InputDrivenEnv.input_data``)."""
    return {"config": cfg.to_dict(), "input_data": input_data}


def config_changes(before: dict[str, Any], after: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """``{field: (before, after)}`` for the fields a resume must not change silently (all
    but ``RESUME_MAY_CHANGE``); ``before`` is ``TrainConfig.to_dict`` of a config, as JSON
    gives it back (a field it lacks, added by a later version, counts as its default; an
    older version's fields count as ``TrainConfig.from_dict`` reads them, ``migrated``)."""
    new, defaults = after.to_dict(), TrainConfig().to_dict()
    before = migrated(before)
    old = {k: before.get(k, defaults[k]) for k in new}
    return {k: (old[k], new[k]) for k in new if old[k] != new[k] and k not in RESUME_MAY_CHANGE}


def describe_changes(changes: dict[str, tuple[Any, Any]]) -> str:
    return ", ".join(f"{k} ({a!r} -> {b!r})" for k, (a, b) in changes.items())


def check_resume(path: Path, num_iterations: int) -> int:
    """The iterations the run in ``path`` has done (its latest checkpoint, which ``--resume``
    continues from). A resume may keep ``num_iterations`` or raise it (to extend a finished
    run), never lower it below what is done: config.json would then contradict the logs."""
    from idb_jax.checkpoint import Checkpointer  # orbax: no compiled work

    checkpoints = Checkpointer(path / "checkpoints")
    try:
        done = checkpoints.latest()
    finally:
        checkpoints.close()
    if done is None:
        raise FileNotFoundError(
            f"cannot resume {path}: its checkpoints/ holds no checkpoint (the run stopped before "
            f"its first one); start it again in another folder, e.g. python train.py --config "
            f"{path / CONFIG}"
        )
    if num_iterations < done:
        raise ValueError(
            f"cannot resume {path} with num_iterations={num_iterations}: it has done {done} "
            f"iterations (its latest checkpoint); give --num-iterations {done} or more (more "
            f"extends the run), or start a new run"
        )
    return done


def resume_changes(
    path: Path,
    cfg: TrainConfig,
    input_data: dict[str, Any],
    allow_config_change: bool = False,
) -> dict[str, tuple[Any, Any]]:
    """What resuming the run in ``path`` with ``cfg`` and ``input_data`` (the environment's,
    ``InputDrivenEnv.input_data``) changes of what its latest checkpoint recorded: ``{field:
    (before, after)}``, and ``{"input_data.NAME": (before, after)}`` for input data whose
    fingerprint changed (a trace folder edited since, or a relative path that now names
    another folder).

    Any such change, made by a flag or by editing config.json, is refused with a
    ``ValueError`` unless ``allow_config_change``: a resume continues the same experiment, and
    only ``RESUME_MAY_CHANGE`` may differ. A checkpoint of a version that recorded nothing is
    checked against config.json."""
    from idb_jax.checkpoint import Checkpointer  # orbax: no compiled work

    checkpoints = Checkpointer(path / "checkpoints")
    try:
        done, record = checkpoints.latest(), checkpoints.record()
    finally:
        checkpoints.close()
    if record is not None:
        before, source = record["config"], f"its checkpoint of iteration {done}"
    elif (path / CONFIG).is_file():
        before, source = json.loads((path / CONFIG).read_text()), CONFIG
    else:
        return {}
    changes = config_changes(before, cfg)
    changed = describe_changes(changes)
    for name, now in input_data.items():
        then = (record or {}).get("input_data", {}).get(name)
        if then is None:
            continue
        if then["sha256"] != now["sha256"]:
            changes[f"input_data.{name}"] = (then, now)
            changed += (", " if changed else "") + (
                f"the files of {name} ({then['path']}, sha256 {then['sha256'][:12]}...; now "
                f"{now['path']}, sha256 {now['sha256'][:12]}...), on which the earlier "
                f"iterations trained or tested"
            )
        elif then["path"] != now["path"]:
            warnings.warn(
                f"resuming {path}: {name} is now {now['path']} (it was {then['path']}); its "
                f"files are the same (sha256 {now['sha256'][:12]}...), so the run goes on",
                stacklevel=2,
            )
    if changes and not allow_config_change:
        raise ValueError(
            f"cannot resume {path}: it differs from what {source} recorded in {changed}. A "
            f"resume continues the same experiment; only {', '.join(RESUME_MAY_CHANGE)} may "
            f"change. Undo the change (in config.json, the flags or the data), start a new run, "
            f"or pass --allow-config-change (in Python: train(..., allow_config_change=True)) "
            f"to continue with it anyway, recorded in {path / CONFIG_CHANGES}"
        )
    return changes
