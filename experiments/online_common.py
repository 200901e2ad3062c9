"""The online CLIs' flags and setup (experiments.nail, .airl, .gail); the run loop, checkpoints, resume and
output files are `experiments.common.drive`, shared with the offline CLIs."""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

import nail_jax as nj
from experiments.argtypes import nonnegative_int, positive_int
from experiments.common import Experiment, add_shared_arguments, diverged_seeds, final_scores, load_dataset
from nail_jax import online
from nail_jax.rl.sac import SACConfig

DEFAULT_ENV_STEPS = {"pointmass": 100_000}  # Brax environments: 20M
# The flags that map one-to-one onto a config field take that field's default, so the CLI and the library
# cannot drift apart; the run-shape flags (--num-envs, --policy-steps, ...) have CLI-sized defaults of their own.
_SAC = SACConfig()
_ONLINE = online.OnlineConfig()


def build_parser(algorithm: str, doc: str) -> argparse.ArgumentParser:
    """The argument parser of `python -m experiments.<algorithm>` for NAIL, AIRL and GAIL: the shared
    flags plus the online ones (--env-steps, --num-envs, --transfer, the discriminator's options).
    """
    p = argparse.ArgumentParser(prog=f"python -m experiments.{algorithm}", description=doc,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_shared_arguments(p)
    p.add_argument("--env-steps", type=positive_int, default=None,
                   help="environment steps per seed (default 20M for Brax, 100k for pointmass)")
    p.add_argument("--num-envs", type=positive_int, default=128, help="parallel environments per seed")
    p.add_argument("--rollout-length", type=positive_int, default=8,
                   help="vectorised env steps collected per iteration")
    p.add_argument("--warmup-steps", type=nonnegative_int, default=None,
                   help="vectorised random-action steps that seed the replay buffer (default: one iteration's)")
    p.add_argument("--policy-steps", type=positive_int, default=128, help="SAC gradient steps per iteration")
    p.add_argument("--bc-steps", type=nonnegative_int, default=0,
                   help="behavioural-cloning steps on the demonstrations before the first rollout (the paper's "
                        "remedy for non-overlapping support; needs expert actions)")
    p.add_argument("--disc-steps", type=positive_int, default=8, help="discriminator gradient steps per iteration")
    p.add_argument("--disc-lr", type=float, default=_ONLINE.disc_lr, help="discriminator learning rate")
    p.add_argument("--disc-window", type=positive_int, default=_ONLINE.disc_window,
                   help="iterations of agent samples the discriminator draws from (1: the fresh ones, Algorithm 1; "
                        "more: also the replay buffer's older ones, a mixture of past policies; see docs/online.md)")
    p.add_argument("--batch-size", type=positive_int, default=_SAC.batch_size,
                   help="SAC and discriminator minibatch size")
    p.add_argument("--buffer-size", type=positive_int, default=_SAC.buffer_size,
                   help="replay buffer transitions per seed")
    p.add_argument("--actor-lr", type=float, default=_SAC.actor_lr, help="policy learning rate")
    p.add_argument("--critic-lr", type=float, default=_SAC.critic_lr, help="soft Q learning rate")
    p.add_argument("--tau", type=float, default=_SAC.tau,
                   help="target critics' averaging rate in (0, 1] (smaller: the soft Q targets move more slowly)")
    p.add_argument("--gradient-penalty", type=float, default=_ONLINE.gradient_penalty_weight,
                   help="discriminator gradient-penalty weight")
    p.add_argument("--logit-penalty", type=float, default=_ONLINE.logit_penalty_weight,
                   help="weight of a drift penalty (E[l^2] over expert and agent) on the discriminator's logits, "
                        "which bounds their scale once the classes separate (0: off)")
    p.add_argument("--observation", choices=sorted(online.observations.BUILTIN), default="state_action",
                   help="what the discriminator sees: (s,a), s, or (s,s')")
    choices = online.reward_models.ESTIMATORS[algorithm]
    if len(choices) > 1:
        p.add_argument("--estimator", choices=list(choices), default=choices[0],
                       help="density-ratio estimator: BCE logits, KLIEP, or BCE logits nu(o) - w log pi~(a|s) with "
                            "w learned from --prior-weight-init (bce-prior; w = 1 is AIRL's discriminator)"
                       if algorithm == "nail"
                       else "bce: GAIL's JS discriminator; kliep: the f-GAN reverse-KL discriminator")
    if algorithm in ("nail", "airl"):
        p.add_argument("--prior-feature-floor", type=float, default=None,
                       help="with --estimator=bce-prior: floor the classifier's feature log pi~(a|s) at this many "
                            "nats (default: no floor), bounding the heavy-tailed gradient on its weight"
                       if algorithm == "nail" else
                       "floor log pi~(a|s) in the discriminator's logits nu_bar - log pi~ at this many nats "
                       "(default: no floor), so that beyond it nu_bar, not -log pi~, must separate the expert's "
                       "actions from the agent's (see docs/online.md)")
    if algorithm == "nail":
        p.add_argument("--prior-weight-init", type=float, default=_ONLINE.prior_weight_init,
                       help="with --estimator=bce-prior: the weight w on -log pi~ at the start (0: plain BCE logits; "
                            "1: AIRL's discriminator, so that the run starts as AIRL's); w is learned from there")
        p.add_argument("--prior-weight-min", type=float, default=None,
                       help="with --estimator=bce-prior: keep w at or above this (default: unbounded); near pi~ "
                            "w is the policy step's entropy temperature, which a falling w lowers")
    if algorithm == "airl":
        p.add_argument("--disentangled", action="store_true", help="nu_bar = f(s) + gamma h(s') - h(s)")
        p.add_argument("--entropy-weight", type=_entropy_weight, default=_ONLINE.entropy_weight,
                       help="the temperature alpha on -log pi in the policy step: a positive number (1: AIRL's "
                            "entropy-regularised problem; less: a sharper policy than the expert's at the fixed "
                            "point) or 'auto' (tuned toward minus the action dimension, as GAIL's; see docs/online.md)")
    p.add_argument("--fixed-horizon", action="store_true",
                   help="train in environments without early termination (episodes end only at the time limit), "
                        "so that a negative learned reward cannot be escaped by falling; evaluation keeps it")
    p.add_argument("--truncate-termination", action="store_true",
                   help="train with an early termination stored as a time limit instead: the episode resets there "
                        "and its last step is bootstrapped from s', so a fall neither ends the value at 0 nor "
                        "goes on from the fallen state; evaluation keeps the termination")
    p.add_argument("--absorbing", action="store_true",
                   help="DAC's absorbing states instead: termination stays, a terminal transition of the agent or "
                        "the expert leads into an absorbing state, and the discriminator learns its reward")
    if algorithm != "gail":
        p.add_argument("--entropy-floor", type=_entropy_floor, default="auto" if algorithm == "nail" else "none",
                       help="keep the policy's entropy above this many nats with a tuned multiplier on -log pi: a "
                            "number, 'auto' (minus the action dimension) or 'none'; NAIL's unstructured estimator "
                            "lets the entropy collapse without it")
        p.add_argument("--floor-multiplier", choices=("log", "linear"), default=_ONLINE.entropy_floor_multiplier,
                       help="the entropy floor's multiplier beta: 'log' (Adam on log beta: it can sink to ~0 above "
                            "the floor and then rise too slowly) or 'linear' (Adam on beta, projected onto beta >= 0)")
    if algorithm == "nail":
        p.add_argument("--kl-weight", type=float, default=_ONLINE.kl_weight,
                       help="weight >= 1 on KL(pi || pi~) in the policy step (1: Algorithm 1; more: shorter, "
                            "proximal steps with the same fixed points; from 1/(1 - gamma) on the objective is a "
                            "true lower bound; see README)")
    p.add_argument("--eval-every", type=positive_int, default=None,
                   help="iterations between evaluations (default: ~20 in all)")
    p.add_argument("--transfer", action="store_true",
                   help="afterwards, train a fresh policy on the frozen learned reward for as many env steps and "
                        "report its true return")
    return p


def _entropy_floor(text: str) -> float | str | None:
    if text in ("auto", "none"):
        return None if text == "none" else text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of nats, 'auto' or 'none', got {text!r}") from None


def _entropy_weight(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'auto', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'auto', got {text!r}")
    return value


def make_config(algorithm: str, args, env_name: str, ds, act_dim: int) -> online.OnlineConfig:
    """The `OnlineConfig` of an online CLI run: iterations from --env-steps / (--num-envs x
    --rollout-length), evaluation every --eval-every iterations (default: 20 points).
    """
    # The count flags are positive_int, so `or` below only replaces a flag that was not given (None).
    env_steps = args.env_steps or DEFAULT_ENV_STEPS.get(env_name, 20_000_000)
    per_iter = args.num_envs * args.rollout_length
    iterations = max(1, env_steps // per_iter)
    eval_every = args.eval_every or max(1, iterations // 20)
    iterations = max(eval_every, iterations // eval_every * eval_every)
    episode_length = args.episode_length or ds.metadata.get("episode_length") or nj.envs.default_episode_length(env_name)
    floor = getattr(args, "entropy_floor", None)
    sac = SACConfig(num_envs=args.num_envs, batch_size=args.batch_size, buffer_size=args.buffer_size,
                    gamma=args.gamma, actor_lr=args.actor_lr, critic_lr=args.critic_lr, tau=args.tau,
                    hidden=tuple(args.hidden))
    return online.OnlineConfig(
        algorithm=algorithm, estimator=getattr(args, "estimator", "bce"), observation=args.observation,
        disentangled=getattr(args, "disentangled", False), iterations=iterations,
        rollout_length=args.rollout_length,
        warmup_steps=args.rollout_length if args.warmup_steps is None else args.warmup_steps, bc_steps=args.bc_steps,
        fixed_horizon=args.fixed_horizon, truncate_termination=args.truncate_termination, absorbing=args.absorbing,
        entropy_floor=-float(act_dim) if floor == "auto" else floor,
        entropy_floor_multiplier=getattr(args, "floor_multiplier", _ONLINE.entropy_floor_multiplier),
        disc_steps=args.disc_steps, disc_window=args.disc_window,
        kl_weight=getattr(args, "kl_weight", _ONLINE.kl_weight),
        entropy_weight=getattr(args, "entropy_weight", _ONLINE.entropy_weight),
        disc_batch_size=args.batch_size, disc_lr=args.disc_lr, disc_hidden=tuple(args.hidden),
        gradient_penalty_weight=args.gradient_penalty, logit_penalty_weight=args.logit_penalty,
        prior_feature_floor=getattr(args, "prior_feature_floor", None),
        prior_weight_init=getattr(args, "prior_weight_init", _ONLINE.prior_weight_init),
        prior_weight_min=getattr(args, "prior_weight_min", None),
        policy_steps=args.policy_steps,
        sac=sac, eval_every=eval_every, eval_episodes=args.eval_episodes, episode_length=int(episode_length),
        matmul_precision=args.matmul_precision, deferred_eval=args.deferred_eval)


def setup(algorithm: str, args) -> Experiment:
    """The `Experiment` of an online CLI run: dataset, env, config, the chunked program and its summary
    fields (env steps/s, gradient updates/s, reward-transfer returns with --transfer).
    """
    ds, env_name, env = load_dataset(args)
    config = make_config(algorithm, args, env_name, ds, env.action_size)
    program = online.make_program(config, env, ds)
    expert, random_ = ds.metadata.get("expert_return_mean"), ds.metadata.get("random_return")
    print(f"{config.iterations} iterations of {config.env_steps_per_iteration} env steps "
          f"({config.sac.num_envs} envs x {config.rollout_length}), {config.disc_steps} discriminator and "
          f"{config.policy_steps} policy steps each; evaluation every {config.eval_every}")

    def summary(metrics, wall_s, carry):
        last = lambda f: np.asarray(getattr(metrics, f))[:, -1]
        env_steps = int(last("env_steps").max())
        return {"env_steps": env_steps, "gradient_steps": int(last("gradient_steps").max()),
                "env_steps_per_s": float(last("env_steps").sum() / wall_s),
                "gradient_updates_per_s": float(last("gradient_steps").sum() / wall_s),
                "final_reward_std": float(np.nanmean(last("reward_std"))),
                "final_disc_accuracy": float(np.nanmean(last("disc_accuracy"))),
                "diverged_seeds": diverged_seeds(metrics, "env step")}

    def transfer_and_report(carry, out):
        transfer = online.make_transfer(config, env, ds)
        fn = jax.jit(jax.vmap(transfer))
        keys = jax.random.split(jax.random.key(args.seed + 1), args.num_seeds)
        frozen = (carry.disc_params, carry.pi_tilde_params)
        t0 = time.perf_counter()
        compiled = fn.lower(keys, frozen).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        _, m = jax.block_until_ready(compiled(keys, frozen))
        run_s = time.perf_counter() - t0
        returns = np.asarray(m.stochastic_return)  # [seeds, evaluations]
        scores = final_scores(returns[:, -1], expert, random_)
        curve = returns.tolist()
        print(f"reward transfer: fresh policy on the frozen learned reward reached {scores['final_return_mean']:.2f} "
              f"(normalised {scores['normalized_score']:.3f}); run {run_s:.1f} s + compile {compile_s:.1f} s")
        return {"transfer": {"diverged_seeds": diverged_seeds(m, "env step", "reward-transfer seeds"), **scores,
                             "returns_per_eval": curve, "env_steps": np.asarray(m.env_steps)[0].tolist(),
                             "wall_time_s": run_s, "compile_time_s": compile_s}}

    finish = transfer_and_report if args.transfer else None

    cfg = dataclasses.asdict(config)
    cfg["observation"] = str(config.observation)
    return Experiment(program, ds, env_name, cfg, online.OnlineMetrics, "env_steps", summary, finish)


def main(algorithm: str, doc: str, argv=None) -> int:
    """Run the online CLI for `algorithm` ('nail', 'airl' or 'gail'); returns the exit code."""
    from experiments.common import run

    return run(algorithm, doc, argv, parser=build_parser(algorithm, doc), setup=setup)
