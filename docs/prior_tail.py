"""How steep NAIL's bce-prior policy step is where pi has left pi~: the prior in the soft targets (CPU).

    python docs/prior_tail.py RUN_DIR [CHECKPOINT] [ROWS]

SAC's soft target for a replay row (s, a, s') is nu(o) + gamma (min Q'(s', a') - penalty), a' ~ pi(.|s'), with
penalty = log pi(a'|s') - prior + beta log pi(a'|s') (beta: the entropy floor's multiplier) and, for the bce-prior
estimator, prior = log pi~(a'|s') - w f, f = max(log pi~, floor): D's w f part moved into the policy step (Lemma
Q_relations). Above the feature's floor the prior is (1 - w) log pi~; below it log pi~ + w |floor|, whose slope in
log pi~ is 1, as in plain NAIL, where the unfloored estimator's is 1 - w. Rebuilds the program of the
`--estimator=bce-prior` NAIL run in RUN_DIR (its config.json), loads every seed from CHECKPOINT (default: the
run's checkpoint.msgpack), and on ROWS uniform replay rows (default 65536, SAC's own draw) prints per seed: the
estimate mean(log pi - log pi~) of KL(pi || pi~) at s', quantiles of log pi~(a'|s'), the share of a' below the
feature's floor, the prior's mean and 0.1% quantile next to (1 - w) log pi~'s (what it would be unfloored), the
penalty's mean and maximum, the reward nu and min Q'(s', a') (mean and spread), and the critic's squared error on
these targets. docs/online.md's "weight w bounded below" section has the answers for its CPU runs.
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from nail_jax import distributions, networks
from nail_jax.rl import replay
from run_checkpoint import load


def seed_terms(run, rows: int = 65536) -> list[dict]:
    """For every seed of `run` (run_checkpoint.load's result), the soft-target terms above on `rows` uniform replay
    rows, as numpy values: w, beta, kl, below (scalars); lp, prior, unfloored, penalty, nu, q_next ([rows]); q_err."""
    program = run.experiment.program
    cfg, sac = program.config, program.algorithm.config
    if cfg.estimator != "bce-prior":
        raise SystemExit(f"a run of estimator {cfg.estimator!r}; this reads bce-prior runs")
    if cfg.absorbing:  # SAC's targets take s_a's one action there (rl.absorbing), which this does not rebuild
        raise SystemExit("an --absorbing run; this reads runs without absorbing states")
    rm, policy = program.reward_model, program.algorithm.policy
    floor = -np.inf if cfg.prior_feature_floor is None else cfg.prior_feature_floor
    q_apply = jax.vmap(networks.QCritic(tuple(sac.hidden)).apply, in_axes=(0, None, None))

    def one_seed(c, key):
        k_rows, k_next = jax.random.split(key)
        b = replay.sample(c.sac.buffer, k_rows, rows)
        t = program.algorithm.soft_target(c.sac, b, k_next, (c.disc_params, c.pi_tilde_params))  # SAC's own
        u, logp = t.pre_tanh_next, t.log_prob_next
        lp_tilde = distributions.log_prob_from_pre_tanh(u, *policy.apply(c.pi_tilde_params, b.next_obs))
        prior = rm.policy_prior(c.disc_params, c.pi_tilde_params, b.next_obs, u)
        q = q_apply(c.sac.q_params, b.obs, b.action)
        w = rm.logit_prior_weight(c.disc_params)
        return dict(w=w, beta=t.beta, kl=jnp.mean(logp - lp_tilde), lp=lp_tilde, below=jnp.mean(lp_tilde < floor),
                    prior=prior, unfloored=(1.0 - w) * lp_tilde, penalty=t.penalty_next, nu=t.reward,
                    q_next=t.q_next, q_err=jnp.mean((q - t.target[None]) ** 2))

    report = jax.jit(one_seed)
    return [{k: np.asarray(v) for k, v in report(jax.tree.map(lambda x: x[i], run.carry), jax.random.key(i)).items()}
            for i in range(run.carry.key.shape[0])]


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit(__doc__.split("\n\n")[1])
    ckpt = argv[1] if len(argv) > 1 and argv[1] else None
    run = load(argv[0], ckpt, "nail")
    rows = int(argv[2]) if len(argv) > 2 else 65536
    cfg, sac = run.experiment.program.config, run.experiment.program.algorithm.config
    print(f"{ckpt or argv[0]}: env step {run.env_step}; {rows} replay rows per seed; feature floor "
          f"{cfg.prior_feature_floor}, entropy floor {sac.entropy_floor} ({sac.entropy_floor_multiplier} multiplier)")
    q = np.quantile
    for i, r in enumerate(seed_terms(run, rows)):
        print(f"seed {i}: w {float(r['w']):.3f}, beta {float(r['beta']):.3f}; KL(pi || pi~) {float(r['kl']):.3f}; "
              f"log pi~(a'|s') median {q(r['lp'], 0.5):.2f}, 1% {q(r['lp'], 0.01):.2f}, min {r['lp'].min():.1f}; "
              f"below the floor {float(r['below']):.2%}; prior mean {r['prior'].mean():.2f}, 0.1% "
              f"{q(r['prior'], 0.001):.1f} (unfloored {r['unfloored'].mean():.2f}, {q(r['unfloored'], 0.001):.1f}); "
              f"penalty mean {r['penalty'].mean():.2f}, max {r['penalty'].max():.1f}; nu {r['nu'].mean():.2f} "
              f"(spread {r['nu'].std():.2f}); min Q' {r['q_next'].mean():.1f} (spread {r['q_next'].std():.1f}); "
              f"critic's squared error {float(r['q_err']):.4g}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
