"""Spread the seed axis of a vmapped program over devices with `jax.sharding` (no pmap).

Seeds are independent, so sharding the leading (seed) axis of every per-seed input over a 1-D mesh lets
XLA run each device's seeds locally with no communication; the dataset is replicated. Results per seed
equal the single-device run up to float rounding. Multi-host: call `jax.distributed.initialize()` first
(the CLIs' `--distributed`); `jax.devices()` then spans every host and arrays are assembled from each
process's shards.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nail_jax.errors import ConfigError, describe

SEED_AXIS = "seeds"


def choose_devices(num_seeds: int, requested: int | None = None, devices: Sequence | None = None) -> list:
    """The devices to shard `num_seeds` seeds over: `requested` of them, or by default as many of all
    devices as divide the seed count (so 10 seeds on 4 GPUs use 2)."""
    devices = list(jax.devices() if devices is None else devices)
    if requested is None:
        return devices[: math.gcd(num_seeds, len(devices))]
    if not 1 <= requested <= len(devices):
        raise ConfigError(describe("devices", f"between 1 and the {len(devices)} available", requested,
                                   f"pass --devices={len(devices)} or fewer"))
    if num_seeds % requested:
        raise ConfigError(describe("devices", f"a divisor of num_seeds={num_seeds}", requested,
                                   f"pass --num-seeds as a multiple of {requested}, or --devices={math.gcd(num_seeds, requested)}"))
    return devices[:requested]


def seed_mesh(devices: Sequence) -> Mesh:
    """A one-axis device mesh over `devices`, the axis named SEED_AXIS (seeds are split along it)."""
    return Mesh(np.asarray(devices), (SEED_AXIS,))


def seed_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh, the rest whole."""
    return NamedSharding(mesh, PartitionSpec(SEED_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding that keeps a full copy on every device of `mesh` (the dataset, see `replicate`)."""
    return NamedSharding(mesh, PartitionSpec())


def _put(x, sharding: NamedSharding):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(_put(jax.random.key_data(x), sharding))
    host = np.asarray(x)
    # make_array_from_callback asks each process only for its own shards, so this also works multi-host.
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def shard_seeds(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf of a per-seed pytree (leading seed axis) split over the mesh."""
    return jax.tree.map(lambda x: _put(x, seed_sharding(mesh)), tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf whole on every device of the mesh (the dataset)."""
    return jax.tree.map(lambda x: _put(x, replicated(mesh)), tree)


def to_host(tree: Any) -> Any:
    """Fetch a (possibly multi-host) sharded pytree to numpy on this process; PRNG keys stay keys."""

    def gather(x):
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    def one(x):
        if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(gather(jax.random.key_data(x)))
        return gather(x)

    return jax.tree.map(one, tree)


def run_seeds(train, keys, devices: Sequence | None = None, num_devices: int | None = None):
    """`jax.jit(jax.vmap(train))(keys)` with the seed axis sharded over devices; results on the host."""
    devs = choose_devices(keys.shape[0], num_devices, devices)
    mesh = seed_mesh(devs)
    out = jax.jit(jax.vmap(train), out_shardings=seed_sharding(mesh))(shard_seeds(keys, mesh))
    return to_host(out)
