"""GAIL (JS discriminator, reward -log(1 - D)) or, with --estimator=kliep, the f-GAN reverse-KL adversarial baseline; soft actor-critic policy step.

    python -m experiments.gail --env=halfcheetah --num-seeds=4 --transfer
"""
import sys

from experiments.online_common import main

if __name__ == "__main__":
    sys.exit(main("gail", __doc__))
