"""Online throughput: environment steps/s and gradient updates/s of NAIL, AIRL and GAIL iterations (rollout
of N parallel environments, discriminator steps, soft actor-critic steps, all in one compiled call), swept
over the number of parallel environments and of vmapped seeds, with compile time apart.

    python benchmarks/online_throughput.py                   # Brax ant (MJX), prints a table, writes JSON
    python benchmarks/online_throughput.py --tiny            # seconds on a CPU, on the point mass (tests)

Each configuration is also timed as rollout alone (one discriminator and one policy step per iteration),
which bounds the environment throughput (not in --tiny mode; `--modes full` leaves it out, halving the
compiles). `--eval-episodes N` also times one evaluation point as the CLIs run it (N stochastic and N
deterministic episodes of `--episode-length` steps per seed, one batched rollout), so that a whole run's time
splits into iterations and evaluations. A measurement, never a test: it asserts nothing about speed.
"""
from __future__ import annotations

import argparse
import os
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
import nail_jax as nj
from benchmarks.timing import compile_seconds, median_seconds
from experiments.argtypes import nonnegative_int, positive_int
from experiments.common import device_kind
from nail_jax import online
from nail_jax.io import atomic_write_json
from nail_jax.rl.sac import SACConfig


def make_config(algorithm: str, num_envs: int, args, rollout_only: bool) -> online.OnlineConfig:
    """An `OnlineConfig` of one timed run: `num_envs` environments per seed, the benchmark's step counts;
    `rollout_only` makes the discriminator and policy phases one step each, to time the rollout alone.
    """
    sac = SACConfig(num_envs=num_envs, batch_size=args.batch_size, buffer_size=args.buffer_size,
                    hidden=tuple(args.hidden))
    return online.OnlineConfig(
        algorithm=algorithm, rollout_length=args.rollout_length, warmup_steps=1,
        disc_steps=1 if rollout_only else args.disc_steps, policy_steps=1 if rollout_only else args.policy_steps,
        disc_batch_size=args.batch_size, disc_hidden=tuple(args.hidden), sac=sac, episode_length=args.episode_length,
        iterations=args.iterations, eval_every=args.iterations, eval_episodes=max(1, args.eval_episodes),
        entropy_floor=args.entropy_floor if algorithm != "gail" else None)


def time_evaluation(program, carry, seeds: int, repeats: int):
    """(compile_s, seconds) of one evaluation point of the vmapped seeds' policies in `carry`: the rollout the
    CLIs run at every evaluation unless deferred (`program.evaluate`, eval_episodes of each kind per seed)."""
    fn = jax.jit(jax.vmap(lambda p, k: program.evaluate(p, k)[0]))
    params, keys = carry.sac.policy_params, jax.random.split(jax.random.key(1), seeds)
    compiled, compile_s = compile_seconds(fn, params, keys)
    return compile_s, median_seconds(lambda _: compiled(params, keys), None, repeats)[1]


def time_iterations(config, env, demos, seeds: int, repeats: int, evaluation: bool = False):
    """(compile_s, seconds per call, evaluation) of `config.iterations` iterations vmapped over `seeds`,
    state donated; evaluation is `time_evaluation`'s (compile_s, seconds) at the end, or None."""
    program = online.make_program(config, env, demos)
    keys = jax.random.split(jax.random.key(0), seeds)
    carry = jax.jit(jax.vmap(lambda k: program.init(k, program.data)[0]))(keys)

    def run(c):
        return jax.lax.scan(lambda c, _: (program.iteration(c, program.data)[0], None), c, None,
                            length=config.iterations)[0]

    fn = jax.jit(jax.vmap(run), donate_argnums=0)
    compiled, compile_s = compile_seconds(fn, carry)
    carry, sec = median_seconds(compiled, carry, repeats)
    return compile_s, sec, time_evaluation(program, carry, seeds, repeats) if evaluation else None


