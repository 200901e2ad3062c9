"""N environments stepped together with auto-reset, keeping what auto-reset usually destroys.

Brax's AutoResetWrapper overwrites `obs` with the reset observation when an episode ends, so the true
s' of the last step is lost; and its `done` merges termination with the time limit. Here each step
returns a `Transition` whose `next_obs` is the real next state, with `terminated` (the MDP ended: no
bootstrap) apart from `truncated` (the time limit: bootstrap from next_obs). An env whose
`termination_as_truncation` attribute is True (`nail_jax.envs.TerminationAsTruncation`) has its terminations
stored as truncations: the episode still ends and resets there, and s' is bootstrapped from.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array


class Transition(NamedTuple):
    """N parallel environments' step: obs [N, S], action [N, A], reward [N], next_obs [N, S] (the true next
    state even when the episode ended and the env auto-reset), terminated [N] and truncated [N].
    """
    obs: Array  # [N, S]
    action: Array  # [N, A]
    reward: Array  # [N]
    next_obs: Array  # [N, S], the true next state, also at episode ends
    terminated: Array  # [N] bool
    truncated: Array  # [N] bool


@struct.dataclass
class VecEnvState:
    """N auto-resetting environments: their batched state, the step t [N] into each episode, the running
    return [N], the return of each env's last finished episode [N] (NaN before one), and the key.
    """
    env_state: Any  # batched environment state [N, ...]
    t: Array  # [N] steps into the current episode
    episode_return: Array  # [N] return so far of the current episode
    last_return: Array  # [N] return of each env's last finished episode (NaN before one finished)
    key: Array


def make_vec_env(env, num_envs: int, episode_length: int):
    """(reset(key) -> VecEnvState, step(vstate, actions [N, A]) -> (vstate, Transition)), both pure."""
    as_truncation = bool(getattr(env, "termination_as_truncation", False))

    def reset(key: Array) -> VecEnvState:
        k_env, k_next = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))
        zeros = jnp.zeros(num_envs)
        return VecEnvState(states, jnp.zeros(num_envs, jnp.int32), zeros, jnp.full(num_envs, jnp.nan, jnp.float32), k_next)

    def step(vs: VecEnvState, actions: Array) -> tuple[VecEnvState, Transition]:
        nxt = jax.vmap(env.step)(vs.env_state, actions)
        t = vs.t + 1
        done = nxt.done > 0
        terminated = jnp.zeros_like(done) if as_truncation else done
        truncated = ((t >= episode_length) | done) & ~terminated
        end = terminated | truncated
        k_reset, k_next = jax.random.split(vs.key)
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))

        def pick(a, b):
            mask = end.reshape(end.shape + (1,) * (a.ndim - 1))
            return jnp.where(mask, a, b)

        env_state = jax.tree.map(pick, fresh, nxt)
        ret = vs.episode_return + nxt.reward
        trans = Transition(vs.env_state.obs, actions, nxt.reward, nxt.obs, terminated, truncated)
        return VecEnvState(env_state, jnp.where(end, 0, t), jnp.where(end, 0.0, ret),
                           jnp.where(end, ret, vs.last_return), k_next), trans

    return reset, step
