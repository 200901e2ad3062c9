"""Absorbing states for early termination (DAC: Kostrikov et al. 2019, "Discriminator-Actor-Critic").

A learned reward is defined on (s, a) only; with `terminated` masking the bootstrap, whatever follows an
episode's end is worth exactly 0, which rewards falling wherever the learned reward is negative (log q/p~,
AIRL's nu_bar, NAIL's r_lb) and punishes it wherever it is positive. DAC makes the end explicit instead:
every observation gains a trailing indicator (0 for real states), a terminal transition leads to the
absorbing state s_a = (0, ..., 0, 1) and bootstraps from it, and s_a loops onto itself under the zero
action. The discriminator sees the expert's and the agent's absorbing transitions, so the reward of being
absorbed, r(s_a, 0), is learned like any other, and Q(s_a, 0) = r(s_a, 0) / (1 - gamma) follows from it.
s_a's only action is the zero action: the critic bootstraps from Q(s_a, 0), log pi and log pi~ count 0 there,
and the policy is not trained at s_a (`single_action`, `real_mean`; DAC's code masks its target action and
its actor loss the same way).

DAC stores one self-loop (s_a, 0, s_a) per terminal transition. Every self-loop is the same row, so rather
than storing them, `mix_self_loops` puts them into a minibatch at the rate they would be drawn from a
buffer holding one per absorbing transition: n_a / (n + n_a) of the rows, n_a of the n stored rows leading
into s_a.
"""
from __future__ import annotations

from typing import NamedTuple, TypeVar

import jax
import jax.numpy as jnp

Array = jax.Array
Rows = TypeVar("Rows", bound=NamedTuple)  # Transition or Samples: fields obs, action, next_obs, ...


def with_flag(obs: Array) -> Array:
    """[..., S] -> [..., S + 1]: a real state's observation with its absorbing indicator 0 appended."""
    return jnp.concatenate([obs, jnp.zeros(obs.shape[:-1] + (1,), obs.dtype)], axis=-1)


def absorbing_state(dim: int, dtype=jnp.float32) -> Array:
    """s_a [dim] = (0, ..., 0, 1), of an observation space that already has the indicator (dim = S + 1)."""
    return jnp.zeros(dim, dtype).at[-1].set(1)


def is_absorbing(obs: Array) -> Array:
    """[..., S + 1] -> [...] bool: whether each observation is s_a (its indicator is set)."""
    return obs[..., -1] > 0.5


def into_absorbing(rows: Rows) -> Rows:
    """Rows (next_obs [B, S + 1], terminated [B], ...) with each terminal s' replaced by s_a and nothing
    terminated any more: the end becomes a transition into s_a, from which the critic bootstraps."""
    s_a = absorbing_state(rows.next_obs.shape[-1], rows.next_obs.dtype)
    return rows._replace(next_obs=jnp.where(rows.terminated[:, None], s_a, rows.next_obs),
                         terminated=jnp.zeros_like(rows.terminated))


def mix_self_loops(rows: Rows, key: Array, num_absorbing: Array, num_rows: Array) -> Rows:
    """Replace each row of a minibatch drawn uniformly from `num_rows` stored rows, `num_absorbing` of which
    lead into s_a, by the self-loop (s_a, 0, s_a) with probability num_absorbing / (num_rows +
    num_absorbing): a uniform draw from those rows plus one stored self-loop per absorbing transition.
    Fields other than obs, action and next_obs (reward, terminated, truncated) become 0 in a self-loop.
    """
    n = rows.obs.shape[0]
    p = num_absorbing / jnp.maximum(num_rows + num_absorbing, 1)
    loop = jax.random.uniform(key, (n,)) < p
    s_a = absorbing_state(rows.obs.shape[-1], rows.obs.dtype)

    def put(name, x):
        fill = s_a if name in ("obs", "next_obs") else jnp.zeros(x.shape[1:], x.dtype)
        return jnp.where(loop.reshape((n,) + (1,) * (x.ndim - 1)), fill, x)

    return type(rows)(*(put(name, getattr(rows, name)) for name in rows._fields))


def single_action(obs: Array, x: Array) -> Array:
    """x [B, ...] with its rows at s_a (where obs [B, S + 1] is absorbing) set to 0. s_a offers one action, the
    zero action (DAC), so there an action is 0 and its log-probability under any policy (log pi, log pi~) is 0:
    nothing is chosen at s_a and nothing is charged for a choice. Without this the tanh-Gaussian's density at
    0 would enter the rewards and soft Q targets at s_a and could grow without bound as the policy narrows."""
    hit = is_absorbing(obs)
    return jnp.where(hit.reshape(hit.shape + (1,) * (x.ndim - hit.ndim)), jnp.zeros_like(x), x)


def real_mean(obs: Array, x: Array) -> Array:
    """The mean of x [B] over the rows whose obs [B, S + 1] is a real state, not s_a (0 if there are none):
    the policy acts, and is trained and its entropy measured, only where it has a choice (DAC)."""
    w = 1.0 - is_absorbing(obs).astype(x.dtype)
    return jnp.sum(w * x) / jnp.maximum(jnp.sum(w), 1.0)


def count_absorbing(next_obs: Array, valid: Array | None = None) -> Array:
    """How many rows of next_obs [N, S + 1] are s_a (among those where `valid` [N] is set); int32 []."""
    hits = is_absorbing(next_obs)
    return jnp.sum(hits if valid is None else hits & valid, dtype=jnp.int32)


class WithAbsorbingIndicator:
    """`env` whose observations carry DAC's absorbing indicator: obs [S + 1] = (obs, 0). The dynamics,
    rewards and termination are `env`'s own; the learner turns terminal transitions into transitions into
    s_a (`into_absorbing`), which no real observation equals."""

    def __init__(self, env):
        self.env = env
        self.observation_size = env.observation_size + 1

    def __getattr__(self, name):  # action_size, ...: those of `env`
        return getattr(self.env, name)

    def reset(self, key: Array):
        """The wrapped env's reset, its observation flagged as real."""
        state = self.env.reset(key)
        return state.replace(obs=with_flag(state.obs))

    def step(self, state, action: Array):
        """The wrapped env's step (from its own observation, without the flag), the result flagged."""
        nxt = self.env.step(state.replace(obs=state.obs[..., :-1]), action)
        return nxt.replace(obs=with_flag(nxt.obs))


class OnRealStates:
    """A network trained on (obs, indicator), e.g. a policy saved by a run with absorbing states, applied to
    real states' (standardised) observations [..., S]: `apply` appends their indicator's value, 0 (its
    standardised value too, as the indicator is standardised by mean 0 and std 1)."""

    def __init__(self, network):
        self.network = network

    def __getattr__(self, name):  # act_dim, hidden, ...: those of `network`
        return getattr(self.network, name)

    def apply(self, params, obs: Array):
        """The network's output at (obs, 0)."""
        return self.network.apply(params, with_flag(obs))
