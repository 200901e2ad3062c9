"""DAC's absorbing states (nail_jax.rl.absorbing): terminal transitions lead into s_a and bootstrap from it,
s_a's self-loops join minibatches at the rate of one per absorbing transition, the expert's terminal
transitions are absorbed the same way, evaluation keeps the env's termination, and a saved policy takes raw
observations."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nail_jax as nj
from experiments.online_common import build_parser, make_config
from nail_jax import networks, online
from nail_jax import io as nio
from nail_jax.rl import absorbing, replay
from nail_jax.rl.sac import SACConfig
from nail_jax.rl.vec_env import Transition
from tests.test_online import tiny_config
from tests.test_rl import CounterEnv


def _rows(n, obs_dim=3):
    obs = jnp.arange(n * obs_dim, dtype=jnp.float32).reshape(n, obs_dim).at[:, -1].set(0.0)
    return Transition(obs, jnp.ones((n, 1)), jnp.ones(n), obs + 100.0 * (1 - jnp.eye(obs_dim)[-1]),
                      jnp.zeros(n, bool), jnp.zeros(n, bool))


def test_a_terminal_transition_leads_into_the_absorbing_state_and_bootstraps():
    t = _rows(3)._replace(terminated=jnp.array([False, True, False]), truncated=jnp.array([False, False, True]))
    a = absorbing.into_absorbing(t)
    np.testing.assert_array_equal(a.next_obs[1], [0.0, 0.0, 1.0])  # s_a
    kept = np.array([0, 2])  # a time limit is no end
    np.testing.assert_array_equal(np.asarray(a.next_obs)[kept], np.asarray(t.next_obs)[kept])
    assert not a.terminated.any() and a.truncated.tolist() == [False, False, True]
    assert absorbing.count_absorbing(a.next_obs) == 1
    assert absorbing.count_absorbing(a.next_obs, jnp.array([True, False, True])) == 0


def test_self_loops_join_a_minibatch_at_one_per_absorbing_transition():
    """10 of 30 stored rows lead into s_a, so a uniform draw from them plus one stored self-loop each is a
    self-loop with probability 10 / 40; a self-loop is (s_a, 0, s_a) with reward 0 and no end."""
    n = 200_000
    m = absorbing.mix_self_loops(_rows(n), jax.random.key(0), jnp.int32(10), jnp.int32(30))
    loop = np.asarray(absorbing.is_absorbing(m.obs))
    assert abs(loop.mean() - 0.25) < 0.005  # 5 standard deviations of the binomial mean
    s_a = np.array([0.0, 0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(m.obs)[loop], np.broadcast_to(s_a, (loop.sum(), 3)))
    np.testing.assert_array_equal(np.asarray(m.next_obs)[loop], np.broadcast_to(s_a, (loop.sum(), 3)))
    assert not np.asarray(m.action)[loop].any() and not np.asarray(m.reward)[loop].any()
    np.testing.assert_array_equal(np.asarray(m.obs)[~loop], np.asarray(_rows(n).obs)[~loop])  # the rest kept
    none = absorbing.mix_self_loops(_rows(8), jax.random.key(0), jnp.int32(0), jnp.int32(30))
    np.testing.assert_array_equal(none.obs, _rows(8).obs)


def test_replay_recent_is_the_newest_rows_with_unwritten_ones_masked():
    buf = replay.init(_rows(3), 6)
    buf = replay.add(buf, _rows(3))
    rows, valid = replay.recent(buf, 4)
    assert valid.tolist() == [False, True, True, True]
    np.testing.assert_array_equal(rows.obs[1:], _rows(3).obs)
    buf = replay.add(replay.add(buf, _rows(3)), _rows(3)._replace(reward=jnp.arange(3.0)))  # wraps around
    rows, valid = replay.recent(buf, 4)
    assert valid.all() and rows.reward.tolist() == [1.0, 0.0, 1.0, 2.0]


def test_online_run_with_absorbing_states_on_a_terminating_env():
    """CounterEnv terminates at t = 3 (obs 103). With absorbing states the buffer holds flagged observations,
    nothing terminated, and s_a as the s' of each of the 4 terminal steps (7 steps of 2 envs); the expert's
    terminal transitions are absorbed the same way; evaluation still ends at the env's own termination
    (return 3, reward 1 a step); the reward transfer runs on the frozen reward of the same spaces."""
    env = CounterEnv(end=3)
    obs = np.stack([np.arange(100.0, 104.0)] * 4)[..., None]  # 4 expert episodes: 100 -> 103, terminated
    demos = nj.data.from_trajectories(obs, np.zeros((4, 3, 1)), terminated_last=np.ones(4, bool))
    cfg = tiny_config("airl", iterations=1, eval_every=1, rollout_length=7, warmup_steps=0, disc_steps=2,
                      policy_steps=2, episode_length=50, eval_episodes=1, absorbing=True,
                      sac=SACConfig(num_envs=2, batch_size=8, buffer_size=64, hidden=(8,)))
    train = online.make_train(cfg, env, demos)
    carry, m = jax.jit(train)(jax.random.key(0))
    buf = carry.sac.buffer
    n = int(buf.size)
    cur, nxt = np.asarray(buf.data.obs[:n]), np.asarray(buf.data.next_obs[:n])
    into = nxt[:, 1] == 1.0
    assert into.sum() == 4 and not np.asarray(buf.data.terminated[:n]).any()
    np.testing.assert_array_equal(nxt[into], np.broadcast_to([0.0, 1.0], (4, 2)))
    np.testing.assert_array_equal(cur[into, 0], 102.0)  # the step that ended the episode
    np.testing.assert_array_equal(nxt[~into, 0], cur[~into, 0] + 1.0)
    assert not cur[:, 1].any()  # real states are flagged 0
    d = train.program.data
    np.testing.assert_array_equal(np.asarray(d.next_obs)[2::3], np.broadcast_to([0.0, 1.0], (4, 2)))
    assert not np.asarray(d.terminated).any() and float(d.obs_mean[-1]) == 0.0 and float(d.obs_std[-1]) == 1.0
    np.testing.assert_array_equal(np.asarray(m.stochastic_return), 3.0)
    assert np.isfinite(np.asarray(m.disc_loss_after)[-1]) and np.isfinite(np.asarray(m.q_loss)[-1])
    _, mt = jax.jit(online.make_transfer(cfg, env, demos))(jax.random.key(1),
                                                            (carry.disc_params, carry.pi_tilde_params))
    np.testing.assert_array_equal(np.asarray(mt.stochastic_return), 3.0)


def test_absorbing_states_a_fixed_horizon_and_truncated_termination_exclude_each_other_and_have_cli_flags():
    env = CounterEnv(end=3)
    demos = nj.data.from_trajectories(np.zeros((2, 4, 1)), np.zeros((2, 3, 1)))
    with pytest.raises(nj.ConfigError, match="absorbing: expected False when fixed_horizon is set"):
        online.make_train(tiny_config("nail", absorbing=True, fixed_horizon=True), env, demos)
    with pytest.raises(nj.ConfigError, match="absorbing: expected False when truncate_termination is set"):
        online.make_train(tiny_config("nail", absorbing=True, truncate_termination=True), env, demos)
    with pytest.raises(nj.ConfigError, match="truncate_termination: expected False when fixed_horizon is set"):
        online.make_train(tiny_config("airl", truncate_termination=True, fixed_horizon=True), env, demos)
    args = build_parser("nail", "").parse_args(["--env=pointmass", "--absorbing"])
    cfg = make_config("nail", args, "pointmass", nj.load_demos("pointmass"), 2)
    assert cfg.absorbing and not cfg.fixed_horizon and dataclasses.replace(cfg, absorbing=False) != cfg
    args = build_parser("airl", "").parse_args(["--env=pointmass", "--truncate-termination"])
    cfg = make_config("airl", args, "pointmass", nj.load_demos("pointmass"), 2)
    assert cfg.truncate_termination and not cfg.absorbing and not cfg.fixed_horizon


def test_a_saved_absorbing_policy_takes_raw_observations(tmp_path):
    """A policy trained on (obs, indicator) and saved with its (S + 1)-dim normaliser acts on raw [S] states
    as the network does on (obs, 0)."""
    policy = networks.TanhGaussianPolicy(2, (8,), log_std_max=2.0)
    params = policy.init(jax.random.key(0), jnp.zeros((1, 4)))
    mean, std = jnp.array([1.0, -1.0, 0.5, 0.0]), jnp.array([2.0, 1.0, 4.0, 1.0])
    path = str(tmp_path / "policy.msgpack")
    nio.save_policy(path, params, nj.data.Normalizer(mean, std), 2, (8,), {"log_std_max": 2.0, "absorbing": True})
    obs = jnp.array([[0.3, -0.7, 2.0], [1.0, 1.0, 1.0]])
    expected = nj.distributions.mode(policy.apply(params, (absorbing.with_flag(obs) - mean) / std)[0])
    np.testing.assert_allclose(nj.load_policy(path)(obs), expected, rtol=1e-6)
    net, _, m, s = nio.read_policy(path)
    assert m.shape == (3,) and s.shape == (3,) and net.act_dim == 2


def test_the_absorbing_state_has_one_action_at_no_log_prob_cost():
    """single_action zeroes the rows at s_a (actions and log-probs alike), real_mean averages over the rest,
    and the reward models' log pi~ is 0 at s_a and the tanh-Gaussian's log-prob elsewhere."""
    obs = jnp.array([[1.0, 2.0, 0.0], [0.0, 0.0, 1.0], [3.0, 4.0, 0.0]])
    np.testing.assert_array_equal(absorbing.single_action(obs, jnp.array([[0.5, -0.5]] * 3)),
                                  [[0.5, -0.5], [0.0, 0.0], [0.5, -0.5]])
    np.testing.assert_array_equal(absorbing.single_action(obs, jnp.array([7.0, 8.0, 9.0])), [7.0, 0.0, 9.0])
    assert float(absorbing.real_mean(obs, jnp.array([1.0, 100.0, 3.0]))) == 2.0
    assert float(absorbing.real_mean(obs[1:2], jnp.array([100.0]))) == 0.0
    policy = networks.TanhGaussianPolicy(2, (8,))
    pp = policy.init(jax.random.key(0), obs)
    action = jnp.full((3, 2), 0.3)
    expected = np.asarray(nj.distributions.log_prob(action, *policy.apply(pp, obs)))
    obs_model = online.observations.make_observation("state_action")
    for flag in (False, True):
        model = online.reward_models.make_reward_model("nail", "bce", obs_model, policy, jnp.zeros(3), jnp.ones(3),
                                                       3, 2, hidden=(8,), absorbing=flag)
        got = np.asarray(model.log_prior(pp, obs, action))
        np.testing.assert_allclose(got[[0, 2]], expected[[0, 2]], rtol=1e-6)
        assert got[1] == (0.0 if flag else expected[1])


def test_sac_bootstraps_from_the_zero_action_at_the_absorbing_state_and_does_not_train_the_policy_there():
    """A buffer of s_a's self-loops only, reward 1, gamma 0.5 and a log-prior of 100 everywhere: the soft Q
    target at s_a is r + gamma Q'(s_a, 0) with no log-prob term, so Q(s_a, 0) settles at 1 / (1 - 0.5) = 2
    (with the log-prob terms it would be near 100), and the policy, which has no choice at s_a, is not updated."""
    env = absorbing.WithAbsorbingIndicator(CounterEnv(end=3))
    cfg = SACConfig(num_envs=2, batch_size=16, buffer_size=32, hidden=(16,), gamma=0.5, tau=1.0, critic_lr=1e-2,
                    fixed_alpha=1.0, updates_per_iteration=400, absorbing=True)
    sac = nj.rl.sac.make_sac(cfg, env, reward_fn=lambda b, aux: jnp.ones(b.obs.shape[0]),
                             log_prior_fn=lambda obs, a, aux: jnp.full(obs.shape[0], 100.0))
    state = sac.init(jax.random.key(0))
    s_a = jnp.broadcast_to(absorbing.absorbing_state(2), (32, 2))
    loops = Transition(s_a, jnp.zeros((32, 1)), jnp.zeros(32), s_a, jnp.zeros(32, bool), jnp.zeros(32, bool))
    state = state.replace(buffer=replay.add(state.buffer, loops))
    new, m = jax.jit(sac.update)(state)
    critic = networks.QCritic(tuple(cfg.hidden))
    q = jax.vmap(critic.apply, in_axes=(0, None, None))(new.q_params, s_a[:1], jnp.zeros((1, 1)))
    np.testing.assert_allclose(np.asarray(q), 2.0, atol=0.05)
    for a, b in zip(jax.tree.leaves(new.policy_params), jax.tree.leaves(state.policy_params)):
        np.testing.assert_array_equal(a, b)
    assert float(m["entropy"]) == 0.0  # no real state in any minibatch
