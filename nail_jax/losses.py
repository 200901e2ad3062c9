"""The paper's losses and rewards as pure, per-batch functions (in the manner of rlax / acme losses).

No state and no config objects: every function takes arrays and returns a scalar loss or a per-sample
reward, with shapes checked by chex. Signs follow the paper (see the equation named in each docstring):

- nu denotes a log density-ratio estimate. The DV and KLIEP losses learn nu ~ log p/q (a *cost*), the
  BCE loss learns logits ~ log q/p (a *reward*), at their optima.
- Every loss is to be *minimised*.

Optional `*_weights` arguments turn minibatch means into weighted expectations (they are normalised to
sum to one); the exact tabular tests use them to evaluate expectations under known distributions.
"""
from __future__ import annotations

from typing import Callable

import chex
import jax
import jax.numpy as jnp

Array = jax.Array


def _mean(x: Array, weights: Array | None) -> Array:
    if weights is None:
        return jnp.mean(x)
    chex.assert_equal_shape([x, weights])
    return jnp.sum(x * weights) / jnp.sum(weights)


def _log_mean_exp(x: Array, weights: Array | None) -> Array:
    if weights is None:
        return jax.nn.logsumexp(x) - jnp.log(x.shape[0])
    chex.assert_equal_shape([x, weights])
    return jax.nn.logsumexp(x, b=weights) - jnp.log(jnp.sum(weights))


# ---------------------------------------------------------------------------------------------------
# NAIL: lower-bound reward and the Q-relation lemma
# ---------------------------------------------------------------------------------------------------


def lower_bound_reward(log_ratio: Array, log_pi_tilde: Array) -> Array:
    """r_lb(s,a) = log q(s,a)/p^pi~(s,a) + log pi~(a|s)   (Eq. lb_objective, Lemma lowerbound).

    Args: log_ratio [B] = log q/p^pi~, log_pi_tilde [B] = log pi~(a|s). Returns [B].
    """
    chex.assert_equal_shape([log_ratio, log_pi_tilde])
    return log_ratio + log_pi_tilde


def soft_q_of_lower_bound_reward(q_adv: Array, log_pi_tilde: Array) -> Array:
    """Q^soft_{r_lb, pi~}(s,a) = Q_{r_adv, pi~}(s,a) + log pi~(a|s)   (Lemma Q_relations).

    Args: q_adv [B], the (non-soft) Q-function of reward r for policy pi~; log_pi_tilde [B]. Returns [B],
    the soft Q-function of r_lb = r + log pi~ for the same policy.
    """
    chex.assert_equal_shape([q_adv, log_pi_tilde])
    return q_adv + log_pi_tilde


# ---------------------------------------------------------------------------------------------------
# Donsker-Varadhan critic (ONAIL critic = ValueDice inner maximisation) and the ValueDice policy loss
# ---------------------------------------------------------------------------------------------------


def dv_objective(
    q_expert: Array,
    q_next: Array,
    q_init: Array,
    gamma: float,
    not_terminated: Array | None = None,
    expert_weights: Array | None = None,
    init_weights: Array | None = None,
) -> Array:
    """The Donsker-Varadhan estimate of KL(p^pi || q) after the change of variables (Eq. VD_obj):

        J(Q, pi) = -log E_q[exp(Q(s,a) - gamma E_{a'~pi} Q(s',a'))] + (1 - gamma) E_{s0, a0~pi}[Q(s0,a0)].

    The critic maximises J (Eq. nail_critic); ValueDice's policy minimises it. The minibatch log-mean-exp
    is a biased estimate of the first term, as in ValueDice.

    Args:
      q_expert: [B] Q(s,a) on expert transitions.
      q_next: [B] Q(s', a') with a' ~ pi(.|s') (pi~ for ONAIL).
      q_init: [B0] Q(s0, a0) with a0 ~ pi(.|s0).
      gamma: discount.
      not_terminated: [B] optional 0/1 mask; a terminated transition has no continuation value, so its
        nu = Q(s,a). Truncated transitions keep their bootstrap.
      expert_weights, init_weights: optional weights for exact expectations.
    Returns: scalar J.
    """
    chex.assert_rank([q_expert, q_next, q_init], 1)
    chex.assert_equal_shape([q_expert, q_next])
    if not_terminated is not None:
        chex.assert_equal_shape([q_next, not_terminated])
        q_next = q_next * not_terminated
    nu = q_expert - gamma * q_next
    return -_log_mean_exp(nu, expert_weights) + (1.0 - gamma) * _mean(q_init, init_weights)


