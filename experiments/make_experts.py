"""Make expert demonstrations in the project's .npz format.

    python -m experiments.make_experts --env=pointmass   # the bundled quick-start demos (analytic expert)

The pointmass expert is a PD controller. Trained experts for the Brax tasks (ant, hopper, walker2d,
halfcheetah) are not part of this release yet: pass your own demonstrations with --env=PATH.npz.
"""
from __future__ import annotations

import argparse
import shlex
import sys

import jax

from nail_jax import data, envs, experts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="pointmass", help="environment name (only 'pointmass' has a built-in expert)")
    p.add_argument("--num-trajectories", type=int, default=50, help="number of demonstrations (default 50)")
    p.add_argument("--episode-length", type=int, default=None, help="steps per trajectory (default: the env's)")
    p.add_argument("--noise-std", type=float, default=0.1, help="std of the expert's Gaussian action noise")
    p.add_argument("--deterministic", action="store_true", help="record the noiseless expert")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed")
    p.add_argument("--output", default=None, help="output .npz (default: the bundled package data path)")
    args = p.parse_args(argv)
    if args.env != "pointmass":
        p.error(f"--env={args.env}: no built-in expert for this environment yet; only 'pointmass' is supported. "
                "Record demonstrations with nail_jax.experts.collect_demonstrations and your own policy.")
    env = envs.make_env(args.env)
    T = args.episode_length or envs.default_episode_length(args.env)
    key = jax.random.key(args.seed)
    k_demo, k_rand = jax.random.split(key)
    act = experts.pointmass_expert(0.0 if args.deterministic else args.noise_std)
    meta = {"env": args.env, "backend": "jax", "source": "nail_jax.experts.pointmass_expert", "seed": args.seed,
            "policy": "deterministic" if args.deterministic else "stochastic",
            "command": "python -m experiments.make_experts " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))}
    ds = experts.collect_demonstrations(env, act, k_demo, args.num_trajectories, T, meta)
    ds.metadata["random_return"] = experts.random_policy_return(env, k_rand, args.num_trajectories, T)
    out = args.output or data.bundled_path(args.env)
    data.save(ds, out)
    m = ds.metadata
    print(f"wrote {out}: {len(ds)} transitions, expert return {m['expert_return_mean']:.2f} "
          f"+- {m['expert_return_std']:.2f}, random return {m['random_return']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
