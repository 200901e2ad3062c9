"""Matmul precision as a configuration choice.

Parameters and optimiser states stay float32 whatever is chosen here; only the inputs of matrix
multiplications are rounded. The choice is applied at trace time (`jax.default_matmul_precision`), so it
is part of the compiled program and costs nothing at run time.

  "default"  the backend's default: TF32 tensor-core matmuls on NVIDIA Ampere/Hopper, float32 on CPU
  "float32"  true float32 matmuls (slowest on GPU; bit-for-bit the CPU semantics)
  "tensorfloat32"  10-bit-mantissa inputs, float32 accumulation
  "bfloat16" bfloat16 inputs, float32 accumulation (fastest; least accurate)
"""
from __future__ import annotations

import functools
from typing import Callable

import jax

from nail_jax.errors import ConfigError, describe

MATMUL_PRECISIONS = ("default", "float32", "tensorfloat32", "bfloat16")


def check_matmul_precision(precision: str) -> None:
    if precision not in MATMUL_PRECISIONS:
        raise ConfigError(describe("matmul_precision", f"one of {list(MATMUL_PRECISIONS)}", repr(precision),
                                   "pass matmul_precision='default'"))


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
