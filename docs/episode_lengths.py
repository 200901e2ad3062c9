"""How long a saved policy's stochastic episodes last in the standard environment, with its own termination,
and where the torso's height stood when an episode ended.

    python docs/episode_lengths.py POLICY ENV [--episodes=N] [--backend=mujoco]

Rolls out N (default 4) stochastic episodes of POLICY (a run's policy.msgpack, or a bundled expert
such as nail_jax/demos/ant_expert.msgpack; a policy trained with absorbing states takes raw observations,
`nail_jax.load_policy` appends their indicator) in `nail_jax.envs.make_env(ENV, BACKEND)` (MJX by default;
`--backend=mujoco` is the same task on MuJoCo's C engine, many times faster on a CPU), each up to 1000 steps and
stopped at the environment's termination (the rollout of `python -m experiments.render`, without the drawing),
and prints each episode's length, its return and, for an episode that ended before 1000 steps on ant, hopper or
walker2d, the torso's height after the last step against the task's healthy range: ant's episodes end above it
(a hop past z = 1.0) as well as below it (a fall). docs/online.md's ant runs use it: does the agent fall at
once, and does it end the way the expert does? (CPU: about 30 s an episode on MJX, a few with `--backend=mujoco`.)
"""
import argparse

import jax

from experiments.render import rollout_states
from nail_jax.envs import make_env
from nail_jax.io import load_policy

Z_INDEX = {"ant": 2, "hopper": 1, "walker2d": 1}  # qpos index of the torso's height (ant's free joint: x, y, z)
STEPS = 1000


def end_cause(env, env_name: str, last_qpos) -> str:
    """Where the torso's height z stood after an episode's last step, against the task's healthy z range."""
    lo, hi = env.unwrapped._healthy_z_range
    z = float(last_qpos[Z_INDEX[env_name]])
    where = "above" if z > hi else "below" if z < lo else "inside (another condition ended it)"
    return f", ended with torso z {z:.3f}: {where} the healthy range ({lo}, {hi})"


def main(path: str, env_name: str, episodes: int = 4, backend: str = "mjx") -> None:
    act, env = load_policy(path), make_env(env_name, backend)
    lengths, returns = [], []
    for e in range(episodes):
        ep = rollout_states(env, act, jax.random.PRNGKey(100 + e), STEPS, deterministic=False)
        n = len(ep.qpos)
        lengths.append(n)
        returns.append(ep.ret)
        cause = end_cause(env, env_name, ep.last_qpos) if n < STEPS and env_name in Z_INDEX else ""
        print(f"episode {e}: length {n}, return {ep.ret:.1f}{cause}", flush=True)
    print(f"{sum(n < STEPS for n in lengths)} of {episodes} ended before {STEPS} steps; "
          f"mean length {sum(lengths) / episodes:.1f}, mean return {sum(returns) / episodes:.1f}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy")
    p.add_argument("env")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--backend", default="mjx")
    a = p.parse_args()
    main(a.policy, a.env, a.episodes, a.backend)
