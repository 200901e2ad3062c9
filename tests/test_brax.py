"""The Brax path on the CPU: demonstrations with terminations (collected on MuJoCo's C engine, which steps the
same Brax task and compiles in seconds; test_host_physics checks it against MJX), and a tiny make_train whose
evaluation rolls out in the MJX environment. Slow (MJX compiles for tens of seconds), still run in CI."""
import jax
import numpy as np
import pytest

import nail_jax as nj
from nail_jax import experts


@pytest.mark.slow
def test_brax_hopper_demos_and_onail_evaluation():
    host, env = nj.envs.make_env("hopper", "mujoco"), nj.envs.make_env("hopper", "mjx")
    assert (env.observation_size, env.action_size) == (host.observation_size, host.action_size) == (11, 3)
    act = lambda obs, k: jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
    ds = experts.collect_demonstrations(host, act, jax.random.key(0), 4, 40, {"env": "hopper", "backend": "mujoco"})
    t = ds.transitions
    # a random hopper falls: episodes end by termination, which stays apart from truncation
    assert t.terminated.sum() >= 1 and not (t.terminated & t.truncated).any()
    assert (t.terminated | t.truncated).sum() == 4
    returns = np.bincount(t.episode_id, weights=t.reward)
    np.testing.assert_allclose(returns, ds.metadata["trajectory_returns"], rtol=1e-4)

    cfg = nj.TrainConfig(
        algorithm="onail", algo=nj.ONAILConfig(hidden=(16, 16), batch_size=16, critic_steps=5, actor_steps=5),
        bc=nj.BCConfig(hidden=(16, 16), batch_size=16, max_steps=20, eval_interval_steps=10),
        iterations=2, eval_every=1, eval_episodes=2, episode_length=40,
        deferred_eval=True)  # one MJX rollout in the program instead of two (init's and chunk's): half the compile
    # conftest's level-0 compile: this MJX program runs for about a second, and compiling it at full optimisation
    # (tests.helpers.jit_long_run) took 18.4 s against 13.6 s for the whole test alone on 2 cores
    _, m = jax.jit(nj.make_train(cfg, ds, env))(jax.random.key(0))
    assert m.stochastic_return.shape == (3,)
    assert np.all(np.isfinite(m.stochastic_return)) and np.all(np.isfinite(m.deterministic_return))
