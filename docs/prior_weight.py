"""Does NAIL's bce-prior classifier want the log pi~ feature? Its BCE objective against the weight w (CPU).

    python docs/prior_weight.py RUN_DIR [CHECKPOINT]

Rebuilds the program of the `--estimator=bce-prior` NAIL run in RUN_DIR (its config.json), loads every seed's
discriminator {nu, w} and frozen snapshot pi~ from CHECKPOINT (default: the run's checkpoint.msgpack), and,
with nu held fixed, evaluates the discriminator's BCE objective on the whole demonstration set against the last
iteration's agent transitions (the samples its last steps were drawn from, Algorithm 1) for w from 0 to 2, the
minimising w on that grid, and the gradient dBCE/dw at the learned w over 64 minibatches of the run's batch size
(mean, spread, and the share of minibatches whose gradient has the mean's sign), with the mean log pi~ of expert
and agent samples and Adam's moments of w's gradient (m, v, and m / sqrt(v), the step in units of the learning
rate). docs/online.md's bce-prior sections have the answers for their halfcheetah runs.
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from nail_jax.online.train import _sample, _samples  # the minibatch draw of training's discriminator steps
from nail_jax.rl import replay
from run_checkpoint import load

GRID = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0)


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit(__doc__.split("\n\n")[1])
    run_dir = argv[0]
    ckpt = argv[1] if len(argv) > 1 else f"{run_dir}/checkpoint.msgpack"
    run = load(run_dir, ckpt, "nail")
    if run.args.estimator != "bce-prior":
        raise SystemExit(f"{run_dir} is a run of estimator {run.args.estimator!r}; this reads bce-prior runs")
    program, carry, keys, step = run.experiment.program, run.carry, run.carry.key, run.env_step
    rm, d, cfg = program.reward_model, program.data, program.config
    expert = _samples(d)
    rows, batch = cfg.env_steps_per_iteration, cfg.disc_batch_size
    print(f"{ckpt}, written at env step {step}: BCE on {expert.obs.shape[0]} expert and the last {rows} agent "
          f"transitions, nu fixed")

    def seed_report(disc, pi_tilde, buffer, key):
        agent = _samples(replay.recent(buffer, rows)[0])
        bce = lambda w, e, a: rm.loss({"nu": disc["nu"], "w": w}, e, a, pi_tilde, key)[1]["objective"]
        curve = jnp.stack([bce(jnp.asarray(w), expert, agent) for w in GRID])

        def grad_on(k):
            ke, ka = jax.random.split(k)
            return jax.grad(bce)(disc["w"], _sample(expert, ke, batch), _sample(agent, ka, batch))

        grads = jax.vmap(grad_on)(jax.random.split(key, 64))
        lp = lambda b: rm.log_prior(pi_tilde, b.obs, b.action).mean()
        return curve, grads, lp(expert), lp(agent)

    for i in range(keys.shape[0]):
        seed = jax.tree.map(lambda x: x[i], (carry.disc_params, carry.pi_tilde_params, carry.sac.buffer))
        adam = carry.disc_opt[0]  # optax.adam's ScaleByAdamState
        m, v = float(adam.mu["w"][i]), float(adam.nu["w"][i])
        curve, grads, lp_e, lp_a = jax.jit(seed_report)(*seed, jax.random.key(i))
        curve, grads, w = np.asarray(curve), np.asarray(grads), float(seed[0]["w"])
        sign = np.sign(grads.mean())
        print(f"seed {i}: w = {w:.4f}; BCE at w = " + ", ".join(f"{g}: {c:.4f}" for g, c in zip(GRID, curve))
              + f" (lowest at {GRID[int(np.argmin(curve))]}); dBCE/dw at w: mean {grads.mean():.2e}, std "
              f"{grads.std():.2e}, {np.mean(np.sign(grads) == sign):.0%} of minibatches of the mean's sign; mean "
              f"log pi~ expert {float(lp_e):.2f}, agent {float(lp_a):.2f}; Adam's m {m:.3g}, v {v:.3g}, m/sqrt(v) "
              f"{m / np.sqrt(v):.3f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
