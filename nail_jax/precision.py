"""Matmul precision as a configuration choice.

Parameters and optimiser states stay float32 whatever is chosen here; only the inputs of matrix
multiplications are rounded. The choice is applied at trace time (`jax.default_matmul_precision`), so it
is part of the compiled program and costs nothing at run time.

  "float32"  true float32 matmuls: the library's default, for correctness (bit-for-bit the CPU semantics)
  "default"  the backend's default: on NVIDIA Hopper XLA then runs float32 matmuls as TF32 (measured on an
             H200: the same speed as "tensorfloat32"), float32 on CPU
  "tensorfloat32"  10-bit-mantissa inputs, float32 accumulation
  "bfloat16" the lowest setting (jax.lax.Precision.DEFAULT): bfloat16 passes on TPU; on NVIDIA GPUs XLA runs
             float32 inputs at this setting as TF32 too (measured on an H200: the same speed as TF32)
"""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

from nail_jax.errors import ConfigError, describe

MATMUL_PRECISIONS = ("default", "float32", "tensorfloat32", "bfloat16")
# The dtype networks compute in (activations and matmul inputs). "bfloat16" halves the memory traffic of
# the activations and runs matmuls on bf16 tensor cores; parameters, gradients, optimiser states and every
# loss term (log-probs, KL, the Donsker-Varadhan log-mean-exp) stay float32, since network outputs are cast
# back to float32.
COMPUTE_DTYPES = ("float32", "bfloat16")


def check_matmul_precision(precision: str) -> None:
    """Raise a ConfigError unless `precision` is one of MATMUL_PRECISIONS."""
    if precision not in MATMUL_PRECISIONS:
        raise ConfigError(describe("matmul_precision", f"one of {list(MATMUL_PRECISIONS)}", repr(precision),
                                   "pass matmul_precision='float32'"))


def network_dtype(compute_dtype: str):
    """The flax `dtype` argument of a network computing in `compute_dtype` (None: float32, flax's default)."""
    if compute_dtype not in COMPUTE_DTYPES:
        raise ConfigError(describe("compute_dtype", f"one of {list(COMPUTE_DTYPES)}", repr(compute_dtype),
                                   "pass compute_dtype='float32'"))
    return None if compute_dtype == "float32" else jnp.bfloat16


def with_matmul_precision(fn: Callable, precision: str) -> Callable:
    """`fn` traced under the given matmul precision (see the module docstring); "default" returns `fn`."""
    check_matmul_precision(precision)
    if precision == "default":
        return fn

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision(precision):
            return fn(*args, **kwargs)

    return wrapped
