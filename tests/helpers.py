"""Small synthetic datasets for the tests."""
import numpy as np

from nail_jax import data


def synthetic_dataset(num_traj=6, T=20, obs_dim=4, act_dim=2, seed=0, env="pointmass") -> data.Dataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(num_traj, T + 1, obs_dim)).astype(np.float32)
    act = np.tanh(rng.normal(size=(num_traj, T, act_dim))).astype(np.float32)
    rew = rng.normal(size=(num_traj, T)).astype(np.float32)
    meta = {"env": env, "expert_return_mean": 1.0, "random_return": 0.0, "episode_length": T}
    return data.from_trajectories(obs, act, rew, metadata=meta)
