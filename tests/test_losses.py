"""Each loss against a value computed by hand on a tiny input."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nail_jax import losses, networks


def test_lower_bound_reward_and_q_relation():
    np.testing.assert_allclose(losses.lower_bound_reward(jnp.array([0.5, -1.0]), jnp.array([-2.0, 0.0])), [-1.5, -1.0])
    np.testing.assert_allclose(losses.soft_q_of_lower_bound_reward(jnp.array([3.0]), jnp.array([-0.5])), [2.5])


def test_dv_objective_hand_computed():
    q_e = jnp.array([1.0, 2.0])
    q_n = jnp.array([0.5, 1.0])
    q_0 = jnp.array([4.0, 6.0])
    g = 0.5
    nu = np.array([1.0 - 0.25, 2.0 - 0.5])
    expected = -math.log(np.mean(np.exp(nu))) + 0.5 * 5.0
    np.testing.assert_allclose(losses.dv_objective(q_e, q_n, q_0, g), expected, rtol=1e-6)
    np.testing.assert_allclose(losses.dv_critic_loss(q_e, q_n, q_0, g), -expected, rtol=1e-6)
    np.testing.assert_allclose(losses.valuedice_policy_loss(q_e, q_n, q_0, g), expected, rtol=1e-6)
    # terminated transitions lose their continuation value
    nu_t = np.array([1.0, 2.0 - 0.5])
    expected_t = -math.log(np.mean(np.exp(nu_t))) + 2.5
    np.testing.assert_allclose(
        losses.dv_objective(q_e, q_n, q_0, g, not_terminated=jnp.array([0.0, 1.0])), expected_t, rtol=1e-6)
    # gradient-penalty term is added with its weight
    np.testing.assert_allclose(
        losses.dv_critic_loss(q_e, q_n, q_0, g, gradient_penalty=2.0, gradient_penalty_weight=10.0),
        -expected + 20.0, rtol=1e-6)


def test_dv_objective_is_invariant_to_constant_shift_of_nu():
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    q_e, q_n, q_0 = (jax.random.normal(k, (8,)) for k in (k1, k2, k3))
    g = 0.9
    c = 1.7  # Q + c shifts nu by (1 - g) c, and the two terms cancel
    np.testing.assert_allclose(
        losses.dv_objective(q_e + c, q_n + c, q_0 + c, g), losses.dv_objective(q_e, q_n, q_0, g), rtol=1e-5)


def test_actor_bc_and_kl_losses():
    np.testing.assert_allclose(losses.onail_actor_loss(jnp.array([1.0, 3.0]), jnp.array([0.5, 0.5])), 2.5)
    np.testing.assert_allclose(losses.sampled_kl(jnp.array([-1.0]), jnp.array([-3.0])), [2.0])
    np.testing.assert_allclose(losses.bc_nll_loss(jnp.array([-1.0, -2.0])), 1.5)


def test_discriminator_losses_hand_computed():
    le, la = jnp.array([0.0, 2.0]), jnp.array([-1.0])
    expected = 0.5 * (math.log(2) + math.log1p(math.exp(-2.0))) + math.log1p(math.exp(-1.0))
    np.testing.assert_allclose(losses.bce_discriminator_loss(le, la), expected, rtol=1e-6)
    nu_a, nu_e = jnp.array([1.0, 3.0]), jnp.array([0.0, math.log(3.0)])
    np.testing.assert_allclose(losses.kliep_loss(nu_a, nu_e), -(2.0 - 2.0 + 1.0), rtol=1e-6)


def test_rewards_hand_computed():
    np.testing.assert_allclose(losses.gail_reward(jnp.array([0.0])), [math.log(2.0)], rtol=1e-6)
    np.testing.assert_allclose(losses.airl_reward(jnp.array([1.0]), jnp.array([-0.5])), [1.5])
    np.testing.assert_allclose(losses.airl_logits(jnp.array([1.0]), jnp.array([-0.5])), [1.5])
    np.testing.assert_allclose(losses.fgan_rkl_reward(jnp.array([0.25])), [-1.25])


def test_airl_disentangled_structure():
    f, h, h_next = jnp.array([1.0, 1.0]), jnp.array([2.0, 2.0]), jnp.array([4.0, 4.0])
    term = jnp.array([0.0, 1.0])
    np.testing.assert_allclose(losses.airl_disentangled_reward(f, h, h_next, term, 0.5), [1.0 + 2.0 - 2.0, 1.0 - 2.0])
    net = networks.DisentangledReward(gamma=0.9, hidden=(8,))
    s, s2 = jax.random.normal(jax.random.key(0), (2, 3, 4))
    params = net.init(jax.random.key(1), s, s2, jnp.zeros(3))
    nu_bar, f_s = net.apply(params, s, s2, jnp.zeros(3))
    h = networks.Discriminator((8,))
    hs = h.apply({"params": params["params"]["shaping"]}, s)
    hs2 = h.apply({"params": params["params"]["shaping"]}, s2)
    np.testing.assert_allclose(nu_bar, f_s + 0.9 * hs2 - hs, rtol=1e-5, atol=1e-6)
    # f depends on s only: changing s' moves nu_bar only through the shaping term
    nu_bar2, f_s2 = net.apply(params, s, s2 + 1.0, jnp.zeros(3))
    np.testing.assert_allclose(f_s2, f_s)


def test_gradient_penalty_of_linear_function():
    w = jnp.array([3.0, 4.0])  # |grad| = 5 everywhere
    real = jax.random.normal(jax.random.key(0), (6, 2))
    fake = jax.random.normal(jax.random.key(1), (6, 2))
    gp = losses.gradient_penalty(lambda x: x @ w, real, fake, jax.random.key(2))
    np.testing.assert_allclose(gp, 16.0, rtol=1e-5)


def test_logit_penalty_hand_computed():
    # (mean(1, 4) + mean(9)) / 2 = (2.5 + 9) / 2
    np.testing.assert_allclose(losses.logit_penalty(jnp.array([1.0, -2.0]), jnp.array([3.0])), 5.75, rtol=1e-6)


def test_orthogonal_regularizer_hand_computed():
    params = {"dense": {"kernel": jnp.array([[1.0, 1.0], [0.0, 1.0]]), "bias": jnp.ones(2)}}
    # W^T W = [[1, 1], [1, 2]], off-diagonal squares sum to 2
    np.testing.assert_allclose(losses.orthogonal_regularizer(params), 2.0)


def test_shape_checks_raise():
    with pytest.raises(AssertionError):
        losses.dv_objective(jnp.zeros(3), jnp.zeros(4), jnp.zeros(2), 0.9)
    with pytest.raises(AssertionError):
        losses.onail_actor_loss(jnp.zeros((3, 1)), jnp.zeros((3, 1)))
