"""`make_update_fn`: one gradient step of any offline algorithm as a pure function, for any JAX codebase."""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from nail_jax.errors import ConfigError, describe
from nail_jax.offline import bc, onail, valuedice
from nail_jax.offline.common import Algorithm, Batch, OfflineState, check_batch, make_config

ALGORITHMS = {
    "bc": (bc.BCConfig, bc.make_algorithm),
    "onail": (onail.ONAILConfig, onail.make_algorithm),
    "valuedice": (valuedice.ValueDiceConfig, valuedice.make_algorithm),
}


def make_algorithm(name: str, obs_dim: int, act_dim: int, config=None, **overrides) -> Algorithm:
    """The `Algorithm` (networks, phases, pi~ hook) of `name` with its paper defaults and `overrides`."""
    if name not in ALGORITHMS:
        raise ConfigError(describe("algorithm", f"one of {sorted(ALGORITHMS)}", repr(name), "check the spelling"))
    for field, v in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if not (isinstance(v, int) and v >= 1):
            raise ConfigError(describe(field, "a positive integer", v, "pass the environment's dimension"))
    config_cls, factory = ALGORITHMS[name]
    if config is None:
        config = make_config(config_cls, overrides)
    elif overrides:
        raise ConfigError(describe("overrides", "either config= or keyword overrides", "both", "pass one"))
    return factory(config, obs_dim, act_dim)


def make_update_fn(name: str, obs_dim: int, act_dim: int, **overrides) -> tuple[Callable, Callable]:
    """Factory of a pure (init, update) pair, in the manner of optax.

        init, update = make_update_fn("onail", obs_dim=11, act_dim=3, actor_steps=100)
        state = init(jax.random.key(0))                      # or init(key, policy_params=bc_params)
        state, metrics = jax.jit(update)(state, batch, key)  # one gradient step

    `update(state, batch, key)` performs exactly one gradient step. Which step (critic or actor) and
    when pi~ is refreshed follow from `state.step` and the algorithm's schedule: ONAIL runs
    `critic_steps` DV critic steps against the frozen pi~, then `actor_steps` I-projection steps, then
    sets pi~ <- pi; ValueDice alternates 5 critic : 1 actor steps; BC takes NLL steps.

    Batch fields are [B, d] (`Batch(obs, action, next_obs, init_obs)`); observations should be
    normalised the way evaluation will normalise them. `metrics` = {"loss", "phase"} where phase indexes
    `algorithm.phases`. The returned functions carry `.algorithm` (networks, `policy_apply`, `act`).
    Everything is vmappable: `jax.vmap(init)(keys)`, `jax.vmap(update)(states, batches, keys)`.
    """
    alg = make_algorithm(name, obs_dim, act_dim, **overrides)
    ends = jnp.cumsum(jnp.array([p.num_steps for p in alg.phases]))
    period = alg.steps_per_iteration
    branches = [p.step for p in alg.phases]

    def init(key: jax.Array, policy_params=None) -> OfflineState:
        return alg.init(key, policy_params)

    def update(state: OfflineState, batch: Batch, key: jax.Array):
        check_batch(batch, obs_dim, act_dim)
        pos = state.step % period
        phase = jnp.searchsorted(ends, pos, side="right").astype(jnp.int32)
        if len(branches) == 1:
            state, m = branches[0](state, batch, key)
        else:
            state, m = jax.lax.switch(phase, branches, state, batch, key)
        state = state.replace(step=state.step + 1)
        finished = (state.step % period) == 0
        refreshed = alg.end_of_iteration(state)
        state = jax.tree.map(lambda new, old: jnp.where(finished, new, old), refreshed, state)
        return state, {"loss": m["loss"], "phase": phase}

    init.algorithm = update.algorithm = alg
    return init, update
