"""argparse types of the CLIs' and benchmarks' integer flags. They refuse bad values as the flags are parsed,
before anything is loaded or traced, with argparse's one-line error naming the flag (status 2). No jax here:
`benchmarks/profile_offline.py --summarise` runs where jax is not installed."""
from __future__ import annotations

import argparse
from typing import Callable


def _int_at_least(minimum: int, what: str) -> Callable[[str], int]:
    """An argparse type: the integer written in a flag's text if it is >= `minimum`, else argparse's one-line
    error (which names the flag) with the fix."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}. Fix: pass {minimum} or more")
        return value

    return parse


# argparse types: refuse bad values when the flags are parsed, before anything is loaded or traced (a flag
# that defaults to None stays None: the default is not parsed).
positive_int = _int_at_least(1, "a positive integer")  # counts: 0, negatives and non-integers are refused
nonnegative_int = _int_at_least(0, "a non-negative integer")  # seeds: numpy's generators refuse negative ones
