"""The wall-clock timer of the online benchmark and the roofline: the median of timed calls after one untimed
warm-up (which absorbs compilation and first-call allocation), blocking on each call's outputs so that JAX's
asynchronous dispatch does not hide device time. (`offline_throughput.py` times its own calls: each draws
fresh keys outside the timed span.)"""
from __future__ import annotations

import time

import jax
import numpy as np


def median_seconds(step, state, repeats: int):
    """(the last state, median seconds) of `repeats` timed calls `state = step(state)` after one warm-up call.

    Threading the state lets `step` donate its input (a donated buffer cannot be passed twice); a step that
    ignores its argument times a fixed call, as `lambda _: fn(*args)`.
    """
    if repeats < 1:
        raise ValueError(f"repeats={repeats}: time at least one call (pass --repeats 1 or more)")
    state = jax.block_until_ready(step(state))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state = jax.block_until_ready(step(state))
        times.append(time.perf_counter() - t)
    return state, float(np.median(times))
