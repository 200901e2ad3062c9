"""Demonstrations from an expert policy, rolled out on the device, in the project's dataset format.

`collect_demonstrations` works for any environment of `nail_jax.envs` and any `act(obs, key)`; it keeps
the true next observation of every step and `terminated` apart from `truncated` (the time limit).
Expert *training* for the Brax tasks belongs to `python -m experiments.make_experts` (see README);
the bundled quick-start task `pointmass` has an analytic PD-controller expert.
"""
from __future__ import annotations

import platform
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from nail_jax import data as data_lib
from nail_jax import envs as envs_lib

Array = jax.Array


def rollout_trajectories(env, act: Callable[[Array, Array], Array], key: Array, num_trajectories: int,
                         episode_length: int):
    """Roll out `num_trajectories` episodes of at most `episode_length` steps.

    Returns numpy arrays obs [N, T, S], action [N, T, A], next_obs [N, T, S], reward [N, T],
    done [N, T] (the MDP terminated at that step) and valid [N, T] (the step happened: False after a
    termination).
    """

    def episode(key):
        k_reset, k_act = jax.random.split(key)
        state = env.reset(k_reset)

        def body(carry, k):
            state, alive = carry
            a = act(state.obs, k)
            nxt = env.step(state, a)
            out = (state.obs, a, nxt.obs, nxt.reward, nxt.done.astype(bool), alive)
            return (nxt, alive & ~nxt.done.astype(bool)), out

        _, out = jax.lax.scan(body, (state, jnp.ones((), bool)), jax.random.split(k_act, episode_length))
        return out

    out = jax.jit(jax.vmap(episode))(jax.random.split(key, num_trajectories))
    return tuple(np.asarray(x) for x in out)


def collect_demonstrations(env, act, key: Array, num_trajectories: int, episode_length: int,
                           metadata: dict | None = None) -> data_lib.Dataset:
    """A `Dataset` of expert rollouts with per-step rewards and per-trajectory returns in its metadata."""
    obs, action, next_obs, reward, done, valid = rollout_trajectories(env, act, key, num_trajectories, episode_length)
    n, T = reward.shape
    last_valid = np.zeros_like(valid)
    lengths = valid.sum(1)
    last_valid[np.arange(n), lengths - 1] = True
    terminated = done & valid
    truncated = last_valid & ~terminated
    m = valid.ravel()
    t = data_lib.Transitions(
        obs=obs.reshape(n * T, -1)[m].astype(np.float32), action=action.reshape(n * T, -1)[m].astype(np.float32),
        next_obs=next_obs.reshape(n * T, -1)[m].astype(np.float32), terminated=terminated.ravel()[m],
        truncated=truncated.ravel()[m], episode_id=np.repeat(np.arange(n, dtype=np.int32), T)[m],
        reward=reward.ravel()[m].astype(np.float32))
    returns = (reward * valid).sum(1)
    meta = dict(metadata or {})
    meta.update(
        obs_dim=int(obs.shape[-1]), act_dim=int(action.shape[-1]), num_trajectories=int(n),
        episode_length=int(episode_length), trajectory_returns=[float(r) for r in returns],
        expert_return_mean=float(returns.mean()), expert_return_std=float(returns.std()),
        jax_version=jax.__version__, python_version=platform.python_version(),
    )
    return data_lib.Dataset(t, meta)


def random_policy_return(env, key: Array, num_episodes: int, episode_length: int) -> float:
    """Mean return of the uniformly random policy a ~ U[-1, 1]^A over `num_episodes` episodes."""
    act = lambda obs, k: jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
    returns = jax.jit(lambda k: envs_lib.rollout_returns(env, act, k, num_episodes, episode_length))(key)
    return float(returns.mean())


def pointmass_expert(noise_std: float = 0.1) -> Callable[[Array, Array], Array]:
    """The PD-controller expert of `PointMass`, with Gaussian exploration noise (stochastic demos)."""

    def act(obs, key):
        a = envs_lib.PointMass.expert_action(obs)
        return jnp.clip(a + noise_std * jax.random.normal(key, a.shape), -1.0, 1.0)

    return act
