"""Shard the run axis (sweep points x seeds) over devices with ``jax.sharding``.

Every leaf of the training carry has the run axis first, so one
``NamedSharding`` over a 1-D mesh axis ``seeds`` places whole runs on devices;
the jitted chunk then runs each device's runs where they live. Several hosts
join through ``jax.distributed.initialize()`` before this is called; the mesh
then spans ``jax.devices()``.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


class ShardingError(ValueError):
    """The requested device count does not fit the runs."""


def choose_device_count(num_runs: int, requested: int, available: int) -> int:
    """Devices to use: ``requested`` (0 = as many as divide ``num_runs`` evenly)."""
    if requested > available:
        visible = f"{available} device is" if available == 1 else f"{available} devices are"
        raise ShardingError(f"run.devices={requested} but only {visible} visible")
    if requested:
        if num_runs % requested:
            raise ShardingError(
                f"{num_runs} runs cannot be split evenly over {requested} "
                "devices; choose a seed count divisible by the device count"
            )
        return requested
    return max(d for d in range(1, available + 1) if num_runs % d == 0)


def run_mesh(num_runs: int, requested: int = 0) -> Mesh | None:
    """A mesh over the devices that will hold the runs, or None for one device."""
    devices = jax.devices()
    n = choose_device_count(num_runs, requested, len(devices))
    if n == 1:
        return None
    return Mesh(np.asarray(devices[:n]), ("seeds",))


def shard_runs(tree, requested: int = 0):
    """Place a pytree whose leaves all lead with the run axis across devices."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return tree
    mesh = run_mesh(leaves[0].shape[0], requested)
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("seeds")))
