"""Training an expert with the project's own SAC (`nail_jax.rl.sac`) in chunks, so a driver can show
progress, checkpoint and resume. Used by `python -m experiments.make_experts --trainer=sac`."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from nail_jax import envs as envs_lib
from nail_jax.data import Normalizer
from nail_jax.rl.sac import SAC, SACConfig, SACState, make_sac


class ExpertProgram(NamedTuple):
    """SAC expert training as pure pieces for a resumable driver: `init(key)` (after the random-action
    warm-up), `chunk(state)` (eval_every env steps of training, then an evaluation), their counts.
    """
    sac: SAC
    init: callable  # key -> SACState (after the random-action warm-up)
    chunk: callable  # state -> (state, (stochastic_return, deterministic_return, metrics))
    num_chunks: int
    env_steps_per_chunk: int


def make_expert_program(env, config: SACConfig, total_env_steps: int, warmup_env_steps: int = 10_000,
                        eval_every_env_steps: int = 50_000, eval_episodes: int = 10) -> ExpertProgram:
    """Build the SAC expert-training program for `env`: a random-action warm-up of `warmup_env_steps`, then
    `num_chunks` chunks of `eval_every_env_steps` environment steps, each ended by `eval_episodes`
    stochastic and deterministic evaluation episodes. Shapes follow `config.num_envs` parallel envs.
    """
    sac = make_sac(config, env)
    n = config.num_envs
    warmup_iters = max(1, warmup_env_steps // n)
    iters_per_chunk = max(1, eval_every_env_steps // n)
    num_chunks = max(1, (total_env_steps - warmup_iters * n) // (iters_per_chunk * n))
    identity = Normalizer.identity(env.observation_size)

    def init(key) -> SACState:
        s = sac.init(key)
        s, _ = jax.lax.scan(lambda s, _: (sac.collect(s, True)[0], None), s, None, length=warmup_iters)
        return s

    def chunk(s: SACState):
        def it(s, _):
            s, _ = sac.collect(s)
            return sac.update(s)

        s, ms = jax.lax.scan(it, s, None, length=iters_per_chunk)
        k_eval, k_next = jax.random.split(s.key)
        ev = envs_lib.evaluate(env, sac.policy.apply, s.policy_params, identity, k_eval, eval_episodes,
                               config.episode_length)
        return s.replace(key=k_next), (ev.stochastic_return, ev.deterministic_return, jax.tree.map(jnp.mean, ms))

    return ExpertProgram(sac, init, chunk, num_chunks, iters_per_chunk * n)
