"""NAIL's learned reward on upright and on flipped halfcheetah states (CPU, MJX).

    python docs/flip_reward.py RUN_DIR CHECKPOINT POLICY [POLICY ...]

Rebuilds the program of the NAIL run in RUN_DIR (its config.json), loads the discriminator and the frozen
snapshot pi~ of seed 0 from CHECKPOINT (that run's checkpoint.msgpack as it was written after some evaluation
point, e.g. copied while the run went on), and prints NAIL's reward per step, r_lb = log q/p~ + log pi~(a|s)
(Eq. lower_bound_reward; log q/p~ the discriminator's logit), with its two terms, on the demonstrations and on
four stochastic episodes of each POLICY (a policy file such as eval_policies/NNNNN.msgpack), split into upright
steps and upside-down ones (|torso pitch| > pi/2): does the policy flip because the reward it is trained on
rates the flipped states above its own? README's "Without the two flipped demonstrations" has the answer for
one seed (CPU, about 2 minutes a call).
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from halfcheetah_posture import EPISODES, make_rollouts, policy_file
from nail_jax import envs
from nail_jax.online.reward_models import Samples
from nail_jax.online.train import _samples  # training's view of transitions
from run_checkpoint import load


def learned_reward(run_dir: str, ckpt: str):
    """(env, `terms(samples) -> (log q/p~, log pi~)` of seed 0 in `ckpt`, the env step it was written at,
    the demonstrations as Samples)."""
    run = load(run_dir, ckpt, "nail")
    program = run.experiment.program
    disc, pi_tilde = (jax.tree.map(lambda x: x[0], t) for t in (run.carry.disc_params, run.carry.pi_tilde_params))
    rm = program.reward_model
    terms = jax.jit(lambda b: (rm.reward(disc, b, pi_tilde), rm.log_prior(pi_tilde, b.obs, b.action)))
    d = program.data
    return (envs.make_env(run.experiment.env_name, run.args.backend), terms, run.env_step,
            _samples(d))


def line(name: str, terms, b: Samples, upside: np.ndarray) -> str:
    log_ratio, log_prior = (np.asarray(t) for t in terms(b))
    parts = []
    for label, m in (("upright", ~upside), ("upside down", upside)):
        if m.any():
            parts.append(f"{label} ({m.mean():.0%} of steps): r_lb {np.mean(log_ratio[m] + log_prior[m]):.2f} = "
                         f"log q/p~ {np.mean(log_ratio[m]):.2f} + log pi~ {np.mean(log_prior[m]):.2f}")
    return f"{name}: " + "; ".join(parts)


def main(argv: list[str]) -> None:
    if len(argv) < 3:
        raise SystemExit(__doc__.split("\n\n")[1])
    run_dir, ckpt, policies = argv[0], argv[1], argv[2:]
    env, terms, step, demos = learned_reward(run_dir, ckpt)
    print(f"reward of {ckpt} (written at env step {step})")
    print(line("demonstrations", terms, demos, np.abs(np.asarray(demos.obs)[:, 1]) > np.pi / 2), flush=True)
    net = policy_file(policies[0])[0]
    rollouts = make_rollouts(env, net)
    for path in policies:
        ep = rollouts(policy_file(path)[1], jax.random.split(jax.random.key(0), EPISODES))
        flat = lambda x: jnp.asarray(x.reshape((-1,) + x.shape[2:]))
        b = Samples(flat(ep.obs), flat(ep.action), flat(ep.next_obs), jnp.zeros(ep.reward.size, bool))
        upside = np.abs(ep.obs[:, :, 1].reshape(-1)) > np.pi / 2
        print(line(f"{path} (returns {', '.join(f'{r:.0f}' for r in ep.reward.sum(1))})", terms, b, upside),
              flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
