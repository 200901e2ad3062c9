"""Expert datasets as flat transition arrays, their loaders, splits and normalisation.

Every loader returns a `Dataset`: one `Transitions` of arrays with a leading transition axis
(`obs`, `action`, `next_obs` float32; `terminated`, `truncated` bool, kept apart; `episode_id` int32;
optional `reward` float32) plus a metadata dict (env, backend, expert/random return, source, ...).

File formats (`load` detects them from their keys):
- nail_jax `.npz`: the fields above plus `metadata` (a JSON string);
- O-NAIL `.npz`: `state_trajs` [N, T, S], `action_trajs` [N, T, A];
- ValueDice / DAC `.npz`: `states`, `actions`, `next_states`, `dones`.
"""
from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from importlib import resources
from typing import Any, NamedTuple

import numpy as np

from nail_jax.errors import DatasetError, describe
from nail_jax.hyperparameters import check_seed
from nail_jax.io import atomic_write

ACTION_BOUND_TOLERANCE = 1e-5


class Transitions(NamedTuple):
    """Flat expert (or agent) transitions, N of them, from any number of trajectories.

    Fields: obs [N, S], action [N, A] (or None for state-only demonstrations), next_obs [N, S] (the true next
    state, also at episode ends), terminated [N] and truncated [N] (kept apart: only termination stops
    bootstrapping), episode_id [N] int32, reward [N] or None.
    """
    obs: Any  # [N, S]
    action: Any  # [N, A]
    next_obs: Any  # [N, S]
    terminated: Any  # [N] bool: the MDP ended; no bootstrap from next_obs
    truncated: Any  # [N] bool: a time limit cut the episode; next_obs is a real state
    episode_id: Any  # [N] int32
    reward: Any = None  # [N] float32 or None


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Demonstrations: `transitions` and the file's `metadata` (env, dims, returns, command).

    `load` and `load_demos` return it validated (shapes, NaN / inf, the action bound); `validate` checks
    one built otherwise, e.g. by `from_trajectories`. The properties read the dims and counts off the arrays.
    """
    transitions: Transitions
    metadata: dict

    @property
    def obs_dim(self) -> int:
        """S, the observation dimension."""
        return int(self.transitions.obs.shape[1])

    @property
    def act_dim(self) -> int:
        """A, the action dimension."""
        return int(self.transitions.action.shape[1])

    @property
    def num_trajectories(self) -> int:
        """The number of distinct episodes (`episode_id` values) in the dataset."""
        return int(np.unique(self.transitions.episode_id).size)

    def __len__(self) -> int:
        return int(self.transitions.obs.shape[0])

    def take(self, mask_or_index) -> "Dataset":
        """The transitions selected by a boolean mask or an index array, with a copy of the metadata."""
        t = self.transitions
        sub = Transitions(*(None if x is None else np.asarray(x)[mask_or_index] for x in t))
        return Dataset(sub, dict(self.metadata))


# -------------------------------------------------------------------------------------------------
# validation
# -------------------------------------------------------------------------------------------------


def validate(ds: Dataset, obs_dim: int | None = None, act_dim: int | None = None, name: str = "dataset",
             require_actions: bool = True) -> Dataset:
    """Check shapes, dtypes, finiteness and action bounds; raise `DatasetError` naming the problem.

    Actions must lie in [-1, 1] (the tanh policy's range); obs/act dims must match the environment when
    `obs_dim` / `act_dim` are given. With `require_actions=False` (state-only imitation), a dataset may
    hold `action=None`.
    """
    t = ds.transitions
    if t.action is None:
        if require_actions:
            raise DatasetError(describe(f"{name}.action", "expert actions [N, A]", "none (action=None)",
                                        "record the actions, or imitate from observations (online NAIL/GAIL "
                                        "with observation='state' or 'state_transition')"))
        z = np.zeros((np.shape(t.obs)[0], 0 if act_dim is None else act_dim), np.float32)
        validate(Dataset(t._replace(action=z), ds.metadata), obs_dim, None, name)
        return ds
    n = t.obs.shape[0] if np.ndim(t.obs) >= 1 else 0
    if n == 0:
        raise DatasetError(describe(f"{name}.obs", "at least one transition", "0 transitions",
                                    "pass a dataset that holds demonstrations"))
    for field in ("obs", "action", "next_obs"):
        x = getattr(t, field)
        if np.ndim(x) != 2:
            raise DatasetError(describe(f"{name}.{field}", "a 2-D array [N, dim]", f"shape {np.shape(x)}",
                                        "flatten trajectories into transitions (N = trajectories x steps)"))
        if x.shape[0] != n:
            raise DatasetError(describe(f"{name}.{field}", f"{n} rows (as obs)", f"{x.shape[0]} rows",
                                        "every field needs one row per transition"))
    for field in ("terminated", "truncated", "episode_id") + (("reward",) if t.reward is not None else ()):
        x = getattr(t, field)
        if np.shape(x) != (n,):
            raise DatasetError(describe(f"{name}.{field}", f"shape ({n},)", f"shape {np.shape(x)}",
                                        "store one value per transition"))
    if t.next_obs.shape[1] != t.obs.shape[1]:
        raise DatasetError(describe(f"{name}.next_obs", f"dim {t.obs.shape[1]} (as obs)",
                                    f"dim {t.next_obs.shape[1]}", "next_obs must be states of the same space"))
    for field in ("obs", "action", "next_obs", "reward"):
        x = getattr(t, field)
        if x is None:
            continue
        bad = ~np.isfinite(x)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            raise DatasetError(describe(
                f"{name}.{field}", "finite values", f"{int(bad.sum())} NaN/inf entries (first at row {rows[0]})",
                "remove or repair those transitions before training"))
    amax = float(np.max(np.abs(t.action)))
    if amax > 1.0 + ACTION_BOUND_TOLERANCE:
        raise DatasetError(describe(
            f"{name}.action", "values in [-1, 1] (the tanh policy's range)", f"max |action| = {amax:.4g}",
            "rescale actions to [-1, 1] by the environment's action bounds, e.g. a / high"))
    if obs_dim is not None and ds.obs_dim != obs_dim:
        raise DatasetError(describe(
            f"{name}.obs", f"dim {obs_dim} (the environment's observation size)", f"dim {ds.obs_dim}",
            "use demonstrations recorded in this environment (Brax and Gymnasium observations differ)"))
    if act_dim is not None and ds.act_dim != act_dim:
        raise DatasetError(describe(
            f"{name}.action", f"dim {act_dim} (the environment's action size)", f"dim {ds.act_dim}",
            "use demonstrations recorded in this environment"))
    return ds


def _as_transitions(**fields) -> Transitions:
    f = dict(fields)
    out = Transitions(
        obs=np.asarray(f["obs"], np.float32),
        action=np.asarray(f["action"], np.float32),
        next_obs=np.asarray(f["next_obs"], np.float32),
        terminated=np.asarray(f["terminated"]).astype(bool),
        truncated=np.asarray(f["truncated"]).astype(bool),
        episode_id=np.asarray(f["episode_id"]).astype(np.int32),
        reward=None if f.get("reward") is None else np.asarray(f["reward"], np.float32),
    )
    return out


def from_trajectories(obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray | None = None,
                      terminated_last: np.ndarray | None = None, metadata: dict | None = None) -> Dataset:
    """Build a dataset from stacked trajectories obs [N, T+1, S] (including the final next state),
    actions [N, T, A], optional rewards [N, T] and a per-trajectory flag `terminated_last` [N]
    (the last step terminated the MDP rather than hitting the time limit)."""
    obs, actions = np.asarray(obs), np.asarray(actions)
    if obs.ndim != 3 or actions.ndim != 3 or obs.shape[1] != actions.shape[1] + 1:
        raise DatasetError(describe("trajectories", "obs [N, T+1, S] and actions [N, T, A]",
                                    f"obs {obs.shape}, actions {actions.shape}",
                                    "include the state after the last action in obs"))
    n, T = actions.shape[:2]
    term = np.zeros((n, T), bool)
    trunc = np.zeros((n, T), bool)
    last = np.zeros(n, bool) if terminated_last is None else np.asarray(terminated_last, bool)
    term[:, -1] = last
    trunc[:, -1] = ~last
    t = _as_transitions(
        obs=obs[:, :-1].reshape(n * T, -1), action=actions.reshape(n * T, -1), next_obs=obs[:, 1:].reshape(n * T, -1),
        terminated=term.ravel(), truncated=trunc.ravel(), episode_id=np.repeat(np.arange(n), T),
        reward=None if rewards is None else np.asarray(rewards).reshape(n * T))
    return Dataset(t, dict(metadata or {}))


# -------------------------------------------------------------------------------------------------
# files
# -------------------------------------------------------------------------------------------------


def _open_npz(path: str) -> dict:
    if not os.path.exists(path):
        raise DatasetError(describe("path", "an existing .npz file", repr(path), "check the path or env name"))
    if os.path.getsize(path) == 0:
        raise DatasetError(describe("file", "a non-empty .npz archive", f"an empty file {path!r}",
                                    "regenerate or re-copy the dataset"))
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise DatasetError(describe("file", "a complete .npz archive", f"an unreadable file {path!r} ({e})",
                                    "the file is truncated or corrupt; regenerate or re-copy it")) from e


def load(path: str, validate_data: bool = True) -> Dataset:
    """Load a dataset in any supported format and validate it: a .npz (nail_jax, O-NAIL or ValueDice,
    detected from its keys), a D4RL-style .hdf5 / .h5 file, or a local Minari dataset folder
    (see `nail_jax.data_formats` for their field mappings)."""
    if os.path.isdir(path) or str(path).endswith((".hdf5", ".h5")):
        from nail_jax import data_formats

        ds = data_formats.load_minari(path, False) if os.path.isdir(path) else data_formats.load_d4rl(path, False)
        ds.metadata.setdefault("path", os.path.abspath(path))
        return validate(ds, name=os.path.basename(os.path.normpath(path))) if validate_data else ds
    z = _open_npz(path)
    if "obs" in z and "action" in z:
        ds = _from_nail_npz(z)
    elif "state_trajs" in z:
        ds = _from_onail_npz(z)
    elif "states" in z and "next_states" in z:
        ds = _from_valuedice_npz(z)
    else:
        raise DatasetError(describe("file keys", "nail_jax (obs, action, ...), O-NAIL (state_trajs, action_trajs) "
                                    "or ValueDice (states, actions, next_states, dones) keys",
                                    sorted(z), "convert the file to one of these formats"))
    ds.metadata.setdefault("path", os.path.abspath(path))
    return validate(ds, name=os.path.basename(path)) if validate_data else ds


def _from_nail_npz(z: dict) -> Dataset:
    if "next_obs" not in z and "next_obs_final" in z and "episode_id" in z:
        ep = z["episode_id"]
        last = np.ones(ep.shape[0], bool)
        last[:-1] = ep[1:] != ep[:-1]
        if int(last.sum()) != z["next_obs_final"].shape[0]:
            raise DatasetError(describe("next_obs_final", f"{int(last.sum())} rows (one per episode end)",
                                        z["next_obs_final"].shape[0], "re-save the dataset with nail_jax.data.save"))
        next_obs = np.empty_like(z["obs"])
        next_obs[:-1] = z["obs"][1:]
        next_obs[last] = z["next_obs_final"]
        z = dict(z, next_obs=next_obs)
    missing = [k for k in ("obs", "action", "next_obs", "terminated", "truncated", "episode_id") if k not in z]
    if missing:
        raise DatasetError(describe("file keys", "obs, action, next_obs, terminated, truncated, episode_id",
                                    f"missing {missing}", "re-save the dataset with nail_jax.data.save"))
    meta = json.loads(str(z["metadata"])) if "metadata" in z else {}
    t = _as_transitions(**{k: z.get(k) for k in Transitions._fields})
    return Dataset(t, meta)


def _from_onail_npz(z: dict) -> Dataset:
    s, a = z["state_trajs"], z.get("action_trajs")
    if a is None or s.ndim != 3 or a.ndim != 3 or s.shape[:2] != a.shape[:2]:
        raise DatasetError(describe("state_trajs/action_trajs", "arrays [N, T, d] with equal N and T",
                                    f"{getattr(s, 'shape', None)} and {getattr(a, 'shape', None)}",
                                    "store both trajectory arrays"))
    # O-NAIL stores T states and T actions; the last action has no next state, so it is dropped.
    ds = from_trajectories(s, a[:, :-1], metadata={"source": "onail_npz"})
    return ds


def _from_valuedice_npz(z: dict, max_episode_steps: int = 1000) -> Dataset:
    dones = np.asarray(z["dones"]).astype(bool).ravel()
    n = dones.shape[0]
    episode_id = np.concatenate([[0], np.cumsum(dones)[:-1]]).astype(np.int32)
    # ValueDice's `dones` mark every episode end; only an end before the time limit is a termination.
    lengths = np.bincount(episode_id)
    step_in_episode = np.arange(n) - np.concatenate([[0], np.cumsum(lengths)[:-1]])[episode_id]
    truncated = dones & (step_in_episode + 1 >= max_episode_steps)
    t = _as_transitions(obs=z["states"], action=z["actions"], next_obs=z["next_states"],
                        terminated=dones & ~truncated, truncated=truncated, episode_id=episode_id)
    return Dataset(t, {"source": "valuedice_npz"})


def _next_obs_is_shifted_obs(t: Transitions) -> np.ndarray | None:
    """Where every next_obs inside an episode is the following row's obs, return the mask of episode-final
    rows (whose next_obs must be stored); else None."""
    ep = np.asarray(t.episode_id)
    last = np.ones(ep.shape[0], bool)
    last[:-1] = ep[1:] != ep[:-1]
    inner = ~last[:-1]
    if np.array_equal(np.asarray(t.next_obs)[:-1][inner], np.asarray(t.obs)[1:][inner]):
        return last
    return None


def save(ds: Dataset, path: str) -> None:
    """Write the nail_jax `.npz` format atomically (write to a temporary file, then rename).

    When next_obs repeats the next row's obs inside every episode (contiguous trajectories), only the
    episode-final next_obs are stored (`next_obs_final`); `load` restores the full array exactly.
    """
    arrays = {k: np.asarray(v) for k, v in ds.transitions._asdict().items() if v is not None}
    last = _next_obs_is_shifted_obs(ds.transitions)
    if last is not None:
        arrays["next_obs_final"] = arrays.pop("next_obs")[last]
    arrays["metadata"] = np.asarray(json.dumps(ds.metadata, sort_keys=True))
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def bundled_path(env_name: str) -> str:
    """Path of the bundled demonstrations `nail_jax/demos/<env_name>.npz` (package data; may not exist)."""
    return str(resources.files("nail_jax") / "demos" / f"{env_name}.npz")


def load_demos(env_name: str) -> Dataset:
    """The demonstrations bundled with the package for `env_name` (see README's table)."""
    path = bundled_path(env_name)
    if not os.path.exists(path):
        bundled = sorted(p.name[:-4] for p in (resources.files("nail_jax") / "demos").iterdir() if p.name.endswith(".npz"))
        raise DatasetError(describe(
            "demonstrations", f"a bundled dataset for {env_name!r}", f"none (bundled: {bundled})",
            f"pass a dataset file instead, e.g. --env=/path/to/{env_name}.npz (any nail_jax, O-NAIL or "
            "ValueDice .npz recorded in that environment)"))
    return load(path)


# -------------------------------------------------------------------------------------------------
# selection, splits, normalisation, initial states
# -------------------------------------------------------------------------------------------------


def select_trajectories(ds: Dataset, k: int, seed: int = 0) -> Dataset:
    """K trajectories drawn without replacement by `seed` (in their original order)."""
    ids = np.unique(ds.transitions.episode_id)
    if not 1 <= k <= ids.size:
        raise DatasetError(describe("num_demos", f"1 <= num_demos <= {ids.size} (trajectories in the dataset)",
                                    k, f"pass --num-demos between 1 and {ids.size}"))
    check_seed("seed", seed)
    chosen = np.sort(np.random.default_rng(seed).choice(ids, size=k, replace=False))
    out = ds.take(np.isin(ds.transitions.episode_id, chosen))
    out.metadata["selected_episodes"] = chosen.tolist()
    return out


def split_by_trajectory(ds: Dataset, val_fraction: float, seed: int = 0) -> tuple[Dataset, Dataset]:
    """Train/validation split by whole trajectories, so validation states are unseen in training.

    With a single trajectory the last `val_fraction` of its steps form the validation set (a contiguous
    tail, the closest a single trajectory allows to held-out behaviour).
    """
    if not 0.0 < val_fraction < 1.0:
        raise DatasetError(describe("val_fraction", "a fraction in (0, 1)", val_fraction, "use e.g. 0.1"))
    check_seed("seed", seed)
    ids = np.unique(ds.transitions.episode_id)
    if ids.size == 1:
        n = len(ds)
        n_val = max(1, int(round(val_fraction * n)))
        return ds.take(np.arange(n - n_val)), ds.take(np.arange(n - n_val, n))
    n_val = min(ids.size - 1, max(1, int(round(val_fraction * ids.size))))
    val_ids = np.random.default_rng(seed).choice(ids, size=n_val, replace=False)
    is_val = np.isin(ds.transitions.episode_id, val_ids)
    return ds.take(~is_val), ds.take(is_val)


class Normalizer(NamedTuple):
    """Observation standardisation (x - mean) / std with the expert's statistics."""

    mean: Any  # [S]
    std: Any  # [S]

    @classmethod
    def from_dataset(cls, ds: Dataset, min_std: float = 1e-3) -> "Normalizer":
        """Per-dimension mean and std [S] of the dataset's observations, the std floored at `min_std`."""
        obs = np.asarray(ds.transitions.obs, np.float64)
        # Constant dimensions (e.g. contact forces that never fire) would divide by zero.
        return cls(obs.mean(0).astype(np.float32), np.maximum(obs.std(0), min_std).astype(np.float32))

    @classmethod
    def identity(cls, obs_dim: int) -> "Normalizer":
        """The normaliser that leaves observations [..., obs_dim] unchanged (mean 0, std 1)."""
        return cls(np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32))

    def normalize(self, obs):
        """(obs - mean) / std, for obs [..., S]."""
        return (obs - self.mean) / self.std

    def denormalize(self, obs):
        """The inverse of `normalize`: obs * std + mean, for obs [..., S]."""
        return obs * self.std + self.mean


def initial_states(ds: Dataset, mode: str = "all") -> np.ndarray:
    """States s0 for the (1 - gamma) E_{s0}[Q(s0, a0)] term: 'all' expert states (O-NAIL's choice) or
    the 'first' state of each trajectory. Returns [M, S]."""
    if mode == "all":
        return np.asarray(ds.transitions.obs)
    if mode == "first":
        ep = np.asarray(ds.transitions.episode_id)
        first = np.concatenate([[True], ep[1:] != ep[:-1]])
        return np.asarray(ds.transitions.obs)[first]
    raise DatasetError(describe("init_states", "'all' or 'first'", repr(mode), "pass one of the two"))
