"""Every bundled demonstration file: loads, right shapes, finite, returns equal the sum of rewards, the
expert clearly beats the random policy; and a shipped expert, re-run on the CPU, matches its metadata."""
import os
from importlib import resources

import jax
import numpy as np
import pytest

import nail_jax as nj

DIMS = {"pointmass": (4, 2), "ant": (27, 8), "hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6)}
BUNDLED = sorted(p.name[:-4] for p in (resources.files("nail_jax") / "demos").iterdir()
                 if p.name.endswith(".npz"))


def test_pointmass_is_bundled():
    assert "pointmass" in BUNDLED


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_demos_are_sound(name):
    ds = nj.load_demos(name)  # validates: shapes, NaN/inf, action bounds
    m = ds.metadata
    assert (ds.obs_dim, ds.act_dim) == DIMS[name] == (m["obs_dim"], m["act_dim"])
    assert m["env"] == name and "command" in m and "seed" in m and "backend" in m
    returns = np.bincount(ds.transitions.episode_id, weights=ds.transitions.reward)
    np.testing.assert_allclose(returns, m["trajectory_returns"], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.mean(returns), m["expert_return_mean"], rtol=1e-4)
    assert len(returns) == m["num_trajectories"]
    gap = m["expert_return_mean"] - m["random_return"]
    standard_error = m["expert_return_std"] / np.sqrt(m["num_trajectories"])
    assert gap > 5 * standard_error and gap > 0.5 * abs(m["expert_return_mean"])
    if name != "pointmass":
        assert {"brax_version", "mujoco_version"} <= set(m)
        assert os.path.exists(nj.data.bundled_path(name).replace(".npz", "_expert.msgpack"))


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in BUNDLED if n != "pointmass"][:1])
def test_shipped_expert_reproduces_its_return_on_cpu(name):
    from nail_jax.io import load_policy

    ds = nj.load_demos(name)
    m = ds.metadata
    act = load_policy(nj.data.bundled_path(name).replace(".npz", "_expert.msgpack"))
    env = nj.envs.make_env(name, m["backend"])
    T = 250  # a short trajectory keeps the CPU test cheap; compare with the demos' first T steps
    # jitted: run eagerly, the MJX reset would dispatch (and compile) op by op, several times slower
    rollout = jax.jit(lambda k: nj.envs.rollout_returns(env, lambda obs, kk: act(obs, kk), k, 1, T))
    ret = float(rollout(jax.random.key(123))[0])
    t = ds.transitions
    ep = np.asarray(t.episode_id)
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    partial = np.array([np.asarray(t.reward)[s:s + T][ep[s:s + T] == ep[s]].sum() for s in starts])
    lo = partial.mean() - 4 * partial.std() - 0.1 * abs(partial.mean())
    assert ret > lo, (ret, partial.mean(), partial.std())
