"""How long a saved policy's stochastic episodes last in the standard environment, with its own termination.

    python docs/episode_lengths.py POLICY ENV [EPISODES]

Rolls out EPISODES (default 4) stochastic episodes of POLICY (a run's policy.msgpack; a policy trained with
absorbing states takes raw observations, `nail_jax.load_policy` appends their indicator) in
`nail_jax.envs.make_env(ENV)` (MJX), each up to 1000 steps and stopped at the environment's termination, and
prints each episode's length and return. docs/online.md's ant runs use it: does the agent fall at once? (CPU,
about a minute a call.)
"""
import sys

import jax

from nail_jax.envs import make_env
from nail_jax.io import load_policy


def main(path: str, env_name: str, episodes: int = 4) -> None:
    act = load_policy(path)
    env = make_env(env_name)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    for e in range(episodes):
        key, k = jax.random.split(jax.random.PRNGKey(100 + e))
        state, ret, length = reset(k), 0.0, 0
        while length < 1000:
            key, k = jax.random.split(key)
            state = step(state, act(state.obs, k))
            ret, length = ret + float(state.reward), length + 1
            if float(state.done) > 0:
                break
        print(f"episode {e}: length {length}, return {ret:.1f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 4)
