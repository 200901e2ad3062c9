"""The vectorised env loop (true terminal observations, terminated vs truncated), the replay buffer, and SAC."""
import math
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import nail_jax as nj
from nail_jax.rl import replay
from nail_jax.rl.sac import SACConfig, make_sac
from nail_jax.rl.vec_env import Transition, make_vec_env
from tests.helpers import jit_long_run


@struct.dataclass
class _S:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


class CounterEnv:
    """obs = (t + offset,); terminates when t reaches `end` (if given). Reset offset differs per key."""

    observation_size, action_size = 1, 1

    def __init__(self, end=None):
        self.end = end

    def reset(self, key):
        return _S(jnp.array([100.0]), jnp.zeros(()), jnp.zeros(()))

    def step(self, s, a):
        t = s.obs[0] + 1.0
        done = jnp.zeros(()) if self.end is None else (t - 100.0 >= self.end).astype(jnp.float32)
        return _S(jnp.array([t]), jnp.ones(()), done)


def _run(env, episode_length, steps, n=2):
    reset, step = make_vec_env(env, n, episode_length)
    vs = reset(jax.random.key(0))
    out = []
    for _ in range(steps):
        vs, tr = jax.jit(step)(vs, jnp.zeros((n, 1)))
        out.append(tr)
    return vs, jax.tree.map(lambda *x: np.stack(x), *out)


def test_terminal_observation_is_kept_and_termination_is_not_truncation():
    vs, tr = _run(CounterEnv(end=3), episode_length=10, steps=5)
    # steps 1..3 of the first episode, then a reset: next_obs at the terminal step is the real s' = 103,
    # and the next transition starts from the reset observation 100.
    np.testing.assert_array_equal(tr.next_obs[:, 0, 0], [101, 102, 103, 101, 102])
    np.testing.assert_array_equal(tr.obs[:, 0, 0], [100, 101, 102, 100, 101])
    np.testing.assert_array_equal(tr.terminated[:, 0], [0, 0, 1, 0, 0])
    assert not tr.truncated.any()
    np.testing.assert_allclose(vs.last_return, [3.0, 3.0])


def test_time_limit_is_truncation():
    vs, tr = _run(CounterEnv(end=None), episode_length=2, steps=4)
    np.testing.assert_array_equal(tr.truncated[:, 0], [0, 1, 0, 1])
    assert not tr.terminated.any()
    np.testing.assert_array_equal(tr.next_obs[:, 0, 0], [101, 102, 101, 102])


def test_termination_as_truncation_resets_there_and_bootstraps():
    """envs.TerminationAsTruncation: the episode still ends and resets at the env's termination, with the true
    s' = 103 kept, but the step is stored as truncated (bootstrapped), never as terminated."""
    vs, tr = _run(nj.envs.TerminationAsTruncation(CounterEnv(end=3)), episode_length=10, steps=5)
    np.testing.assert_array_equal(tr.next_obs[:, 0, 0], [101, 102, 103, 101, 102])
    np.testing.assert_array_equal(tr.obs[:, 0, 0], [100, 101, 102, 100, 101])
    np.testing.assert_array_equal(tr.truncated[:, 0], [0, 0, 1, 0, 0])
    assert not tr.terminated.any()
    np.testing.assert_allclose(vs.last_return, [3.0, 3.0])


def test_replay_buffer_wraps_around_and_samples_written_rows():
    ex = {"x": jnp.zeros((2, 3))}
    buf = replay.init(ex, 6)
    for i in range(4):
        buf = replay.add(buf, {"x": jnp.full((2, 3), float(i + 1))})
    assert int(buf.size) == 6 and int(buf.ptr) == 2
    np.testing.assert_array_equal(buf.data["x"][:, 0], [4, 4, 2, 2, 3, 3])
    s = replay.sample(buf, jax.random.key(0), 100)
    assert set(np.unique(s["x"][:, 0])) <= {2.0, 3.0, 4.0}
    small = replay.add(replay.init(ex, 6), {"x": jnp.full((2, 3), 7.0)})
    assert set(np.unique(replay.sample(small, jax.random.key(1), 50)["x"])) == {7.0}


def test_replay_sample_recent_draws_the_last_rows_across_the_wrap():
    """The window of the newest n rows draws what indexing the newest batch would; it wraps around the
    ring, and a window wider than what is stored clips to the rows written so far."""
    ex = {"x": jnp.zeros((2,))}
    buf = replay.init(ex, 6)
    for i in range(4):  # rows [40, 41, 20, 21, 30, 31], ptr 2: the newest two are rows 0-1, the two before 4-5
        buf = replay.add(buf, {"x": jnp.array([10.0 * (i + 1), 10.0 * (i + 1) + 1])})
    k = jax.random.key(3)
    newest = jnp.array([40.0, 41.0])
    np.testing.assert_array_equal(replay.sample_recent(buf, k, 64, 2)["x"],
                                  newest[jax.random.randint(k, (64,), 0, 2)])
    assert set(np.unique(replay.sample_recent(buf, k, 200, 4)["x"])) == {30.0, 31.0, 40.0, 41.0}
    assert set(np.unique(replay.sample_recent(buf, k, 400, 100)["x"])) == {20.0, 21.0, 30.0, 31.0, 40.0, 41.0}
    one = replay.add(replay.init(ex, 6), {"x": jnp.array([7.0, 8.0])})
    assert set(np.unique(replay.sample_recent(one, k, 100, 6)["x"])) == {7.0, 8.0}


