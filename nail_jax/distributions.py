"""Tanh-squashed diagonal Gaussian policies as pure functions of (mean, log_std).

The policy of the paper's experiments (Sec. "Experiments", after Haarnoja et al. 2018): a Gaussian with a
state-dependent diagonal covariance whose samples u are squashed by a = tanh(u) to respect the action
bounds [-1, 1]. Every function takes the Gaussian's parameters `mean`, `log_std` of shape [..., A] and
works on any leading batch shape.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Array = jax.Array

# Expert actions may sit exactly on the bound; atanh(±1) is infinite, so they are clipped first.
ACTION_CLIP_EPS = 1e-6
_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(u: Array, mean: Array, log_std: Array) -> Array:
    """log N(u; mean, diag(exp(log_std))^2), summed over the last axis. Shapes [..., A] -> [...]."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def log_tanh_jacobian(u: Array) -> Array:
    """sum_i log(1 - tanh(u_i)^2), stably: log(1 - tanh^2 u) = 2 (log 2 - u - softplus(-2u)).

    The naive form loses all precision once |u| > ~9 in float32, exactly where squashed samples near the
    action bounds live. Shape [..., A] -> [...].
    """
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def log_prob_from_pre_tanh(u: Array, mean: Array, log_std: Array) -> Array:
    """log pi(a|s) for a = tanh(u), evaluated on the pre-tanh value u (change of variables). [..., A] -> [...]."""
    return gaussian_log_prob(u, mean, log_std) - log_tanh_jacobian(u)


def sample(key: Array, mean: Array, log_std: Array) -> tuple[Array, Array, Array]:
    """Reparameterised sample a = tanh(mean + std * eps).

    Returns (action [..., A], pre_tanh [..., A], log_prob [...]), the log-prob computed on the pre-tanh
    value so that it stays finite even when tanh rounds to ±1.
    """
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + jnp.exp(log_std) * eps
    return jnp.tanh(u), u, log_prob_from_pre_tanh(u, mean, log_std)


def pre_tanh(action: Array, eps: float = ACTION_CLIP_EPS) -> Array:
    """The pre-tanh value atanh(a) of given actions in [-1, 1], clipped to ±(1 - eps) first. [..., A] -> [..., A]."""
    return jnp.arctanh(jnp.clip(action, -1.0 + eps, 1.0 - eps))


def log_prob(action: Array, mean: Array, log_std: Array, eps: float = ACTION_CLIP_EPS) -> Array:
    """log pi(a|s) of given actions in [-1, 1] (e.g. expert data), clipped to ±(1 - eps) before atanh.

    Shapes [..., A] -> [...].
    """
    return log_prob_from_pre_tanh(pre_tanh(action, eps), mean, log_std)


def mode(mean: Array) -> Array:
    """The deterministic action tanh(mean) used for deterministic evaluation. [..., A]."""
    return jnp.tanh(mean)


def kl_divergence(mean_p: Array, log_std_p: Array, mean_q: Array, log_std_q: Array) -> Array:
    """Analytic KL(pi_p(.|s) || pi_q(.|s)) of two tanh-Gaussians at the same state.

    tanh is a bijection applied to both, so the KL equals the KL of the pre-tanh diagonal Gaussians:
    sum_i [log s_q/s_p + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2]. Shapes [..., A] -> [...].
    """
    var_ratio = jnp.exp(2.0 * (log_std_p - log_std_q))
    mahalanobis = ((mean_p - mean_q) * jnp.exp(-log_std_q)) ** 2
    return jnp.sum(log_std_q - log_std_p + 0.5 * (var_ratio + mahalanobis) - 0.5, axis=-1)


def entropy_estimate(log_prob_of_sample: Array) -> Array:
    """Single-sample entropy estimate -log pi(a|s) of a tanh-Gaussian (no closed form exists). [...]."""
    return -log_prob_of_sample
