"""ValueDice (Kostrikov et al. 2020) offline: the DV saddle point, alternating critic and actor steps."""
from __future__ import annotations

import dataclasses

import jax

from nail_jax import losses
from nail_jax.offline.common import (Algorithm, OfflineState, Phase, actor_critic, dv_terms, init_networks,
                                     make_dv_critic_step, not_terminated, policy_gradient_step)


@dataclasses.dataclass(frozen=True)
class ValueDiceConfig:
    """Defaults: the paper's Table and O-NAIL's ValueDice baseline (no gradient penalty, no orthogonal
    regulariser). The official ValueDice used gradient_penalty_weight=10, orthogonal_weight=1e-4."""

    hidden: tuple = (256, 256)
    batch_size: int = 256
    gamma: float = 0.99
    critic_lr: float = 1e-3
    actor_lr: float = 1e-5
    critic_steps: int = 5  # N_Q
    actor_steps: int = 1  # N_pi
    gradient_penalty_weight: float = 0.0
    orthogonal_weight: float = 0.0
    compute_dtype: str = "float32"  # of the policy and critic networks: "float32" or "bfloat16" (nail_jax.precision)


def make_algorithm(config: ValueDiceConfig, obs_dim: int, act_dim: int) -> Algorithm:
    """ValueDice as an offline `Algorithm`: the saddle point of Eq. VD_obj, alternating critic steps that
    maximise it (the same DV step as O-NAIL's, with a' ~ the current pi) and actor steps that minimise it
    through a' and a0, `config.critic_steps` to `config.actor_steps` per iteration.
    """
    policy, critic, policy_opt, critic_opt = actor_critic(config, act_dim)

    def init(key, policy_params=None) -> OfflineState:
        return init_networks(policy, critic, policy_opt, critic_opt, obs_dim, act_dim, key, policy_params)

    # The critic's inner maximisation is the same DV step as ONAIL's, with actions from the current pi.
    critic_step = make_dv_critic_step(policy, critic, critic_opt, config.gamma, lambda s: s.policy_params,
                                      config.gradient_penalty_weight, config.orthogonal_weight)

    def actor_loss(policy_params, state: OfflineState, batch, key):
        """Eq. VD_obj minimised by pi, gradients through a' and a0; the critic is held fixed."""
        q_e, q_n, q_0, _ = dv_terms(policy, critic, jax.lax.stop_gradient(state.critic_params),
                                    policy_params, batch, key)
        return losses.valuedice_policy_loss(q_e, q_n, q_0, config.gamma, not_terminated(batch))

    actor_step = policy_gradient_step(policy_opt, actor_loss)
    phases = (Phase("critic", config.critic_steps, critic_step), Phase("actor", config.actor_steps, actor_step))
    return Algorithm("valuedice", config, init, phases, lambda s: s, policy, critic)
