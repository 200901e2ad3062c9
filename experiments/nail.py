"""Online NAIL (Algorithm 1 of Arenz and Neumann): estimate the ratio q/p~ for the frozen policy pi~ that sampled, then improve the policy on r_lb = log q/p~ + log pi~ with entropy-regularised soft actor-critic.

    python -m experiments.nail --env=halfcheetah --num-seeds=4 --transfer
"""
import sys

from experiments.online_common import main

if __name__ == "__main__":
    sys.exit(main("nail", __doc__))
