"""Where the seeds run: a 1-D device mesh over the seed axis, placement, and how the seeds on one
device are batched (vmap, or one by one)."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

MAP_THRESHOLD = 200_000  # decoder rows x width above which XLA:CPU runs seeds faster one by one

def default_batching(cfg) -> str:
    """How a `train.StepConfig` batches its seeds: `vmap` for accelerators and small CPU programs, `map`
    for large CPU programs.

    On XLA:CPU a vmapped matmul becomes a batched dot; for the VdP setting (64 x 33 decoder rows,
    width 192) that runs 2.4x slower than issuing the seeds' dots one after another, while for the
    pendulum setting (32 x 13 rows, width 128) batching is 2x faster (`experiments.benchmark`).
    """
    rows = cfg.batch_size * (cfg.weights.k_m + 1)
    large = rows * cfg.spec.hidden >= MAP_THRESHOLD
    return "map" if jax.default_backend() == "cpu" and large else "vmap"

def seed_mesh(num_seeds: int, max_devices: int | None = None) -> Mesh:
    """A 1-D mesh over the largest number of local devices that divides the seed count."""
    devices = jax.local_devices()
    limit = min(len(devices), max_devices or len(devices), num_seeds)
    count = max(d for d in range(1, limit + 1) if num_seeds % d == 0)
    return Mesh(np.array(devices[:count]), ("seeds",))

def seed_sharding(mesh: Mesh) -> NamedSharding:
    """The leading (seed) axis split across `mesh`."""
    return NamedSharding(mesh, PartitionSpec("seeds"))

def shard_seeds(tree, mesh: Mesh):
    """Place the leading (seed) axis of every leaf across `mesh`."""
    return jax.device_put(tree, seed_sharding(mesh))

def seed_sharded(abstract, mesh: Mesh):
    """Abstract values (shape, dtype) placed as `shard_seeds` places arrays, for compiling ahead of them."""
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=seed_sharding(mesh)), abstract)

def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))
