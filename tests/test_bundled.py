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
    ret = nj.envs.rollout_returns(env, lambda obs, k: act(obs, k), jax.random.key(123), 1, m["episode_length"])
    lo = m["expert_return_mean"] - 4 * m["expert_return_std"] - 0.1 * abs(m["expert_return_mean"])
    assert float(ret[0]) > lo, (float(ret[0]), m["expert_return_mean"], m["expert_return_std"])
