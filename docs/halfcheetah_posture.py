"""What a halfcheetah policy does: return, distance run and posture over four stochastic episodes (CPU, MJX).

    python docs/halfcheetah_posture.py runs/cpu/nail-hc-ds2-seed2 [RUN_DIR ...]
    python docs/halfcheetah_posture.py --every-point RUN_DIR [RUN_DIR ...]

For the bundled expert and each run folder's `policy.msgpack`: the four episodes' returns, the torso's final x
(how far it ran), the mean torso pitch (observation 1, radians) and the fraction of steps with |pitch| > pi/2,
i.e. upside down. With --every-point, the same for every evaluation point's policy of a run made with
--keep-eval-policies (its `eval_policies/`, seed 0), beside the run's own score there, so that every drop of a
curve can be told apart, not only the last. README's NAIL halfcheetah paragraphs use it to tell a flipped
collapse from one that stands.
"""
import csv
import glob
import os
import sys
from typing import NamedTuple

import jax
import numpy as np

from nail_jax import distributions, envs
from nail_jax.io import read_policy

EPISODES, STEPS = 4, 1000
EXPERT = "nail_jax/demos/halfcheetah_expert.msgpack"


def policy_file(path: str):
    """(network, (params, obs_mean, obs_std)) of a policy file, seed 0's where it holds several."""
    network, *policy = read_policy(path)
    return network, tuple(policy)


class Episodes(NamedTuple):
    """E episodes of T steps: observations [E, T, S], actions [E, T, A], next observations [E, T, S], rewards
    [E, T] and the torso's x after each step [E, T]."""
    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    x: np.ndarray


def make_rollouts(env, net):
    """`rollouts((params, obs_mean, obs_std), keys [E])`: the `Episodes` of E stochastic episodes, one per
    key; compiled once for every policy of the same network."""

    def episode(policy, key):
        params, obs_mean, obs_std = policy
        k_reset, k_act = jax.random.split(key)

        def body(state, k):
            mean, log_std = net.apply(params, (state.obs - obs_mean) / obs_std)
            action = distributions.sample(k, mean, log_std)[0]
            nxt = env.step(state, action)
            return nxt, (state.obs, action, nxt.obs, nxt.reward, nxt.pipeline_state.q[0])

        return jax.lax.scan(body, env.reset(k_reset), jax.random.split(k_act, STEPS))[1]

    run = jax.jit(jax.vmap(episode, in_axes=(None, 0)))
    return lambda policy, keys: Episodes(*map(np.asarray, run(policy, keys)))


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:.1f}" for v in values) + "]"


def describe(rollouts, policy) -> str:
    ep = rollouts(policy, jax.random.split(jax.random.key(0), EPISODES))
    pitch = ep.obs[:, :, 1]
    return (f"returns {_fmt(ep.reward.sum(1))}, final x {_fmt(ep.x[:, -1])}, mean pitch {pitch.mean():.2f}, "
            f"upside down {np.mean(np.abs(pitch) > np.pi / 2):.3f}")


def every_point(env, run_dir: str) -> None:
    """Every evaluation point's policy of `run_dir` (seed 0), beside the run's score there."""
    files = sorted(glob.glob(os.path.join(run_dir, "eval_policies", "*.msgpack")))
    if not files:
        raise SystemExit(f"{run_dir}: no eval_policies/; rerun it with --keep-eval-policies")
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        rows = {int(r["eval_index"]): r for r in csv.DictReader(f) if r["seed"] == "0"}
    rollouts = make_rollouts(env, policy_file(files[0])[0])
    for path in files:
        i = int(os.path.basename(path).split(".")[0])
        row = rows.get(i, {})
        print(f"{run_dir} point {i} (env step {row.get('env_steps', '?')}, score {row.get('normalized_score', '?')}): "
              + describe(rollouts, policy_file(path)[1]), flush=True)


def main(argv: list[str]) -> None:
    env = envs.make_env("halfcheetah")
    if argv[:1] == ["--every-point"]:
        for d in argv[1:]:
            every_point(env, d)
        return
    for name, path in [("expert", EXPERT)] + [(d, f"{d}/policy.msgpack") for d in argv]:
        net, policy = policy_file(path)
        print(f"{name}: " + describe(make_rollouts(env, net), policy), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
