"""make_update_fn, the phase schedule, vmap-equals-loop, BC early stopping and make_train."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nail_jax as nj
from nail_jax import ConfigError
from nail_jax.offline import bc
from nail_jax.offline.train import sample_batch
from tests.helpers import DEFAULT_EMITTERS, run_planted_divergence, scale_per_seed, synthetic_dataset

SMALL = dict(hidden=(16, 16), batch_size=8)


def _batch(key, obs_dim=11, act_dim=3, B=8):
    k = jax.random.split(key, 4)
    return nj.Batch(
        obs=jax.random.normal(k[0], (B, obs_dim)),
        action=jnp.tanh(jax.random.normal(k[1], (B, act_dim))),
        next_obs=jax.random.normal(k[2], (B, obs_dim)),
        init_obs=jax.random.normal(k[3], (B, obs_dim)),
    )


def _leaves_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


SNIPPET = """
import jax, jax.numpy as jnp
from nail_jax import make_update_fn, Batch
init, update = make_update_fn("onail", obs_dim=11, act_dim=3, hidden=(32, 32))
state = init(jax.random.key(0))
k = jax.random.split(jax.random.key(5), 4)
batch = Batch(jax.random.normal(k[0], (16, 11)), jnp.tanh(jax.random.normal(k[1], (16, 3))),
              jax.random.normal(k[2], (16, 11)), jax.random.normal(k[3], (16, 11)))