def dv_critic_loss(
    q_expert: Array,
    q_next: Array,
    q_init: Array,
    gamma: float,
    not_terminated: Array | None = None,
    gradient_penalty: Array | float = 0.0,
    gradient_penalty_weight: float = 0.0,
    expert_weights: Array | None = None,
    init_weights: Array | None = None,
) -> Array:
    """Critic loss -J(Q, pi~) + w * GP of the DV objective (Eq. nail_critic; `dv_objective` for args).

    At the optimum nu = Q - gamma P^pi~ Q = log p^pi~/q + const (Eq. optimalNuDV), so the learned Q
    approximates -Q_{r_adv}^{pi~}: a cost. `gradient_penalty` is a value from `gradient_penalty`.
    """
    j = dv_objective(q_expert, q_next, q_init, gamma, not_terminated, expert_weights, init_weights)
    return -j + gradient_penalty_weight * gradient_penalty


def valuedice_policy_loss(
    q_expert: Array,
    q_next: Array,
    q_init: Array,
    gamma: float,
    not_terminated: Array | None = None,
) -> Array:
    """ValueDice's policy loss: the policy minimises the DV saddle objective J itself (Eq. VD_obj).

    Gradients reach the policy through the reparameterised a' ~ pi(.|s') in `q_next` and a0 ~ pi(.|s0)
    in `q_init`. Shapes as in `dv_objective`. Returns a scalar.
    """
    return dv_objective(q_expert, q_next, q_init, gamma, not_terminated)


# ---------------------------------------------------------------------------------------------------
# ONAIL actor (I-projection) and behavioural cloning
# ---------------------------------------------------------------------------------------------------


def sampled_kl(log_pi: Array, log_pi_tilde: Array) -> Array:
    """Single-sample estimate log pi(a|s) - log pi~(a|s) of KL(pi || pi~) at a ~ pi. [B] -> [B]."""
    chex.assert_equal_shape([log_pi, log_pi_tilde])
    return log_pi - log_pi_tilde


def onail_actor_loss(q_pi: Array, kl: Array, weights: Array | None = None) -> Array:
    """ONAIL's I-projection actor loss (Eq. nail_actor_loss), with the learned critic Q ~ -Q_adv:

        L(pi) = -E_{s~z} E_{a~pi}[Q_adv + log pi~ - log pi] = E_{s~z}[ E_{a~pi} Q(s,a) + KL(pi(.|s) || pi~(.|s)) ].

    Args:
      q_pi: [B] learned critic Q(s, a) at reparameterised a ~ pi(.|s) (the critic is held fixed).
      kl: [B] KL(pi || pi~) at s: `distributions.kl_divergence` (analytic) or `sampled_kl`.
    Returns: scalar loss.
    """
    chex.assert_rank(q_pi, 1)
    chex.assert_equal_shape([q_pi, kl])
    return _mean(q_pi + kl, weights)


def bc_nll_loss(log_prob: Array, weights: Array | None = None) -> Array:
    """Behavioural cloning: -E_{(s,a)~q}[log pi(a|s)]   (Sec. "Offline NAIL", J_bc). [B] -> scalar."""
    chex.assert_rank(log_prob, 1)
    return -_mean(log_prob, weights)


# ---------------------------------------------------------------------------------------------------
# Discriminators: AIRL logits, BCE, KLIEP / f-GAN reverse KL
# ---------------------------------------------------------------------------------------------------


def airl_logits(nu_bar: Array, log_pi: Array) -> Array:
    """AIRL discriminator logits nu(s,a) = nu_bar_theta(s,a) - log pi(a|s)   (Eq. airl_disc). [B] -> [B]."""
    chex.assert_equal_shape([nu_bar, log_pi])
    return nu_bar - log_pi


def airl_disentangled_reward(
    f_s: Array, h_s: Array, h_next: Array, terminated: Array, gamma: float
) -> Array:
    """Disentangled nu_bar(s, s') = f(s) + gamma (1 - terminated) h(s') - h(s)   (Fu et al., Sec. AirlAsNail).

    f is the state-only reward, h a potential-based shaping term, which leaves optimal policies unchanged.
    Args: f_s, h_s, h_next, terminated, each [B]. Returns [B].
    """
    chex.assert_equal_shape([f_s, h_s, h_next, terminated])
    return f_s + gamma * (1.0 - terminated.astype(f_s.dtype)) * h_next - h_s


def bce_discriminator_loss(
    logits_expert: Array,
    logits_agent: Array,
    expert_weights: Array | None = None,
    agent_weights: Array | None = None,
) -> Array:
    """Binary cross-entropy with equal class weights, expert = class 1 (Eq. GAN, Eq. dre_classification):

        L = -E_q[log sigmoid(l)] - E_p[log(1 - sigmoid(l))].

    At the optimum the logits l = log q/p (Eq. dre_classification). Args [B_e], [B_a]. Returns scalar.
    """
    chex.assert_rank([logits_expert, logits_agent], 1)
    return _mean(jax.nn.softplus(-logits_expert), expert_weights) + _mean(
        jax.nn.softplus(logits_agent), agent_weights
    )


