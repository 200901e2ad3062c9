"""Worked example: imitation in a Gymnasium MuJoCo task with nail_jax, on a CPU.

  1. record demonstrations in Gymnasium's Hopper-v5 from a policy this project trained (the SAC expert
     that `experiments.make_experts` trained on Brax's hopper, shipped in nail_jax/demos; the two
     hoppers share their observation layout and action bounds);
  2. train O-NAIL on them (BC warm start, then critic / actor iterations) with `nail_jax.make_train`;
  3. evaluate the BC warm start and the O-NAIL policy in Gymnasium.

    python examples/gymnasium_hopper.py                  # about 3 minutes on 2 CPU cores
    python examples/gymnasium_hopper.py --num-demos 4 --iterations 20 --out runs/gym-hopper
"""
from __future__ import annotations

import argparse
import os

import jax
import numpy as np

import nail_jax as nj
from experiments.argtypes import nonnegative_int, positive_int
from nail_jax.envs.gymnasium import collect_demonstrations, evaluate


def main(argv=None):
    """Collect demonstrations in a Gymnasium MuJoCo env, train O-NAIL on them and evaluate in Gymnasium."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--num-demos", type=positive_int, default=10)
    p.add_argument("--iterations", type=positive_int, default=10)
    p.add_argument("--critic-steps", type=positive_int, default=200)
    p.add_argument("--actor-steps", type=positive_int, default=2000)
    p.add_argument("--eval-episodes", type=positive_int, default=5)
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--out", default="runs/gymnasium-hopper")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    expert = nj.load_policy(os.path.join(os.path.dirname(nj.data.bundled_path("hopper")), "hopper_expert.msgpack"))
    demos = collect_demonstrations(args.env, expert, num_episodes=args.num_demos, seed=args.seed,
                                   metadata={"expert": "nail_jax/demos/hopper_expert.msgpack"})
    nj.data.save(demos, os.path.join(args.out, "demos.npz"))
    t = demos.transitions
    print(f"{args.env}: {args.num_demos} demos, {len(demos)} transitions, expert return "
          f"{demos.metadata['expert_return_mean']:.1f} +- {demos.metadata['expert_return_std']:.1f}, "
          f"{int(t.terminated.sum())} ended by a fall")

    config = nj.TrainConfig(algorithm="onail",
                            algo=nj.ONAILConfig(critic_steps=args.critic_steps, actor_steps=args.actor_steps),
                            bc=nj.BCConfig(max_steps=20_000), iterations=args.iterations, eval_every=args.iterations)
    train = nj.make_train(config, demos)  # no JAX env: evaluation happens in Gymnasium below
    program = train.program
    carry, _ = jax.jit(program.init)(jax.random.key(args.seed), program.data)
    bc_params = carry.state.policy_params
    state, _ = jax.jit(train)(jax.random.key(args.seed))

    alg = program.algorithm
    rows = []
    for name, params in (("BC warm start", bc_params), ("O-NAIL", state.policy_params)):
        path = os.path.join(args.out, f"{name.split()[0].lower()}_policy.msgpack")
        nj.io.save_policy(path, params, program.normalizer, alg.policy.act_dim, alg.policy.hidden)
        r = evaluate(args.env, nj.load_policy(path), num_episodes=args.eval_episodes, seed=1000 + args.seed)
        rows.append((name, float(np.mean(r)), float(np.std(r))))
    print(f"{'policy':<14} {'return (stochastic, ' + str(args.eval_episodes) + ' episodes)':>34}")
    print(f"{'expert':<14} {demos.metadata['expert_return_mean']:>26.1f} +- {demos.metadata['expert_return_std']:.1f}")
    for name, m, s in rows:
        print(f"{name:<14} {m:>26.1f} +- {s:.1f}")
    print(f"wrote {args.out}/{{demos.npz, bc_policy.msgpack, o-nail_policy.msgpack}}")


if __name__ == "__main__":
    main()
