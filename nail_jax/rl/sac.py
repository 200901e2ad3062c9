"""Soft actor-critic (Haarnoja et al. 2018) as pure functions over a pytree state, vmappable over seeds.

It maximises E[sum_t gamma^t (r_t - alpha log pi(a_t|s_t))]. The reward may be the environment's or a
function `reward_fn(transition, aux)` of a stored transition and an auxiliary pytree (e.g. a frozen
discriminator), evaluated when a minibatch is sampled; with `fixed_alpha=1` this is exactly the
entropy-regularised problem that NAIL's policy step solves (Eq. lb_objective). With a log prior
log pi~ the bonus becomes -alpha (log pi - log pi~), and `entropy_floor` adds a tuned -beta log pi that keeps
H(pi) above the floor (a Lagrange multiplier, zero in effect while the entropy is above it).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from nail_jax import distributions, hyperparameters, networks
from nail_jax.errors import ConfigError, describe
from nail_jax.rl import absorbing, replay
from nail_jax.rl.vec_env import Transition, VecEnvState, make_vec_env

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic hyperparameters: `num_envs` parallel environments stepped once per iteration,
    then `updates_per_iteration` gradient steps on `batch_size` replayed transitions; `fixed_alpha` fixes
    the entropy temperature (1 gives the objective E[r - log pi] of NAIL's policy step), None tunes it.
    """
    num_envs: int = 16
    episode_length: int = 1000
    batch_size: int = 256
    buffer_size: int = 1_000_000
    updates_per_iteration: int = 16  # gradient steps per vectorised env step (UTD 1 with 16 envs)
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    hidden: tuple = (256, 256)
    init_alpha: float = 1.0
    fixed_alpha: float | None = None  # None: tune alpha towards target_entropy
    target_entropy: float | None = None  # None: -act_dim
    # With fixed_alpha: keep the policy's entropy above this level with a tuned multiplier beta >= 0 on an
    # extra -beta log pi (held in log_alpha, starting at init_alpha). None: off. NAIL's KL(pi || pi~) term
    # alone lets the entropy drift down without bound once the estimator stops representing -log pi~.
    entropy_floor: float | None = None
    # How the floor's multiplier is parametrised. "log": beta = exp(log_alpha), Adam on log beta; its steps are
    # relative, so a long stretch above the floor drives beta to e^-30 or below, and it then takes as many steps to
    # come back (a halfcheetah seed's entropy fell from -1.6 to -35 while beta stayed below 0.005: docs/online.md).
    # "linear": log_alpha holds beta itself, Adam on beta projected onto beta >= 0: exactly 0 above the floor, and
    # back to 1 within about 1 / alpha_lr steps of the entropy crossing it.
    entropy_floor_multiplier: str = "log"
    reward_scale: float = 1.0
    log_std_max: float = 2.0
    # DAC's absorbing states (nail_jax.rl.absorbing): `env` observes (obs, indicator), terminal transitions are
    # stored as transitions into s_a and bootstrap from it, and minibatches hold s_a's self-loops at the rate
    # of one per stored absorbing transition. For learned rewards that must price the end of an episode.
    absorbing: bool = False


@struct.dataclass
class SACState:
    """SAC's whole state as one pytree: policy, twin critics (stacked) and their targets, log alpha (with an
    entropy floor: log beta, or beta itself if `entropy_floor_multiplier="linear"`), their optimiser states, the
    replay buffer, the environments, the key and the env-step count.
    """
    policy_params: Any
    policy_opt: Any
    q_params: Any  # two critics, stacked on a leading axis
    q_opt: Any
    target_q_params: Any
    log_alpha: Array
    alpha_opt: Any
    buffer: replay.ReplayBuffer
    env: VecEnvState
    key: Array
    env_steps: Array


class SoftTarget(NamedTuple):
    """The critic's soft target on a minibatch [B] and its parts: the weights alpha and beta (the entropy floor's
    multiplier; 0 without a floor) []; the reward; a' ~ pi(.|s') as its pre-tanh value u' [B, A] with log pi(a'|s');
    the penalty alpha [log pi - log pi~](a'|s') + beta log pi(a'|s'); min Q'(s', a') of the target critics;
    target = reward + gamma (1 - terminated) (q_next - penalty)."""
    alpha: Array
    beta: Array
    reward: Array
    pre_tanh_next: Array
    log_prob_next: Array
    penalty_next: Array
    q_next: Array
    target: Array


class SAC(NamedTuple):
    """SAC as pure functions: `init(key)`, `collect(state, random_actions)` (one vectorised env step into
    the buffer) and `update(state, aux)` (gradient steps on replayed transitions; `aux`, e.g. the
    discriminator and pi~ parameters, reaches the reward and log-prior functions given to `make_sac`).
    `soft_target(state, batch, key, aux)` is the critic's target that `update` regresses on, with its parts
    (for diagnostics: docs/prior_tail.py).
    """
    config: SACConfig
    policy: networks.TanhGaussianPolicy
    init: Callable[[Array], SACState]
    collect: Callable[..., tuple[SACState, Transition]]
    update: Callable[[SACState, Any], tuple[SACState, dict]]
    soft_target: Callable[[SACState, Transition, Array, Any], SoftTarget]


