"""Make expert demonstrations in the project's .npz format.

    python -m experiments.make_experts --env=pointmass                        # analytic PD expert (bundled)
    python -m experiments.make_experts --env=halfcheetah --trainer=sac --env-steps=1000000 --output-dir=experts/
    python -m experiments.make_experts --env=halfcheetah --from-params=experts/halfcheetah_expert.msgpack

With --trainer=sac an expert is trained with the project's SAC on the Brax environment (checkpointed
after every evaluation, so --resume continues it), its policy is saved, and demonstrations are rolled out.
--from-params skips training and rolls out a saved expert.
"""
from __future__ import annotations

import argparse
import os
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
    p.add_argument("--backend", default="mjx", help="Brax physics backend")
    p.add_argument("--trainer", choices=["sac"], default=None, help="train an expert first (Brax envs)")
    p.add_argument("--env-steps", type=int, default=1_000_000, help="SAC environment steps")
    p.add_argument("--num-envs", type=int, default=4, help="SAC parallel environments")
    p.add_argument("--eval-every", type=int, default=50_000, help="env steps between expert evaluations")
    p.add_argument("--output-dir", default="experts", help="where the trained expert and its log go")
    p.add_argument("--resume", action="store_true", help="continue SAC training from --output-dir's checkpoint")
    p.add_argument("--from-params", default=None, help="roll out this saved expert policy (.msgpack) instead")
    args = p.parse_args(argv)
    command = "python -m experiments.make_experts " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    env = envs.make_env(args.env, args.backend)
    T = args.episode_length or envs.default_episode_length(args.env)
    key = jax.random.key(args.seed)
    k_demo, k_rand = jax.random.split(key)
    meta = {"env": args.env, "backend": "jax" if args.env == "pointmass" else args.backend, "seed": args.seed,
            "policy": "deterministic" if args.deterministic else "stochastic", "command": command}
    if args.trainer == "sac":
        args.from_params = train_sac_expert(args, env, T)
    if args.from_params:
        from nail_jax.io import load_policy

        policy = load_policy(args.from_params)
        act = (lambda obs, k: policy(obs)) if args.deterministic else (lambda obs, k: policy(obs, k))
        meta["source"] = f"expert policy {os.path.basename(args.from_params)}"
        meta["expert_training"] = _training_record(args.from_params, args.env)
        meta.update(_versions())
    elif args.env == "pointmass":
        act = experts.pointmass_expert(0.0 if args.deterministic else args.noise_std)
        meta["source"] = "nail_jax.experts.pointmass_expert"
    else:
        p.error(f"--env={args.env}: pass --trainer=sac to train an expert, or --from-params=EXPERT.msgpack")
    ds = experts.collect_demonstrations(env, act, k_demo, args.num_trajectories, T, meta)
    ds.metadata["random_return"] = experts.random_policy_return(env, k_rand, args.num_trajectories, T)
    analytic = args.env == "pointmass" and not (args.trainer or args.from_params)
    out = args.output or (data.bundled_path(args.env) if analytic else f"{args.output_dir}/{args.env}.npz")
    data.save(ds, out)
    m = ds.metadata
    print(f"wrote {out}: {len(ds)} transitions, expert return {m['expert_return_mean']:.2f} "
          f"+- {m['expert_return_std']:.2f}, random return {m['random_return']:.2f}")
    return 0


def _training_record(params_path: str, env_name: str) -> dict:
    """What the expert file says about its training, plus the last line of its SAC log if one lies beside it."""
    import json

    from flax import serialization

    with open(params_path, "rb") as f:
        rec = json.loads(serialization.msgpack_restore(f.read())["meta"])
    log = os.path.join(os.path.dirname(params_path), f"{env_name}_sac_log.jsonl")
    if os.path.exists(log):
        with open(log) as f:
            last = json.loads(f.read().strip().splitlines()[-1])
        rec.update(train_env_steps=last["env_steps"], train_wall_s=last["wall_s"], train_device="CPU"
                   if jax.devices()[0].platform == "cpu" else jax.devices()[0].device_kind)
    return rec


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for name in ("brax", "mujoco", "mujoco-mjx", "jax"):
        try:
            out[f"{name.replace('-', '_')}_version"] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


def train_sac_expert(args, env, episode_length) -> str:
    """Train with SAC in chunks (checkpointed), log each evaluation, save the policy; return its path."""
    import json
    import time

    from nail_jax import checkpoint, io as nio
    from nail_jax.experts_sac import make_expert_program
    from nail_jax.rl.sac import SACConfig

    os.makedirs(args.output_dir, exist_ok=True)
    cfg = SACConfig(num_envs=args.num_envs, episode_length=episode_length, updates_per_iteration=args.num_envs)
    prog = make_expert_program(env, cfg, args.env_steps, eval_every_env_steps=args.eval_every)
    init, chunk = jax.jit(prog.init), jax.jit(prog.chunk, donate_argnums=0)
    ckpt = os.path.join(args.output_dir, f"{args.env}_sac_checkpoint.msgpack")
    log_path = os.path.join(args.output_dir, f"{args.env}_sac_log.jsonl")
    t0 = time.perf_counter()
    key = jax.random.key(args.seed)
    done = 0
    if args.resume and os.path.exists(ckpt):
        # The checkpoint only needs the state's structure; running the random warm-up again would be wasted.
        state, extra = checkpoint.load(ckpt, jax.eval_shape(prog.init, key))
        done = int(extra["chunks_done"])
    else:
        state = init(key)
    print(f"SAC expert on {args.env}: {prog.num_chunks} chunks of {prog.env_steps_per_chunk} env steps", flush=True)
    for i in range(done, prog.num_chunks):
        state, (r_s, r_d, m) = chunk(state)
        rec = {"chunk": i + 1, "env_steps": int(state.env_steps), "return_stochastic": float(r_s),
               "return_deterministic": float(r_d), "wall_s": time.perf_counter() - t0,
               **{k: float(v) for k, v in m.items()}}
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)
        checkpoint.save(ckpt, state, {"chunks_done": i + 1})
        path = os.path.join(args.output_dir, f"{args.env}_expert.msgpack")
        nio.save_policy(path, state.policy_params, data.Normalizer.identity(env.observation_size), env.action_size,
                        cfg.hidden, {"env": args.env, "env_steps": int(state.env_steps), "trainer": "sac",
                                     "train_command": " ".join(["python -m experiments.make_experts"] + sys.argv[1:]),
                                     "return_deterministic": float(r_d), "log_std_max": cfg.log_std_max})
    return os.path.join(args.output_dir, f"{args.env}_expert.msgpack")


if __name__ == "__main__":
    sys.exit(main())
