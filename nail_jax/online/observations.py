"""What the discriminator sees: o = phi(s, a, s'), the paper's step-based observation model p(o|tau).

The paper matches distributions over observations o (Sec. "imitation learning from observations"); with
step-based observations the reward stays Markovian (Prop. stateReward and its next-state extension).
An observation function is pure, maps batches ([B, S], [B, A], [B, S]) to [B, D], and must not read
an argument it does not need, so that demonstrations without actions work with `state` and
`state_transition`.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from nail_jax.errors import ConfigError, describe

Array = jax.Array


class Observation(NamedTuple):
    """The discriminator's observation o = phi(s, a, s') of the paper's p(o|tau): `fn` maps obs [B, S],
    action [B, A], next_obs [B, S] to o [B, D]; `uses_action` False means expert actions are never read.
    """
    fn: Callable[[Array, Array, Array], Array]  # (obs [B,S], action [B,A], next_obs [B,S]) -> o [B,D]
    uses_action: bool  # False: expert actions are never read
    name: str


def state_action(obs: Array, action: Array, next_obs: Array) -> Array:
    """o = (s, a): GAIL / AIRL's q(s, a), the default."""
    return jnp.concatenate([obs, action], axis=-1)


def state(obs: Array, action: Array, next_obs: Array) -> Array:
    """o = s: state-marginal matching q(s) (Ghasemipour et al. 2020)."""
    return obs


def state_transition(obs: Array, action: Array, next_obs: Array) -> Array:
    """o = (s, s'): GAIfO's q(s, s') (Torabi et al. 2018)."""
    return jnp.concatenate([obs, next_obs], axis=-1)


BUILTIN = {
    "state_action": Observation(state_action, True, "state_action"),
    "state": Observation(state, False, "state"),
    "state_transition": Observation(state_transition, False, "state_transition"),
}


def make_observation(spec) -> Observation:
    """A built-in by name ('state_action', 'state', 'state_transition'), an `Observation`, or a user's
    pure function fn(obs, action, next_obs) -> o (assumed to read the action)."""
    if isinstance(spec, Observation):
        return spec
    if callable(spec):
        return Observation(spec, True, getattr(spec, "__name__", "custom"))
    if spec not in BUILTIN:
        raise ConfigError(describe("observation", f"one of {sorted(BUILTIN)} or a function (obs, action, next_obs) -> o",
                                   repr(spec), "pass observation='state_action'"))
    return BUILTIN[spec]