def make_sac(config: SACConfig, env, reward_fn: Callable[[Transition, Any], Array] | None = None,
             log_prior_fn: Callable[[Array, Array, Any], Array] | None = None) -> SAC:
    """SAC on `env`. `reward_fn(transition, aux)` replaces the environment reward; `log_prior_fn(obs, pre_tanh,
    aux) -> log pi~(tanh(pre_tanh)|obs)` turns the entropy bonus -alpha log pi into -alpha (log pi - log pi~), i.e.
    maximises E[sum_t gamma^t (r - alpha KL(pi || pi~))]. Both read the auxiliary pytree `aux` passed to
    `update`. The prior is only ever evaluated at samples of the current policy, never at old buffer actions, and
    it is given their pre-tanh values u: log pi and log pi~ then share the change of variables exactly, where
    atanh(tanh(u)) in float32 is off by 0.004 at u = 6 and clipped to 7.25 from u ~ 8 (distributions.ACTION_CLIP_EPS).
    """
    hyperparameters.check(config)
    obs_dim, act_dim = env.observation_size, env.action_size
    policy = networks.rl_policy(config, act_dim)
    critic = networks.QCritic(tuple(config.hidden))
    pi_opt, q_opt, a_opt = optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.alpha_lr)
    floor = config.entropy_floor is not None
    if floor and config.fixed_alpha is None:
        raise ConfigError(describe("entropy_floor", "None unless fixed_alpha is set (a tuned alpha already holds "
                                   "the entropy at target_entropy)", config.entropy_floor,
                                   "set target_entropy instead, or fix alpha"))
    if config.entropy_floor_multiplier not in ("log", "linear"):
        raise ConfigError(describe("entropy_floor_multiplier", "'log' or 'linear'", config.entropy_floor_multiplier,
                                   "pass entropy_floor_multiplier='linear'"))
    linear = config.entropy_floor_multiplier == "linear"
    if linear and not floor:
        raise ConfigError(describe("entropy_floor_multiplier", "'log' unless entropy_floor is set (it parametrises "
                                   "the floor's multiplier)", "'linear'", "set entropy_floor, or drop the option"))
    target_entropy = config.entropy_floor if floor else (
        -float(act_dim) if config.target_entropy is None else config.target_entropy)
    tuned = floor or config.fixed_alpha is None
    vec_reset, vec_step = make_vec_env(env, config.num_envs, config.episode_length)
    q_apply = jax.vmap(critic.apply, in_axes=(0, None, None))  # both critics at once: [2, B]
    capacity = max(config.num_envs, config.buffer_size // config.num_envs * config.num_envs)

    def init(key: Array) -> SACState:
        k_pi, k_q, k_env, k_next = jax.random.split(key, 4)
        obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        pp = policy.init(k_pi, obs)
        qp = jax.vmap(lambda k: critic.init(k, obs, act))(jax.random.split(k_q, 2))
        alpha0 = config.init_alpha if tuned else config.fixed_alpha
        alpha0 = jnp.asarray(alpha0, jnp.float32)  # strongly typed: a weak type would retrace
        log_alpha = alpha0 if linear else jnp.log(alpha0)
        example = Transition(jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)), jnp.zeros(1), jnp.zeros((1, obs_dim)),
                             jnp.zeros(1, bool), jnp.zeros(1, bool))
        return SACState(pp, pi_opt.init(pp), qp, q_opt.init(qp), qp, log_alpha, a_opt.init(log_alpha),
                        replay.init(example, capacity), vec_reset(k_env), k_next, jnp.zeros((), jnp.int32))

    def collect(state: SACState, random_actions: bool = False) -> tuple[SACState, Transition]:
        """One step of every environment (uniform random actions while warming up), stored in the buffer."""
        k_act, k_next = jax.random.split(state.key)
        obs = state.env.env_state.obs
        if random_actions:
            actions = jax.random.uniform(k_act, (config.num_envs, act_dim), minval=-1.0, maxval=1.0)
        else:
            actions = distributions.sample(k_act, *policy.apply(state.policy_params, obs))[0]
        env, trans = vec_step(state.env, actions)
        if config.absorbing:
            trans = absorbing.into_absorbing(trans)
        return state.replace(env=env, buffer=replay.add(state.buffer, trans), key=k_next,
                             env_steps=state.env_steps + config.num_envs), trans

    def weights(state: SACState) -> tuple[Array, Array]:
        # alpha weighs [log pi - log pi~]; beta, the entropy floor's multiplier, an extra log pi
        multiplier = state.log_alpha if linear else jnp.exp(state.log_alpha)
        return (config.fixed_alpha, multiplier) if floor else (multiplier, 0.0)

    def penalty(alpha, beta, aux, obs, u, logp):  # alpha [log pi - log pi~](a|s) + beta log pi(a|s), a = tanh(u)
        log_ratio = logp if log_prior_fn is None else logp - log_prior_fn(obs, u, aux)
        return alpha * log_ratio + beta * logp if floor else alpha * log_ratio

    def soft_target(state: SACState, b: Transition, key: Array, aux) -> SoftTarget:
        """The critic's target r + gamma (1 - terminated) (min Q'(s', a') - penalty(s', a')), a' ~ pi, on `b`."""
        reward = b.reward if reward_fn is None else reward_fn(b, aux)
        reward = config.reward_scale * reward
        a_next, u_next, logp_next = distributions.sample(key, *policy.apply(state.policy_params, b.next_obs))
        alpha, beta = weights(state)
        pen_next = penalty(alpha, beta, aux, b.next_obs, u_next, logp_next)
        if config.absorbing:  # from s_a only its zero action, at no log-prob cost: Q'(s_a, 0)
            a_next, pen_next = (absorbing.single_action(b.next_obs, x) for x in (a_next, pen_next))
        q_next = jnp.min(q_apply(state.target_q_params, b.next_obs, a_next), axis=0)
        target = reward + config.gamma * (1.0 - b.terminated.astype(jnp.float32)) * (q_next - pen_next)
        return SoftTarget(alpha, beta, reward, u_next, logp_next, pen_next, q_next, target)

    def one_update(state: SACState, key: Array, aux, num_absorbing):
        k_batch, k_next, k_pi = jax.random.split(key, 3)
        b: Transition = replay.sample(state.buffer, k_batch, config.batch_size)
        if config.absorbing:  # a key of its own only here: without absorbing states every draw stays as it was
            b = absorbing.mix_self_loops(b, jax.random.fold_in(k_batch, 1), num_absorbing, state.buffer.size)
        alpha, beta = weights(state)
        target = jax.lax.stop_gradient(soft_target(state, b, k_next, aux).target)

        def q_loss(qp):
            q = q_apply(qp, b.obs, b.action)
            return jnp.mean((q - target[None]) ** 2)

        ql, qg = jax.value_and_grad(q_loss)(state.q_params)
        upd, q_opt_state = q_opt.update(qg, state.q_opt, state.q_params)
        q_params = optax.apply_updates(state.q_params, upd)

        # the policy has no choice at s_a, so its rows there train nothing and say nothing of its entropy
        mean = (lambda x: absorbing.real_mean(b.obs, x)) if config.absorbing else jnp.mean

        def pi_loss(pp):
            a, u, logp = distributions.sample(k_pi, *policy.apply(pp, b.obs))
            q = jnp.min(q_apply(q_params, b.obs, a), axis=0)
            return mean(penalty(alpha, beta, aux, b.obs, u, logp) - q), logp

        (pl, logp), pg = jax.value_and_grad(pi_loss, has_aux=True)(state.policy_params)
        upd, pi_opt_state = pi_opt.update(pg, state.policy_opt, state.policy_params)
        policy_params = optax.apply_updates(state.policy_params, upd)

        log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt
        if tuned:
            entropy_gap = jax.lax.stop_gradient(mean(logp) + target_entropy)
            ag = -entropy_gap  # d/dx of -x (log pi + target_entropy), x = log alpha, log beta or beta
            upd, alpha_opt_state = a_opt.update(ag, state.alpha_opt, state.log_alpha)
            log_alpha = optax.apply_updates(state.log_alpha, upd)
            if linear:
                log_alpha = jnp.maximum(log_alpha, 0.0)

        target_q = optax.incremental_update(q_params, state.target_q_params, config.tau)
        new = state.replace(policy_params=policy_params, policy_opt=pi_opt_state, q_params=q_params, q_opt=q_opt_state,
                            target_q_params=target_q, log_alpha=log_alpha, alpha_opt=alpha_opt_state)
        # "alpha": the whole weight on -log pi (alpha + beta with an entropy floor)
        return new, {"q_loss": ql, "pi_loss": pl, "alpha": alpha + beta, "entropy": -mean(logp)}

    def update(state: SACState, aux=None) -> tuple[SACState, dict]:
        """`updates_per_iteration` gradient steps on minibatches from the buffer; mean metrics."""
        k_upd, k_next = jax.random.split(state.key)
        state = state.replace(key=k_next)
        # The buffer does not change during the updates; rows not yet written are zeros, never s_a.
        n_abs = absorbing.count_absorbing(state.buffer.data.next_obs) if config.absorbing else None
        state, ms = jax.lax.scan(lambda s, k: one_update(s, k, aux, n_abs), state,
                                 jax.random.split(k_upd, config.updates_per_iteration))
        return state, jax.tree.map(jnp.mean, ms)

    return SAC(config, policy, init, collect, update, soft_target)
