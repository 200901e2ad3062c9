"""A replay buffer as a pytree of fixed-size device arrays: insertion and uniform sampling stay on device."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array


@struct.dataclass
class ReplayBuffer:
    """A device-resident ring buffer: `data` a pytree of [capacity, ...] arrays, `ptr` the next write index,
    `size` the filled count (<= capacity).
    """
    data: Any  # pytree of [capacity, ...] arrays
    ptr: Array
    size: Array

    @property
    def capacity(self) -> int:
        """The number of transitions the buffer holds when full."""
        return jax.tree.leaves(self.data)[0].shape[0]


def init(example: Any, capacity: int) -> ReplayBuffer:
    """An empty buffer shaped like one batch `example` ([n, ...] leaves) times capacity rows."""
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape[1:], x.dtype), example)
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add(buf: ReplayBuffer, batch: Any) -> ReplayBuffer:
    """Insert a batch of n rows at the write pointer, wrapping around (capacity must be a multiple of n)."""
    n = jax.tree.leaves(batch)[0].shape[0]
    data = jax.tree.map(lambda d, x: jax.lax.dynamic_update_slice_in_dim(d, x.astype(d.dtype), buf.ptr, 0),
                        buf.data, batch)
    return ReplayBuffer(data, (buf.ptr + n) % buf.capacity, jnp.minimum(buf.size + n, buf.capacity))


def sample(buf: ReplayBuffer, key: Array, batch_size: int) -> Any:
    """Uniform rows (with replacement) among those written so far."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda d: d[idx], buf.data)


def sample_recent(buf: ReplayBuffer, key: Array, batch_size: int, rows: Array | int) -> Any:
    """Uniform rows (with replacement) among the `rows` written last, clipped to those written so far.

    Row j of that window is the j-th oldest of them, so a window of the last n rows of a batch inserted by
    `add` draws exactly what `batch[randint(key, (batch_size,), 0, n)]` would draw.
    """
    rows = jnp.clip(rows, 1, jnp.maximum(buf.size, 1))
    idx = (buf.ptr - rows + jax.random.randint(key, (batch_size,), 0, rows)) % buf.capacity
    return jax.tree.map(lambda d: d[idx], buf.data)


def recent(buf: ReplayBuffer, rows: int) -> tuple[Any, Array]:
    """The `rows` rows written last (oldest first) and a mask [rows] of those that hold data: while fewer
    are stored, the first rows - size are left out, as `sample_recent` clips its window."""
    j = jnp.arange(rows)
    data = jax.tree.map(lambda d: d[(buf.ptr - rows + j) % buf.capacity], buf.data)
    return data, j >= rows - jnp.minimum(rows, buf.size)
