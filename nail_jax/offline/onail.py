"""O-NAIL (Algorithm 2): a DV critic against a frozen pi~, then many I-projection actor steps, then pi~ <- pi."""
from __future__ import annotations

import dataclasses

import jax

from nail_jax import distributions, losses
from nail_jax.errors import ConfigError, describe
from nail_jax.offline.common import (Algorithm, OfflineState, Phase, actor_critic, init_networks,
                                     make_dv_critic_step, policy_gradient_step, sample_actions)


@dataclasses.dataclass(frozen=True)
class ONAILConfig:
    """Defaults: the paper's Table (HalfCheetah) and O-NAIL's code."""

    hidden: tuple = (256, 256)
    batch_size: int = 256
    gamma: float = 0.99
    critic_lr: float = 1e-3
    actor_lr: float = 1e-4
    critic_steps: int = 1000  # N_Q
    actor_steps: int = 10_000  # N_pi
    kl: str = "analytic"  # KL(pi || pi~) of the actor loss: "analytic" (pre-tanh Gaussians) or "sampled"
    gradient_penalty_weight: float = 0.0  # the paper found no benefit; available for experiments
    orthogonal_weight: float = 0.0
    compute_dtype: str = "float32"  # of the policy and critic networks: "float32" or "bfloat16" (nail_jax.precision)


def make_algorithm(config: ONAILConfig, obs_dim: int, act_dim: int) -> Algorithm:
    """O-NAIL (Algorithm nail_alg:onail) as an offline `Algorithm`. Per iteration: N_Q DV critic steps on
    Eq. nail_critic with a' ~ pi~ (the frozen snapshot), then N_pi actor steps on Eq. nail_actor_loss
    (minimise E_{s~q}[E_{a~pi} Q(s, a) + KL(pi || pi~)(s)], the critic fixed), then pi~ <- pi.
    Batches hold expert obs / action / next_obs [B, *] and initial states [B, S].
    """
    if config.kl not in ("analytic", "sampled"):
        raise ConfigError(describe("kl", "'analytic' or 'sampled'", repr(config.kl), "pass kl='analytic'"))
    policy, critic, policy_opt, critic_opt = actor_critic(config, act_dim)

    def init(key, policy_params=None) -> OfflineState:
        state = init_networks(policy, critic, policy_opt, critic_opt, obs_dim, act_dim, key, policy_params)
        return state.replace(pi_tilde_params=state.policy_params)

    critic_step = make_dv_critic_step(policy, critic, critic_opt, config.gamma, lambda s: s.pi_tilde_params,
                                      config.gradient_penalty_weight, config.orthogonal_weight,
                                      sampler_is_frozen=True)

    def actor_loss(policy_params, state: OfflineState, batch, key):
        """Eq. nail_actor_loss on the expert states z(s) = q(s), with Q and pi~ fixed."""
        a, u, logp, mean, log_std = sample_actions(policy, policy_params, batch.obs, key)
        q_pi = critic.apply(jax.lax.stop_gradient(state.critic_params), batch.obs, a)
        if batch.pi_tilde is not None:  # precomputed for the iteration (pi~ is frozen during it)
            mean_t, log_std_t = jax.lax.stop_gradient(batch.pi_tilde.obs)
        else:
            mean_t, log_std_t = jax.lax.stop_gradient(policy.apply(state.pi_tilde_params, batch.obs))
        if config.kl == "analytic":
            kl = distributions.kl_divergence(mean, log_std, mean_t, log_std_t)
        else:
            kl = losses.sampled_kl(logp, distributions.log_prob_from_pre_tanh(u, mean_t, log_std_t))
        return losses.onail_actor_loss(q_pi, kl)

    actor_step = policy_gradient_step(policy_opt, actor_loss)

    def refresh_pi_tilde(state: OfflineState) -> OfflineState:
        return state.replace(pi_tilde_params=state.policy_params)

    phases = (Phase("critic", config.critic_steps, critic_step),
              Phase("actor", config.actor_steps, actor_step, frozen=("critic_params",)))
    return Algorithm("onail", config, init, phases, refresh_pi_tilde, policy, critic,
                     frozen_policy=lambda s: s.pi_tilde_params)
