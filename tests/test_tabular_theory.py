"""Exact checks of the paper's theory on a random tabular MDP (5 states, 3 actions, gamma 0.9, float64)."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from nail_jax import losses, tabular

S, A, GAMMA = 5, 3, 0.9


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _problem(seed=0):
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    mdp = tabular.random_mdp(k1, S, A, GAMMA)
    expert_pi = tabular.random_policy(k2, S, A, concentration=0.7)
    pi_tilde = tabular.random_policy(k3, S, A)
    assert mdp.transitions.dtype == jnp.float64
    return mdp, expert_pi, pi_tilde


def _minimise(loss_fn, x0, steps=500):
    """Full-batch L-BFGS in float64, run until the gradient vanishes."""
    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss_fn)

    def step(carry, _):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=loss_fn)
        return (optax.apply_updates(x, updates), state), None

    (x, _), _ = jax.lax.scan(step, (x0, opt.init(x0)), None, length=steps)
    grad_norm = jnp.linalg.norm(jax.grad(loss_fn)(x))
    assert grad_norm < 1e-9, grad_norm
    return x


def test_stationary_distribution_is_a_fixed_point():
    mdp, expert_pi, _ = _problem()
    p = tabular.stationary_distribution(mdp, expert_pi)
    np.testing.assert_allclose(p.sum(), 1.0, atol=1e-12)
    # d = (1-g) p0 + g P_pi^T d  (the reset semantics of the paper's problem formulation)
    d = p.sum(-1)
    rhs = (1 - GAMMA) * mdp.init_dist + GAMMA * jnp.einsum("sa,sat->t", p, mdp.transitions)
    np.testing.assert_allclose(d, rhs, atol=1e-12)


def test_q_relation_lemma_holds_to_machine_precision():
    mdp, _, pi_tilde = _problem()
    r = jax.random.normal(jax.random.key(7), (S, A), jnp.float64)
    lhs = tabular.soft_q_function(mdp, r + jnp.log(pi_tilde), pi_tilde)
    q_adv = tabular.q_function(mdp, r, pi_tilde)
    rhs = losses.soft_q_of_lower_bound_reward(q_adv.ravel(), jnp.log(pi_tilde).ravel()).reshape(S, A)
    assert jnp.max(jnp.abs(lhs - rhs)) < 1e-9
    # and the relation is not trivially true: the plain Q of r_lb differs from it
    assert jnp.max(jnp.abs(tabular.q_function(mdp, r + jnp.log(pi_tilde), pi_tilde) - rhs)) > 1e-2


def test_lower_bound_objective_is_tight_at_pi_tilde():
    """J_NAIL,pi~(pi~) = -KL(p^pi~ || q), and in the step-based stationary form the gap is exactly the
    state-marginal KL: J_NAIL,pi~(pi) = -KL(p^pi || q) + KL(d^pi || d^pi~) for every pi."""
    mdp, expert_pi, pi_tilde = _problem()
    q = tabular.stationary_distribution(mdp, expert_pi)
    p_tilde = tabular.stationary_distribution(mdp, pi_tilde)
    r_lb = losses.lower_bound_reward(tabular.log_density_ratio(q, p_tilde), jnp.log(pi_tilde))
    j_tilde = tabular.lower_bound_objective(mdp, pi_tilde, r_lb)
    np.testing.assert_allclose(j_tilde, -tabular.reverse_kl(p_tilde, q), atol=1e-12)
    for seed in range(5):
        pi = tabular.random_policy(jax.random.key(100 + seed), S, A)
        p = tabular.stationary_distribution(mdp, pi)
        state_kl = tabular.reverse_kl(p.sum(-1), p_tilde.sum(-1))
        np.testing.assert_allclose(
            tabular.lower_bound_objective(mdp, pi, r_lb), -tabular.reverse_kl(p, q) + state_kl, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("greedy", [False, True])
def test_nail_iterations_decrease_reverse_kl_monotonically(greedy, seed):
    """Theorem nail_alg with the exact ratio: soft policy improvement and full greedy steps."""
    mdp, expert_pi, _ = _problem(seed)
    q = tabular.stationary_distribution(mdp, expert_pi)
    pi = jnp.full((S, A), 1.0 / A, jnp.float64)
    kls = [tabular.reverse_kl(tabular.stationary_distribution(mdp, pi), q)]
    step = jax.jit(lambda pi: tabular.nail_iteration(mdp, pi, q, greedy=greedy))
    for _ in range(60 if greedy else 300):
        pi = step(pi)
        kls.append(tabular.reverse_kl(tabular.stationary_distribution(mdp, pi), q))
    kls = np.array(kls)
    assert kls[0] > 1e-2
    assert np.all(np.diff(kls) <= 1e-13), np.diff(kls).max()
    assert kls[-1] < 1e-6, kls[-1]
    np.testing.assert_allclose(pi, expert_pi, atol=1e-3)


@pytest.mark.parametrize("greedy", [False, True])
def test_kl_weight_keeps_the_monotone_decrease_and_the_fixed_point_with_shorter_steps(greedy):
    """OnlineConfig.kl_weight: improving J_lambda = E[r_adv - lambda (log pi - log pi~)] with lambda = 3, which is
    J lowered by (lambda - 1) E[KL(pi || pi~)], zero at pi~: the reverse KL still falls at every step and reaches
    the expert, and each step stays closer to pi~ than at lambda = 1."""
    mdp, expert_pi, _ = _problem(2)
    q = tabular.stationary_distribution(mdp, expert_pi)
    uniform = jnp.full((S, A), 1.0 / A, jnp.float64)
    rkl = lambda pi: tabular.reverse_kl(tabular.stationary_distribution(mdp, pi), q)
    step = jax.jit(lambda pi, lam: tabular.nail_iteration(mdp, pi, q, greedy=greedy, kl_weight=lam))

    def step_kl(pi_new):  # E_{d^pi_new}[KL(pi_new || pi~)] from pi~ = uniform
        return tabular.expected_policy_kl(tabular.stationary_distribution(mdp, pi_new), pi_new, uniform)

    first_1, first_3 = step(uniform, 1.0), step(uniform, 3.0)
    assert step_kl(first_3) < 0.5 * step_kl(first_1)
    assert rkl(first_1) < rkl(first_3) < rkl(uniform)
    pi, kls = uniform, [rkl(uniform)]
    for _ in range(180 if greedy else 900):
        pi = step(pi, 3.0)
        kls.append(rkl(pi))
    kls = np.array(kls)
    assert np.all(np.diff(kls) <= 1e-13), np.diff(kls).max()
    assert kls[-1] < 1e-6, kls[-1]
    np.testing.assert_allclose(pi, expert_pi, atol=1e-3)


def test_kl_weight_of_one_over_one_minus_gamma_makes_the_objective_a_true_lower_bound():
    """KL(d^pi || d^pi~) <= gamma/(1 - gamma) E_{d^pi}[KL(pi || pi~)] (convexity of KL over the discounted mixture
    of time steps, then the chain rule along the path), so with lambda = 1/(1 - gamma) the state-marginal gap of
    J (the tightness test above) is paid for: J_lambda(pi) <= -KL(p^pi || q) for every pi, with equality at pi~,
    and Lemma 1's implication holds. J itself (lambda = 1) lies above -KL for some of the same policies."""
    lam = 1.0 / (1.0 - GAMMA)
    above_at_one = 0
    for seed in range(5):
        mdp, expert_pi, pi_tilde = _problem(seed)
        q = tabular.stationary_distribution(mdp, expert_pi)
        p_tilde = tabular.stationary_distribution(mdp, pi_tilde)
        r_lb = losses.lower_bound_reward(tabular.log_density_ratio(q, p_tilde), jnp.log(pi_tilde))
        j = lambda pi, w: tabular.lower_bound_objective(mdp, pi, r_lb, pi_tilde, w)
        np.testing.assert_allclose(j(pi_tilde, lam), -tabular.reverse_kl(p_tilde, q), atol=1e-12)
        for i, eps in enumerate([0.03, 0.3, 1.0, 3.0] * 3):  # near pi~ and far from it
            noise = jax.random.normal(jax.random.key(1000 * seed + i), (S, A), jnp.float64)
            pi = jax.nn.softmax(jnp.log(pi_tilde) + eps * noise, axis=-1)
            p = tabular.stationary_distribution(mdp, pi)
            step_kl = tabular.expected_policy_kl(p, pi, pi_tilde)
            assert tabular.reverse_kl(p.sum(-1), p_tilde.sum(-1)) <= GAMMA / (1 - GAMMA) * step_kl + 1e-12
            assert j(pi, lam) <= -tabular.reverse_kl(p, q) + 1e-12
            above_at_one += int(j(pi, 1.0) > -tabular.reverse_kl(p, q) + 1e-6)
    assert above_at_one > 0


