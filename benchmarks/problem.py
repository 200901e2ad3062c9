"""The offline benchmarks' problem, one definition for `offline_throughput.py`, `profile_offline.py` and
`roofline.py`: an O-NAIL iteration at the paper's network and batch sizes with ant's dims (27 / 8), given as
argparse flags, and the shrunken problem of their `--tiny` smoke runs. The three must describe the same work,
since roofline.py divides its FLOP count by offline_throughput.py's measured time. No jax here:
`profile_offline.py --summarise` runs where jax is not installed."""
from __future__ import annotations

import argparse

from experiments.argtypes import positive_int

# The problem of a --tiny run: seconds on a CPU. Shared so that roofline.py --tiny weighs its FLOP mix by the
# same N_Q / N_pi that offline_throughput.py --tiny timed.
TINY_PROBLEM = {"hidden": [16, 16], "batch_size": 16, "dataset_size": 500, "critic_steps": 2, "actor_steps": 4}


def add_problem_flags(p: argparse.ArgumentParser, *, critic_steps: int, actor_steps: int, role: str) -> None:
    """Add the problem's flags to `p`: the networks' `--hidden` widths, `--batch-size`, ant's `--obs-dim` and
    `--act-dim`, the synthetic `--dataset-size` (transitions, which are also the initial states), and the ONAIL
    iteration's N_Q (`--critic-steps`) and N_pi (`--actor-steps`), whose defaults differ between the scripts.
    `role` says in the help what the script does with the iteration ("timed", "traced")."""
    p.add_argument("--hidden", type=positive_int, nargs="+", default=[256, 256], help="hidden widths of every network")
    p.add_argument("--batch-size", type=positive_int, default=256)
    p.add_argument("--obs-dim", type=positive_int, default=27)
    p.add_argument("--act-dim", type=positive_int, default=8)
    p.add_argument("--dataset-size", type=positive_int, default=50_000,
                   help="synthetic transitions (= initial states); the pi~ tables hold 3 rows per transition")
    p.add_argument("--critic-steps", type=positive_int, default=critic_steps, help=f"ONAIL N_Q of the {role} iteration")
    p.add_argument("--actor-steps", type=positive_int, default=actor_steps, help=f"ONAIL N_pi of the {role} iteration")


def shrink_to_tiny(args: argparse.Namespace) -> None:
    """Replace the problem's flags in `args` by `TINY_PROBLEM`'s (in place); the script shrinks its own flags."""
    for name, value in TINY_PROBLEM.items():
        setattr(args, name, list(value) if isinstance(value, list) else value)
