"""The divergence guard shared by the offline and online training loops: a seed whose update yields a
non-finite loss or parameter is frozen at its last finite state, and the step is recorded, while the other
seeds of a vmapped call go on unchanged (a NaN in one seed never reaches another, and a diverged seed's last
policy stays usable)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def all_finite(tree) -> Array:
    """True iff every floating-point leaf of `tree` is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.ones((), bool)


def guard(old, new, diverged_at: Array, step: Array, ok: Array):
    """Divergence guard of one seed: keep `new` if `ok` (its losses and parameters are finite) and the seed
    is healthy, else freeze the seed at `old`, its last finite state, and record `step`, the first step of
    the failed update. `old` and `new` are pytrees of one structure; returns (state, diverged_at), where
    diverged_at stays -1 while the seed is healthy and, once set, never changes."""
    keep_old = (diverged_at >= 0) | ~ok
    state = jax.tree.map(lambda n, o: jnp.where(keep_old, o, n), new, old)
    return state, jnp.where((diverged_at < 0) & ~ok, step, diverged_at)