state, metrics = jax.jit(update)(state, batch, jax.random.key(1))
key = jax.random.key(2)
states = jax.vmap(init)(jax.random.split(key, 8))
batches = jax.tree.map(lambda x: jnp.broadcast_to(x, (8,) + x.shape), batch)
keys = jax.random.split(key, 8)
states, metrics = jax.jit(jax.vmap(update))(states, batches, keys)
print("ok", metrics["loss"].shape)
"""

# What README says of the state and of `update` after the snippet: one update is one step; the state carries
# the policy with pure apply / act functions (as flax's TrainState carries apply_fn); the algorithm's own.
STATE_CHECKS = """
import numpy as np
assert int(state.step) == 1 and states.step.shape == (8,) and np.all(np.isfinite(metrics["loss"]))
alg = update.algorithm
mean, log_std = alg.policy_apply(state.policy_params, batch.obs)
assert mean.shape == log_std.shape == (16, 3)
a = alg.act(state.policy_params, batch.obs, jax.random.key(0))
assert a.shape == (16, 3) and jnp.all(jnp.abs(a) <= 1)
np.testing.assert_allclose(state.policy_apply(state.policy_params, batch.obs)[0], mean)
np.testing.assert_allclose(state.act(batch.obs, deterministic=True), jnp.tanh(mean), rtol=1e-6)
assert state.act(batch.obs, jax.random.key(0)).shape == (16, 3)
print("state ok")
"""


def test_readme_snippet_runs_outside_the_repository(tmp_path):
    import subprocess
    import sys

    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", SNIPPET + STATE_CHECKS], cwd=tmp_path, env=env, capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr
    assert "ok (8,)" in out.stdout and "state ok" in out.stdout


def test_onail_schedule_pi_tilde_and_frozen_networks():
    n_q, n_pi = 3, 4
    init, update = nj.make_update_fn("onail", 11, 3, critic_steps=n_q, actor_steps=n_pi, **SMALL)
    update = jax.jit(update)
    state = init(jax.random.key(0))
    key = jax.random.key(1)
    for step in range(2 * (n_q + n_pi) + 1):
        key, kb, ku = jax.random.split(key, 3)
        new, m = update(state, _batch(kb), ku)
        in_critic_phase = step % (n_q + n_pi) < n_q
        assert int(m["phase"]) == (0 if in_critic_phase else 1)
        if in_critic_phase:
            assert _leaves_equal(new.policy_params, state.policy_params)  # the actor does not move
            assert not _leaves_equal(new.critic_params, state.critic_params)
        else:
            assert _leaves_equal(new.critic_params, state.critic_params)  # the critic does not move
            assert not _leaves_equal(new.policy_params, state.policy_params)
        boundary = (step + 1) % (n_q + n_pi) == 0
        if boundary:
            assert _leaves_equal(new.pi_tilde_params, new.policy_params)  # pi~ <- pi
            assert not _leaves_equal(new.pi_tilde_params, state.pi_tilde_params)
        else:
            assert _leaves_equal(new.pi_tilde_params, state.pi_tilde_params)  # frozen in between
        state = new


def test_valuedice_schedule_five_to_one():
    init, update = nj.make_update_fn("valuedice", 11, 3, **SMALL)
    update = jax.jit(update)
    state = init(jax.random.key(0))
    phases = []
    for i in range(12):
        state, m = update(state, _batch(jax.random.key(i)), jax.random.key(100 + i))
        phases.append(int(m["phase"]))
    assert phases == [0, 0, 0, 0, 0, 1] * 2


def test_bc_update_lowers_nll():
    init, update = nj.make_update_fn("bc", 11, 3, hidden=(32, 32), lr=1e-2)
    state = init(jax.random.key(0))
    batch = _batch(jax.random.key(1), B=32)
    first = None
    update = jax.jit(update)
    for i in range(50):
        state, m = update(state, batch, jax.random.key(i))
        first = m["loss"] if first is None else first
    assert m["loss"] < first - 0.5


def test_vmapped_update_equals_loop():
    init, update = nj.make_update_fn("onail", 11, 3, critic_steps=2, actor_steps=2, **SMALL)
    keys = jax.random.split(jax.random.key(0), 3)
    states = jax.vmap(init)(keys)
    batches = jax.vmap(_batch)(jax.random.split(jax.random.key(1), 3))
    ukeys = jax.random.split(jax.random.key(2), 3)
    vupdate = jax.jit(jax.vmap(update))
    supdate = jax.jit(update)
    vs = states
    singles = [init(k) for k in keys]
    for t in range(4):
        vs, _ = vupdate(vs, batches, ukeys)
        singles = [supdate(s, jax.tree.map(lambda x: x[i], batches), ukeys[i])[0] for i, s in enumerate(singles)]
    for i, s in enumerate(singles):
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[i], vs.policy_params)), jax.tree.leaves(s.policy_params)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("algorithm", ["onail", "valuedice"])
def test_bfloat16_compute_dtype_keeps_float32_state_and_tracks_float32_updates(algorithm):
    """compute_dtype="bfloat16" rounds activations only: parameters, optimiser states and losses stay
    float32, and a few updates from the same start move the parameters as float32 updates do (to bf16 accuracy)."""
    kw = dict(critic_steps=2, actor_steps=2, **SMALL) if algorithm == "onail" else SMALL
    runs = {}
    for dtype in ("float32", "bfloat16"):
        init, update = nj.make_update_fn(algorithm, 11, 3, compute_dtype=dtype, **kw)
        state, update = init(jax.random.key(0)), jax.jit(update)
        start = state
        for i in range(6):  # critic and actor steps of both schedules
            state, m = update(state, _batch(jax.random.key(i)), jax.random.key(100 + i))
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves((state.policy_params, state.critic_params,
                                                                    state.policy_opt_state)) if x.dtype != jnp.int32)
        assert m["loss"].dtype == jnp.float32 and np.isfinite(float(m["loss"]))
        runs[dtype] = (start, state)
    (s32, e32), (s16, e16) = runs["float32"], runs["bfloat16"]
    assert all(_leaves_equal(a, b) for a, b in [(s32.policy_params, s16.policy_params)])  # same start
    params = lambda s: (s.policy_params, s.critic_params)
    d32 = jax.tree.leaves(jax.tree.map(lambda a, b: a - b, params(e32), params(s32)))
    d16 = jax.tree.leaves(jax.tree.map(lambda a, b: a - b, params(e16), params(s16)))
    cos = sum(float(jnp.vdot(a, b)) for a, b in zip(d32, d16)) / np.sqrt(
        sum(float(jnp.vdot(a, a)) for a in d32) * sum(float(jnp.vdot(b, b)) for b in d16))
    assert cos > 0.9, cos
    with pytest.raises(ConfigError, match="compute_dtype: expected one of"):
        nj.make_update_fn(algorithm, 11, 3, compute_dtype="float16")


def test_config_errors():
    with pytest.raises(ConfigError, match="algorithm: expected one of"):
        nj.make_update_fn("gail_offline", 3, 1)
    with pytest.raises(ConfigError, match="actor_lr: expected a positive learning rate, found -0.1"):
        nj.make_update_fn("onail", 3, 1, actor_lr=-0.1)
    with pytest.raises(ConfigError, match=r"gamma: expected a discount in \[0, 1\), found 1.0"):
        nj.make_update_fn("valuedice", 3, 1, gamma=1.0)
    with pytest.raises(ConfigError, match=r"found \['critic_stepz'\]"):
        nj.make_update_fn("onail", 3, 1, critic_stepz=3)
    with pytest.raises(ConfigError, match="obs_dim"):
        nj.make_update_fn("bc", 0, 1)
    with pytest.raises(ConfigError, match="kl"):
        nj.make_update_fn("onail", 3, 1, kl="exact")


def test_negative_seeds_are_refused_by_name():
    """numpy's generators, which draw the demos and the train/validation split, refuse negative seeds with a
    bare "expected non-negative integer" from deep inside the loader; the library names the seed first."""
    ds = synthetic_dataset()
    with pytest.raises(ConfigError, match="seed: expected a non-negative integer, found -1. Fix: pass 0 or more"):
        nj.data.select_trajectories(ds, 2, -1)
    with pytest.raises(ConfigError, match="seed: expected a non-negative integer, found -3"):
        nj.data.split_by_trajectory(ds, 0.2, -3)
    with pytest.raises(ConfigError, match="split_seed: expected a non-negative integer, found -1"):
        nj.make_train(nj.TrainConfig(algorithm="bc", split_seed=-1), ds, nj.envs.make_env("pointmass"))
    assert len(nj.data.select_trajectories(ds, 2, 0).metadata["selected_episodes"]) == 2  # 0 is a seed


def test_wrong_batch_shape_is_rejected():
    init, update = nj.make_update_fn("bc", 11, 3, **SMALL)
    with pytest.raises(AssertionError):
        update(init(jax.random.key(0)), _batch(jax.random.key(1), obs_dim=10), jax.random.key(2))


# ---------------------------------------------------------------------------------------------------
# make_train on the pure-JAX point mass
# ---------------------------------------------------------------------------------------------------


def _tiny_config(algorithm, **kw):
    algo = {"onail": nj.ONAILConfig(critic_steps=20, actor_steps=40, **SMALL),
            "valuedice": nj.ValueDiceConfig(**SMALL), "bc": None}[algorithm]
    bc_cfg = nj.BCConfig(hidden=SMALL["hidden"], batch_size=8, max_steps=200, eval_interval_steps=50, patience=2,
                         lr=1e-3)
    base = dict(algorithm=algorithm, algo=algo, bc=bc_cfg, iterations=4, eval_every=2, eval_episodes=2,
                episode_length=20)
    base.update(kw)
    return nj.TrainConfig(**base)


@pytest.fixture(scope="module")
def pointmass():
    return nj.data.select_trajectories(nj.load_demos("pointmass"), 6, seed=0), nj.envs.make_env("pointmass")


def test_make_train_vmap_equals_single_seed(pointmass):
    ds, env = pointmass
    train = nj.make_train(_tiny_config("onail"), ds, env)
    keys = jax.random.split(jax.random.key(0), 2)
    states, ms = jax.jit(jax.vmap(train))(keys)
    assert ms.stochastic_return.shape == (2, 3)  # evaluation after BC, then every 2 of 4 iterations
    bc_steps = int(ms.gradient_steps[0, 0])
    np.testing.assert_array_equal(ms.gradient_steps[0], [bc_steps, bc_steps + 120, bc_steps + 240])
    assert np.all(np.isfinite(ms.stochastic_return)) and np.all(np.isfinite(ms.deterministic_return))
    s1, m1 = jax.jit(train)(keys[1])
    np.testing.assert_allclose(ms.stochastic_return[1], m1.stochastic_return, rtol=1e-4, atol=1e-4)
    for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[1], states.policy_params)), jax.tree.leaves(s1.policy_params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_several_datasets_in_one_program_train_each_as_alone(pointmass):
    """make_train over datasets of 2 and 6 demonstrations (padded, stacked) gives each member the run it
    would have alone: the same BC warm start (its own validation rows), steps, losses and returns."""
    ds6, env = pointmass
    ds2 = nj.data.select_trajectories(ds6, 2, seed=1)
    cfg = _tiny_config("onail")
    key = jax.random.key(4)
    program = nj.make_program(cfg, [ds2, ds6], env)
    assert program.members == 2 and program.data.obs.shape[0] == 2 and len(program.normalizer) == 2
    np.testing.assert_array_equal(program.data.num_train, [nj.make_program(cfg, d, env).data.obs.shape[0]
                                                           for d in (ds2, ds6)])
    s_both, m_both = jax.jit(nj.make_train(cfg, [ds2, ds6], env))(key)
    assert m_both.stochastic_return.shape == (2, 3)
    for g, d in enumerate((ds2, ds6)):
        s, m = jax.jit(nj.make_train(cfg, d, env))(key)
        np.testing.assert_array_equal(m_both.gradient_steps[g], m.gradient_steps)  # same early stop
        # Not the actor loss: it holds the critic's output bias, which the shift-invariant DV loss leaves
        # to Adam's normalised rounding noise (0.015 apart here), while no gradient of the policy sees it.
        for field in ("bc_val_nll", "critic_loss", "stochastic_return", "deterministic_return"):
            np.testing.assert_allclose(getattr(m_both, field)[g], getattr(m, field), rtol=1e-4, atol=1e-4,
                                       err_msg=field)
        for a, b in zip(jax.tree.leaves(s_both.policy_params), jax.tree.leaves(s.policy_params)):
            np.testing.assert_allclose(a[g], b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ConfigError, match="batch_size: expected at most"):
        nj.make_program(_tiny_config("onail", algo=nj.ONAILConfig(batch_size=500)), [ds2, ds6], env)


@pytest.mark.parametrize("algorithm", ["bc", "valuedice"])
def test_make_train_runs_each_algorithm(pointmass, algorithm):
    ds, env = pointmass
    kw = dict(iterations=60, eval_every=30) if algorithm == "valuedice" else {}
    _, ms = jax.jit(nj.make_train(_tiny_config(algorithm, **kw), ds, env))(jax.random.key(0))
    assert ms.stochastic_return.shape == (3,) and np.all(np.isfinite(ms.stochastic_return))


def test_bc_early_stopping_restores_best_parameters(pointmass):
    ds, _ = pointmass
    bc_cfg = nj.BCConfig(hidden=(16, 16), batch_size=8, eval_interval_steps=50, patience=1, lr=5e-2)
    program = nj.make_program(_tiny_config("bc", bc=bc_cfg), ds, None)
    alg = program.algorithm
    cfg = alg.config
    d = program.data
    block = bc.make_block(alg, lambda k: sample_batch(d, k, cfg.batch_size), d.val_obs, d.val_action)
    es = bc.init_early_stopping(alg.init(jax.random.key(0)))
    es, vals = jax.jit(lambda es, ks: jax.lax.scan(block, es, ks))(es, jax.random.split(jax.random.key(1), 30))
    best_nll = bc.nll(alg.policy, es.best_params, d.val_obs, d.val_action)
    np.testing.assert_allclose(best_nll, es.best_val_nll, rtol=1e-6)
    np.testing.assert_allclose(es.best_val_nll, np.min(np.asarray(vals)), rtol=1e-6)
    # patience 1 at a large learning rate stops well before 30 checks, and then nothing moves
    assert bool(es.stopped) and int(es.steps_taken) < 30 * 50
    assert int(es.train.step) == int(es.steps_taken)
    es2, _ = jax.jit(block)(es, jax.random.key(5))
    assert _leaves_equal(es2.train.policy_params, es.train.policy_params)
    assert _leaves_equal(es2.best_params, es.best_params)
    final_nll = bc.nll(alg.policy, es.train.policy_params, d.val_obs, d.val_action)
    assert best_nll <= final_nll


def test_bc_scan_while_equals_scan_and_stops_with_the_last_seed(pointmass):
    """The early-exit loop of BC's warm start gives the full scan's result, per seed under vmap, but runs
    only the blocks of its slowest seed."""
    ds, _ = pointmass
    bc_cfg = nj.BCConfig(hidden=(16, 16), batch_size=8, eval_interval_steps=50, patience=1, lr=5e-2)
    program = nj.make_program(_tiny_config("bc", bc=bc_cfg), ds, None)
    alg, d = program.algorithm, program.data
    block = bc.make_block(alg, lambda k: sample_batch(d, k, alg.config.batch_size), d.val_obs, d.val_action)
    es0 = jax.vmap(lambda k: bc.init_early_stopping(alg.init(k)))(jax.random.split(jax.random.key(0), 3))
    ks = jax.vmap(lambda k: jax.random.split(k, 30))(jax.random.split(jax.random.key(1), 3))
    full = jax.jit(jax.vmap(lambda e, k: jax.lax.scan(block, e, k)[0]), compiler_options=DEFAULT_EMITTERS)(es0, ks)
    early_exit = lambda e, k: bc.scan_while(lambda x, kk: block(x, kk)[0], e, k, lambda x: ~x.stopped)
    early, runs = jax.jit(jax.vmap(early_exit), compiler_options=DEFAULT_EMITTERS)(es0, ks)
    assert bool(np.all(np.asarray(full.stopped)))
    np.testing.assert_array_equal(early.steps_taken, full.steps_taken)
    np.testing.assert_array_equal(runs, np.asarray(full.steps_taken) // 50)  # each seed ran until it stopped
    assert int(np.max(runs)) < 30
    for a, b in zip(jax.tree.leaves((early.best_params, early.train.policy_params, early.best_val_nll)),
                    jax.tree.leaves((full.best_params, full.train.policy_params, full.best_val_nll))):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_make_train_rejects_bad_inputs(pointmass):
    ds, env = pointmass
    with pytest.raises(ConfigError, match="eval_every"):
        nj.make_train(_tiny_config("onail", eval_every=3), ds, env)
    with pytest.raises(ConfigError, match="batch_size: expected at most"):
        nj.make_train(_tiny_config("onail", algo=nj.ONAILConfig(batch_size=10_000)), ds, env)
    wrong = nj.envs.PointMass()
    wrong.observation_size = 5
    with pytest.raises(nj.DatasetError, match="dim 5"):
        nj.make_train(_tiny_config("onail"), ds, wrong)


def test_planted_diverging_seed_is_frozen_and_others_continue(pointmass):
    ds, env = pointmass
    program = nj.make_program(_tiny_config("onail", iterations=4, eval_every=2), ds, env)
    # Plant: seed 1's critic weights are scaled so that its activations overflow float32 (finite params, inf loss).
    m0, planted, (c_ref, m_ref), (c_bad, m_bad) = run_planted_divergence(program, lambda c, scale: c._replace(
        state=c.state.replace(critic_params=scale_per_seed(c.state.critic_params, scale))))
    bc_steps = int(m0.gradient_steps[1])
    np.testing.assert_array_equal(m_bad.diverged_at, [-1, bc_steps, -1])  # frozen at its first update
    # the frozen seed kept its last finite state: its planted starting parameters
    assert _leaves_equal(jax.tree.map(lambda x: x[1], c_bad.state.policy_params),
                         jax.tree.map(lambda x: x[1], planted.state.policy_params))
    assert nj.divergence.all_finite(c_bad.state.policy_params)
    # the healthy seeds are unaffected
    for i in (0, 2):
        assert _leaves_equal(jax.tree.map(lambda x: x[i], c_bad.state.policy_params),
                             jax.tree.map(lambda x: x[i], c_ref.state.policy_params))
    np.testing.assert_array_equal(m_ref.diverged_at, [-1, -1, -1])


def test_same_seed_same_device_is_bit_identical(pointmass):
    ds, env = pointmass
    cfg = _tiny_config("onail")
    _, m1 = jax.jit(nj.make_train(cfg, ds, env))(jax.random.key(7))
    jax.clear_caches()  # a fresh compilation, as a new process would do
    _, m2 = jax.jit(nj.make_train(cfg, ds, env))(jax.random.key(7))
    for a, b in zip(m1, m2):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    _, m3 = jax.jit(nj.make_train(cfg, ds, env))(jax.random.key(8))
    assert not np.array_equal(np.asarray(m1.stochastic_return), np.asarray(m3.stochastic_return))


@pytest.mark.parametrize("algorithm", ["onail", "bc"])
def test_deferred_evaluation_gives_the_in_loop_returns(pointmass, algorithm):
    """deferred_eval rolls out the same policies with the same keys after training, all in one batch."""
    ds, env = pointmass
    keys = jax.random.split(jax.random.key(3), 2)
    _, m_loop = jax.jit(jax.vmap(nj.make_train(_tiny_config(algorithm), ds, env)))(keys)
    _, m_late = jax.jit(jax.vmap(nj.make_train(_tiny_config(algorithm, deferred_eval=True), ds, env)))(keys)
    assert np.all(np.isfinite(m_late.stochastic_return))
    np.testing.assert_allclose(m_late.stochastic_return, m_loop.stochastic_return, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(m_late.deterministic_return, m_loop.deterministic_return, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(m_late.gradient_steps, m_loop.gradient_steps)


def test_pi_tilde_tables_give_the_steps_that_recompute_pi_tilde():
    """O-NAIL's once-per-iteration table of pi~ outputs feeds each step the values it would compute itself."""
    from benchmarks.offline_throughput import synthetic_data
    from nail_jax.offline.train import frozen_policy_tables, run_iteration, tables_pay_off

    d = synthetic_data(300, 11, 3)
    alg = nj.make_algorithm("onail", 11, 3, hidden=(16, 16), batch_size=8, critic_steps=3, actor_steps=40)
    state = alg.init(jax.random.key(0))
    # pi~ unlike pi, so that a step reading pi's outputs in place of pi~'s would differ
    state = state.replace(pi_tilde_params=jax.tree.map(lambda x: 1.3 * x + 0.05, state.pi_tilde_params))
    tables = frozen_policy_tables(alg, state, d)
    mean, log_std = alg.policy.apply(state.pi_tilde_params, d.next_obs)
    np.testing.assert_allclose(tables.next_obs[0], mean, atol=1e-6)
    np.testing.assert_allclose(tables.next_obs[1], log_std, atol=1e-6)
    key = jax.random.key(5)
    opt_states = lambda s: [x for x in jax.tree.leaves((s.policy_opt_state, s.critic_opt_state))
                            if jnp.issubdtype(x.dtype, jnp.floating)]  # (not Adam's step count)
    for phase in alg.phases:
        step = jax.jit(phase.step)  # (eagerly, each of the step's hundreds of ops would compile on its own)
        fresh, m_fresh = step(state, sample_batch(d, key, 8), key)
        cached, m_cached = step(state, sample_batch(d, key, 8, tables), key)
        np.testing.assert_allclose(m_cached["loss"], m_fresh["loss"], rtol=1e-5)
        # The same gradients: Adam's first moments after one step are (1 - beta1) g. (Not the parameters:
        # Adam's first step is lr * g / (|g| + eps), so a gradient at rounding level, such as that of the critic's
        # output bias, to which the DV loss is invariant without terminations, moves a parameter by anything up
        # to lr, differently in two compilations.)
        scale = max(float(np.max(np.abs(x))) for x in opt_states(fresh))
        for a, b in zip(opt_states(fresh), opt_states(cached)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * scale)
    # a whole iteration, tables forced on against off: the same losses
    run = lambda t: jax.jit(lambda s, k: run_iteration(alg, s, k, d, 8, 1, t))(state, key)[1]
    np.testing.assert_allclose(jnp.stack(run(True)), jnp.stack(run(False)), rtol=1e-4)
    # tabulating pays off at 43 steps of 8 rows against 900 table rows? No; at the paper's 11000 steps, yes.
    assert not tables_pay_off(alg, d, 8)
    paper = nj.make_algorithm("onail", 11, 3, hidden=(16, 16), batch_size=8)
    assert tables_pay_off(paper, d, 8)
    assert not tables_pay_off(nj.make_algorithm("valuedice", 11, 3, hidden=(16, 16)), d, 8)


