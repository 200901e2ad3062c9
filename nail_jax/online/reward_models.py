"""The learned rewards of the online methods: NAIL (Algorithm 1), AIRL (NAIL's instance, Corollary
AIRLisNAIL) and the adversarial GAIL / f-GAN reverse-KL baselines, as one interface.

Each model has a density-ratio estimator (discriminator) trained on expert against agent observations
o = phi(s, a, s'), and a reward that the policy step maximises; the policy step is soft actor-critic, which
adds -alpha log pi itself (or -alpha (log pi - log pi~) when the model has a prior):

  nail / bce    D(o) ~ log q/p~ (Eq. dre_classification)        r = D(o), prior pi~          alpha = 1
  nail / kliep  nu(o) ~ log p~/q (Eq. fgan_rkl_objective)       r = -nu(o), prior pi~        alpha = 1
  nail / bce-prior  D(o) = nu(o) - w f(log pi~(a|s)), w learned   r = nu(o), prior log pi~ - w f   alpha = 1
  airl          logits nu_bar(o) - log pi~(a|s) (Eq. airl_disc)  r = nu_bar(o) (~ r_lb)       alpha = 1
                (optionally nu_bar(o) - max(log pi~, floor))
  gail / bce    D(o), JS-GAN (Eq. GAN)                           r = -log(1 - sigmoid D)     alpha tuned
  gail / kliep  nu(o), f-GAN reverse KL                          r = -1 - nu(o)              alpha tuned

NAIL's objective E_{p^pi}[r_lb - log pi] with r_lb = r_adv + log pi~ (Eq. lb_objective) is optimised as
E_{p^pi}[r_adv - (log pi - log pi~)]: by Lemma Q_relations the two soft Q-functions differ by exactly
log pi~(a|s), so the policies and their improvement are identical, but log pi~ is then evaluated only at
actions of the current policy instead of at old replay actions, where a narrow pi~ gives rewards of -100s.
`lower_bound_reward` gives r_lb itself for reporting. The bce-prior estimator gives NAIL's classifier the feature
f = log pi~(a|s) (optionally floored) with a learned weight w (from 0: plain BCE, or from 1: AIRL's), since
D ~ log q - log rho~ - log pi~ carries that term exactly, which an MLP of o may fail to represent once pi~ narrows;
unfloored, w = 1 is AIRL's discriminator (Corollary AIRLisNAIL); `project` may hold w at or above a bound, since
near pi~ the policy step is entropy-regularised at temperature w (OnlineConfig.prior_weight_min). Its w f part of D
moves into the prior by the same lemma, which holds for any function of (s, a): r = D + w f = nu(o) at replay actions
and log pi~ - w f at the current policy's. pi~ is the frozen snapshot of the policy that produced the agent samples.
AIRL's `disentangled` option uses nu_bar(s, s') = f(s) + gamma h(s') - h(s), whose f(s) is the reward meant to
transfer.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from nail_jax import distributions, losses, networks
from nail_jax.errors import ConfigError, describe
from nail_jax.online.observations import Observation
from nail_jax.rl import absorbing as absorbing_lib

Array = jax.Array

ESTIMATORS = {"nail": ("bce", "kliep", "bce-prior"), "airl": ("bce",), "gail": ("bce", "kliep")}


class Samples(NamedTuple):
    """A batch of transitions with raw (unnormalised) states: obs [B, S], action [B, A], next_obs [B, S],
    terminated [B]."""

    obs: Array
    action: Array
    next_obs: Array
    terminated: Array


class RewardModel(NamedTuple):
    """A density-ratio estimator / discriminator and the rewards it defines, as pure functions.

    `loss` is the estimator's objective (BCE Eq. dre_classification, KLIEP, or AIRL's Eq. airl_disc);
    `reward` is what the policy maximises (NAIL / AIRL: r_lb = log phi~ + log pi~; GAIL: Eq. adv_reward);
    `transfer_reward` is the frozen reward for reward transfer; `entropy_alpha` SAC's fixed temperature
    (1 for the entropy-regularised objectives) or None (tuned); `log_prior` log pi~(a|s), or None.
    """
    name: str
    init: Callable[[Array], Any]  # key -> discriminator params
    loss: Callable[..., tuple[Array, dict]]  # (params, expert, agent, pi_tilde_params, key) -> (loss, metrics)
    reward: Callable[[Any, Samples, Any], Array]  # (params, samples, pi_tilde_params) -> r [B], the policy's reward
    transfer_reward: Callable[[Any, Samples, Any], Array]  # the frozen reward a fresh policy is trained on
    entropy_alpha: float | None  # SAC's fixed alpha (1: the entropy-regularised objective) or None (tuned)
    log_prior: Callable[[Any, Array, Array], Array] | None  # (pi_tilde_params, obs, action) -> log pi~, or None
    lower_bound_reward: Callable[[Any, Samples, Any], Array]  # r_lb (NAIL, AIRL) or the adversarial reward
    # params -> the learned weight w on the feature -log pi~ in the logits (NAIL's bce-prior estimator), or None
    logit_prior_weight: Callable[[Any], Array] | None = None
    # (params, pi_tilde_params, obs, pre_tanh) -> the log-prior that SAC weighs against log pi at the current policy's
    # samples a = tanh(pre_tanh), from their pre-tanh values (exact where tanh rounds to ±1): log pi~ (bce-prior:
    # log pi~ - w f); None where log_prior is None
    policy_prior: Callable[[Any, Any, Array, Array], Array] | None = None
    # params -> params projected onto the estimator's constraint set, applied after each of its optimiser's steps
    # (bce-prior with a lower bound on w: w = max(w, w_min)); None where the parameters are unconstrained
    project: Callable[[Any], Any] | None = None


def check(algorithm: str, estimator: str, disentangled: bool) -> None:
    """Raise a ConfigError unless `estimator` is offered for `algorithm` and `disentangled` is used only
    with AIRL.
    """
    if algorithm not in ESTIMATORS:
        raise ConfigError(describe("algorithm", f"one of {sorted(ESTIMATORS)}", repr(algorithm), "pass 'nail'"))
    if estimator not in ESTIMATORS[algorithm]:
        raise ConfigError(describe("estimator", f"one of {ESTIMATORS[algorithm]} for {algorithm}", repr(estimator),
                                   f"pass estimator='{ESTIMATORS[algorithm][0]}'"))
    if disentangled and algorithm != "airl":
        raise ConfigError(describe("disentangled", "False unless algorithm='airl'", disentangled,
                                   "drop the disentangled option or use algorithm='airl'"))


def make_reward_model(algorithm: str, estimator: str, observation: Observation, policy: networks.TanhGaussianPolicy,
                      obs_mean: Array, obs_std: Array, obs_dim: int, act_dim: int, hidden=(256, 256),
                      gamma: float = 0.99, disentangled: bool = False,
                      gradient_penalty_weight: float = 0.0, absorbing: bool = False,
                      prior_feature_floor: float | None = None, prior_weight_init: float = 0.0,
                      prior_weight_min: float | None = None, logit_penalty_weight: float = 0.0) -> RewardModel:
    """The reward model of `algorithm` (see the module table). The discriminator sees states standardised
    with the expert statistics (obs_mean, obs_std [S]); pi~ sees raw states, as the policy does. With
    `absorbing`, states carry DAC's indicator (nail_jax.rl.absorbing) and log pi~ is 0 at the absorbing
    state, whose one action is chosen with probability 1 (in AIRL's logits and NAIL's r_lb alike). The bce-prior
    estimator's feature, and AIRL's log pi~ in its logits, is log pi~ floored at `prior_feature_floor` nats (None: not
    floored; see OnlineConfig); the estimator's weight w starts at
    `prior_weight_init` (0: plain BCE; 1: AIRL's logits nu - log pi~) and is kept at or above `prior_weight_min`
    (None: unbounded) by `project`. `logit_penalty_weight` adds `losses.logit_penalty` of the logits the estimator's
    objective sees (AIRL's nu_bar - log pi~, KLIEP's nu) to its loss."""
    check(algorithm, estimator, disentangled)
    norm = lambda s: (s - obs_mean) / obs_std

    def log_prior_pre_tanh(pi_tilde_params, obs: Array, u: Array) -> Array:  # log pi~(tanh u | s)
        lp = distributions.log_prob_from_pre_tanh(u, *policy.apply(pi_tilde_params, obs))
        return absorbing_lib.single_action(obs, lp) if absorbing else lp

    def log_prior(pi_tilde_params, obs: Array, action: Array) -> Array:  # of stored actions: u recovered by atanh
        return log_prior_pre_tanh(pi_tilde_params, obs, distributions.pre_tanh(action))

    def log_pi_tilde(pi_tilde_params, b: Samples) -> Array:
        return log_prior(pi_tilde_params, b.obs, b.action)

    if disentangled:
        net = networks.DisentangledReward(gamma, tuple(hidden))
        S = obs_dim

        def init(key):
            z = jnp.zeros((1, obs_dim))
            return net.init(key, z, z, jnp.zeros(1, bool))

        def nu(params, b: Samples) -> Array:
            return net.apply(params, norm(b.obs), norm(b.next_obs), b.terminated)[0]

        def gp_input(b: Samples) -> Array:
            return jnp.concatenate([norm(b.obs), norm(b.next_obs)], -1)

        def nu_single(params, x):  # one gp_input row -> nu_bar, not terminated
            return net.apply(params, x[None, :S], x[None, S:], jnp.zeros(1, bool))[0][0]

        def state_reward(params, b: Samples) -> Array:
            return net.apply(params, norm(b.obs), norm(b.next_obs), b.terminated)[1]
    else:
        net = networks.Discriminator(tuple(hidden))
        o_dim = observation.fn(jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)), jnp.zeros((1, obs_dim))).shape[-1]

        def init(key):
            return net.init(key, jnp.zeros((1, o_dim)))

        def gp_input(b: Samples) -> Array:
            return observation.fn(norm(b.obs), b.action, norm(b.next_obs))

        def nu(params, b: Samples) -> Array:
            return net.apply(params, gp_input(b))

        def nu_single(params, x):
            return net.apply(params, x[None])[0]

        state_reward = nu

    prior_feature = estimator == "bce-prior"
    feature = (lambda lp: lp) if prior_feature_floor is None else (lambda lp: jnp.maximum(lp, prior_feature_floor))
    if prior_feature:  # params {"nu": the classifier's, "w": its weight on -log pi~}
        base_init, base_nu, base_nu_single = init, nu, nu_single
        init = lambda key: {"nu": base_init(key), "w": jnp.asarray(prior_weight_init, jnp.float32)}
        nu = lambda params, b: base_nu(params["nu"], b)
        nu_single = lambda params, x: base_nu_single(params["nu"], x)

    def penalty(params, expert: Samples, agent: Samples, key):
        if gradient_penalty_weight <= 0.0:
            return 0.0
        return gradient_penalty_weight * losses.gradient_penalty(lambda x: nu_single(params, x), gp_input(expert),
                                                                  gp_input(agent), key)

    airl = algorithm == "airl"
    kliep = estimator == "kliep"

    def loss(params, expert: Samples, agent: Samples, pi_tilde_params, key):
        le, la = nu(params, expert), nu(params, agent)
        if airl or prior_feature:  # logits nu_bar - log pi~, Eq. airl_disc (bce-prior: nu - w log pi~)
            w = params["w"] if prior_feature else 1.0
            le = losses.airl_logits(le, w * feature(log_pi_tilde(pi_tilde_params, expert)))
            la = losses.airl_logits(la, w * feature(log_pi_tilde(pi_tilde_params, agent)))
        if kliep:
            obj = losses.kliep_loss(la, le)
            acc = 0.5 * (jnp.mean(le < 0) + jnp.mean(la > 0))  # nu ~ log p/q: expert below 0, agent above
        else:
            obj = losses.bce_discriminator_loss(le, la)
            acc = 0.5 * (jnp.mean(le > 0) + jnp.mean(la < 0))
        total = obj + penalty(params, expert, agent, key)
        if logit_penalty_weight > 0.0:
            total = total + logit_penalty_weight * losses.logit_penalty(le, la)
        return total, {"objective": obj, "accuracy": acc}

    if prior_feature:
        def reward(params, b: Samples, pi_tilde_params):  # D + w feature; log pi~ - w feature enters as the prior
            return nu(params, b)

        def r_lb(params, b: Samples, pi_tilde_params):  # D + log pi~ = nu - w feature + log pi~
            lp = log_pi_tilde(pi_tilde_params, b)
            return losses.lower_bound_reward(losses.airl_logits(nu(params, b), params["w"] * feature(lp)), lp)

        def policy_prior(params, pi_tilde_params, obs: Array, u: Array) -> Array:  # D's w f part moved here
            lp = log_prior_pre_tanh(pi_tilde_params, obs, u)
            return lp - params["w"] * feature(lp)

        project = None if prior_weight_min is None else (
            lambda params: {**params, "w": jnp.maximum(params["w"], prior_weight_min)})
        return RewardModel("nail", init, loss, reward, reward, 1.0, log_prior, r_lb, lambda params: params["w"],
                           policy_prior, project)
    if algorithm == "nail":
        sign = -1.0 if kliep else 1.0  # KLIEP's nu estimates log p/q: the log-ratio log q/p is -nu

        def reward(params, b: Samples, pi_tilde_params):  # r_adv; the log pi~ of r_lb enters as the prior
            return sign * nu(params, b)

        def r_lb(params, b: Samples, pi_tilde_params):
            return losses.lower_bound_reward(sign * nu(params, b), log_pi_tilde(pi_tilde_params, b))

        def policy_prior(params, pi_tilde_params, obs: Array, u: Array) -> Array:
            return log_prior_pre_tanh(pi_tilde_params, obs, u)

        return RewardModel("nail", init, loss, reward, reward, 1.0, log_prior, r_lb, policy_prior=policy_prior)
    if airl:
        def reward(params, b: Samples, pi_tilde_params):  # nu_bar ~ r_lb; SAC adds the -log pi
            return nu(params, b)

        def transfer(params, b: Samples, pi_tilde_params):
            return state_reward(params, b)

        return RewardModel("airl", init, loss, reward, transfer, 1.0, None, reward)

    def reward(params, b: Samples, pi_tilde_params):
        v = nu(params, b)
        return losses.fgan_rkl_reward(v) if kliep else losses.gail_reward(v)

    return RewardModel("gail", init, loss, reward, reward, None, None, reward)
