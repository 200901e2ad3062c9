"""The CPU Cholesky lowering that replaces jaxlib's LAPACK call for MJX (nail_jax.envs.cpu_cholesky): exact
against NumPy in float64, the same NaN rule for matrices that are not positive definite, the same derivatives, and
free of the deadlock that two concurrent batched LAPACK factorisations cause on a 2-core CPU."""
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nail_jax.envs import cpu_cholesky


def _spd(rng, shape, n):
    a = rng.normal(size=shape + (n, n))
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n)


@pytest.mark.parametrize("n,shape", [(1, ()), (2, (3,)), (5, (2, 3)), (14, (4,))])
def test_factor_matches_numpy_in_float64(n, shape):
    rng = np.random.default_rng(n)
    a = _spd(rng, shape, n)
    garbage_above = a + np.triu(rng.normal(size=a.shape), 1)  # only the lower triangle may be read
    with jax.enable_x64(True):
        got = np.asarray(cpu_cholesky.cholesky_batch_minor(jnp.asarray(garbage_above)))
    np.testing.assert_allclose(got, np.linalg.cholesky(a), rtol=1e-12, atol=1e-12)
    assert got.shape == a.shape


def test_not_positive_definite_gives_nan_for_that_matrix_only():
    a = _spd(np.random.default_rng(0), (3,), 4)
    a[1] = -np.eye(4)
    with jax.enable_x64(True):
        got = np.asarray(cpu_cholesky.cholesky_batch_minor(jnp.asarray(a)))
    assert np.isnan(got[1]).all()
    np.testing.assert_allclose(got[[0, 2]], np.linalg.cholesky(a[[0, 2]]), rtol=1e-12, atol=1e-12)


def test_installed_lowering_serves_jnp_cholesky_and_its_derivative():
    assert cpu_cholesky.install() and cpu_cholesky.install()  # idempotent
    rng = np.random.default_rng(1)
    a = _spd(rng, (2,), 6)
    big = _spd(rng, (), cpu_cholesky.UNROLL_MAX_N + 3)  # the stablehlo path
    with jax.enable_x64(True):
        np.testing.assert_allclose(jax.jit(jnp.linalg.cholesky)(a), np.linalg.cholesky(a), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jax.jit(jnp.linalg.cholesky)(big), np.linalg.cholesky(big), rtol=1e-10, atol=1e-10)
        direction = rng.normal(size=a.shape)
        direction = direction + np.swapaxes(direction, -1, -2)
        f = jax.jit(lambda x: jnp.sum(jnp.sin(jnp.linalg.cholesky(x))))
        _, jvp = jax.jvp(f, (a,), (direction,))
        eps = 1e-6
        central = (f(a + eps * direction) - f(a - eps * direction)) / (2 * eps)
        np.testing.assert_allclose(jvp, central, rtol=1e-6)


# Two independent factorisations of 2048 matrices each: with jaxlib 0.10's LAPACK lowering this program hung
# in every one of 6 tries on the project's 2-core CPU machine (30 s limit, 20 calls each).
_CONCURRENT = textwrap.dedent("""
    import jax, jax.numpy as jnp
    from nail_jax.envs import cpu_cholesky
    cpu_cholesky.install()
    a = jax.random.normal(jax.random.key(0), (2048, 14, 14))
    a = a @ jnp.swapaxes(a, -1, -2) + 14 * jnp.eye(14)
    f = jax.jit(lambda a: jnp.linalg.cholesky(a).sum() + jnp.linalg.cholesky(2.0 * a).sum())
    for _ in range(20):
        a = a + 1e-6
        f(a).block_until_ready()
    print("done")
""")


def test_concurrent_batched_factorisations_finish():
    out = subprocess.run([sys.executable, "-c", _CONCURRENT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("done")
