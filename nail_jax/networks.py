"""Flax networks: MLP, tanh-Gaussian policy, Q critic, discriminators.

Defaults follow the paper and O-NAIL's code: two hidden layers of 256 leaky-ReLU units, and a policy
whose log-std is squashed into [-5, 0] by log_std = -5 + 2.5 (tanh(x) + 1).
"""
from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from nail_jax import distributions, losses

Array = jax.Array
DEFAULT_HIDDEN = (256, 256)


class MLP(nn.Module):
    """Fully connected network: x [..., D] -> [..., out_dim]."""

    hidden: Sequence[int] = DEFAULT_HIDDEN
    out_dim: int = 1
    activation: Callable[[Array], Array] = nn.leaky_relu
    dtype: jnp.dtype | None = None  # computation dtype; parameters stay float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for width in self.hidden:
            x = self.activation(nn.Dense(width, dtype=self.dtype)(x))
        return nn.Dense(self.out_dim, dtype=self.dtype)(x).astype(jnp.float32)


class TanhGaussianPolicy(nn.Module):
    """pi(a|s) = tanh_# N(mean(s), diag(std(s))^2): obs [..., S] -> (mean [..., A], log_std [..., A]).

    Use the pure functions of `nail_jax.distributions` (`sample`, `log_prob`, `mode`, `kl_divergence`)
    on the returned pair; `sample`, `log_prob`, `mode` and `kl` below are the same, bound to a module.
    """

    act_dim: int
    hidden: Sequence[int] = DEFAULT_HIDDEN
    log_std_min: float = -5.0
    log_std_max: float = 0.0
    dtype: jnp.dtype | None = None

    @nn.compact
    def __call__(self, obs: Array) -> tuple[Array, Array]:
        out = MLP(self.hidden, 2 * self.act_dim, dtype=self.dtype)(obs)
        mean, raw = jnp.split(out, 2, axis=-1)
        half_range = 0.5 * (self.log_std_max - self.log_std_min)
        log_std = self.log_std_min + half_range * (jnp.tanh(raw) + 1.0)
        return mean, log_std

    def sample(self, obs: Array, key: Array) -> tuple[Array, Array, Array]:
        """(action, pre_tanh, log_prob) of a reparameterised sample at obs."""
        return distributions.sample(key, *self(obs))

    def log_prob(self, obs: Array, action: Array) -> Array:
        """log pi(action|obs) with clipping before atanh. [..., A] -> [...]."""
        return distributions.log_prob(action, *self(obs))

    def mode(self, obs: Array) -> Array:
        """Deterministic action tanh(mean(obs))."""
        return distributions.mode(self(obs)[0])


def policy_kl(policy: TanhGaussianPolicy, params_p, params_q, obs: Array) -> Array:
    """Analytic KL(pi_p(.|s) || pi_q(.|s)) of two parameter sets of one policy network at states obs [..., S]."""
    return distributions.kl_divergence(*policy.apply(params_p, obs), *policy.apply(params_q, obs))


def rl_policy(config, act_dim: int) -> TanhGaussianPolicy:
    """The tanh-Gaussian policy that the RL trainers (SAC, PPO) train and experts are saved as, from any
    config with `hidden` and `log_std_max`; `nail_jax.io.load_policy` rebuilds the same network."""
    return TanhGaussianPolicy(act_dim, tuple(config.hidden), log_std_max=config.log_std_max)


class QCritic(nn.Module):
    """Q(s, a): (obs [..., S], action [..., A]) -> [...]."""

    hidden: Sequence[int] = DEFAULT_HIDDEN
    dtype: jnp.dtype | None = None

    @nn.compact
    def __call__(self, obs: Array, action: Array) -> Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden, 1, dtype=self.dtype)(x)[..., 0]


class Discriminator(nn.Module):
    """Scalar logits / reward nu(o) of a discriminator input o [..., D] -> [...]."""

    hidden: Sequence[int] = DEFAULT_HIDDEN
    dtype: jnp.dtype | None = None

    @nn.compact
    def __call__(self, o: Array) -> Array:
        return MLP(self.hidden, 1, dtype=self.dtype)(o)[..., 0]


class DisentangledReward(nn.Module):
    """AIRL's shaped reward nu_bar(s, s') = f(s) + gamma (1 - terminated) h(s') - h(s) (Fu et al. 2018).

    Returns (nu_bar [...], f(s) [...]); f is the state-only reward meant to transfer.
    """

    gamma: float = 0.99
    hidden: Sequence[int] = DEFAULT_HIDDEN

    @nn.compact
    def __call__(self, obs: Array, next_obs: Array, terminated: Array) -> tuple[Array, Array]:
        f = Discriminator(self.hidden, name="reward")(obs)
        shaping = Discriminator(self.hidden, name="shaping")
        return losses.airl_disentangled_reward(f, shaping(obs), shaping(next_obs), terminated, self.gamma), f
