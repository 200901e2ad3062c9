"""Foreign dataset formats: local Minari datasets (read and write) and D4RL-style hdf5 files (read).

Field mapping into `nail_jax.data.Transitions`:

  Minari episode_k/        observations [T+1, S] -> obs = [:-1], next_obs = [1:]; actions [T, A] (mapped
                           from the recorded Box action space to [-1, 1]);
                           rewards [T]; terminations [T] -> terminated; truncations [T] -> truncated
  D4RL hdf5                observations, actions, rewards, terminals -> terminated, timeouts -> truncated;
                           next_observations if present, else obs[i + 1] within an episode (the last
                           step of an episode without a stored successor is dropped, as D4RL's
                           qlearning_dataset does)

Minari datasets are found as a folder holding data/main_data.hdf5, or by id (e.g. "mujoco/hopper/expert-v0")
under $MINARI_DATASETS_PATH or ~/.minari/datasets, as Minari itself resolves them; nothing is downloaded.
"""
from __future__ import annotations

import json
import os

import numpy as np

from nail_jax import data as data_lib
from nail_jax.errors import DatasetError, describe
from nail_jax.io import atomic_write_json


def _h5py():
    try:
        import h5py
    except ImportError as e:
        raise DatasetError("reading or writing hdf5 datasets needs h5py. Fix: pip install h5py") from e
    return h5py


def minari_root() -> str:
    """Minari's dataset folder: $MINARI_DATASETS_PATH, else ~/.minari/datasets (Minari's own default)."""
    return os.environ.get("MINARI_DATASETS_PATH", os.path.join(os.path.expanduser("~"), ".minari", "datasets"))


def _minari_dir(path_or_id: str) -> str:
    for cand in (path_or_id, os.path.join(minari_root(), path_or_id)):
        if os.path.isfile(os.path.join(cand, "data", "main_data.hdf5")):
            return cand
    raise DatasetError(describe("Minari dataset", "a folder with data/main_data.hdf5, or a local dataset id",
                                repr(path_or_id), f"check the path or id (ids are looked up under {minari_root()}; "
                                "download with `minari download ID` where a network is available)"))