def test_airl_bce_optimum_recovers_lower_bound_reward():
    """Corollary AIRLisNAIL: logits nu_bar - log pi~ trained by BCE give nu_bar = r_lb of pi~."""
    mdp, expert_pi, pi_tilde = _problem()
    q = tabular.stationary_distribution(mdp, expert_pi).ravel()
    p = tabular.stationary_distribution(mdp, pi_tilde).ravel()
    log_pi_tilde = jnp.log(pi_tilde).ravel()

    def loss(nu_bar):
        logits = losses.airl_logits(nu_bar, log_pi_tilde)
        return losses.bce_discriminator_loss(logits, logits, expert_weights=q, agent_weights=p)

    nu_bar = _minimise(loss, jnp.zeros(S * A, jnp.float64))
    r_lb = losses.lower_bound_reward(jnp.log(q) - jnp.log(p), log_pi_tilde)
    assert jnp.max(jnp.abs(nu_bar - r_lb)) < 1e-6


def test_dv_critic_optimum_is_log_ratio_plus_constant():
    """Eq. optimalNuDV: the DV critic, through the change of variables, gives nu = log p^pi~/q + c."""
    mdp, expert_pi, pi_tilde = _problem()
    q = tabular.stationary_distribution(mdp, expert_pi)
    p = tabular.stationary_distribution(mdp, pi_tilde)
    init_weights = (mdp.init_dist[:, None] * pi_tilde).ravel()

    def loss(q_table):
        q_table = q_table.reshape(S, A)
        q_next = tabular.expected_next_q(mdp, q_table, pi_tilde)
        return losses.dv_critic_loss(
            q_table.ravel(), q_next.ravel(), q_table.ravel(), GAMMA,
            expert_weights=q.ravel(), init_weights=init_weights,
        )

    q_table = _minimise(loss, jnp.zeros(S * A, jnp.float64)).reshape(S, A)
    nu = q_table - GAMMA * tabular.expected_next_q(mdp, q_table, pi_tilde)
    offset = nu - jnp.log(p / q)
    assert jnp.max(offset) - jnp.min(offset) < 1e-6
    # The optimal objective is the reverse KL itself (DV representation, Eq. DV_IL).
    np.testing.assert_allclose(-loss(q_table.ravel()), tabular.reverse_kl(p, q), atol=1e-9)
    # and the learned Q is -Q_{r_adv}^{pi~} up to a constant (Eq. nail_critic)
    q_adv = tabular.q_function(mdp, jnp.log(q / p), pi_tilde)
    shift = q_table + q_adv
    assert jnp.max(shift) - jnp.min(shift) < 1e-5