def test_frozen_critic_cast_once_per_phase_gives_the_per_step_casts_values():
    """Under bf16 activations O-NAIL's actor phase casts its frozen critic once; the iteration is unchanged
    (the same rounding), the state keeps its float32 critic, and float32 is untouched."""
    from benchmarks.offline_throughput import synthetic_data
    from nail_jax.offline.train import cast_frozen_fields, run_iteration

    d = synthetic_data(300, 11, 3)
    alg = nj.make_algorithm("onail", 11, 3, hidden=(16, 16), batch_size=8, critic_steps=3, actor_steps=6,
                            compute_dtype="bfloat16")
    state, key = alg.init(jax.random.key(0)), jax.random.key(3)
    actor = alg.phases[1]
    assert actor.frozen == ("critic_params",) and alg.phases[0].frozen == ()
    cast, held = cast_frozen_fields(alg, actor, state)
    assert {x.dtype for x in jax.tree.leaves(cast.critic_params)} == {jnp.dtype(jnp.bfloat16)}
    assert held["critic_params"] is state.critic_params
    run = lambda once: jax.jit(lambda s, k: run_iteration(alg, s, k, d, 8, cast_frozen=once))(state, key)
    (s_once, l_once), (s_step, l_step) = run(True), run(False)
    np.testing.assert_array_equal(jnp.stack(l_once), jnp.stack(l_step))
    for a, b in zip(jax.tree.leaves(s_once), jax.tree.leaves(s_step)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    f32 = nj.make_algorithm("onail", 11, 3, hidden=(16, 16), batch_size=8, critic_steps=3, actor_steps=6)
    s32 = f32.init(jax.random.key(0))
    assert cast_frozen_fields(f32, f32.phases[1], s32) == (s32, {})
