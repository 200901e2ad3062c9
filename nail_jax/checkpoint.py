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
from nail_jax.io import atomic_write_bytes, read_msgpack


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
    payload = read_msgpack(path, "checkpoint", "resume a run folder that wrote checkpoint.msgpack (runs save one "
                           "after every evaluation).", "the file is truncated; restart the run with --overwrite.")
    leaves_t, treedef = jax.tree.flatten(template)
    if payload["num_leaves"] != len(leaves_t):
        raise NailError(f"checkpoint: expected {len(leaves_t)} arrays for this configuration, found "
                        f"{payload['num_leaves']}: it was written by another configuration, another version of "
                        f"nail_jax or of a library whose state it holds (MJX's, say). Fix: resume with the flags "
                        f"and versions that wrote it (a run's config.json records both), or start the run afresh "
                        f"with --overwrite.")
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


# ---------------------------------------------------------------------------------------------------
# orbax backend: the same contract, stored as an orbax CheckpointManager directory (one step per save,
# the last two kept; orbax finalises each step atomically, so a kill mid-save leaves the previous one).
# ---------------------------------------------------------------------------------------------------


def _to_json(x):
    if isinstance(x, dict):
        return {k: _to_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_json(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)):
        return {"__array__": np.asarray(x).tolist(), "dtype": str(np.asarray(x).dtype)}
    return x


def _from_json(x):
    if isinstance(x, dict):
        if "__array__" in x:
            return np.asarray(x["__array__"], dtype=x["dtype"])
        return {k: _from_json(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_from_json(v) for v in x]
    return x


def _manager(directory: str):
    import orbax.checkpoint as ocp

    return ocp, ocp.CheckpointManager(os.path.abspath(directory),
                                      options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True))


def save_orbax(directory: str, tree: Any, extra: dict | None = None, step: int = 0) -> None:
    """Save `tree` (all seeds' carry) and `extra` as step `step` of an orbax checkpoint directory."""
    ocp, mgr = _manager(directory)
    state = jax.tree.map(lambda x: np.asarray(jax.random.key_data(x) if _is_key(x) else x), tree)
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           extra=ocp.args.JsonSave(_to_json(extra or {}))), force=True)
    mgr.wait_until_finished()
    mgr.close()


def load_orbax(directory: str, template: Any) -> tuple[Any, dict]:
    """The latest step of an orbax checkpoint directory, in the structure of `template`. Returns (tree, extra)."""
    ocp, mgr = _manager(directory)
    step = mgr.latest_step()
    if step is None:
        raise NailError(f"checkpoint: expected an orbax checkpoint in {directory!r}, found none. Fix: resume a run "
                        "folder that was started with --checkpoint-format=orbax.")
    def abstract_leaf(t):
        if _is_key(t):
            kd = jax.eval_shape(jax.random.key_data, t)
            return jax.ShapeDtypeStruct(kd.shape, kd.dtype)
        return jax.ShapeDtypeStruct(t.shape, t.dtype)

    abstract = jax.tree.map(abstract_leaf, template)
    try:
        got = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                        extra=ocp.args.JsonRestore()))
    except Exception as e:
        raise NailError(f"checkpoint: could not restore step {step} of {directory!r} into this configuration ({e}). "
                        "Fix: resume with the same --num-seeds and network sizes.") from e
    finally:
        mgr.close()
    tree = jax.tree.map(lambda t, x: jax.random.wrap_key_data(np.asarray(x)) if _is_key(t) else np.asarray(x),
                        template, got["state"])
    return tree, _from_json(got["extra"])
