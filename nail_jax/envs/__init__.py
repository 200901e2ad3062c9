"""Environments with Brax's functional interface, and batched on-device evaluation rollouts.

An environment here is anything with `reset(key) -> state`, `step(state, action) -> state`,
`observation_size` and `action_size`, where `state.obs`, `state.reward` and `state.done` are arrays:
Brax's `Env` (MJX backend by default), or the cheap pure-JAX `PointMass` used for tests and as the
bundled quick-start task.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from nail_jax.errors import ConfigError, describe

Array = jax.Array
BRAX_ENVS = ("ant", "hopper", "walker2d", "halfcheetah")
# "mujoco": MuJoCo's C engine on the host in place of MJX, for CPU runs (nail_jax.envs.host_physics)
BRAX_BACKENDS = ("mjx", "mujoco", "generalized", "positional", "spring")
ENV_NAMES = BRAX_ENVS + ("pointmass",)


@struct.dataclass
class PointMassState:
    """State of the point-mass task, Brax-`State`-like: obs [4] (position, velocity), reward [], done [],
    and the physical position [2] and velocity [2].
    """
    obs: Array
    reward: Array
    done: Array
    pos: Array
    vel: Array


class PointMass:
    """A damped 2-D point mass pushed towards the origin: obs = (pos, vel) in R^4, action in [-1, 1]^2.

    reward = -|pos| - 0.05 |a|^2; no early termination. Pure JAX, so it jit-compiles in well under a second
    on a CPU; `expert_action` is a PD controller that solves it.
    """

    observation_size = 4
    action_size = 2
    dt = 0.1

    def reset(self, key: Array) -> PointMassState:
        """A start at a uniform position in [-1, 1]^2, at rest; obs [4] = (position, velocity)."""
        pos = jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
        vel = jnp.zeros(2)
        return PointMassState(jnp.concatenate([pos, vel]), jnp.zeros(()), jnp.zeros(()), pos, vel)

    def step(self, state: PointMassState, action: Array) -> PointMassState:
        """One damped double-integrator step under the clipped action [2]; reward -|pos| - 0.05 |a|^2."""
        a = jnp.clip(action, -1.0, 1.0)
        vel = 0.9 * state.vel + self.dt * 2.0 * a
        pos = state.pos + self.dt * vel
        reward = -jnp.linalg.norm(pos) - 0.05 * jnp.sum(a**2)
        return PointMassState(jnp.concatenate([pos, vel]), reward, jnp.zeros(()), pos, vel)

    @staticmethod
    def expert_action(obs: Array) -> Array:
        """The analytic PD-controller expert's action [..., 2] for obs [..., 4], clipped to [-1, 1]."""
        pos, vel = obs[..., :2], obs[..., 2:]
        return jnp.clip(-2.0 * pos - 1.2 * vel, -1.0, 1.0)


DEFAULT_EPISODE_LENGTH = {"pointmass": 100}


def default_episode_length(name: str) -> int:
    """Evaluation episode length of env `name`: 100 for the point mass, 1000 (the paper's) for Brax tasks."""
    return DEFAULT_EPISODE_LENGTH.get(name, 1000)


def make_env(name: str, backend: str = "mjx"):
    """The environment `name` (one of ENV_NAMES); Brax ones on `backend` (MJX by default; "mujoco" is the
    same task with its physics on MuJoCo's C engine on the host, many times faster on a CPU). A Brax task
    installs `cpu_cholesky`'s CPU lowering of the Cholesky factorisation, which MJX runs every step."""
    if name == "pointmass":
        return PointMass()
    if name not in BRAX_ENVS:
        raise ConfigError(describe("env", f"one of {list(ENV_NAMES)} or a dataset path", repr(name),
                                   "check the spelling, or pass --env=/path/to/dataset.npz"))
    if backend not in BRAX_BACKENDS:
        raise ConfigError(describe("backend", f"one of {list(BRAX_BACKENDS)}", repr(backend), "use --backend=mjx"))
    from brax import envs as brax_envs  # imported lazily: Brax takes seconds to import

    from nail_jax.envs import cpu_cholesky

    cpu_cholesky.install()  # MJX's batched Cholesky can deadlock jaxlib 0.10's CPU thread pool
    if backend == "mujoco":
        from nail_jax.envs.host_physics import host_physics

        return _with_shape_inferred_obs_size(host_physics(brax_envs.get_environment(name, backend="mjx")))
    return _with_shape_inferred_obs_size(brax_envs.get_environment(name, backend=backend))


def _with_shape_inferred_obs_size(env):
    """`env` whose `observation_size` comes from shape inference. Brax's own property runs `reset` eagerly,
    primitive by primitive, each compiled on its own: about 50 s on a 2-core CPU, paid by every caller."""
    import functools

    from brax.envs.base import Wrapper

    class ShapeInferredObsSize(Wrapper):
        @functools.cached_property
        def observation_size(self) -> int:
            return int(jax.eval_shape(self.env.reset, jax.random.PRNGKey(0)).obs.shape[-1])

    return ShapeInferredObsSize(env)


