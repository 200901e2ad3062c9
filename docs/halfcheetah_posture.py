"""What a halfcheetah policy does: return, distance run and posture over four stochastic episodes (CPU, MJX).

    python docs/halfcheetah_posture.py runs/cpu/nail-hc-ds2-seed2 [RUN_DIR ...]

For the bundled expert and each run folder's `policy.msgpack`: the four episodes' returns, the torso's final x
(how far it ran), the mean torso pitch (observation 1, radians) and the fraction of steps with |pitch| > pi/2,
i.e. upside down. README's NAIL halfcheetah paragraphs use it to tell a flipped collapse from one that stands.
"""
import sys

import jax
import numpy as np

from nail_jax import envs
from nail_jax.io import load_policy

EPISODES, STEPS = 4, 1000


def rollouts(env, path: str, key):
    """Observations [E, T, S], rewards [E, T] and torso x [E, T] of EPISODES stochastic episodes."""
    act = load_policy(path)

    def episode(key):
        k_reset, k_act = jax.random.split(key)

        def body(state, k):
            nxt = env.step(state, act(state.obs, k))
            return nxt, (state.obs, nxt.reward, nxt.pipeline_state.q[0])

        return jax.lax.scan(body, env.reset(k_reset), jax.random.split(k_act, STEPS))[1]

    return map(np.asarray, jax.jit(jax.vmap(episode))(jax.random.split(key, EPISODES)))


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:.1f}" for v in values) + "]"


def main(run_dirs: list[str]) -> None:
    env = envs.make_env("halfcheetah")
    paths = [("expert", "nail_jax/demos/halfcheetah_expert.msgpack")] + [(d, f"{d}/policy.msgpack") for d in run_dirs]
    for name, path in paths:
        obs, reward, x = rollouts(env, path, jax.random.key(0))
        pitch = obs[:, :, 1]
        print(f"{name}: returns {_fmt(reward.sum(1))}, final x {_fmt(x[:, -1])}, mean pitch {pitch.mean():.2f}, "
              f"upside down {np.mean(np.abs(pitch) > np.pi / 2):.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
