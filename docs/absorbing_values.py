"""What a finished `--absorbing` run's learned reward and critic say about falling: the reward and the soft Q
of the absorbing state s_a against those of the agent's and the expert's real transitions.

    python docs/absorbing_values.py RUN_DIR [ROWS]

Rebuilds the run's program from RUN_DIR/config.json, reads RUN_DIR/checkpoint.msgpack (the carry after its
last evaluation) and, for seed 0, prints the mean learned reward (AIRL's logits nu_bar - log pi~, NAIL's r_lb,
GAIL's reward: the one SAC trained on) and the critic's min(Q1, Q2) on
- the self-loop (s_a, 0, s_a), whose value r(s_a, 0) / (1 - gamma) every fall leads into;
- the agent's last ROWS (default 10,000) stored transitions: those into s_a (falls) and the others;
- the expert's transitions: those into s_a and the others.
docs/online.md's ant run uses it: is falling priced above or below staying up? (CPU, about 35 s for a 1M-row buffer.)
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from nail_jax import networks
from nail_jax.online.reward_models import Samples
from nail_jax.online.train import _samples  # training's view of transitions
from nail_jax.rl import absorbing, replay
from run_checkpoint import load


def main(run_dir: str, rows: int = 10_000) -> None:
    run = load(run_dir)
    program = run.experiment.program
    if not program.config.absorbing:
        raise SystemExit(f"{run_dir}: not an --absorbing run; s_a exists only with --absorbing")
    c = jax.tree.map(lambda x: x[0], run.carry)  # seed 0
    critic = networks.QCritic(tuple(program.config.sac.hidden))
    gamma = program.config.sac.gamma

    def reward_and_q(b: Samples):
        r = program.reward_model.reward(c.disc_params, b, c.pi_tilde_params)
        q = jax.vmap(critic.apply, in_axes=(0, None, None))(c.sac.q_params, b.obs, b.action).min(axis=0)
        return np.asarray(r), np.asarray(q)

    agent, valid = replay.recent(c.sac.buffer, rows)
    agent = jax.tree.map(lambda x: x[np.asarray(valid)], agent)
    expert = program.data
    s_a = absorbing.absorbing_state(expert.obs.shape[-1])[None]
    loop = Samples(s_a, jnp.zeros((1, expert.action.shape[-1])), s_a, jnp.zeros(1, bool))
    r, q = reward_and_q(loop)
    print(f"gamma {gamma}; self-loop (s_a, 0, s_a): reward {r[0]:.2f}, Q {q[0]:.1f} "
          f"(r / (1 - gamma) = {r[0] / (1 - gamma):.1f})")
    for name, x in (("agent", agent), ("expert", expert)):
        r, q = reward_and_q(_samples(x))
        falls = np.asarray(absorbing.is_absorbing(x.next_obs))
        for part, m in (("into s_a", falls), ("the others", ~falls)):
            if m.any():
                print(f"{name}, {part} ({m.sum()} of {len(m)} transitions): reward {r[m].mean():.2f} "
                      f"(spread {r[m].std():.2f}), Q {q[m].mean():.1f} (spread {q[m].std():.1f})")
            else:
                print(f"{name}, {part}: none of {len(m)} transitions")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 10_000)
