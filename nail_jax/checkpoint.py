"""Checkpoints of a whole vmapped training carry (all seeds at once), written atomically.

The pytree is flattened against a template of the same structure (`jax.eval_shape` of the init), so
loading needs no pickling; PRNG keys travel as their raw key data.
"""
from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from flax import serialization

from nail_jax.errors import NailError
from nail_jax.io import atomic_write_bytes


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def save(path: str, tree: Any, extra: dict | None = None) -> None:
    """Write `tree` (any pytree of arrays, typed PRNG keys included) and `extra` (msgpack-able) to `path`."""
    leaves = jax.tree.leaves(tree)
    payload = {
        "leaves": {str(i): np.asarray(jax.random.key_data(x) if _is_key(x) else x) for i, x in enumerate(leaves)},
        "num_leaves": len(leaves),
        "extra": extra or {},
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(payload))


def load(path: str, template: Any) -> tuple[Any, dict]:
    """Read a checkpoint into the structure of `template` (arrays or ShapeDtypeStructs). Returns (tree, extra)."""
    if not os.path.exists(path):
        raise NailError(f"checkpoint: expected {path!r} to exist, found no file. Fix: resume a run folder that "
                        "wrote checkpoint.msgpack (runs save one after every evaluation).")
    try:
        with open(path, "rb") as f:
            payload = serialization.msgpack_restore(f.read())
    except Exception as e:  # msgpack raises several types on truncated input
        raise NailError(f"checkpoint: expected a complete msgpack file, found an unreadable {path!r} ({e}). "
                        "Fix: the file is truncated; restart the run with --overwrite.") from e
    leaves_t, treedef = jax.tree.flatten(template)
    if payload["num_leaves"] != len(leaves_t):
        raise NailError(f"checkpoint: expected {len(leaves_t)} arrays for this configuration, found "
                        f"{payload['num_leaves']}. Fix: resume with the configuration that wrote it.")
    leaves = []
    for i, t in enumerate(leaves_t):
        x = payload["leaves"][str(i)]
        if _is_key(t):
            x = jax.random.wrap_key_data(x)  # the default implementation, which made the keys
        elif tuple(x.shape) != tuple(t.shape):
            raise NailError(f"checkpoint: array {i} expected shape {tuple(t.shape)}, found {tuple(x.shape)}. "
                            "Fix: resume with the same --num-seeds and network sizes.")
        leaves.append(x)
    return jax.tree.unflatten(treedef, leaves), payload["extra"]
