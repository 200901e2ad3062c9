"""Loaders on small synthetic files, splits, selection, normalisation and the error messages."""
import os

import numpy as np
import pytest

from nail_jax import data
from nail_jax.errors import DatasetError
from tests.helpers import synthetic_dataset


def test_nail_npz_round_trip(tmp_path):
    ds = synthetic_dataset()
    path = str(tmp_path / "d.npz")
    data.save(ds, path)
    back = data.load(path)
    for a, b in zip(ds.transitions, back.transitions):
        np.testing.assert_array_equal(a, b)
    assert back.metadata["env"] == "pointmass" and back.num_trajectories == 6 and len(back) == 120
    # terminated and truncated stay apart: every trajectory ends truncated here
    assert back.transitions.truncated.sum() == 6 and not back.transitions.terminated.any()
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp") or f.endswith(".tmp")]


def test_compact_next_obs_storage_is_lossless(tmp_path):
    ds = synthetic_dataset(num_traj=5, T=30, obs_dim=7)
    data.save(ds, str(tmp_path / "c.npz"))
    with np.load(tmp_path / "c.npz") as z:
        assert "next_obs" not in z.files and z["next_obs_final"].shape == (5, 7)
    np.testing.assert_array_equal(data.load(str(tmp_path / "c.npz")).transitions.next_obs, ds.transitions.next_obs)
    # shuffled rows are not contiguous trajectories: next_obs is then stored whole
    perm = np.random.default_rng(0).permutation(len(ds))
    shuffled = ds.take(perm)
    data.save(shuffled, str(tmp_path / "s.npz"))
    with np.load(tmp_path / "s.npz") as z:
        assert "next_obs" in z.files
    np.testing.assert_array_equal(data.load(str(tmp_path / "s.npz")).transitions.next_obs, shuffled.transitions.next_obs)


def test_onail_npz_loader(tmp_path):
    rng = np.random.default_rng(0)
    s = rng.normal(size=(3, 10, 5)).astype(np.float32)
    a = np.tanh(rng.normal(size=(3, 10, 2))).astype(np.float32)
    np.savez(tmp_path / "o.npz", state_trajs=s, action_trajs=a)
    ds = data.load(str(tmp_path / "o.npz"))
    assert len(ds) == 27 and ds.num_trajectories == 3
    np.testing.assert_array_equal(ds.transitions.obs[:9], s[0, :9])
    np.testing.assert_array_equal(ds.transitions.next_obs[:9], s[0, 1:])
    np.testing.assert_array_equal(ds.transitions.action[:9], a[0, :9])