def main(argv=None):
    """Time the online iterations of the module docstring, print the table and write the JSON to --out."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ant")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--algorithms", nargs="+", default=["nail", "airl", "gail"])
    p.add_argument("--num-envs", type=positive_int, nargs="+", default=[128, 512, 2048])
    p.add_argument("--seeds", type=positive_int, nargs="+", default=[1, 4])
    p.add_argument("--rollout-length", type=positive_int, default=8)
    p.add_argument("--policy-steps", type=positive_int, default=128)
    p.add_argument("--disc-steps", type=positive_int, default=8)
    p.add_argument("--batch-size", type=positive_int, default=256)
    p.add_argument("--buffer-size", type=positive_int, default=200_000)
    p.add_argument("--hidden", type=positive_int, nargs="+", default=[256, 256])
    p.add_argument("--episode-length", type=positive_int, default=1000)
    p.add_argument("--entropy-floor", type=float, default=None,
                   help="NAIL / AIRL: the entropy floor (the nail CLI's default is minus the action dimension)")
    p.add_argument("--eval-episodes", type=nonnegative_int, default=0,
                   help="also time one evaluation point of this many episodes of each kind per seed (0: off)")
    p.add_argument("--iterations", type=positive_int, default=10, help="iterations per timed call")
    p.add_argument("--modes", nargs="+", choices=["full", "rollout"], default=["full", "rollout"],
                   help="full iterations, and/or rollout alone (one discriminator and one policy step); each "
                        "mode is a separate compile, so leave `rollout` out where device time is short")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="benchmarks/results/online_throughput.json")
    p.add_argument("--tiny", action="store_true", help="a seconds-long smoke run on the point mass")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats must be 1 or more timed calls, got {args.repeats}")
    args.modes = list(dict.fromkeys(args.modes))  # `--modes full full` would compile and time one mode twice
    if args.tiny:
        args.env, args.num_envs, args.seeds, args.hidden, args.batch_size = "pointmass", [4], [2], [16], 32
        args.buffer_size, args.policy_steps, args.disc_steps, args.iterations, args.repeats = 1000, 4, 2, 2, 1
        args.episode_length, args.rollout_length, args.modes, args.eval_episodes = 20, 4, ["full"], 2

    env = nj.envs.make_env(args.env, args.backend)
    demos = nj.load_demos(args.env)
    results = {"device": device_kind(), "jax": jax.__version__,
               "env": args.env, "backend": args.backend, "args": vars(args), "rows": []}
    print(f"device: {results['device']}, env {args.env} ({args.backend})")
    eval_head = f" {'eval s':>7} {'eval compile s':>14}" if args.eval_episodes else ""
    print(f"{'algorithm':<6} {'envs':>5} {'seeds':>5} {'mode':<9} {'env steps/s':>12} {'updates/s':>10} "
          f"{'s/iteration':>11} {'compile s':>9}{eval_head}")
    for name in args.algorithms:
        for num_envs in args.num_envs:
            for seeds in args.seeds:
                for rollout_only in [m == "rollout" for m in args.modes]:
                    cfg = make_config(name, num_envs, args, rollout_only)
                    evaluation = bool(args.eval_episodes) and not rollout_only
                    compile_s, sec, ev = time_iterations(cfg, env, demos, seeds, args.repeats, evaluation)
                    env_steps = seeds * cfg.iterations * cfg.env_steps_per_iteration
                    updates = seeds * cfg.iterations * (cfg.policy_steps + cfg.disc_steps)
                    row = dict(algorithm=name, num_envs=num_envs, seeds=seeds,
                               mode="rollout" if rollout_only else "full", env_steps_per_s=env_steps / sec,
                               updates_per_s=updates / sec, compile_s=compile_s, seconds_per_call=sec,
                               config=dict(policy_steps=cfg.policy_steps, disc_steps=cfg.disc_steps,
                                           rollout_length=cfg.rollout_length, entropy_floor=cfg.entropy_floor))
                    line = (f"{name:<6} {num_envs:>5} {seeds:>5} {row['mode']:<9} {row['env_steps_per_s']:>12,.0f} "
                            f"{row['updates_per_s']:>10,.0f} {sec / cfg.iterations:>11.4f} {compile_s:>9.1f}")
                    if ev is not None:
                        row.update(eval_compile_s=ev[0], eval_s=ev[1], eval_episodes=args.eval_episodes)
                        line += f" {ev[1]:>7.3f} {ev[0]:>14.1f}"
                    results["rows"].append(row)
                    print(line, flush=True)
                    atomic_write_json(args.out, results)
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
