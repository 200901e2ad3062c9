"""Gymnasium interop, on the CPU: evaluate a nail_jax policy in any Gymnasium environment, record
demonstrations from any Gymnasium environment into the project's dataset format, and expose the
project's JAX environments (Brax / MJX, the point mass) as `gymnasium.Env`.

Actions: nail_jax policies act in [-1, 1]^A (tanh). In a Gymnasium environment whose Box action space has
other bounds, actions are mapped affinely to [low, high] when stepping, and demonstrations store the
[-1, 1] actions, so that they are valid training data for the tanh policies.
"""
from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from nail_jax import data as data_lib
from nail_jax.errors import ConfigError, describe


def _make(env) -> Any:
    if isinstance(env, str):
        try:
            return gym.make(env)
        except gym.error.Error as e:
            raise ConfigError(describe("env", "a registered Gymnasium id (e.g. 'Hopper-v5', 'Pendulum-v1')",
                                       repr(env), f"check the id; gymnasium said: {e}")) from e
    return env


def _action_bounds(env) -> tuple[np.ndarray, np.ndarray]:
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise ConfigError(describe("action space", "a continuous Box", type(space).__name__,
                                   "nail_jax's tanh-Gaussian policies need continuous actions"))
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ConfigError(describe("action space bounds", "finite low and high", f"low={low}, high={high}",
                                   "wrap the env with gymnasium.wrappers.ClipAction / RescaleAction"))
    return low, high


def to_env_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map a in [-1, 1]^A to the Box [low, high]."""
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    return (low + 0.5 * (a + 1.0) * (high - low)).astype(np.float32)


def from_env_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The inverse map, from [low, high] to [-1, 1]^A."""
    return np.clip(2.0 * (np.asarray(action, np.float64) - low) / (high - low) - 1.0, -1.0, 1.0).astype(np.float32)


def _run_episodes(env, policy: Callable, num_episodes: int, seed: int, max_steps: int | None, record: bool):
    env = _make(env)
    low, high = _action_bounds(env)
    obs_dim = int(np.prod(env.observation_space.shape))
    key = jax.random.key(seed)
    returns, episodes = [], []
    for ep in range(num_episodes):
        obs, _ = env.reset(seed=seed + ep)
        traj = {"obs": [], "action": [], "next_obs": [], "reward": [], "terminated": [], "truncated": []}
        ret, t = 0.0, 0
        while True:
            key, k = jax.random.split(key)
            o = np.asarray(obs, np.float32).reshape(obs_dim)
            a = np.asarray(policy(o, k), np.float32).reshape(-1)
            nxt, r, term, trunc, _ = env.step(to_env_action(a, low, high))
            t += 1
            trunc = bool(trunc) or (max_steps is not None and t >= max_steps and not term)
            ret += float(r)
            if record:
                for name, v in (("obs", o), ("action", np.clip(a, -1, 1)),
                                ("next_obs", np.asarray(nxt, np.float32).reshape(obs_dim)), ("reward", r),
                                ("terminated", bool(term)), ("truncated", trunc)):
                    traj[name].append(v)
            obs = nxt
            if term or trunc:
                break
        returns.append(ret)
        episodes.append(traj)
    env.close()
    return np.asarray(returns), episodes


def evaluate(env, act: Callable, num_episodes: int = 10, seed: int = 0, deterministic: bool = False,
             max_steps: int | None = None) -> np.ndarray:
    """Undiscounted returns [num_episodes] of a nail_jax policy in a Gymnasium environment.

    `env` is a Gymnasium id or instance; `act(obs, key, deterministic=False) -> action in [-1, 1]^A` is,
    for example, `nail_jax.load_policy("runs/onail-x/policy.msgpack")` (raw observations in; the saved
    normalisation is applied inside).
    """
    policy = lambda o, k: act(o, None if deterministic else k, deterministic)
    return _run_episodes(env, policy, num_episodes, seed, max_steps, record=False)[0]


def collect_demonstrations(env, policy: Callable, num_episodes: int = 50, seed: int = 0,
                           max_steps: int | None = None, metadata: dict | None = None) -> data_lib.Dataset:
    """Record `num_episodes` episodes of `policy(obs, key) -> action in [-1, 1]^A` into a Dataset.

    `terminated` (the MDP ended) and `truncated` (a time limit, gymnasium's or `max_steps`) stay apart,
    `next_obs` is the true next observation also at the last step, rewards are stored, and the metadata
    records the env id, the per-trajectory returns and their mean and std.
    """
    env = _make(env)
    env_id = getattr(getattr(env, "spec", None), "id", None) or type(env).__name__
    returns, eps = _run_episodes(env, policy, num_episodes, seed, max_steps, record=True)
    cat = lambda k: np.concatenate([np.asarray(e[k]) for e in eps])
    t = data_lib.Transitions(
        obs=cat("obs").astype(np.float32), action=cat("action").astype(np.float32),
        next_obs=cat("next_obs").astype(np.float32), terminated=cat("terminated").astype(bool),
        truncated=cat("truncated").astype(bool),
        episode_id=np.concatenate([np.full(len(e["obs"]), i, np.int32) for i, e in enumerate(eps)]),
        reward=cat("reward").astype(np.float32))
    meta = {"env": env_id, "backend": "gymnasium", "gymnasium_version": gym.__version__,
            "obs_dim": int(t.obs.shape[1]), "act_dim": int(t.action.shape[1]), "num_trajectories": num_episodes,
            "trajectory_returns": returns.tolist(), "expert_return_mean": float(returns.mean()),
            "expert_return_std": float(returns.std()), "seed": seed, "source": "collect_demonstrations"}
    meta.update(metadata or {})
    return data_lib.validate(data_lib.Dataset(t, meta))


class JaxEnv(gym.Env):
    """A project environment (Brax / MJX by name, the point mass, or any object with the Brax-style
    `reset(key)` / `step(state, action)` and `observation_size` / `action_size`) as a `gymnasium.Env`.

    reset/step are jitted once; observations are float32 numpy arrays; actions live in [-1, 1]^A; an
    episode is truncated after `episode_length` steps, terminated when the environment reports `done`.
    """

    metadata = {"render_modes": []}

    def __init__(self, env="pointmass", backend: str = "mjx", episode_length: int | None = None):
        from nail_jax import envs as envs_lib

        self.name = env if isinstance(env, str) else type(env).__name__
        self._env = envs_lib.make_env(env, backend) if isinstance(env, str) else env
        self.episode_length = episode_length or envs_lib.default_episode_length(self.name)
        n, m = self._env.observation_size, self._env.action_size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (m,), np.float32)
        self._reset = jax.jit(self._env.reset)
        self._step = jax.jit(self._env.step)
        self._state, self._t, self._key = None, 0, jax.random.key(0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Gymnasium's reset: (obs, info), reseeding the JAX key when `seed` is given."""
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.key(seed)
        self._key, k = jax.random.split(self._key)
        self._state, self._t = self._reset(k), 0
        return np.asarray(self._state.obs, np.float32), {}

    def step(self, action):
        """Gymnasium's step: (obs, reward, terminated, truncated, info); the action is clipped to [-1, 1]."""
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = jnp.asarray(np.clip(np.asarray(action, np.float32), -1.0, 1.0))
        self._state = self._step(self._state, a)
        self._t += 1
        terminated = bool(self._state.done > 0)
        truncated = self._t >= self.episode_length and not terminated
        return (np.asarray(self._state.obs, np.float32), float(self._state.reward), terminated, truncated,
                {"t": self._t})
