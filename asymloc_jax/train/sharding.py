"""Data-parallel mesh: the batch is sharded over a `data` axis, state/teacher replicated."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P


def make_mesh(num_devices=None):
    devs = jax.devices()[: num_devices or jax.device_count()]
    return jax.sharding.Mesh(np.array(devs), ("data",))


def replicated(mesh):
    return NamedSharding(mesh, P())


def batch_sharding(mesh):
    return NamedSharding(mesh, P("data"))


def shard_batch(batch, mesh):
    """Host batch (leading axis divisible by the mesh size) -> sharded global arrays."""
    n = mesh.devices.size
    for k, v in batch.items():
        if v.shape[0] % n:
            raise ValueError(f"batch axis of {k!r} ({v.shape[0]}) is not divisible by the "
                             f"{n} devices of the data mesh; change data.batch_size")
    return jax.device_put(batch, batch_sharding(mesh))


def replicate(tree, mesh):
    return jax.device_put(tree, replicated(mesh))
