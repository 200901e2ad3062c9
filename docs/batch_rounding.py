"""The same policy, the same keys, another batch size: MuJoCo episodes that differ (CPU, MJX).

    python docs/batch_rounding.py [POLICY.msgpack]

Rolls out five stochastic halfcheetah episodes of a policy (default: the bundled expert) with five fixed keys,
once in a batch of 5 and once as the first 5 of a batch of 80 (the five keys repeated), and prints both sets of
returns. XLA may compile the two batch sizes into kernels that round differently, and 1000 steps of chaotic
contact dynamics grow the last bit into the difference between two episodes: this is why deferred evaluation
(`--deferred-eval`, one batch of every evaluation point) matches evaluation inside the loop only up to
evaluation noise on MuJoCo tasks (docs/reliability.md, "Determinism").
"""
import sys

import jax

from halfcheetah_posture import EXPERT, make_rollouts, policy_file
from nail_jax import envs


def main(path: str = EXPERT) -> None:
    net, policy = policy_file(path)
    rollouts = make_rollouts(envs.make_env("halfcheetah"), net)
    keys = jax.random.split(jax.random.key(3), 5)
    for n in (5, 80):
        reward = rollouts(policy, jax.numpy.concatenate([keys] * (n // 5))).reward[:5]
        print(f"{path}, batch of {n}: returns " + ", ".join(f"{r:.1f}" for r in reward.sum(1)), flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
