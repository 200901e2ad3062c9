"""AIRL as an instance of NAIL (Corollary AIRLisNAIL): BCE on logits nu_bar - log pi~, policy on nu_bar with entropy; --disentangled gives nu_bar = f(s) + gamma h(s') - h(s).

    python -m experiments.airl --env=halfcheetah --num-seeds=4 --transfer
"""
import sys

from experiments.online_common import main

if __name__ == "__main__":
    sys.exit(main("airl", __doc__))