def load_minari(path_or_id: str, validate: bool = True) -> data_lib.Dataset:
    """A local Minari dataset (hdf5 storage) as a Dataset; see the module docstring for the mapping."""
    h5py = _h5py()
    root = _minari_dir(path_or_id)
    meta_path = os.path.join(root, "data", "metadata.json")
    meta = {}
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            meta = json.load(f)
    fields = {k: [] for k in ("obs", "action", "next_obs", "reward", "terminated", "truncated", "episode_id")}
    returns = []
    with h5py.File(os.path.join(root, "data", "main_data.hdf5"), "r") as f:
        names = sorted((k for k in f.keys() if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise DatasetError(describe("Minari dataset", "at least one episode_N group", "none",
                                        "check that the dataset was written completely"))
        for i, name in enumerate(names):
            g = f[name]
            if not isinstance(g["observations"], h5py.Dataset) or not isinstance(g["actions"], h5py.Dataset):
                raise DatasetError(describe(f"{name}/observations", "a Box (array) observation and action space",
                                            "a Dict/Tuple space", "flatten the spaces before recording"))
            o = np.asarray(g["observations"], np.float32).reshape(len(g["observations"]), -1)
            a = np.asarray(g["actions"], np.float32).reshape(len(g["actions"]), -1)
            T = a.shape[0]
            if o.shape[0] != T + 1:
                raise DatasetError(describe(f"{name}/observations", f"{T + 1} rows (one more than actions)",
                                            f"{o.shape[0]} rows", "re-export the dataset with Minari >= 0.4"))
            r = np.asarray(g["rewards"], np.float32).reshape(T)
            fields["obs"].append(o[:-1])
            fields["next_obs"].append(o[1:])
            fields["action"].append(a)
            fields["reward"].append(r)
            fields["terminated"].append(np.asarray(g["terminations"], bool).reshape(T))
            fields["truncated"].append(np.asarray(g["truncations"], bool).reshape(T))
            fields["episode_id"].append(np.full(T, i, np.int32))
            returns.append(float(r.sum()))
    t = data_lib.Transitions(**{k: np.concatenate(v) for k, v in fields.items()})
    space = json.loads(meta["action_space"]) if isinstance(meta.get("action_space"), str) else {}
    low, high = np.asarray(space.get("low", -1.0), np.float64), np.asarray(space.get("high", 1.0), np.float64)
    rescaled = None
    if space.get("type") == "Box" and np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and (
            np.any(low != -1.0) or np.any(high != 1.0)):
        # the tanh policies act in [-1, 1]: map the recorded Box onto it (and say so in the metadata)
        t = t._replace(action=(2.0 * (t.action - low) / (high - low) - 1.0).astype(np.float32))
        rescaled = {"low": low.tolist(), "high": high.tolist()}
    env_spec = json.loads(meta["env_spec"]) if isinstance(meta.get("env_spec"), str) and meta["env_spec"] else {}
    md = {"source": f"minari:{meta.get('dataset_id', os.path.basename(root))}", "env": env_spec.get("id"),
          "minari_version": meta.get("minari_version"), "trajectory_returns": returns,
          "expert_return_mean": float(np.mean(returns)), "expert_return_std": float(np.std(returns)),
          "num_trajectories": len(returns), "actions_rescaled_from": rescaled}
    ds = data_lib.Dataset(t, md)
    return data_lib.validate(ds, name=os.path.basename(root)) if validate else ds


def load_d4rl(path: str, validate: bool = True) -> data_lib.Dataset:
    """A D4RL-style hdf5 file as a Dataset; see the module docstring for the mapping."""
    h5py = _h5py()
    if not os.path.isfile(path):
        raise DatasetError(describe("D4RL file", "an existing .hdf5 file", repr(path), "check the path"))
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(describe("D4RL file", "a readable hdf5 file", f"{path!r} ({e})",
                                    "the file is truncated or not hdf5: re-download or re-export it")) from e
    with f:
        missing = [k for k in ("observations", "actions", "terminals") if k not in f]
        if missing:
            raise DatasetError(describe("D4RL file", "keys observations, actions, terminals (+ rewards, timeouts)",
                                        f"missing {missing}", "pass a D4RL-style file"))
        obs = np.asarray(f["observations"], np.float32)
        act = np.asarray(f["actions"], np.float32)
        term = np.asarray(f["terminals"], bool)
        n = obs.shape[0]
        timeouts = np.asarray(f["timeouts"], bool) if "timeouts" in f else np.zeros(n, bool)
        rew = np.asarray(f["rewards"], np.float32) if "rewards" in f else None
        nxt = np.asarray(f["next_observations"], np.float32) if "next_observations" in f else None
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    end = term | timeouts
    episode_id = np.concatenate([[0], np.cumsum(end[:-1])]).astype(np.int32)
    if nxt is None:
        # s' = the next row within the same episode; an episode's last row has no stored successor
        keep = ~end & (np.arange(n) < n - 1)
        keep |= term  # a terminal transition needs no successor for learning: s' is never bootstrapped
        nxt = np.concatenate([obs[1:], obs[-1:]])
        nxt = np.where(term[:, None], obs, nxt)
        idx = np.nonzero(keep)[0]
        # the step before a dropped one is now the episode's last: mark it truncated (a real s' follows)
        new_trunc = np.zeros(n, bool)
        new_trunc[:-1] = ~keep[1:] & ~term[1:] & (episode_id[1:] == episode_id[:-1]) & keep[:-1]
        truncated = (timeouts | new_trunc)[idx] & ~term[idx]
    else:
        idx = np.arange(n)
        truncated = timeouts & ~term
    t = data_lib.Transitions(obs[idx], act[idx], nxt[idx], term[idx], truncated, episode_id[idx],
                             None if rew is None else rew[idx])
    md = {"source": f"d4rl:{os.path.basename(path)}", "env": attrs.get("env_name") or attrs.get("env")}
    if rew is not None:
        ret = np.bincount(episode_id, weights=rew)
        md.update(trajectory_returns=ret.tolist(), expert_return_mean=float(ret.mean()),
                  expert_return_std=float(ret.std()))
    ds = data_lib.Dataset(t, md)
    return data_lib.validate(ds, name=os.path.basename(path)) if validate else ds


def export_minari(ds: data_lib.Dataset, dataset_id: str, root: str | None = None, env_id: str | None = None,
                  algorithm_name: str = "nail_jax", overwrite: bool = False) -> str:
    """Write `ds` as a local Minari dataset (hdf5 storage, Minari 0.5 layout) that `minari.load_dataset`
    and `load_minari` read. Actions are stored as they are in the dataset ([-1, 1]), with that Box as
    the action space. Returns the dataset's folder."""
    h5py = _h5py()
    if "/" not in dataset_id and not dataset_id.endswith(("-v0", "-v1")):
        raise DatasetError(describe("dataset_id", "a Minari id such as 'nail_jax/hopper-expert-v0'",
                                    repr(dataset_id), "end the id in -vN"))
    root = root or minari_root()
    out = os.path.join(root, dataset_id)
    data_dir = os.path.join(out, "data")
    if os.path.exists(os.path.join(data_dir, "main_data.hdf5")) and not overwrite:
        raise DatasetError(describe("export_minari", "a new dataset id", f"{out!r} exists",
                                    "pass overwrite=True or another id"))
    os.makedirs(data_dir, exist_ok=True)
    t = ds.transitions
    ids = np.asarray(t.episode_id)
    tmp = os.path.join(data_dir, f".main_data.hdf5.tmp{os.getpid()}")
    total = 0
    with h5py.File(tmp, "w") as f:
        for k, e in enumerate(np.unique(ids)):
            rows = np.nonzero(ids == e)[0]
            g = f.create_group(f"episode_{k}")
            g.create_dataset("observations", data=np.concatenate([t.obs[rows], t.next_obs[rows[-1:]]]))
            g.create_dataset("actions", data=np.asarray(t.action[rows], np.float32))
            rew = np.zeros(len(rows), np.float32) if t.reward is None else np.asarray(t.reward[rows], np.float32)
            g.create_dataset("rewards", data=rew)
            g.create_dataset("terminations", data=np.asarray(t.terminated[rows], bool))
            g.create_dataset("truncations", data=np.asarray(t.truncated[rows], bool))
            g.create_group("infos")
            g.attrs.update({"id": k, "total_steps": len(rows), "seed": k, "rewards_sum": float(rew.sum()),
                            "rewards_mean": float(rew.mean()), "rewards_std": float(rew.std()),
                            "rewards_min": float(rew.min()), "rewards_max": float(rew.max())})
            total += len(rows)
    os.replace(tmp, os.path.join(data_dir, "main_data.hdf5"))
    S, A = ds.obs_dim, ds.act_dim
    box = lambda shape, lo, hi: json.dumps({"type": "Box", "dtype": "float32", "shape": [shape],
                                            "low": [lo] * shape, "high": [hi] * shape})
    env_id = env_id or ds.metadata.get("env")
    spec = json.dumps({"id": env_id, "entry_point": None, "reward_threshold": None, "nondeterministic": False,
                       "max_episode_steps": ds.metadata.get("episode_length"), "order_enforce": True,
                       "disable_env_checker": False, "kwargs": {}, "additional_wrappers": [],
                       "vector_entry_point": None}) if env_id else ""
    from importlib.metadata import PackageNotFoundError, version
    try:
        minari_version = version("minari")
    except PackageNotFoundError:
        minari_version = "0.5.4"
    atomic_write_json(os.path.join(data_dir, "metadata.json"), {
        "total_episodes": int(len(np.unique(ids))), "total_steps": int(total), "data_format": "hdf5",
        "observation_space": box(S, float("-inf"), float("inf")), "action_space": box(A, -1.0, 1.0),
        "env_spec": spec, "dataset_id": dataset_id, "algorithm_name": algorithm_name,
        "minari_version": minari_version, "author": ["nail_jax"], "code_permalink": None,
        "description": json.dumps({k: v for k, v in ds.metadata.items() if k != "trajectory_returns"})[:2000]})
    ns = dataset_id.rsplit("/", 1)[0] if "/" in dataset_id else None
    if ns and not os.path.exists(os.path.join(root, ns, "namespace_metadata.json")):
        atomic_write_json(os.path.join(root, ns, "namespace_metadata.json"), {})
    return out
