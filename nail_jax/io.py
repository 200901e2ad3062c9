"""Atomic writes of run outputs, and saving / loading a policy together with its observation normaliser."""
from __future__ import annotations

import json
import os
import tempfile
from typing import Any, Callable, NamedTuple

import jax
import numpy as np
from flax import serialization

from nail_jax.errors import NailError, describe


def atomic_write(path: str, write: Callable[[Any], None]) -> None:
    """Call `write(f)` on a binary file `f` in `path`'s folder, then rename it to `path`: readers never see a
    partial file, and a write that fails or is killed leaves any earlier `path` as it was."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_bytes(path: str, payload: bytes) -> None:
    """Write `payload` to `path` atomically (`atomic_write`)."""
    atomic_write(path, lambda f: f.write(payload))


def atomic_write_text(path: str, text: str) -> None:
    """Write `text` to `path` atomically (a temporary file in the same folder, then a rename)."""
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str, obj: Any) -> None:
    """Write `obj` as indented, key-sorted JSON to `path` atomically; numpy scalars, arrays and tuples
    become JSON numbers and lists.
    """
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def json_value(obj: Any) -> Any:
    """`obj` as `atomic_write_json` writes it and json.load reads it back (tuples as lists, numpy as numbers)."""
    return json.loads(json.dumps(obj, default=_json_default))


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


def read_msgpack(path: str, what: str, missing_fix: str, unreadable_fix: str) -> dict:
    """The payload (a dict) of the msgpack file at `path`: a policy or a checkpoint. A NailError naming
    `what`, the file and the fix when there is no such file, or it is empty, truncated or not msgpack."""
    if not os.path.isfile(path):
        raise NailError(describe(what, f"{path!r} to exist", "no file", missing_fix))
    try:
        with open(path, "rb") as f:
            payload = serialization.msgpack_restore(f.read())
    except Exception as e:  # msgpack raises several types on truncated input
        raise NailError(describe(what, "a complete msgpack file", f"an unreadable {path!r} ({e})",
                                 unreadable_fix)) from e
    if not isinstance(payload, dict):
        raise NailError(describe(what, "a msgpack file holding a dict", f"a {type(payload).__name__} in {path!r}",
                                 unreadable_fix))
    return payload


_POLICY_KEYS = ("params", "obs_mean", "obs_std", "meta")


class SavedPolicy(NamedTuple):
    """A saved policy as data: `network.apply(params, (obs - obs_mean) / obs_std)` gives the tanh-Gaussian's
    (mean, log_std) [..., act_dim] for raw observations [..., obs_dim]."""

    network: Any  # nail_jax.networks.TanhGaussianPolicy
    params: Any  # one seed's parameters
    obs_mean: np.ndarray  # [obs_dim]
    obs_std: np.ndarray  # [obs_dim]


def read_policy(path: str, seed_index: int | None = None) -> SavedPolicy:
    """The network, parameters and observation normaliser of a policy file written by `save_policy` (a run's
    policy.msgpack or eval_policies/NNNNN.msgpack). For a file holding several seeds, `seed_index` picks one
    (default 0). Pure data, so that one compiled function can take the policies of many files as arguments."""
    from nail_jax import networks

    payload = read_msgpack(path, "policy", "pass a run's policy.msgpack (runs write it when they finish)",
                           "the file is incomplete (runs write policies atomically, so it was cut elsewhere, e.g. "
                           "by a copy); copy it again or rerun")
    if any(k not in payload for k in _POLICY_KEYS):
        raise NailError(describe("policy", f"a file written by nail_jax.io.save_policy (keys {list(_POLICY_KEYS)})",
                                 f"keys {sorted(payload)} in {path!r}",
                                 "pass a run's policy.msgpack, not its checkpoint.msgpack"))
    meta = json.loads(payload["meta"])
    params = payload["params"]
    n_seeds = meta.get("num_seeds")
    if n_seeds is not None:
        i = seed_index or 0
        if not (isinstance(i, (int, np.integer)) and 0 <= i < n_seeds):
            raise NailError(describe("seed_index", f"an integer in [0, {n_seeds}) (the seeds in {path!r})",
                                     seed_index, f"pass --seed-index between 0 and {n_seeds - 1}"))
        params = jax.tree.map(lambda x: x[i], params)
    network = networks.TanhGaussianPolicy(meta["act_dim"], tuple(meta["hidden"]),
                                          log_std_max=meta.get("log_std_max", 0.0))
    mean, std = np.asarray(payload["obs_mean"]), np.asarray(payload["obs_std"])
    if meta.get("absorbing"):  # trained on (obs, indicator): raw observations in, the real states' 0 appended
        from nail_jax.rl.absorbing import OnRealStates

        network, mean, std = OnRealStates(network), mean[:-1], std[:-1]
    return SavedPolicy(network, params, mean, std)


def load_policy(path: str, seed_index: int | None = None) -> Callable:
    """`act(obs, key, deterministic=False) -> action` of a saved policy (`read_policy`), raw observations in.

    For a file holding several seeds, `seed_index` picks one (default 0).
    """
    import jax.numpy as jnp

    from nail_jax import distributions

    policy, params, mean_, std_ = read_policy(path, seed_index)

    @jax.jit
    def _dist(obs):
        return policy.apply(params, (obs - mean_) / std_)

    def act(obs, key=None, deterministic: bool = False):
        mean, log_std = _dist(jnp.asarray(obs, jnp.float32))
        if deterministic or key is None:
            return distributions.mode(mean)
        return distributions.sample(key, mean, log_std)[0]

    return act
