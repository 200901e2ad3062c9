"""MJX against MuJoCo's C engine on the host (`--backend=mujoco`, `nail_jax.envs.host_physics`) for the
evaluation rollouts of the Brax tasks: speed, compile time, and whether the physics agree.

    python benchmarks/host_physics.py                          # the four tasks, 64 episodes of each expert
    python benchmarks/host_physics.py --envs walker2d --episodes 200 --out host.json
    python benchmarks/host_physics.py --tiny                   # seconds on a CPU (tests)

For each task and backend: one compiled rollout (`nail_jax.envs.rollout_returns`) of N stochastic episodes of
the bundled expert, as the CLIs' evaluation runs them, timed with its compile time apart; the mean return and
its standard error (the same keys on both backends, so the same reset states and action noise); and, with both
backends, the largest observation and reward difference over the first 10 steps of random actions from the
same reset states (chaotic contact dynamics later grow float32 rounding into different trajectories, so only
the first steps can agree). A measurement, never a test: it prints a table and asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
from benchmarks.timing import compile_seconds
from experiments.argtypes import positive_int
from experiments.common import device_name
from nail_jax import distributions, envs
from nail_jax.data import bundled_path
from nail_jax.io import atomic_write_json, read_policy

BACKENDS = ("mjx", "mujoco")
AGREEMENT_STEPS = 10


def expert_act(env_name: str):
    """`act(obs, key)`: a stochastic action of the bundled expert of `env_name`."""
    net, params, mean, std = read_policy(bundled_path(env_name).replace(".npz", "_expert.msgpack"))

    def act(obs, key):
        m, log_std = net.apply(params, (obs - mean) / std)
        return distributions.sample(key, m, log_std)[0]

    return act


def time_rollout(env, act, episodes: int, episode_length: int) -> dict:
    """Compile and run seconds, returns' mean and standard error of one batched rollout of `episodes`."""
    fn = jax.jit(lambda k: envs.rollout_returns(env, act, k, episodes, episode_length))
    key = jax.random.key(0)
    compiled, compile_s = compile_seconds(fn, key)
    t = time.perf_counter()  # one call: a rollout of seconds has no first-call overhead worth a warm-up
    r = np.asarray(compiled(key), np.float64)
    run_s = time.perf_counter() - t
    return {"compile_s": compile_s, "run_s": run_s, "env_steps_per_s": episodes * episode_length / run_s,
            "return_mean": float(r.mean()), "return_se": float(r.std(ddof=1) / np.sqrt(len(r))) if len(r) > 1 else 0.0}


def first_steps(env, num_envs: int):
    """Observations [1 + AGREEMENT_STEPS, num_envs, obs] and rewards [AGREEMENT_STEPS, num_envs] of random
    actions from fixed reset keys; one compiled program."""

    def run(key):
        def body(s, k):
            s = jax.vmap(env.step)(s, jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0))
            return s, (s.obs, s.reward)

        k_reset, k_act = jax.random.split(key)
        s0 = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        _, (obs, rew) = jax.lax.scan(body, s0, jax.random.split(k_act, AGREEMENT_STEPS))
        return jax.numpy.concatenate([s0.obs[None], obs]), rew

    return tuple(map(np.asarray, jax.jit(run)(jax.random.key(1))))


def make_env(name: str, backend: str, solver: list[int] | None):
    """The task on `backend`; with `solver` = [iterations, line-search iterations], with those solver options
    in place of Brax's, on both backends (to tell an unconverged solver's share of a difference)."""
    if solver is None:
        return envs.make_env(name, backend)
    from brax import envs as brax_envs

    from nail_jax.envs.host_physics import host_physics

    raw = brax_envs.get_environment(name, backend="mjx")
    raw.sys = raw.sys.tree_replace({"opt.iterations": solver[0], "opt.ls_iterations": solver[1]})
    return host_physics(raw) if backend == "mujoco" else raw


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", nargs="+", default=list(envs.BRAX_ENVS), choices=list(envs.BRAX_ENVS))
    p.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=list(BACKENDS))
    p.add_argument("--episodes", type=positive_int, default=64, help="episodes per rollout")
    p.add_argument("--episode-length", type=positive_int, default=1000)
    p.add_argument("--solver-iterations", type=positive_int, nargs=2, default=None, metavar=("ITER", "LS"),
                   help="constraint-solver and line-search iterations for every task on both backends (default: "
                        "Brax's; ant's are 1 and 4)")
    p.add_argument("--tiny", action="store_true", help="hopper, 2 episodes of 20 steps (tests)")
    p.add_argument("--out", default=None, help="JSON file for the table")
    args = p.parse_args(argv)
    if args.tiny:
        args.envs, args.episodes, args.episode_length = ["hopper"], 2, 20
    rows = []
    print(f"| env | backend | return (mean ± s.e., {args.episodes} episodes) | env steps/s | run | compile | "
          f"first {AGREEMENT_STEPS} steps: max obs / reward difference |")
    print("|---|---|---|---|---|---|---|")
    for name in args.envs:
        act, first = expert_act(name), {}
        for backend in args.backends:
            env = make_env(name, backend, args.solver_iterations)
            row = {"env": name, "backend": backend, "episodes": args.episodes, "episode_length": args.episode_length,
                   **time_rollout(env, act, args.episodes, args.episode_length)}
            first[backend] = first_steps(env, 8)
            if len(first) == 2:
                (o0, r0), (o1, r1) = first.values()
                row["first_steps_max_obs_diff"] = float(np.abs(o0 - o1).max())
                row["first_steps_max_reward_diff"] = float(np.abs(r0 - r1).max())
            agree = (f"{row['first_steps_max_obs_diff']:.1e} / {row['first_steps_max_reward_diff']:.1e}"
                     if "first_steps_max_obs_diff" in row else "–")
            print(f"| {name} | {backend} | {row['return_mean']:.1f} ± {row['return_se']:.1f} | "
                  f"{row['env_steps_per_s']:,.0f} | {row['run_s']:.1f} s | {row['compile_s']:.1f} s | {agree} |",
                  flush=True)
            rows.append(row)
    result = {"device": device_name(), "args": vars(args), "rows": rows}
    if args.out:
        atomic_write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
