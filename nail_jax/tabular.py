"""Exact float64 tools for small discrete MDPs, to see and test the theory without approximation.

An MDP is (P [S, A, S], p0 [S], gamma) with the paper's reset semantics: the discounted stationary
distribution p^pi(s,a) = (1 - gamma) sum_t gamma^t p_t^pi(s,a). Policies are tables pi [S, A].
Everything is a linear solve or a closed form; call under `jax.experimental.enable_x64()` (or with
`jax_enable_x64`) for float64.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class TabularMDP(NamedTuple):
    """A finite MDP for the exact theory tests: transitions P(s'|s, a) [S, A, S], the initial-state
    distribution [S], and the discount gamma.
    """
    transitions: Array  # [S, A, S], rows sum to one
    init_dist: Array  # [S]
    gamma: float


def random_mdp(key: Array, num_states: int = 5, num_actions: int = 3, gamma: float = 0.9) -> TabularMDP:
    """A random dense MDP with Dirichlet(1) transition rows and initial distribution."""
    k1, k2 = jax.random.split(key)
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    P = jax.random.dirichlet(k1, jnp.ones(num_states, dtype), (num_states, num_actions))
    p0 = jax.random.dirichlet(k2, jnp.ones(num_states, dtype))
    return TabularMDP(P, p0, gamma)


def random_policy(key: Array, num_states: int, num_actions: int, concentration: float = 1.0) -> Array:
    """A random stochastic policy table [S, A] with Dirichlet rows (all entries positive)."""
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    return jax.random.dirichlet(key, concentration * jnp.ones(num_actions, dtype), (num_states,))


def _state_action_transitions(mdp: TabularMDP, pi: Array) -> Array:
    """P^pi[(s,a), (s',a')] = P(s'|s,a) pi(a'|s'), shape [S*A, S*A]."""
    S, A, _ = mdp.transitions.shape
    return (mdp.transitions[:, :, :, None] * pi[None, None, :, :]).reshape(S * A, S * A)


def state_distribution(mdp: TabularMDP, pi: Array) -> Array:
    """Discounted stationary state distribution d^pi = (1-gamma) (I - gamma P_pi^T)^{-1} p0. [S]."""
    P_pi = jnp.einsum("sa,sat->st", pi, mdp.transitions)
    S = P_pi.shape[0]
    return (1.0 - mdp.gamma) * jnp.linalg.solve(jnp.eye(S, dtype=P_pi.dtype) - mdp.gamma * P_pi.T, mdp.init_dist)


def stationary_distribution(mdp: TabularMDP, pi: Array) -> Array:
    """Discounted stationary state-action distribution p^pi(s,a) = d^pi(s) pi(a|s). [S, A]."""
    return state_distribution(mdp, pi)[:, None] * pi


def q_function(mdp: TabularMDP, reward: Array, pi: Array) -> Array:
    """Q^pi_r = r + gamma P V, V(s) = sum_a pi(a|s) Q(s,a), by one linear solve. reward, pi [S, A] -> [S, A]."""
    S, A = reward.shape
    M = jnp.eye(S * A, dtype=reward.dtype) - mdp.gamma * _state_action_transitions(mdp, pi)
    return jnp.linalg.solve(M, reward.reshape(-1)).reshape(S, A)


def soft_q_function(mdp: TabularMDP, reward: Array, pi: Array) -> Array:
    """Soft Q-function of pi: Q = r + gamma P V^soft, V^soft(s) = E_{a~pi}[Q(s,a) - log pi(a|s)].

    (Eq. softpolicyeval.) The entropy to come enters as the reward gamma * P H(pi). [S, A] -> [S, A].
    """
    entropy = -jnp.sum(pi * jnp.log(pi), axis=-1)  # [S]
    return q_function(mdp, reward + mdp.gamma * jnp.einsum("sat,t->sa", mdp.transitions, entropy), pi)


def log_density_ratio(q: Array, p: Array) -> Array:
    """Exact log q(s,a)/p(s,a) for distributions with full support. [S, A]."""
    return jnp.log(q) - jnp.log(p)


def reverse_kl(p: Array, q: Array) -> Array:
    """D_KL(p || q) = sum p log p/q, the reverse KL of imitation when p = p^pi and q is the expert."""
    return jnp.sum(p * (jnp.log(p) - jnp.log(q)))


def expected_policy_kl(p: Array, pi: Array, pi_tilde: Array) -> Array:
    """E_{(s,a)~p}[log pi(a|s) - log pi~(a|s)], i.e. E_{d^pi}[KL(pi(.|s) || pi~(.|s))] for p = p^pi. [S, A] -> []."""
    return jnp.sum(p * (jnp.log(pi) - jnp.log(pi_tilde)))


def lower_bound_objective(mdp: TabularMDP, pi: Array, reward_lb: Array, pi_tilde: Array | None = None,
                          kl_weight: float = 1.0) -> Array:
    """J(pi) = E_{p^pi}[r_lb - log pi]   (Eq. lb_objective); with kl_weight lambda and pi_tilde [S, A],
    J_lambda(pi) = J(pi) - (lambda - 1) E_{p^pi}[log pi - log pi~], the objective of OnlineConfig.kl_weight."""
    p = stationary_distribution(mdp, pi)
    j = jnp.sum(p * (reward_lb - jnp.log(pi)))
    if pi_tilde is None:
        return j
    return j - (kl_weight - 1.0) * expected_policy_kl(p, pi, pi_tilde)


def soft_policy_improvement(q_soft: Array) -> Array:
    """pi_new(a|s) proportional to exp(Q^soft_{pi~}(s,a)): one soft policy-iteration step. [S, A]."""
    return jax.nn.softmax(q_soft, axis=-1)


def soft_optimal_policy(mdp: TabularMDP, reward: Array, num_iterations: int = 2000) -> Array:
    """The optimal policy of max_pi E_{p^pi}[r - log pi] (Eq. maxent_rl) by soft value iteration.

    The soft Bellman operator is a gamma-contraction; 2000 sweeps at gamma = 0.9 reach machine precision.
    """

    def sweep(v, _):
        q = reward + mdp.gamma * jnp.einsum("sat,t->sa", mdp.transitions, v)
        return jax.nn.logsumexp(q, axis=-1), None

    v, _ = jax.lax.scan(sweep, jnp.zeros(reward.shape[0], reward.dtype), None, length=num_iterations)
    q = reward + mdp.gamma * jnp.einsum("sat,t->sa", mdp.transitions, v)
    return jax.nn.softmax(q, axis=-1)


def nail_iteration(mdp: TabularMDP, pi_tilde: Array, expert: Array, greedy: bool = False,
                   kl_weight: float = 1.0) -> Array:
    """One exact step of Algorithm 1 (NAIL): the exact ratio, then policy improvement on J_NAIL,pi~.

    r_lb = log q/p^pi~ + log pi~. With greedy=False the step is one soft policy improvement
    pi ~ exp(Q^soft_{r_lb, pi~}); with greedy=True it solves the entropy-regularised RL problem for r_lb
    to optimality (the "full greedy step" that the theory allows, Theorem nail_alg).

    kl_weight lambda >= 1 improves J_lambda = E[r_adv - lambda (log pi - log pi~)] instead
    (OnlineConfig.kl_weight), with r_adv = log q/p^pi~: divided by lambda, the same problem for the reward
    r_adv / lambda + log pi~.
    Args: pi_tilde [S, A], expert q(s,a) [S, A]. Returns the new policy [S, A].
    """
    reward = log_density_ratio(expert, stationary_distribution(mdp, pi_tilde)) / kl_weight + jnp.log(pi_tilde)
    if greedy:
        return soft_optimal_policy(mdp, reward)
    return soft_policy_improvement(soft_q_function(mdp, reward, pi_tilde))


def expected_next_q(mdp: TabularMDP, q: Array, pi: Array) -> Array:
    """(P^pi Q)(s,a) = E_{s'~P(.|s,a), a'~pi(.|s')} Q(s',a'), the term of the change of variables. [S, A]."""
    return jnp.einsum("sat,t->sa", mdp.transitions, jnp.sum(pi * q, axis=-1))
