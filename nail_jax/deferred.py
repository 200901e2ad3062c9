"""Running a program's chunks with deferred evaluation, shared by the offline and online programs.

A program (`nail_jax.offline.train.TrainProgram`, `nail_jax.online.train.OnlineProgram`) is init(key, data) ->
(carry, metrics) and chunk(carry, data) -> (carry, metrics), with an evaluation at the end of init and of each
chunk. Under `deferred_eval` those evaluations return NaN, and the policy and PRNG key of every evaluation
point are kept instead; after the last chunk all points are rolled out in one batched rollout with the same
keys, which gives the same returns up to rounding (a larger batch may round differently, and MuJoCo's chaotic
dynamics can grow that into evaluation noise: docs/reliability.md). On a GPU a 1000-step MJX rollout costs
about the same for 10 or 10,000 environments (its steps are sequential and latency-bound), so this makes
evaluation almost free.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def evaluate_points(program, params, keys: Array, data) -> tuple[Array, Array]:
    """(stochastic, deterministic) returns [E] of the policies of E evaluation points: `params` and `keys`
    carry a leading axis [E, ...], `data` is the program's (one member's) data; one rollout of
    E x eval_episodes environments."""
    return jax.vmap(program.evaluate, in_axes=(0, 0, None))(params, keys, data)


def _stack(first, rest):
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)


def run_chunks(program, key: Array, carry, m0, deferred: bool, data):
    """Scan `program.chunk` over its `num_chunks` chunks from `carry` (made by `program.init(key, data)`, whose
    metrics are m0). Returns (final carry, metrics with a leading axis of 1 + num_chunks evaluation points);
    with `deferred`, their returns are filled by one `evaluate_points` rollout at the end."""
    params0 = program.policy_params(carry)

    def chunk(c, _):
        k_eval = program.chunk_eval_key(c)
        c, m = program.chunk(c, data)
        return c, (m, (program.policy_params(c), k_eval) if deferred else None)

    carry, (ms, snaps) = jax.lax.scan(chunk, carry, None, length=program.num_chunks)
    metrics = _stack(m0, ms)
    if deferred:
        params, keys = _stack((params0, program.init_eval_key(key)), snaps)
        r_s, r_d = evaluate_points(program, params, keys, data)
        metrics = metrics._replace(stochastic_return=r_s, deterministic_return=r_d)
    return carry, metrics