def kliep_loss(
    nu_agent: Array,
    nu_expert: Array,
    agent_weights: Array | None = None,
    expert_weights: Array | None = None,
) -> Array:
    """Negated f-GAN reverse-KL discriminator objective, i.e. generalised KLIEP (Eq. fgan_rkl_objective):

        L(nu) = -(E_p[nu] - E_q[exp nu] + 1).

    At the optimum nu = log p/q (a cost); -L is then a lower bound on KL(p || q), tight at the optimum.
    Args [B_a], [B_e]. Returns scalar.
    """
    chex.assert_rank([nu_agent, nu_expert], 1)
    return -(_mean(nu_agent, agent_weights) - _mean(jnp.exp(nu_expert), expert_weights) + 1.0)


# ---------------------------------------------------------------------------------------------------
# Rewards for the policy step
# ---------------------------------------------------------------------------------------------------


def gail_reward(logits: Array) -> Array:
    """GAIL's usual reward -log(1 - D(s,a)) = softplus(l), with D = sigmoid(l) the expert probability
    of a BCE discriminator (Eq. GAN). [B] -> [B]."""
    return jax.nn.softplus(logits)


def airl_reward(nu_bar: Array, log_pi: Array) -> Array:
    """Per-sample AIRL reward nu_bar - log pi (Eq. airl_maxent): the entropy-regularised objective
    E_{p^pi}[nu_bar - log pi] written as a reward. By Corollary AIRLisNAIL, nu_bar ~ r_lb. [B] -> [B]."""
    chex.assert_equal_shape([nu_bar, log_pi])
    return nu_bar - log_pi


def fgan_rkl_reward(nu: Array) -> Array:
    """Adversarial reverse-KL reward f*(D) = -1 - nu for D = -exp(nu) (Eq. adversarial_reward), where
    nu ~ log p/q was learned with `kliep_loss`; it equals -1 + log q/p at the optimum. [B] -> [B]."""
    return -1.0 - nu


# ---------------------------------------------------------------------------------------------------
# Regularisers
# ---------------------------------------------------------------------------------------------------


def gradient_penalty(
    fn: Callable[[Array], Array],
    real: Array,
    fake: Array,
    key: Array,
    target: float = 1.0,
) -> Array:
    """WGAN-GP-style penalty E_x^[(||grad_x fn(x^)|| - target)^2] on random interpolates
    x^ = e * real + (1 - e) * fake, e ~ U[0,1] per sample (Gulrajani et al. 2017; used by ValueDice).

    Args:
      fn: maps one input [D] to a scalar (a critic or discriminator with parameters closed over).
      real, fake: [B, D] inputs, e.g. concatenated (s, a) of expert and policy samples.
    Returns: scalar penalty (unweighted).
    """
    chex.assert_rank([real, fake], 2)
    chex.assert_equal_shape([real, fake])
    eps = jax.random.uniform(key, (real.shape[0], 1), real.dtype)
    x_hat = eps * real + (1.0 - eps) * fake
    grads = jax.vmap(jax.grad(fn))(x_hat)
    norms = jnp.sqrt(jnp.sum(grads**2, axis=-1) + 1e-12)
    return jnp.mean((norms - target) ** 2)


def logit_penalty(logits_expert: Array, logits_agent: Array) -> Array:
    """Drift penalty (E_q[l^2] + E_p[l^2]) / 2 on a discriminator's logits (Karras et al. 2018's
    epsilon E[D(x)^2], there on the real samples).

    Where expert and agent samples separate, BCE's gradient on a sample of logit l decays as exp(-|l|), so nothing
    holds the logits' scale, and with it the scale of a reward read from them (AIRL's nu_bar, SAC's inverse
    temperature at alpha = 1), once the classifier is confident. With weight lam the penalty bounds |l| near the
    root of exp(-|l|) = lam |l| (about 9 at lam = 1e-5) and changes logits that are far below it by little.
    Args [B_e], [B_a]. Returns scalar (unweighted).
    """
    chex.assert_rank([logits_expert, logits_agent], 1)
    return 0.5 * (jnp.mean(jnp.square(logits_expert)) + jnp.mean(jnp.square(logits_agent)))


def orthogonal_regularizer(params, weight_filter: Callable[[tuple, Array], bool] | None = None) -> Array:
    """ValueDice's orthogonal regulariser sum_W ||W^T W (1 - I)||^2 over the 2-D kernels of `params`
    (Brock et al. 2017, as used by Kostrikov et al. 2020). Returns a scalar."""

    def one(path, w):
        if w.ndim != 2 or (weight_filter is not None and not weight_filter(path, w)):
            return jnp.zeros((), jnp.float32)
        gram = w.T @ w
        off = gram * (1.0 - jnp.eye(gram.shape[0], dtype=gram.dtype))
        return jnp.sum(off**2)

    leaves = jax.tree_util.tree_leaves_with_path(params)
    return sum((one(p, w) for p, w in leaves), jnp.zeros((), jnp.float32))