def test_kliep_optimum_is_log_ratio():
    mdp, expert_pi, pi_tilde = _problem()
    q = tabular.stationary_distribution(mdp, expert_pi).ravel()
    p = tabular.stationary_distribution(mdp, pi_tilde).ravel()
    nu = _minimise(lambda nu: losses.kliep_loss(nu, nu, agent_weights=p, expert_weights=q), jnp.zeros(S * A))
    assert jnp.max(jnp.abs(nu - jnp.log(p / q))) < 1e-6
    np.testing.assert_allclose(
        losses.fgan_rkl_reward(nu), -1.0 + jnp.log(q / p), atol=1e-6)


def test_onail_actor_step_improves_lower_bound():
    """Lemma nail_actor_step: a policy with lower actor loss in every state improves J_NAIL,pi~."""
    mdp, expert_pi, pi_tilde = _problem()
    q = tabular.stationary_distribution(mdp, expert_pi)
    p = tabular.stationary_distribution(mdp, pi_tilde)
    r_adv = jnp.log(q / p)
    q_learned = -tabular.q_function(mdp, r_adv, pi_tilde)  # the critic's cost
    # per-state minimiser of E_pi[Q] + KL(pi || pi~) is pi ~ pi~ exp(-Q)
    pi_new = jax.nn.softmax(jnp.log(pi_tilde) - q_learned, axis=-1)
    per_state = lambda pi: jnp.sum(pi * (q_learned + jnp.log(pi) - jnp.log(pi_tilde)), axis=-1)
    assert jnp.all(per_state(pi_new) <= per_state(pi_tilde) + 1e-12)
    r_lb = losses.lower_bound_reward(r_adv, jnp.log(pi_tilde))
    assert tabular.lower_bound_objective(mdp, pi_new, r_lb) > tabular.lower_bound_objective(mdp, pi_tilde, r_lb)
    assert tabular.reverse_kl(tabular.stationary_distribution(mdp, pi_new), q) < tabular.reverse_kl(p, q)
