"""Property-based tests (hypothesis) of the losses' invariants and of the loaders."""
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from nail_jax import data, distributions, losses

finite = st.floats(-5.0, 5.0, allow_nan=False, width=32)
SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(hnp.arrays(np.float32, st.integers(1, 16), elements=finite), st.floats(0.0, 0.99), st.floats(-20.0, 20.0))
def test_dv_objective_invariant_to_constant_added_to_q(q, gamma, c):
    """Q -> Q + c shifts nu = Q - gamma Q' by (1 - gamma) c; the log-mean-exp and the linear term cancel it."""
    q_e, q_n, q_0 = jnp.asarray(q), jnp.asarray(q[::-1]), jnp.asarray(q * 0.5)
    a = losses.dv_objective(q_e, q_n, q_0, gamma)
    b = losses.dv_objective(q_e + c, q_n + c, q_0 + c, gamma)
    np.testing.assert_allclose(a, b, atol=1e-4 * (1 + abs(c)))


@SETTINGS
@given(hnp.arrays(np.float32, (4,), elements=finite), hnp.arrays(np.float32, (4,), elements=st.floats(-5, 0, width=32)),
       hnp.arrays(np.float32, (4,), elements=finite), hnp.arrays(np.float32, (4,), elements=st.floats(-5, 0, width=32)))
def test_kl_is_non_negative_and_zero_on_itself(m1, s1, m2, s2):
    kl = distributions.kl_divergence(jnp.asarray(m1), jnp.asarray(s1), jnp.asarray(m2), jnp.asarray(s2))
    assert kl >= -1e-5
    np.testing.assert_allclose(distributions.kl_divergence(jnp.asarray(m1), jnp.asarray(s1), jnp.asarray(m1),
                                                           jnp.asarray(s1)), 0.0, atol=1e-6)


@SETTINGS
@given(hnp.arrays(np.float32, st.integers(1, 8), elements=finite), hnp.arrays(np.float32, st.integers(1, 8), elements=finite))
def test_discriminator_losses_bounds(le, la):
    assert losses.bce_discriminator_loss(jnp.asarray(le), jnp.asarray(la)) >= 0.0
    # -KLIEP is a lower bound on KL(p||q) >= 0 only at the optimum; the loss itself is >= -(max nu) - 1 + ...
    # what always holds: E_q[exp nu] >= 0, so loss >= -E_p[nu] - 1
    assert losses.kliep_loss(jnp.asarray(la), jnp.asarray(le)) >= -np.mean(la) - 1.0 - 1e-5


@SETTINGS
@given(st.integers(1, 4), st.integers(2, 12), st.integers(1, 5), st.integers(1, 3), st.integers(0, 2**31 - 1))
def test_from_trajectories_save_load_round_trip(n, T, obs_dim, act_dim, seed):
    import tempfile

    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, T + 1, obs_dim))
    act = rng.uniform(-1, 1, size=(n, T, act_dim))
    term = rng.random(n) < 0.5
    ds = data.from_trajectories(obs, act, rng.normal(size=(n, T)), terminated_last=term, metadata={"env": "x"})
    assert len(ds) == n * T and ds.num_trajectories == n
    assert ds.transitions.terminated.sum() == term.sum()
    assert ds.transitions.truncated.sum() == n - term.sum()
    np.testing.assert_array_equal(ds.transitions.next_obs[: T - 1], ds.transitions.obs[1:T])
    with tempfile.TemporaryDirectory() as d:
        data.save(ds, f"{d}/x.npz")
        back = data.load(f"{d}/x.npz")
    for a, b in zip(ds.transitions, back.transitions):
        np.testing.assert_array_equal(a, b)
    tr, va = data.split_by_trajectory(ds, 0.3, seed)
    assert len(tr) + len(va) == len(ds) and len(va) >= 1


@SETTINGS
@given(hnp.arrays(np.float32, (3, 2), elements=st.floats(-0.9921875, 0.9921875, width=32)), hnp.arrays(np.float32, (2,), elements=finite),
       hnp.arrays(np.float32, (2,), elements=st.floats(-3, 0, width=32)))
def test_log_prob_round_trip_of_atanh(a, mean, log_std):
    u = jnp.arctanh(jnp.asarray(a))
    np.testing.assert_allclose(distributions.log_prob(jnp.asarray(a), mean, log_std),
                               distributions.log_prob_from_pre_tanh(u, mean, log_std), rtol=1e-4, atol=1e-3)
