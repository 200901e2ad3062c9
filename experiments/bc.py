"""Behavioural cloning with early stopping on a validation split of whole trajectories.

    python -m experiments.bc --env=ant
"""
import sys

from experiments.common import run

if __name__ == "__main__":
    sys.exit(run("bc", __doc__))
