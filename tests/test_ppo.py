"""PPO (`nail_jax.rl.ppo`): advantages and observation statistics against direct computations, and a short
point-mass run through `experiments.make_experts --trainer=ppo` that must learn, checkpoint and resume."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nail_jax import data, hyperparameters
from nail_jax.errors import ConfigError
from nail_jax.rl.ppo import ObsStats, PPOConfig, gae, update_obs_stats
from tests.helpers import run_module_long


def _gae_reference(r, v, v_next, term, end, gamma, lam):
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        a = 0.0
        for t in reversed(range(T)):
            delta = r[t, n] + gamma * (1 - term[t, n]) * v_next[t, n] - v[t, n]
            a = delta + gamma * lam * (1 - end[t, n]) * a
            adv[t, n] = a
    return adv


def test_gae_matches_a_direct_loop_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    T, N = 7, 5
    r, v, v_next = rng.normal(size=(3, T, N))
    term = rng.random((T, N)) < 0.2
    trunc = (rng.random((T, N)) < 0.2) & ~term
    adv, target = gae(*(jnp.asarray(x) for x in (r, v, v_next, term, term | trunc)), 0.97, 0.9)
    ref = _gae_reference(r, v, v_next, term, term | trunc, 0.97, 0.9)
    np.testing.assert_allclose(adv, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(target, ref + v, rtol=1e-5, atol=1e-6)
    # A truncated step bootstraps from V(s'); a terminated one does not.
    t, n = np.argwhere(trunc)[0]
    assert abs(float(adv[t, n]) - (r[t, n] + 0.97 * v_next[t, n] - v[t, n])) < 1e-5


def test_running_observation_statistics_equal_the_pooled_ones():
    rng = np.random.default_rng(1)
    batches = [rng.normal(loc=3.0, scale=2.0, size=(n, 4)) for n in (5, 17, 1, 40)]
    stats = ObsStats(jnp.zeros(()), jnp.zeros(4), jnp.zeros(4))
    for b in batches:
        stats = update_obs_stats(stats, jnp.asarray(b, jnp.float32))
    pooled = np.concatenate(batches)
    np.testing.assert_allclose(stats.mean, pooled.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.m2 / stats.count, pooled.var(0), rtol=1e-4)


def test_ppo_expert_learns_the_point_mass_and_resumes(tmp_path):
    out = tmp_path / "experts"
    common = ["--env=pointmass", "--trainer=ppo", "--num-envs=64", "--unroll-length=16", "--eval-every=10240",
              "--num-trajectories=10", "--episode-length=100", f"--output-dir={out}"]
    for steps in (["--env-steps=20480"], ["--env-steps=40960", "--resume"]):
        p = run_module_long("experiments.make_experts", common + steps)  # 56 s in all; 99 s in-process at level 0
        assert p.returncode == 0, p.stderr[-3000:]
    log = [json.loads(line) for line in (out / "pointmass_ppo_log.jsonl").read_text().splitlines()]
    assert [r["chunk"] for r in log] == list(range(1, 5)) and log[-1]["env_steps"] == 40960
    ds = data.load(str(out / "pointmass.npz"))
    m = ds.metadata
    assert m["expert_training"]["trainer"] == "ppo" and m["expert_training"]["train_env_steps"] == 40960
    # random actions score about -115 on this task, the PD expert about -7
    assert m["expert_return_mean"] > -25 and m["random_return"] < -80, (m["expert_return_mean"], m["random_return"])
    assert np.isfinite(jax.tree.leaves(ds.transitions.obs)).all()


def test_resumed_ppo_state_owns_its_buffers():
    """The chunk donates its state, and XLA refuses a buffer donated twice: a resumed state (fresh Brax MJX
    environments around the checkpointed learner) must not share buffers between leaves, as MJX's eagerly
    built state does (qpos and q)."""
    import argparse

    import nail_jax as nj
    from experiments.make_experts import _ppo_trainer

    args = argparse.Namespace(num_envs=2, unroll_length=16, discount=0.97, entropy_cost=1e-2, learning_rate=3e-4,
                              reward_scale=1.0, eval_every=32, env_steps=64, trainer="ppo")
    tr = _ppo_trainer(args, nj.envs.make_env("hopper", "mjx"), 10)
    key = jax.random.key(0)
    # as `train_expert` resumes: the saved tree's structure from eval_shape, its values host arrays (as a
    # checkpoint file gives them), so only the environments' reset is compiled
    learner, _ = tr.saved(jax.eval_shape(tr.init, key))
    restored = tr.restore((jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), learner), key), key)
    ptrs = [x.unsafe_buffer_pointer() for x in jax.tree.leaves(restored) if isinstance(x, jax.Array)]
    assert len(ptrs) > 20 and len(set(ptrs)) == len(ptrs)


@pytest.mark.parametrize("field, value, pattern", [
    ("gae_lambda", 1.5, r"gae_lambda: expected a GAE lambda in \[0, 1\], found 1.5"),
    ("clip_eps", 0.0, "clip_eps: expected a positive clipping range, found 0.0"),
    ("entropy_cost", float("nan"), "entropy_cost: expected a non-negative weight, found nan"),
    ("max_grad_norm", float("inf"), "max_grad_norm: expected a positive gradient norm, found inf"),
    ("reward_scale", float("nan"), "reward_scale: expected a finite number, found nan"),
])
def test_ppo_config_errors_name_the_field(field, value, pattern):
    """PPOConfig's real-valued fields are range-checked by name before anything is built; NaN and inf too."""
    with pytest.raises(ConfigError, match=pattern):
        hyperparameters.check(PPOConfig(**{field: value}))
    hyperparameters.check(PPOConfig())  # the defaults pass