def test_sac_learns_pointmass():
    env = nj.envs.make_env("pointmass")
    cfg = SACConfig(num_envs=8, episode_length=100, batch_size=128, buffer_size=20_000, updates_per_iteration=8,
                    hidden=(32, 32))
    sac = make_sac(cfg, env)

    def train(key):
        s = sac.init(key)
        s, _ = jax.lax.scan(lambda s, _: (sac.collect(s, True)[0], None), s, None, length=50)

        def it(s, _):
            s, _ = sac.collect(s)
            return sac.update(s)

        s, m = jax.lax.scan(it, s, None, length=1200)
        ev = nj.envs.evaluate(env, sac.policy.apply, s.policy_params, nj.Normalizer.identity(4), jax.random.key(1),
                              8, 100)
        return ev.deterministic_return, m

    ret, m = jit_long_run(train)(jax.random.key(0))
    random_return = nj.load_demos("pointmass").metadata["random_return"]  # about -117
    assert ret > -25.0 > random_return, ret
    assert m["alpha"][-1] < m["alpha"][0]  # the temperature adapts towards the target entropy


def test_sac_with_custom_reward_and_fixed_alpha():
    env = nj.envs.make_env("pointmass")
    cfg = SACConfig(num_envs=2, episode_length=10, batch_size=8, buffer_size=40, updates_per_iteration=2,
                    hidden=(8,), fixed_alpha=1.0)
    seen = {}

    def reward_fn(b: Transition, aux):
        seen["called"] = True
        return aux * jnp.ones_like(b.reward)

    sac = make_sac(cfg, env, reward_fn)
    s = sac.init(jax.random.key(0))
    s, _ = sac.collect(s, True)
    s, m = jax.jit(sac.update)(s, jnp.float32(2.0))
    assert seen and float(m["alpha"]) == 1.0 and float(jnp.exp(s.log_alpha)) == 1.0


def test_sac_state_types_are_stable_across_iterations():
    """A weakly typed leaf in the initial state would make every jitted loop compile twice."""
    env = nj.envs.make_env("pointmass")
    sac = make_sac(SACConfig(num_envs=1, episode_length=10, batch_size=4, buffer_size=20, updates_per_iteration=1,
                             hidden=(4,)), env)
    s0 = sac.init(jax.random.key(0))
    s1, _ = sac.update(sac.collect(s0)[0])
    sig = lambda s: [(x.shape, x.dtype, getattr(x, "weak_type", False)) for x in jax.tree.leaves(s)]
    assert sig(s0) == sig(s1)


@pytest.mark.parametrize("multiplier, lr", [("log", 3e-2), ("linear", 1e-1)])
def test_entropy_floor_holds_the_entropy_against_a_narrow_prior(multiplier, lr):
    """With fixed alpha and a log prior, SAC minimises KL(pi || pi~) (zero reward here): a narrow pi~ (a Gaussian
    of std 0.05 at 0, on the pre-tanh value) pulls the entropy far below 0. An entropy floor at 0 nats stops it
    there, with a positive multiplier, in either parametrisation; without the floor the entropy ends more than a
    nat lower. A floor far below the entropy leaves the linear multiplier at exactly 0 (the log one only tends to
    it). An unknown parametrisation, or 'linear' without a floor, is refused."""
    env = nj.envs.make_env("pointmass")
    log_prior = lambda obs, u, aux: -0.5 * jnp.sum((u / 0.05) ** 2, -1) - jnp.log(0.05 * jnp.sqrt(2 * jnp.pi))

    def final_entropy(floor):
        cfg = SACConfig(num_envs=4, episode_length=20, batch_size=64, buffer_size=400, updates_per_iteration=50,
                        hidden=(16,), fixed_alpha=1.0, entropy_floor=floor, init_alpha=0.1, alpha_lr=lr,
                        actor_lr=3e-3, critic_lr=3e-3,
                        entropy_floor_multiplier="log" if floor is None else multiplier)
        sac = make_sac(cfg, env, lambda b, aux: jnp.zeros_like(b.reward), log_prior)

        def run(key):
            s = jax.lax.scan(lambda s, _: (sac.collect(s, True)[0], None), sac.init(key), None, length=20)[0]
            return jax.lax.scan(lambda s, _: sac.update(s), s, None, length=12)

        s, m = jax.jit(run)(jax.random.key(0))
        return float(m["entropy"][-1]), float(m["alpha"][-1]), float(s.log_alpha)

    free, alpha_free, _ = final_entropy(None)
    held, alpha_held, _ = final_entropy(0.0)
    assert free < -1.0 and alpha_free == 1.0, (free, alpha_free)
    assert -0.2 < held < 0.2 and alpha_held > 10.0, (held, alpha_held)
    above, _, parameter = final_entropy(-50.0)
    assert above > -50.0 and (parameter == 0.0 if multiplier == "linear" else parameter < math.log(1e-3)), parameter
    with pytest.raises(nj.ConfigError, match="entropy_floor"):
        make_sac(SACConfig(entropy_floor=0.0), env)
    with pytest.raises(nj.ConfigError, match="entropy_floor_multiplier: expected 'log' or 'linear'"):
        make_sac(SACConfig(fixed_alpha=1.0, entropy_floor=0.0, entropy_floor_multiplier="exp"), env)
    with pytest.raises(nj.ConfigError, match="entropy_floor_multiplier: expected 'log' unless entropy_floor is set"):
        make_sac(SACConfig(fixed_alpha=1.0, entropy_floor_multiplier="linear"), env)
