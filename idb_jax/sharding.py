"""Spreading a run over every device: the seed axis, or else the input-sequence axis.

A run's work has two batch axes: the seeds (independent programs, vmapped) and, inside each
seed, the n input sequences x k rollouts. With D devices, ``placement`` shards the seed axis when
D divides ``num_seeds`` (no communication at all: each device trains its own seeds), else the
n input sequences when D divides ``num_inputs`` (the rollouts split over devices; the
updates' sums over the batch become cross-device reductions, placed by XLA), else it keeps
the run on one device and says why.

Multi-process runs (one process per host, or several on one machine) start with
``jax.distributed`` when ``JAX_COORDINATOR_ADDRESS`` is set (``maybe_initialize_distributed``);
the mesh then spans every process's devices, and each process runs the same program on its
own shard. Every array that leaves the devices goes through ``to_host``, which gathers what
spans processes, so every process holds the same metrics; only the primary process (index 0)
writes the run folder (``is_primary``).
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


DISTRIBUTED_ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def maybe_initialize_distributed() -> bool:
    """Join a multi-process run when ``JAX_COORDINATOR_ADDRESS`` is set; True if it did.

    Before any JAX computation (it fixes the devices). The environment: ``JAX_COORDINATOR_ADDRESS``
    (``HOST:PORT`` of process 0, which serves there), ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID`` (0 to N-1); the last two may be left to jax's cluster detection (SLURM,
    Open MPI, ...). ``JAX_LOCAL_DEVICE_IDS`` (read by jax) limits a process to some of its
    host's GPUs. On CPUs the processes' collectives go through gloo."""
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if not address or jax.distributed.is_initialized():
        return False
    counts = {}
    for name in DISTRIBUTED_ENV[1:]:
        value = os.environ.get(name)
        try:
            counts[name] = None if value in (None, "") else int(value)
        except ValueError:
            raise ValueError(f"{name} must be a whole number, got {value!r}") from None
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            address,
            num_processes=counts["JAX_NUM_PROCESSES"],
            process_id=counts["JAX_PROCESS_ID"],
        )
    except ValueError as e:
        raise ValueError(
            f"JAX_COORDINATOR_ADDRESS={address} is set, so this process joins a multi-process "
            f"run, but {str(e)[0].lower()}{str(e)[1:]} Set JAX_NUM_PROCESSES (how many) and "
            f"JAX_PROCESS_ID (0 for the process at that address, then 1, 2, ...)"
        ) from None
    return True


def is_primary() -> bool:
    """Whether this process writes the run's files: the only one, or process 0 of several."""
    return jax.process_index() == 0


def _is_key(x: Any) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_host(tree: Any) -> Any:
    """``tree``'s arrays as numpy on this process (``jax.device_get``), those that span
    processes gathered whole: every process gets the same values. With several processes, a
    collective: every process calls it at the same point of the run. PRNG keys stay keys."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x: Any) -> Any:
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return jax.device_get(x)
        if _is_key(x):
            data = multihost_utils.process_allgather(jax.random.key_data(x), tiled=True)
            return jax.random.wrap_key_data(np.asarray(data), impl=jax.random.key_impl(x))
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree.map(one, tree)


def broadcast(value: Any) -> Any:
    """Process 0's ``value`` (numbers, arrays) on every process; itself with one process."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    return jax.device_get(multihost_utils.broadcast_one_to_all(value))


def _put(tree: Any, sharding: NamedSharding) -> Any:
    """``jax.device_put`` of a tree this process holds whole onto ``sharding``; on a mesh that
    spans processes, each process places its own devices' shards (PRNG keys as their data)."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def one(x: Any) -> Any:
        if _is_key(x):
            data = _put(jax.random.key_data(x), sharding)
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(one, tree)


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
        return _put(state, NamedSharding(self.mesh, spec))

    def replicate(self, tree: Any) -> Any:
        if self.mesh is None:
            return tree
        return _put(tree, NamedSharding(self.mesh, P()))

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
