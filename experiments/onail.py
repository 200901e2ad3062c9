"""O-NAIL (Algorithm 2 of Arenz and Neumann): BC warm start, then N_Q DV-critic steps and N_pi I-projection actor steps per iteration.

    python -m experiments.onail --env=ant
"""
import sys

from experiments.common import run

if __name__ == "__main__":
    sys.exit(run("onail", __doc__))
