"""How long a saved policy's stochastic episodes last in the standard environment, with its own termination.

    python docs/episode_lengths.py POLICY ENV [EPISODES]

Rolls out EPISODES (default 4) stochastic episodes of POLICY (a run's policy.msgpack; a policy trained with
absorbing states takes raw observations, `nail_jax.load_policy` appends their indicator) in
`nail_jax.envs.make_env(ENV)` (MJX), each up to 1000 steps and stopped at the environment's termination (the
rollout of `python -m experiments.render`, without the drawing), and prints each episode's length and return.
docs/online.md's ant runs use it: does the agent fall at once? (CPU, about a minute a call.)
"""
import sys

import jax

from experiments.render import rollout_states
from nail_jax.envs import make_env
from nail_jax.io import load_policy


def main(path: str, env_name: str, episodes: int = 4) -> None:
    act, env = load_policy(path), make_env(env_name)
    for e in range(episodes):
        qpos, _, ret = rollout_states(env, act, jax.random.PRNGKey(100 + e), 1000, deterministic=False)
        print(f"episode {e}: length {len(qpos)}, return {ret:.1f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 4)