class _Delegating:
    """A wrapper whose attributes (observation_size, action_size, reset, step, ...) are `env`'s own unless it
    defines them."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)


class WithoutTermination(_Delegating):
    """`env` with its early termination removed: `done` is always 0, so an episode ends only at the time
    limit (a fixed horizon, as the `seals` versions of the MuJoCo tasks do for imitation). Rewards,
    observations and physics are `env`'s own.

    Why: with early termination an agent trained on a learned reward that is negative where it differs
    from the expert (log q/p~ < 0, AIRL's nu_bar, NAIL's r_lb) gains by ending its episodes at once; the
    variable horizon leaks that shortcut (on Brax ant, AIRL's episodes shrank to 4-10 steps).
    """

    def reset(self, key: Array):
        """The wrapped env's reset, with `done` cleared."""
        state = self.env.reset(key)
        return state.replace(done=jnp.zeros_like(state.done))

    def step(self, state, action: Array):
        """The wrapped env's step with `done` cleared: its termination is ignored."""
        nxt = self.env.step(state, action)
        return nxt.replace(done=jnp.zeros_like(nxt.done))


class TerminationAsTruncation(_Delegating):
    """`env` whose early terminations end the episode as its time limit does: the episode resets there, and
    `rl.vec_env` stores the step as truncated, not terminated (this class's `termination_as_truncation`), so
    that SAC bootstraps from the true s' instead of valuing what follows it at 0. Rewards, observations and
    physics are `env`'s own.

    Why: like `WithoutTermination` it takes away the shortcut of ending an episode to escape a negative
    learned reward (an end is worth the critic's value of s', not 0), but the agent does not go on from a
    state the task would have ended in. On Brax ant only the four feet collide with the floor, so an ant that
    flips under `WithoutTermination` lies upside down with its torso below the floor until the time limit:
    80% of the latest replay rows of an AIRL run at 507k env steps were such states (docs/online.md).
    """

    termination_as_truncation = True  # read by rl.vec_env; reset and step are env's own


class EvalResult(NamedTuple):
    """Returns of one evaluation: the mean over E episodes of the stochastic and the deterministic (tanh of
    the mean) policy, [] each, and the per-episode returns, [E] each.
    """
    stochastic_return: Array  # [] mean over episodes
    deterministic_return: Array  # []
    stochastic_returns: Array  # [E]
    deterministic_returns: Array  # [E]


def rollout_returns(env, act: Callable[..., Array], key: Array, num_episodes: int, episode_length: int,
                    episode_flags: Array | None = None) -> Array:
    """Undiscounted returns [num_episodes] of `act(obs, key) -> action`, vmapped over episodes and
    scanned over steps; rewards after the first `done` are masked (Brax keeps stepping the physics).

    With `episode_flags` [num_episodes], the policy is called as `act(obs, key, flag)`, so one compiled
    rollout can serve several policies (evaluation runs stochastic and deterministic episodes together,
    which halves the compile time of a Brax environment's step).
    """

    def episode(key, flag):
        k_reset, k_act = jax.random.split(key)
        state = env.reset(k_reset)

        def body(carry, k):
            state, alive, ret = carry
            action = act(state.obs, k) if flag is None else act(state.obs, k, flag)
            nxt = env.step(state, action)
            ret = ret + alive * nxt.reward
            alive = alive * (1.0 - nxt.done)
            return (nxt, alive, ret), None

        keys = jax.random.split(k_act, episode_length)
        (_, _, ret), _ = jax.lax.scan(body, (state, jnp.ones(()), jnp.zeros(())), keys)
        return ret

    keys = jax.random.split(key, num_episodes)
    if episode_flags is None:
        return jax.vmap(lambda k: episode(k, None))(keys)
    return jax.vmap(episode)(keys, episode_flags)


def evaluate(env, policy_apply: Callable, policy_params, normalizer, key: Array, num_episodes: int = 10,
             episode_length: int = 1000) -> EvalResult:
    """The paper's protocol: mean return of `num_episodes` rollouts of the stochastic policy, and of the
    deterministic one (tanh of the mean), both through the training observation normalisation.

    `policy_apply(params, obs) -> (mean, log_std)`; `normalizer` has `.mean` and `.std`. Both kinds of
    episode run in one batched rollout of 2 * num_episodes environments.
    """
    from nail_jax import distributions

    def act(obs, k, deterministic):
        mean, log_std = policy_apply(policy_params, (obs - normalizer.mean) / normalizer.std)
        return jnp.where(deterministic, distributions.mode(mean), distributions.sample(k, mean, log_std)[0])

    flags = jnp.arange(2 * num_episodes) >= num_episodes
    returns = rollout_returns(env, act, key, 2 * num_episodes, episode_length, flags)
    r_s, r_d = returns[:num_episodes], returns[num_episodes:]
    return EvalResult(r_s.mean(), r_d.mean(), r_s, r_d)
