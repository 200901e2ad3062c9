"""What an online run's learned reward pays for, feature by feature, on the agent's latest states (CPU).

    python docs/reward_features.py RUN_DIR [CHECKPOINT] [ROWS]

Rebuilds the NAIL, AIRL or GAIL run in RUN_DIR (its config.json), loads every seed from CHECKPOINT (default: the
run's checkpoint.msgpack) and takes the ROWS (default 65536) replay rows written last: the agent's latest
transitions (s, a, s'). On them it evaluates r(s, a, s'), the reward the run's SAC trains on (`RewardModel.reward`
with the frozen discriminator and pi~; AIRL's nu_bar, NAIL's r_adv, GAIL's adversarial reward), and prints per seed:

- r's mean on those rows and on as many expert transitions, and r's correlation with the environment's own reward
  on the agent's rows (which the replay buffer keeps beside them): does the learned reward rank the agent's
  transitions as the task does?
- for each observation feature j, the agent's mean of it in expert standard deviations from the expert's mean, and
  the mean change of r when feature j of s and of s' is set to the expert's mean on every row, all else kept: what
  the reward would pay the agent for matching the expert in that one feature. The ten largest are printed.
- log pi~(a|s), the snapshot policy's log-density, at the agent's and at the expert's actions: AIRL's logits are
  nu_bar - log pi~, so where pi~ is narrow the expert's actions are improbable under it and -log pi~ alone can
  separate the classes, leaving nu_bar (the reward) free to rank them either way.
- on ant, where the agent's rows stand: the share with the torso's height below the task's healthy range (0.2,
  a state the task ends in), below the floor (z < 0: only the feet collide with it, so a flipped ant's torso sinks
  through), and upside down (the torso's up axis pointing down).

docs/online.md's ant sections use it: on ant the discriminator separates expert from agent perfectly, and this
says by what, and whether running (x velocity, ant's feature 13) is among what it pays for.
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from nail_jax import distributions
from nail_jax.online.train import _sample, _samples  # training's view of transitions and its minibatch draw
from nail_jax.rl import replay
from run_checkpoint import load

# Brax ant's observation: qpos without x, y (torso z, orientation quaternion, 8 hip and ankle angles), then qvel
# (torso linear and angular velocity, 8 joint velocities).
ANT_FEATURES = (["z", "qw", "qx", "qy", "qz"] + [f"angle{i}" for i in range(8)]
                + ["vx", "vy", "vz", "wx", "wy", "wz"] + [f"joint_vel{i}" for i in range(8)])


def feature_names(env_name: str, obs_dim: int) -> list[str]:
    """Names of the observation's features: Brax ant's where the run is on ant, obs[j] otherwise."""
    if env_name == "ant" and obs_dim == len(ANT_FEATURES):
        return ANT_FEATURES
    return [f"obs[{j}]" for j in range(obs_dim)]


def ant_posture(obs: np.ndarray) -> str:
    """Where ant states [N, 27] stand: shares below the healthy range, below the floor and upside down."""
    z, qx, qy = obs[:, 0], obs[:, 2], obs[:, 3]
    up = 1.0 - 2.0 * (qx ** 2 + qy ** 2)  # the torso's up axis, rotated by the quaternion, along the world's z
    return (f"torso below the healthy range (z < 0.2) {np.mean(z < 0.2):.1%}, below the floor (z < 0) "
            f"{np.mean(z < 0):.1%}, upside down {np.mean(up < 0):.1%}")


def seed_terms(run, rows: int = 65536) -> list[dict]:
    """For every seed of `run` (run_checkpoint.load's result), on its `rows` latest replay rows: r_agent [rows],
    r_expert [rows], true_reward [rows], obs [rows, S], z_agent [S] (the agent's feature means in expert stds from the expert's
    means) and gain [S] (mean change of r with feature j of s and s' set to the expert's mean), as numpy values."""
    program = run.experiment.program
    if program.config.absorbing:  # rows into s_a carry the indicator feature, which the expert's means do not
        raise SystemExit("an --absorbing run; this reads runs without absorbing states")
    rm, d, policy = program.reward_model, program.data, program.algorithm.policy
    mean, std = d.obs_mean, d.obs_std

    def log_pi_tilde(c, samples):
        return distributions.log_prob(samples.action, *policy.apply(c.pi_tilde_params, samples.obs))

    def one_seed(c, key):
        b, mask = replay.recent(c.sac.buffer, rows)
        w = mask / jnp.maximum(mask.sum(), 1)
        reward = lambda samples: rm.reward(c.disc_params, samples, c.pi_tilde_params)
        agent, expert = _samples(b), _sample(d, key, rows)
        r = reward(agent)
        r_exp = reward(expert)

        def gain(j):  # feature j of s and s' moved to the expert's mean
            s, s2 = b.obs.at[:, j].set(mean[j]), b.next_obs.at[:, j].set(mean[j])
            return jnp.sum(w * (reward(agent._replace(obs=s, next_obs=s2)) - r))

        z = (jnp.sum(w[:, None] * b.obs, 0) - mean) / std
        return dict(r_agent=r, mask=mask, r_expert=r_exp, true_reward=b.reward, obs=b.obs, z_agent=z,
                    gain=jax.lax.map(gain, jnp.arange(mean.shape[0])), lp_agent=log_pi_tilde(c, agent),
                    lp_expert=log_pi_tilde(c, expert))

    report = jax.jit(one_seed)
    out = []
    for i in range(run.carry.key.shape[0]):
        t = {k: np.asarray(v) for k, v in report(jax.tree.map(lambda x: x[i], run.carry), jax.random.key(i)).items()}
        m = t.pop("mask")
        for k in ("r_agent", "true_reward", "obs", "lp_agent"):
            t[k] = t[k][m]
        out.append(t)
    return out


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit(__doc__.split("\n\n")[1])
    ckpt = argv[1] if len(argv) > 1 and argv[1] else None
    run = load(argv[0], ckpt)
    rows = int(argv[2]) if len(argv) > 2 else 65536
    program = run.experiment.program
    names = feature_names(run.experiment.env_name, int(program.data.obs.shape[1]))
    print(f"{ckpt or argv[0]}: {program.config.algorithm} on {run.experiment.env_name}, env step {run.env_step}; "
          f"the {rows} latest replay rows per seed")
    for i, t in enumerate(seed_terms(run, rows)):
        corr = np.corrcoef(t["r_agent"], t["true_reward"])[0, 1]
        print(f"seed {i}: r on the agent's rows {t['r_agent'].mean():.2f} (spread {t['r_agent'].std():.2f}), on the "
              f"expert's {t['r_expert'].mean():.2f}; correlation with the true reward on the agent's rows {corr:.3f} "
              f"(true reward mean {t['true_reward'].mean():.2f})")
        print(f"    log pi~(a|s): median {np.median(t['lp_agent']):.2f} at the agent's actions, "
              f"{np.median(t['lp_expert']):.2f} at the expert's (1% quantile {np.quantile(t['lp_expert'], 0.01):.1f})")
        if names is ANT_FEATURES:
            print(f"    the agent's rows: {ant_posture(t['obs'])}")
        for j in np.argsort(-t["gain"])[:10]:
            print(f"    {names[j]:>11}: agent at {t['z_agent'][j]:+.2f} expert stds, r gains {t['gain'][j]:+.2f} "
                  f"when set to the expert's mean", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
