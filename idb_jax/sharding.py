"""Spreading a run over every device: the seed axis, or else the input-sequence axis.

A run's work has two batch axes: the seeds (independent programs, vmapped) and, inside each
seed, the n input sequences x k rollouts. With D devices, ``placement`` shards the seed axis when
D divides ``num_seeds`` (no communication at all: each device trains its own seeds), else the
n input sequences when D divides ``num_inputs`` (the rollouts split over devices; the
updates' sums over the batch become cross-device reductions, placed by XLA), else it keeps
the run on one device and says why. Multi-host runs start with ``jax.distributed`` when its
environment (``JAX_COORDINATOR_ADDRESS``) is set; the mesh then spans every host's devices.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from idb_jax.config import TrainConfig

AXIS = "batch"


def maybe_initialize_distributed() -> bool:
    """Join a multi-host run when its coordinator is configured; True if it did."""
    if os.environ.get("JAX_COORDINATOR_ADDRESS") and not jax.distributed.is_initialized():
        jax.distributed.initialize()
        return True
    return False


@dataclass(frozen=True)
class Placement:
    """Where a run's arrays live: ``axis`` is "seeds", "inputs" or None (one device)."""

    mesh: Mesh | None
    axis: str | None

    @property
    def num_devices(self) -> int:
        return 1 if self.mesh is None else self.mesh.size

    def describe(self, members: int, num_inputs: int) -> str:
        """One line for the user: which devices, and what each one runs."""
        if self.mesh is None:
            return f"one device ({jax.devices()[0]})"
        devices = ", ".join(str(d) for d in self.mesh.devices.flat)
        if self.axis == "seeds":
            share = f"{members} seeds (x sweep settings), {members // self.num_devices} per device"
        else:
            share = (
                f"each seed's {num_inputs} input sequences and their rollouts, "
                f"{num_inputs // self.num_devices} per device"
            )
        return f"{self.num_devices} devices ({devices}): {share}"

    def place_state(self, state: Any) -> Any:
        """Put a (seed-stacked) train state on the mesh."""
        if self.mesh is None:
            return state
        spec = P(AXIS) if self.axis == "seeds" else P()
        return jax.device_put(state, NamedSharding(self.mesh, spec))

    def replicate(self, tree: Any) -> Any:
        if self.mesh is None:
            return tree
        return jax.device_put(tree, NamedSharding(self.mesh, P()))

    def constrain_inputs(self, inputs: Any) -> Any:
        """Inside the compiled step: split the n input sequences (and so their rollouts) over
        the devices when the placement shards the input axis."""
        if self.axis != "inputs":
            return inputs
        return jax.lax.with_sharding_constraint(inputs, NamedSharding(self.mesh, P(AXIS)))


def placement(
    cfg: TrainConfig, devices: list | None = None, members: int | None = None
) -> Placement:
    """Where a run of ``cfg`` goes on ``devices`` (default: all). ``members``: the size of the
    leading (seed) axis, ``num_seeds`` times the number of settings of a sweep (default:
    ``num_seeds``)."""
    devices = jax.devices() if devices is None else list(devices)
    count = len(devices)
    members = cfg.num_seeds if members is None else members
    if count == 1:
        return Placement(None, None)
    mesh = Mesh(np.asarray(devices), (AXIS,))
    if members % count == 0:
        return Placement(mesh, "seeds")
    if cfg.num_inputs % count == 0:
        return Placement(mesh, "inputs")
    warnings.warn(
        f"{count} devices, but neither the {members} seeds (x sweep settings) nor num_inputs="
        f"{cfg.num_inputs} is a multiple of {count}; the run stays on one device "
        f"(choose num_seeds or num_inputs divisible by {count} to use them all)",
        stacklevel=2,
    )
    return Placement(None, None)
