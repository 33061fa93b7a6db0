"""Data-parallel mesh over every device of every process: the batch is sharded over a
`data` axis, the state and the teacher are replicated.

One process or several (distributed.initialize), the same code: each process makes only
the rows of the global batch its own devices hold (`local_rows`) and the global array is
assembled from those (`shard_batch`), so the global batch, and the run, do not depend on
how many processes make it.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P


def make_mesh(num_devices=None):
    """1-D `data` mesh over the first `num_devices` of jax.devices() (all processes')."""
    devs = jax.devices()[: num_devices or jax.device_count()]
    return jax.sharding.Mesh(np.array(devs), ("data",))


def replicated(mesh):
    return NamedSharding(mesh, P())


def batch_sharding(mesh):
    return NamedSharding(mesh, P("data"))


def check_batch_size(batch_size, mesh):
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(f"data.batch_size {batch_size} is not divisible by the {n} "
                         "devices of the data mesh; change data.batch_size")


def local_rows(mesh, batch_size):
    """(lo, hi): the rows [lo, hi) of a global batch of `batch_size` that this process's
    devices hold (all of them for one process)."""
    check_batch_size(batch_size, mesh)
    idx = batch_sharding(mesh).addressable_devices_indices_map((batch_size,))
    spans = sorted((s[0].indices(batch_size)[:2] for s in idx.values()))
    lo, hi = spans[0][0], spans[-1][1]
    if sum(b - a for a, b in spans) != hi - lo:
        raise ValueError("this process's devices do not hold one contiguous block of the "
                         "batch; build the mesh with make_mesh")
    return lo, hi


def shard_batch(batch, mesh, batch_size=None):
    """This process's rows of a batch (dict of [b_local, ...] arrays; all rows for one
    process) -> global arrays [batch_size, ...] sharded over the data axis."""
    sh = batch_sharding(mesh)
    out = {}
    for k, v in batch.items():
        n = batch_size or v.shape[0] * jax.process_count()
        check_batch_size(n, mesh)
        out[k] = jax.make_array_from_process_local_data(sh, np.asarray(v),
                                                        (n,) + v.shape[1:])
    return out


def replicate(tree, mesh):
    """Host (or single-device) arrays, equal on every process -> arrays replicated over
    every device of the mesh."""
    sh = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])

    return jax.tree.map(put, tree)


def to_host(tree):
    """Replicated (or fully addressable) arrays -> NumPy, without collectives: each
    process reads its own copy, so any subset of processes may call it."""

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)

    return jax.tree.map(get, tree)
