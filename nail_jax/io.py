"""Atomic writes of run outputs, and saving / loading a policy together with its observation normaliser."""
from __future__ import annotations

import json
import os
import tempfile
from typing import Any, Callable

import jax
import numpy as np
from flax import serialization


def atomic_write_bytes(path: str, payload: bytes) -> None:
    """Write to a temporary file in the same folder, then rename: readers never see a partial file."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    """Write `text` to `path` atomically (a temporary file in the same folder, then a rename)."""
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str, obj: Any) -> None:
    """Write `obj` as indented, key-sorted JSON to `path` atomically; numpy scalars, arrays and tuples
    become JSON numbers and lists.
    """
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def save_policy(path: str, policy_params, normalizer, act_dim: int, hidden, extra: dict | None = None) -> None:
    """Save policy parameters (any leading seed axis kept) with the observation normaliser they need."""
    payload = {
        "params": jax.tree.map(np.asarray, policy_params),
        "obs_mean": np.asarray(normalizer.mean),
        "obs_std": np.asarray(normalizer.std),
        "meta": json.dumps({"act_dim": int(act_dim), "hidden": [int(h) for h in hidden], **(extra or {})}),
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(payload))


def load_policy(path: str, seed_index: int | None = None) -> Callable:
    """`act(obs, key, deterministic=False) -> action` of a saved policy, raw observations in.

    For a file holding several seeds, `seed_index` picks one (default 0).
    """
    import jax.numpy as jnp

    from nail_jax import distributions, networks

    with open(path, "rb") as f:
        payload = serialization.msgpack_restore(f.read())
    meta = json.loads(payload["meta"])
    params = payload["params"]
    n_seeds = meta.get("num_seeds")
    if n_seeds is not None:
        params = jax.tree.map(lambda x: x[seed_index or 0], params)
    policy = networks.TanhGaussianPolicy(meta["act_dim"], tuple(meta["hidden"]),
                                         log_std_max=meta.get("log_std_max", 0.0))
    mean_, std_ = jnp.asarray(payload["obs_mean"]), jnp.asarray(payload["obs_std"])

    @jax.jit
    def _dist(obs):
        return policy.apply(params, (obs - mean_) / std_)

    def act(obs, key=None, deterministic: bool = False):
        mean, log_std = _dist(jnp.asarray(obs, jnp.float32))
        if deterministic or key is None:
            return distributions.mode(mean)
        return distributions.sample(key, mean, log_std)[0]

    return act
