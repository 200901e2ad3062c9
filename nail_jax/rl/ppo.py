"""Proximal policy optimisation (Schulman et al. 2017) with many parallel environments, as pure functions over
a pytree state, vmappable over seeds. Used to train experts where massive on-device parallelism beats
sample efficiency (Brax ant on a GPU), with the same tanh-Gaussian policy network that SAC and the
imitation learners use, so a PPO expert loads and rolls out exactly like any other saved policy.

One iteration collects `unroll_length` steps of `num_envs` environments (`lax.scan` over steps, `vmap`
over environments), computes generalised advantages with the *true* next observation of every step (so a
time-limit truncation bootstraps from V(s') and a termination does not), then runs `epochs` passes of
`num_minibatches` clipped-surrogate gradient steps. Observations are standardised with running statistics,
which are saved with the policy.

The policy samples u ~ N(mean(s), std(s)), a = tanh(u) and stores u: the tanh Jacobian depends on u alone,
so it cancels in the probability ratio, which therefore uses the Gaussian of u. The entropy bonus is that of
the squashed action a.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from nail_jax import distributions, hyperparameters, networks
from nail_jax.data import Normalizer
from nail_jax.rl.vec_env import VecEnvState, make_vec_env

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters: each iteration collects `num_envs` x `unroll_length` steps, then runs `epochs`
    passes of `num_minibatches` clipped-surrogate minibatch steps on GAE(`gamma`, `gae_lambda`) advantages.
    """
    num_envs: int = 2048
    episode_length: int = 1000
    unroll_length: int = 20  # steps per environment per iteration
    num_minibatches: int = 32
    epochs: int = 4  # passes over each iteration's batch
    gamma: float = 0.97
    gae_lambda: float = 0.95
    clip_eps: float = 0.3
    entropy_cost: float = 1e-2
    value_cost: float = 0.5
    lr: float = 3e-4
    max_grad_norm: float = 1.0
    reward_scale: float = 1.0
    hidden: tuple = (256, 256)
    value_hidden: tuple = (256, 256, 256, 256, 256)
    log_std_max: float = 2.0
    min_obs_std: float = 1e-3  # the floor `Normalizer.from_dataset` uses too


@struct.dataclass
class ObsStats:
    """Running mean and summed squared deviations (Chan et al.'s parallel update) of observations."""

    count: Array  # []
    mean: Array  # [S]
    m2: Array  # [S]


@struct.dataclass
class PPOLearner:
    """Everything that learns: what a checkpoint must keep (the environments can simply be reset)."""

    policy_params: Any
    value_params: Any
    opt: Any
    obs_stats: ObsStats
    env_steps: Array
    iterations: Array


@struct.dataclass
class PPOState:
    """PPO's whole state: the learner (networks, optimiser, observation statistics), the parallel
    environments' state, and the PRNG key.
    """
    learner: PPOLearner
    env: VecEnvState
    key: Array


class PPO(NamedTuple):
    """PPO as pure functions: `init(key)`, `reset_envs(learner, key)` (for resuming with fresh
    environments), `iteration(state)` -> (state, metrics), and `normalizer(stats)` for the saved policy.
    """
    config: PPOConfig
    policy: networks.TanhGaussianPolicy
    init: Callable[[Array], PPOState]
    reset_envs: Callable[[PPOLearner, Array], PPOState]
    iteration: Callable[[PPOState], tuple[PPOState, dict]]
    normalizer: Callable[[ObsStats], Normalizer]


def update_obs_stats(stats: ObsStats, obs: Array) -> ObsStats:
    """Merge a batch obs [..., S] into running statistics (exact, order-independent up to rounding)."""
    x = obs.reshape(-1, obs.shape[-1])
    n = jnp.asarray(x.shape[0], jnp.float32)
    mean_b = x.mean(0)
    m2_b = jnp.sum((x - mean_b) ** 2, 0)
    total = stats.count + n
    delta = mean_b - stats.mean
    return ObsStats(total, stats.mean + delta * n / total, stats.m2 + m2_b + delta**2 * stats.count * n / total)


def gae(reward: Array, value: Array, next_value: Array, terminated: Array, episode_end: Array, gamma: float,
        lam: float) -> tuple[Array, Array]:
    """Generalised advantage estimates over one unroll [T, N] and their value targets A + V.

    delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t), with s'_t the true next state, and
    A_t = delta_t + gamma lam (1 - end_t) A_{t+1}, where end_t = terminated or truncated stops the sum at an
    episode boundary (the next row is another episode) and A_T = 0 past the unroll.
    """
    not_term = 1.0 - terminated.astype(jnp.float32)
    not_end = 1.0 - episode_end.astype(jnp.float32)
    delta = reward + gamma * not_term * next_value - value

    def back(a_next, x):
        d, c = x
        a = d + gamma * lam * c * a_next
        return a, a

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, not_end), reverse=True)
    return adv, adv + value


