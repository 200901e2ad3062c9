"""ValueDice offline: BC warm start, then the DV saddle point with 5 critic : 1 actor steps.

    python -m experiments.valuedice --env=ant
"""
import sys

from experiments.common import run

if __name__ == "__main__":
    sys.exit(run("valuedice", __doc__))
