"""The counts behind README's note on Lemma 1 (exact tabular MDPs, float64).

    python docs/lemma_check.py
Part 1: on 300 random 5x3 MDPs (gamma 0.9), 10 random policies each: how many improve J_NAIL,pi~ over pi~ and
how many of those still have a larger reverse KL. Part 1b: the same MDPs with 10 policies each near pi~ (log
pi~ plus noise of scale 0.3), for J (kl_weight 1) and for J_lambda with kl_weight 1/(1 - gamma) = 10
(OnlineConfig.kl_weight), which is a true lower bound, and the largest ratio of the state-marginal KL to the
policy KL. Part 2: on 40 random MDPs, whether NAIL's iterations (soft improvement; full greedy steps) decrease
the reverse KL monotonically.
"""
import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
from nail_jax import tabular  # noqa: E402


def lemma_count(policy, kl_weight=1.0):
    """(improving, violations) over the 300 MDPs: policies pi = policy(pi~, key) with J_lambda(pi) > J(pi~), and
    how many of those have a reverse KL of at least pi~'s; also the largest KL(d^pi || d^pi~) / E[KL(pi || pi~)]."""
    improving = violations = 0
    ratio = 0.0  # any lambda >= 1 + ratio closes the state-marginal gap for these policies
    for seed in range(300):
        ks = jax.random.split(jax.random.key(seed), 4)
        mdp = tabular.random_mdp(ks[0], 5, 3, 0.9)
        q = tabular.stationary_distribution(mdp, tabular.random_policy(ks[1], 5, 3, 0.7))
        pt = tabular.random_policy(ks[2], 5, 3)
        p_tilde = tabular.stationary_distribution(mdp, pt)
        r_lb = jnp.log(q / p_tilde) + jnp.log(pt)
        j_tilde = tabular.lower_bound_objective(mdp, pt, r_lb)
        for j in range(10):
            pi = policy(pt, jax.random.fold_in(ks[3], j))
            p = tabular.stationary_distribution(mdp, pi)
            ratio = max(ratio, float(tabular.reverse_kl(p.sum(-1), p_tilde.sum(-1))
                                     / tabular.expected_policy_kl(p, pi, pt)))
            if tabular.lower_bound_objective(mdp, pi, r_lb, pt, kl_weight) > j_tilde:
                improving += 1
                violations += int(tabular.reverse_kl(p, q) >= -j_tilde)
    return improving, violations, ratio


improving, violations, _ = lemma_count(lambda pt, key: tabular.random_policy(key, 5, 3))
print(f"Lemma 1: {violations} of {improving} improving random policies had a larger reverse KL")


def near(pt, key):
    return jax.nn.softmax(jnp.log(pt) + 0.3 * jax.random.normal(jax.random.fold_in(key, 100), (5, 3)), axis=-1)


for lam in (1.0, 10.0):
    improving, violations, ratio = lemma_count(near, lam)
    print(f"Lemma 1 near pi~, kl_weight {lam:g}: {violations} of {improving} improving policies had a larger "
          "reverse KL")
print(f"largest KL(d^pi || d^pi~) / E[KL(pi || pi~)] near pi~: {ratio:.3f} (the bound: gamma/(1 - gamma) = 9)")

for greedy in (False, True):
    bad, worst = 0, 0.0
    for seed in range(40):
        ks = jax.random.split(jax.random.key(seed), 3)
        mdp = tabular.random_mdp(ks[0], 5, 3, 0.9)
        q = tabular.stationary_distribution(mdp, tabular.random_policy(ks[1], 5, 3, 0.7))
        step = jax.jit(lambda pi: tabular.nail_iteration(mdp, pi, q, greedy=greedy))
        pi = jnp.full((5, 3), 1 / 3)
        kls = [tabular.reverse_kl(tabular.stationary_distribution(mdp, pi), q)]
        for _ in range(60 if greedy else 300):
            pi = step(pi)
            kls.append(tabular.reverse_kl(tabular.stationary_distribution(mdp, pi), q))
        bad += int(np.diff(np.array(kls)).max() > 1e-13)
        worst = max(worst, float(kls[-1]))
    print(f"NAIL iterations ({'greedy' if greedy else 'soft improvement'}): {40 - bad} of 40 MDPs monotone, "
          f"largest final KL {worst:.1e}")