def make_ppo(config: PPOConfig, env) -> PPO:
    """PPO on `env` (any `nail_jax.envs` environment). Returns pure init / iteration functions."""
    hyperparameters.check(config)
    obs_dim, act_dim = env.observation_size, env.action_size
    policy = networks.rl_policy(config, act_dim)
    value = networks.MLP(tuple(config.value_hidden), 1)
    opt = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))
    vec_reset, vec_step = make_vec_env(env, config.num_envs, config.episode_length)
    n_samples = config.num_envs * config.unroll_length
    if n_samples % config.num_minibatches:
        raise ValueError(f"PPOConfig: expected num_envs * unroll_length ({n_samples}) divisible by "
                         f"num_minibatches ({config.num_minibatches}). Fix: change one of them.")
    mb = n_samples // config.num_minibatches

    def normalizer(stats: ObsStats) -> Normalizer:
        var = stats.m2 / jnp.maximum(stats.count, 1.0)
        std = jnp.maximum(jnp.sqrt(var), config.min_obs_std)
        # Before any data the first rollout sees raw observations (identity), not obs / min_obs_std.
        return Normalizer(stats.mean, jnp.where(stats.count > 0, std, 1.0))

    def reset_envs(learner: PPOLearner, key: Array) -> PPOState:
        k_env, k_next = jax.random.split(key)
        return PPOState(learner, vec_reset(k_env), k_next)

    def init(key: Array) -> PPOState:
        k_pi, k_v, k_rest = jax.random.split(key, 3)
        pp = policy.init(k_pi, jnp.zeros((1, obs_dim)))
        vp = value.init(k_v, jnp.zeros((1, obs_dim)))
        stats = ObsStats(jnp.zeros(()), jnp.zeros(obs_dim), jnp.zeros(obs_dim))
        learner = PPOLearner(pp, vp, opt.init((pp, vp)), stats, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
        return reset_envs(learner, k_rest)

    def loss_fn(params, norm: Normalizer, batch, key):
        pp, vp = params
        obs, u, old_logp, adv, target = batch
        nobs = norm.normalize(obs)
        mean, log_std = policy.apply(pp, nobs)
        ratio = jnp.exp(distributions.gaussian_log_prob(u, mean, log_std) - old_logp)
        surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - config.clip_eps, 1.0 + config.clip_eps) * adv)
        v = value.apply(vp, nobs)[..., 0]
        v_loss = 0.5 * jnp.mean((v - target) ** 2)
        # Entropy of the squashed action a = tanh(u): H(u) + E[log(1 - tanh(u)^2)], the expectation from one
        # reparameterised sample. H(u) alone would reward ever wider u and push actions into saturation.
        _, u_new, _ = distributions.sample(key, mean, log_std)
        entropy = (jnp.mean(jnp.sum(log_std, -1)) + 0.5 * act_dim * (1.0 + math.log(2 * math.pi))
                   + jnp.mean(distributions.log_tanh_jacobian(u_new)))
        pi_loss = -jnp.mean(surrogate)
        total = pi_loss + config.value_cost * v_loss - config.entropy_cost * entropy
        clipped = jnp.mean(jnp.abs(ratio - 1.0) > config.clip_eps)
        return total, {"pi_loss": pi_loss, "v_loss": v_loss, "entropy": entropy, "clip_fraction": clipped}

    def iteration(state: PPOState) -> tuple[PPOState, dict]:
        """Collect one unroll of every environment, then `epochs` x `num_minibatches` PPO steps."""
        ln = state.learner
        norm = normalizer(ln.obs_stats)
        k_roll, k_sgd, k_next = jax.random.split(state.key, 3)

        def step(vs, k):
            obs = vs.env_state.obs
            mean, log_std = policy.apply(ln.policy_params, norm.normalize(obs))
            action, u, _ = distributions.sample(k, mean, log_std)
            vs, tr = vec_step(vs, action)
            return vs, (tr, u, distributions.gaussian_log_prob(u, mean, log_std), vs.last_return)

        env, (tr, u, logp, last_ret) = jax.lax.scan(step, state.env, jax.random.split(k_roll, config.unroll_length))
        v_all = value.apply(ln.value_params, norm.normalize(jnp.stack([tr.obs, tr.next_obs])))[..., 0]
        adv, target = gae(config.reward_scale * tr.reward, v_all[0], v_all[1], tr.terminated,
                          tr.terminated | tr.truncated, config.gamma, config.gae_lambda)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        stats = update_obs_stats(ln.obs_stats, tr.obs)
        norm = normalizer(stats)
        flat = jax.tree.map(lambda x: x.reshape((n_samples,) + x.shape[2:]), (tr.obs, u, logp, adv, target))

        def epoch(carry, k):
            def minibatch(carry, x):
                params, opt_state = carry
                idx, k_ent = x
                batch = jax.tree.map(lambda x: x[idx], flat)
                (_, m), g = jax.value_and_grad(loss_fn, has_aux=True)(params, norm, batch, k_ent)
                upd, opt_state = opt.update(g, opt_state, params)
                return (optax.apply_updates(params, upd), opt_state), m

            k_perm, k_ent = jax.random.split(k)
            perm = jax.random.permutation(k_perm, n_samples).reshape(config.num_minibatches, mb)
            return jax.lax.scan(minibatch, carry, (perm, jax.random.split(k_ent, config.num_minibatches)))

        (params, opt_state), ms = jax.lax.scan(epoch, ((ln.policy_params, ln.value_params), ln.opt),
                                               jax.random.split(k_sgd, config.epochs))
        learner = PPOLearner(params[0], params[1], opt_state, stats, ln.env_steps + n_samples, ln.iterations + 1)
        metrics = jax.tree.map(jnp.mean, ms)
        # Return of the last finished training episode of each environment (NaN where none finished yet).
        metrics["train_return"] = jnp.nanmean(last_ret[-1])
        return PPOState(learner, env, k_next), metrics

    return PPO(config, policy, init, reset_envs, iteration, normalizer)