def test_valuedice_npz_loader_separates_termination_from_timeout(tmp_path):
    rng = np.random.default_rng(0)
    n = 7
    dones = np.array([0, 0, 1, 0, 0, 0, 1], bool)  # episode 0 ends early (terminated), episode 1 hits the limit
    np.savez(tmp_path / "v.npz", states=rng.normal(size=(n, 3)), actions=np.zeros((n, 1)),
             next_states=rng.normal(size=(n, 3)), dones=dones)
    z = dict(np.load(tmp_path / "v.npz"))
    ds = data._from_valuedice_npz(z, max_episode_steps=4)
    np.testing.assert_array_equal(ds.transitions.episode_id, [0, 0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(ds.transitions.terminated, [0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(ds.transitions.truncated, [0, 0, 0, 0, 0, 0, 1])
    assert len(data.load(str(tmp_path / "v.npz"))) == n


def test_split_by_trajectory_is_disjoint_and_deterministic():
    ds = synthetic_dataset(num_traj=20)
    train, val = data.split_by_trajectory(ds, 0.1, seed=3)
    assert set(np.unique(train.transitions.episode_id)).isdisjoint(np.unique(val.transitions.episode_id))
    assert val.num_trajectories == 2 and train.num_trajectories == 18
    train2, val2 = data.split_by_trajectory(ds, 0.1, seed=3)
    np.testing.assert_array_equal(val.transitions.obs, val2.transitions.obs)
    # a single trajectory is split into a contiguous tail
    one = data.select_trajectories(ds, 1, seed=0)
    tr, va = data.split_by_trajectory(one, 0.1)
    assert len(tr) == 18 and len(va) == 2


def test_select_trajectories_by_seed():
    ds = synthetic_dataset(num_traj=10)
    a = data.select_trajectories(ds, 4, seed=1)
    b = data.select_trajectories(ds, 4, seed=1)
    c = data.select_trajectories(ds, 4, seed=2)
    assert a.num_trajectories == 4
    assert a.metadata["selected_episodes"] == b.metadata["selected_episodes"]
    assert a.metadata["selected_episodes"] != c.metadata["selected_episodes"]
    with pytest.raises(DatasetError, match="num_demos"):
        data.select_trajectories(ds, 11)


def test_normalizer_round_trip_and_constant_dims():
    ds = synthetic_dataset()
    obs = ds.transitions.obs.copy()
    obs[:, 0] = 5.0  # a constant dimension
    ds = data.Dataset(ds.transitions._replace(obs=obs), ds.metadata)
    n = data.Normalizer.from_dataset(ds)
    z = n.normalize(obs)
    assert np.all(np.isfinite(z))
    np.testing.assert_allclose(z[:, 1:].mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z[:, 1:].std(0), 1.0, atol=1e-4)
    np.testing.assert_allclose(n.denormalize(z), obs, atol=1e-5)


def test_initial_states_modes():
    ds = synthetic_dataset(num_traj=3, T=5)
    assert data.initial_states(ds, "all").shape == (15, 4)
    first = data.initial_states(ds, "first")
    np.testing.assert_array_equal(first, ds.transitions.obs[[0, 5, 10]])
    with pytest.raises(DatasetError, match="init_states"):
        data.initial_states(ds, "last")


def _bad(ds, **fields):
    return data.Dataset(ds.transitions._replace(**fields), ds.metadata)


def test_validation_errors_name_the_problem(tmp_path):
    ds = synthetic_dataset()
    obs = ds.transitions.obs.copy()
    obs[3, 1] = np.nan
    with pytest.raises(DatasetError, match=r"obs: expected finite values, found 1 NaN/inf entries \(first at row 3\)"):
        data.validate(_bad(ds, obs=obs))
    act = ds.transitions.action.copy()
    act[0, 0] = 1.5
    with pytest.raises(DatasetError, match=r"action: expected values in \[-1, 1\].*max \|action\| = 1.5.*rescale"):
        data.validate(_bad(ds, action=act))
    with pytest.raises(DatasetError, match="dim 27 .*found dim 4"):
        data.validate(ds, obs_dim=27)
    with pytest.raises(DatasetError, match="action: expected dim 8"):
        data.validate(ds, act_dim=8)
    empty = ds.take(np.zeros(len(ds), bool))
    with pytest.raises(DatasetError, match="at least one transition"):
        data.validate(empty)
    with pytest.raises(DatasetError, match="2-D array"):
        data.validate(_bad(ds, obs=ds.transitions.obs[:, 0]))


def test_file_errors(tmp_path):
    ds = synthetic_dataset()
    path = tmp_path / "d.npz"
    data.save(ds, str(path))
    blob = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        data.load(str(tmp_path / "trunc.npz"))
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(DatasetError, match="empty file"):
        data.load(str(tmp_path / "empty.npz"))
    with pytest.raises(DatasetError, match="existing .npz"):
        data.load(str(tmp_path / "missing.npz"))
    np.savez(tmp_path / "odd.npz", foo=np.zeros(3))
    with pytest.raises(DatasetError, match=r"found \['foo'\]"):
        data.load(str(tmp_path / "odd.npz"))
    with pytest.raises(DatasetError, match="bundled dataset for 'humanoid'"):
        data.load_demos("humanoid")


def test_bundled_pointmass_demos_are_sound():
    ds = data.load_demos("pointmass")
    m = ds.metadata
    assert ds.obs_dim == 4 and ds.act_dim == 2 and ds.num_trajectories == 50
    returns = np.bincount(ds.transitions.episode_id, weights=ds.transitions.reward)
    np.testing.assert_allclose(returns, m["trajectory_returns"], rtol=1e-4)
    assert m["expert_return_mean"] > m["random_return"] + 50
    assert "command" in m and m["env"] == "pointmass"


def test_a_failed_write_leaves_the_earlier_file_and_no_temporary(tmp_path, monkeypatch):
    """Outputs are written atomically (nail_jax.io.atomic_write, which data.save and every run output use): a
    write that fails half-way leaves the earlier file intact and removes its temporary file."""
    from nail_jax import io as nio

    path = tmp_path / "demos.npz"
    ds = synthetic_dataset(num_traj=2, T=5)
    data.save(ds, str(path))
    before = path.read_bytes()

    def broken_savez(f, **arrays):
        f.write(b"half an archive")
        raise OSError("disk full")

    monkeypatch.setattr(data.np, "savez_compressed", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        data.save(synthetic_dataset(num_traj=3, T=5), str(path))
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["demos.npz"]
    with pytest.raises(KeyboardInterrupt):  # a kill (Ctrl-C) mid-write too
        nio.atomic_write(str(path), lambda f: (f.write(b"x"), (_ for _ in ()).throw(KeyboardInterrupt())))
    assert path.read_bytes() == before and len(list(tmp_path.iterdir())) == 1
    assert len(data.load(str(path))) == len(ds)
