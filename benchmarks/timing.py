"""The wall-clock timers of the benchmark scripts: the compile time of a jitted function, kept apart from its
run time, and the median of timed calls after one untimed warm-up (which absorbs first-call allocation),
blocking on each call's outputs so that JAX's asynchronous dispatch does not hide device time.
(`offline_throughput.py` times its own calls: each draws fresh keys outside the timed span.)"""
from __future__ import annotations

import time

import jax
import numpy as np


def compile_seconds(fn, *args):
    """(the ahead-of-time compiled `fn` for `args`, seconds spent tracing, lowering and compiling it)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def median_seconds(step, state, repeats: int):
    """(the last state, median seconds) of `repeats` timed calls `state = step(state)` after one warm-up call.

    Threading the state lets `step` donate its input (a donated buffer cannot be passed twice); a step that
    ignores its argument times a fixed call, as `lambda _: fn(*args)`.
    """
    if repeats < 1:
        raise ValueError(f"repeats={repeats}: time at least one call")
    state = jax.block_until_ready(step(state))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state = jax.block_until_ready(step(state))
        times.append(time.perf_counter() - t)
    return state, float(np.median(times))
