"""Make expert demonstrations in the project's .npz format.

    python -m experiments.make_experts --env=pointmass                        # analytic PD expert (bundled)
    python -m experiments.make_experts --env=halfcheetah --trainer=sac --env-steps=1000000 --output-dir=experts/
    python -m experiments.make_experts --env=halfcheetah --from-params=experts/halfcheetah_expert.msgpack

With --trainer=sac or --trainer=ppo an expert is trained with the project's SAC or PPO on the Brax environment
(checkpointed after every chunk, so --resume continues it), its policy is saved, and demonstrations are rolled
out. SAC is sample-efficient and trained the CPU experts; PPO with thousands of environments suits a GPU:

    python -m experiments.make_experts --env=ant --trainer=ppo --env-steps=30000000 --num-envs=4096 \\
        --unroll-length=20 --reward-scale=10 --eval-every=5000000 --output-dir=experts/
--from-params skips training and rolls out a saved expert.
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys
from typing import Callable, NamedTuple

import jax

from experiments.argtypes import nonnegative_int, positive_int
from experiments.common import BACKEND_HELP, device_kind
from nail_jax import data, envs, experts
from nail_jax.errors import NailError


def main(argv=None) -> int:
    """Train an expert (--trainer), or load one (--from-params), and roll out its demonstrations to .npz."""
    p = argparse.ArgumentParser(prog="python -m experiments.make_experts", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="pointmass", help="environment name (only 'pointmass' has a built-in expert)")
    p.add_argument("--num-trajectories", type=positive_int, default=50, help="number of demonstrations (default 50)")
    p.add_argument("--episode-length", type=positive_int, default=None,
                   help="steps per trajectory (default: the env's)")
    p.add_argument("--noise-std", type=float, default=0.1, help="std of the expert's Gaussian action noise")
    p.add_argument("--deterministic", action="store_true", help="record the noiseless expert")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="PRNG seed")
    p.add_argument("--output", default=None, help="output .npz (default: the bundled package data path)")
    p.add_argument("--backend", default="mjx", choices=list(envs.BRAX_BACKENDS), help=BACKEND_HELP)
    p.add_argument("--trainer", choices=["sac", "ppo"], default=None,
                   help="train an expert first: sac (sample-efficient, CPU) or ppo (thousands of envs, GPU)")
    p.add_argument("--env-steps", type=positive_int, default=1_000_000, help="training environment steps")
    p.add_argument("--num-envs", type=positive_int, default=None,
                   help="parallel environments (default: sac 4, ppo 2048)")
    p.add_argument("--updates-per-iteration", type=positive_int, default=None,
                   help="SAC: gradient steps per iteration of --num-envs env steps (default --num-envs: one each)")
    p.add_argument("--eval-every", type=positive_int, default=50_000,
                   help="env steps per logged, checkpointed chunk (SAC also evaluates there)")
    p.add_argument("--unroll-length", type=positive_int, default=20, help="PPO: steps per environment per iteration")
    p.add_argument("--discount", type=float, default=0.97, help="PPO: discount gamma")
    p.add_argument("--entropy-cost", type=float, default=1e-2, help="PPO: entropy bonus weight")
    p.add_argument("--learning-rate", type=float, default=3e-4, help="PPO: Adam step size")
    p.add_argument("--reward-scale", type=float, default=1.0, help="PPO: reward multiplier")
    p.add_argument("--output-dir", default="experts", help="where the trained expert and its log go")
    p.add_argument("--resume", action="store_true", help="continue SAC training from --output-dir's checkpoint")
    p.add_argument("--from-params", default=None, help="roll out this saved expert policy (.msgpack) instead")
    args = p.parse_args(argv)
    try:
        return _make(p, args, argv)
    except NailError as e:  # a bad environment, backend, expert file or resume: one line, as the other CLIs
        print(f"error: {e}", file=sys.stderr)
        return 2


def _make(p: argparse.ArgumentParser, args, argv) -> int:
    command = "python -m experiments.make_experts " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    env = envs.make_env(args.env, args.backend)
    T = args.episode_length or envs.default_episode_length(args.env)
    key = jax.random.key(args.seed)
    k_demo, k_rand = jax.random.split(key)
    meta = {"env": args.env, "backend": "jax" if args.env == "pointmass" else args.backend, "seed": args.seed,
            "policy": "deterministic" if args.deterministic else "stochastic", "command": command}
    if args.trainer:
        args.from_params = train_expert(args, env, T)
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
        p.error(f"--env={args.env}: pass --trainer=sac or --trainer=ppo to train an expert, or --from-params=EXPERT.msgpack")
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

    from nail_jax.io import read_msgpack

    rec = json.loads(read_msgpack(params_path, "from_params", "pass an expert's .msgpack",
                                  "the file is incomplete; copy it again")["meta"])
    log = os.path.join(os.path.dirname(params_path), f"{env_name}_{rec.get('trainer', 'sac')}_log.jsonl")
    if os.path.exists(log):
        with open(log) as f:
            lines = [json.loads(line) for line in f.read().strip().splitlines()]
        last = lines[-1]
        # Older logs did not record their device; they were all made on the CPU.
        rec.update(train_env_steps=last["env_steps"], train_wall_s=last["wall_s"],
                   train_device=last.get("device", "CPU"), train_segments=device_segments(lines))
    return rec


def device_segments(log: list[dict]) -> list[dict]:
    """Consecutive chunks of a training log on the same device, merged: [{device, chunks, env_steps, wall_s}],
    steps and wall time per segment (a resumed run's log continues the cumulative counts)."""
    segments, steps, wall = [], 0, 0.0
    for rec in log:
        device = rec.get("device", "CPU")
        d_steps, d_wall = rec["env_steps"] - steps, rec["wall_s"] - wall
        steps, wall = rec["env_steps"], rec["wall_s"]
        if segments and segments[-1]["device"] == device:
            seg = segments[-1]
            seg.update(chunks=seg["chunks"] + 1, env_steps=seg["env_steps"] + d_steps, wall_s=seg["wall_s"] + d_wall)
        else:
            segments.append({"device": device, "chunks": 1, "env_steps": d_steps, "wall_s": d_wall})
    return segments


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for name in ("brax", "mujoco", "mujoco-mjx", "jax"):
        try:
            out[f"{name.replace('-', '_')}_version"] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


class Trainer(NamedTuple):
    """What the shared training loop needs from an RL trainer (SAC or PPO) to run, log and checkpoint it."""

    name: str
    hidden: tuple
    log_std_max: float
    num_chunks: int
    init: Callable  # key -> state
    chunk: Callable  # state -> (state, {metric: scalar})   (jitted, state donated)
    saved: Callable  # state -> the pytree a checkpoint keeps
    restore: Callable  # (saved pytree, key) -> state
    policy: Callable  # state -> (policy params, Normalizer)


def _sac_trainer(args, env, episode_length) -> Trainer:
    import optax

    from nail_jax.experts_sac import make_expert_program
    from nail_jax.rl.sac import SACConfig

    n = args.num_envs or 4
    cfg = SACConfig(num_envs=n, episode_length=episode_length, updates_per_iteration=args.updates_per_iteration or n)
    prog = make_expert_program(env, cfg, args.env_steps, eval_every_env_steps=args.eval_every)
    identity = data.Normalizer.identity(env.observation_size)

    def chunk(state):
        state, (r_s, r_d, m) = prog.chunk(state)
        return state, {"env_steps": state.env_steps, "gradient_steps": optax.tree_utils.tree_get(state.q_opt, "count"),
                       "return_stochastic": r_s, "return_deterministic": r_d, **m}

    return Trainer("sac", cfg.hidden, cfg.log_std_max, prog.num_chunks, jax.jit(prog.init),
                   jax.jit(chunk, donate_argnums=0), lambda s: s, lambda tree, key: tree,
                   lambda s: (s.policy_params, identity))


def _ppo_trainer(args, env, episode_length) -> Trainer:
    from nail_jax.rl.ppo import PPOConfig, make_ppo

    cfg = PPOConfig(num_envs=args.num_envs or 2048, episode_length=episode_length, unroll_length=args.unroll_length,
                    gamma=args.discount, entropy_cost=args.entropy_cost, lr=args.learning_rate,
                    reward_scale=args.reward_scale)
    ppo = make_ppo(cfg, env)
    per_iter = cfg.num_envs * cfg.unroll_length
    iters = max(1, args.eval_every // per_iter)
    num_chunks = max(1, args.env_steps // (iters * per_iter))

    def chunk(state):
        state, ms = jax.lax.scan(lambda s, _: ppo.iteration(s), state, None, length=iters)
        m = {k: v.mean() for k, v in ms.items() if k != "train_return"}
        return state, {"env_steps": state.learner.env_steps, "return_train": ms["train_return"][-1], **m}

    # Environments are not checkpointed (they are large and PPO needs no history): a resumed run resets them.
    # The reset is jitted like init: run eagerly, MJX's state shares buffers between leaves (qpos and q), which
    # the chunk's buffer donation rejects ("donate the same buffer twice"); a jitted output owns its buffers.
    return Trainer("ppo", cfg.hidden, cfg.log_std_max, num_chunks, jax.jit(ppo.init), jax.jit(chunk, donate_argnums=0),
                   lambda s: (s.learner, s.key), jax.jit(lambda tree, key: ppo.reset_envs(tree[0], tree[1])),
                   lambda s: (s.learner.policy_params, ppo.normalizer(s.learner.obs_stats)))


def _last_logged_wall(log_path: str) -> float:
    """Training wall time so far, from the log (checkpoints written before it was recorded there)."""
    import json

    if not os.path.exists(log_path):
        return 0.0
    with open(log_path) as f:
        lines = f.read().strip().splitlines()
    return float(json.loads(lines[-1])["wall_s"]) if lines else 0.0


def train_expert(args, env, episode_length) -> str:
    """Train with `--trainer` in chunks (checkpointed after each), log each chunk, save the policy; return its path."""
    import json
    import time

    from nail_jax import checkpoint, io as nio

    os.makedirs(args.output_dir, exist_ok=True)
    tr = (_sac_trainer if args.trainer == "sac" else _ppo_trainer)(args, env, episode_length)
    ckpt = os.path.join(args.output_dir, f"{args.env}_{tr.name}_checkpoint.msgpack")
    log_path = os.path.join(args.output_dir, f"{args.env}_{tr.name}_log.jsonl")
    policy_path = os.path.join(args.output_dir, f"{args.env}_expert.msgpack")
    key = jax.random.key(args.seed)
    done = 0
    t0 = time.perf_counter()
    if args.resume and os.path.exists(ckpt):
        # The checkpoint only needs the state's structure; running the trainer's initialisation would be wasted.
        saved, extra = checkpoint.load(ckpt, tr.saved(jax.eval_shape(tr.init, key)))
        state, done = tr.restore(saved, jax.random.fold_in(key, int(extra["chunks_done"]))), int(extra["chunks_done"])
        t0 -= float(extra["wall_s"]) if "wall_s" in extra else _last_logged_wall(log_path)
    else:
        state = tr.init(key)
    device = device_kind()
    print(f"{tr.name.upper()} expert on {args.env} ({device}): {tr.num_chunks} chunks", flush=True)
    counts = ("env_steps", "gradient_steps")  # logged as ints, the rest as floats
    for i in range(done, tr.num_chunks):
        state, m = tr.chunk(state)
        rec = {"chunk": i + 1, **{k: (int(v) if k in counts else float(v)) for k, v in m.items()},
               "wall_s": time.perf_counter() - t0, "device": device}
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)
        checkpoint.save(ckpt, tr.saved(state), {"chunks_done": i + 1, "wall_s": rec["wall_s"]})
        params, norm = tr.policy(state)
        nio.save_policy(policy_path, params, norm, env.action_size, tr.hidden,
                        {"env": args.env, "env_steps": rec["env_steps"], "trainer": tr.name,
                         "train_command": " ".join(["python -m experiments.make_experts"] + sys.argv[1:]),
                         "log_std_max": tr.log_std_max,
                         **{k: rec[k] for k in ("return_deterministic", "return_train") if k in rec}})
    return policy_path


if __name__ == "__main__":
    sys.exit(main())
