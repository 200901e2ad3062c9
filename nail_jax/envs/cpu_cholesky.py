"""A CPU lowering of the Cholesky factorisation that MJX's physics runs every step, in place of jaxlib's LAPACK call.

Why: MJX factorises the mass matrix and the Newton solver's Hessian with `jax.scipy.linalg.cho_factor`. On the
CPU, jaxlib 0.10 lowers a batched Cholesky to a LAPACK custom call whose kernel splits the batch into chunks,
schedules them on XLA's intra-op thread pool and blocks until they finish, from a thread of that same pool. When
two such calls run at once on a machine with two cores, both pool threads wait for chunks that no thread is left
to run, and the program hangs for ever with no CPU use (seen here in an online NAIL iteration with 256 Brax ant
environments; `tests/test_cpu_cholesky.py` reproduces it with two independent factorisations of 2048 matrices).
Later jaxlib releases run those chunks inline (0.11.1 on, by a public report); 0.10.2 is the newest on the
package index this project's CPU machines use.

The replacement is plain XLA: the right-looking algorithm, unrolled over the n columns, with the matrices'
batch as the minor (vectorised) dimension, for MJX's small matrices (ant's are 14 × 14). Its MJX rollouts run
at LAPACK's speed within the CPU's run-to-run noise and compile some seconds longer (`benchmarks/cpu_cholesky.py`).
Larger or complex matrices go to XLA's own Cholesky expansion (`stablehlo.cholesky`), also free of the LAPACK
call. Only the CPU lowering changes: GPU programs and the primitive's differentiation rules are untouched.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.mlir import ir
from jax.extend.mlir.dialects import stablehlo
from jax.interpreters import mlir

# Above this size the unrolled program's length (n steps, n² elements each) stops paying for itself.
UNROLL_MAX_N = 32
ENV_VAR = "NAIL_JAX_CPU_CHOLESKY"  # "lapack" keeps jaxlib's own lowering
_installed = False


def cholesky_batch_minor(a: jax.Array) -> jax.Array:
    """Lower Cholesky factors L (L Lᵀ = a) of real symmetric positive-definite a, [..., n, n] -> [..., n, n].

    Reads only the lower triangle of `a`; the strict upper triangle of L is zero. A matrix that is not positive
    definite gives NaN in all its entries, as jaxlib's LAPACK lowering does (`jnp.linalg.cholesky` then zeroes
    the upper triangle). Unrolled over the n columns, so meant for small n (MJX's mass matrices).
    """
    n = a.shape[-1]
    rest = jnp.moveaxis(a, (-2, -1), (0, 1))  # [n, n, ...batch]: elementwise work vectorises over the batch
    factor = jnp.zeros_like(rest)
    for j in range(n):
        d = jnp.sqrt(rest[j, j])
        col = rest[j + 1:, j] / d
        factor = factor.at[j, j].set(d).at[j + 1:, j].set(col)
        if j + 1 < n:  # the trailing block loses this column's outer product
            rest = rest.at[j + 1:, j + 1:].add(-col[:, None] * col[None, :])
    failed = jnp.isnan(jnp.diagonal(factor, 0, 0, 1)).any(-1)  # [...batch]
    factor = jnp.where(failed, jnp.nan, factor)
    return jnp.moveaxis(factor, (0, 1), (-2, -1))


def _lowering(ctx, operand):
    aval, = ctx.avals_in
    if aval.shape[-1] <= UNROLL_MAX_N and np.issubdtype(aval.dtype, np.floating):
        return mlir.lower_fun(cholesky_batch_minor, multiple_results=False)(ctx, operand)
    return [stablehlo.cholesky(operand, lower=ir.BoolAttr.get(True))]


def install() -> bool:
    """Make every CPU program compiled from now on lower `lax.linalg.cholesky_p` to XLA code instead of the
    LAPACK custom call (see the module docstring). Idempotent; True if the lowering is in place. Setting the
    environment variable NAIL_JAX_CPU_CHOLESKY=lapack before the first call keeps jaxlib's lowering."""
    global _installed
    if os.environ.get(ENV_VAR, "").lower() == "lapack":
        return _installed
    if not _installed:
        mlir.register_lowering(jax.lax.linalg.cholesky_p, _lowering, platform="cpu")
        _installed = True
    return _installed
