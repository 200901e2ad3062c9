"""tanh-Gaussian log-probs and KL against Monte Carlo; numerical stability near the bounds."""
import jax
import jax.numpy as jnp
import numpy as np

from nail_jax import distributions as D
from nail_jax import networks


def test_log_prob_matches_histogram_density():
    mean, log_std = jnp.array([0.4]), jnp.array([-0.3])
    a, u, logp = D.sample(jax.random.key(0), jnp.broadcast_to(mean, (400_000, 1)), jnp.broadcast_to(log_std, (400_000, 1)))
    counts, edges = np.histogram(np.asarray(a[:, 0]), bins=40, range=(-0.98, 0.98))
    width = edges[1] - edges[0]
    empirical = counts / (a.shape[0] * width)
    centres = jnp.asarray(0.5 * (edges[1:] + edges[:-1]))[:, None]
    analytic = np.exp(np.asarray(D.log_prob(centres, mean, log_std)))
    ok = counts > 2000  # bins with enough samples for a ~2% relative standard error
    assert ok.sum() > 25
    np.testing.assert_allclose(empirical[ok], analytic[ok], rtol=0.08)
    # the log-prob returned with a sample equals the log-prob of that action
    np.testing.assert_allclose(logp[:1000], D.log_prob(a[:1000], mean, log_std), rtol=1e-4, atol=1e-4)


def test_log_prob_is_stable_at_the_bounds():
    u = jnp.array([[20.0, -20.0]])
    lp = D.log_prob_from_pre_tanh(u, jnp.zeros(2), jnp.zeros(2))
    assert jnp.isfinite(lp).all()
    # actions exactly on the bound are clipped before atanh
    lp = D.log_prob(jnp.array([[1.0, -1.0]]), jnp.zeros(2), jnp.zeros(2))
    assert jnp.isfinite(lp).all()
    # stable Jacobian equals the naive one where the naive one is accurate
    u = jnp.linspace(-3, 3, 7)[:, None]
    np.testing.assert_allclose(D.log_tanh_jacobian(u), jnp.log(1 - jnp.tanh(u[:, 0]) ** 2), rtol=1e-5)


def test_analytic_kl_matches_monte_carlo():
    k = jax.random.key(1)
    mp, lsp = jnp.array([0.3, -0.5]), jnp.array([-0.4, -1.0])
    mq, lsq = jnp.array([0.0, -0.2]), jnp.array([-0.7, -0.5])
    n = 500_000
    a, u, logp = D.sample(k, jnp.broadcast_to(mp, (n, 2)), jnp.broadcast_to(lsp, (n, 2)))
    logq = D.log_prob_from_pre_tanh(u, mq, lsq)
    mc = logp - logq
    se = float(jnp.std(mc) / np.sqrt(n))
    analytic = float(D.kl_divergence(mp, lsp, mq, lsq))
    assert abs(float(jnp.mean(mc)) - analytic) < 4 * se + 1e-4
    assert D.kl_divergence(mp, lsp, mp, lsp) == 0.0
    assert analytic > 0.1


def test_policy_network_shapes_and_std_range():
    pi = networks.TanhGaussianPolicy(act_dim=3, hidden=(16, 16))
    obs = jax.random.normal(jax.random.key(0), (5, 4)) * 100.0
    params = pi.init(jax.random.key(1), obs)
    mean, log_std = pi.apply(params, obs)
    assert mean.shape == log_std.shape == (5, 3)
    assert jnp.all(log_std >= -5.0) and jnp.all(log_std <= 0.0)
    a, u, lp = pi.apply(params, obs, jax.random.key(2), method=pi.sample)
    assert a.shape == (5, 3) and lp.shape == (5,) and jnp.all(jnp.abs(a) <= 1.0)
    np.testing.assert_allclose(pi.apply(params, obs, method=pi.mode), jnp.tanh(mean))
    other = pi.init(jax.random.key(3), obs)
    kl = networks.policy_kl(pi, params, other, obs)
    assert kl.shape == (5,) and jnp.all(kl > 0)
    np.testing.assert_allclose(networks.policy_kl(pi, params, params, obs), 0.0, atol=1e-6)
