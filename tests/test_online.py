"""Online NAIL / AIRL / GAIL: the ratio estimators' optima, tiny end-to-end runs on the pure-JAX point mass
that must improve both the discriminator objective and the imitation return, vmap = loop over seeds,
true terminal observations in the replay buffer, state-only imitation without expert actions, and the CLI
with reward transfer."""
import dataclasses
import json

import flax
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import nail_jax as nj
from nail_jax import online
from nail_jax.online.observations import Observation
from nail_jax.online.reward_models import Samples, make_reward_model
from nail_jax.rl.sac import SACConfig
from tests.helpers import jit_long_run, run_planted_divergence, scale_per_seed
from tests.test_rl import CounterEnv

TINY_SAC = SACConfig(num_envs=8, batch_size=128, buffer_size=20_000, hidden=(64, 64))


def tiny_config(algorithm, iterations=40, **kw):
    base = dict(algorithm=algorithm, iterations=iterations, rollout_length=25, warmup_steps=25, disc_steps=20,
                disc_batch_size=128, policy_steps=100, episode_length=100, eval_every=10, eval_episodes=10,
                disc_hidden=(64, 64), sac=TINY_SAC)
    base.update(kw)
    return online.OnlineConfig(**base)


@pytest.fixture(scope="module")
def pointmass():
    return nj.envs.make_env("pointmass"), nj.load_demos("pointmass")


def _fit(model, expert, agent, steps=1500, lr=3e-3):
    params = model.init(jax.random.key(0))
    opt = optax.adam(lr)

    @jax.jit
    def step(c, k):
        p, o = c
        g = jax.grad(lambda p: model.loss(p, expert, agent, None, k)[0])(p)
        u, o = opt.update(g, o, p)
        return (optax.apply_updates(p, u), o), None

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(jax.random.key(1), steps))
    return params


@pytest.mark.parametrize("estimator", ["bce", "kliep"])
def test_ratio_estimators_reach_the_log_density_ratio(estimator):
    """Expert q = N(0, 1), agent p = N(1, 1) in one dimension: log q/p (o) = 0.5 - o. NAIL's reward r_adv is
    the estimated log q/p whichever estimator (BCE logits, Eq. dre_classification; KLIEP's -nu, Eq.
    fgan_rkl_objective) learned it."""
    n = 4096
    k1, k2 = jax.random.split(jax.random.key(0))
    e = jax.random.normal(k1, (n, 1))
    a = 1.0 + jax.random.normal(k2, (n, 1))
    z = jnp.zeros((n, 1))
    expert, agent = Samples(e, z, e, jnp.zeros(n, bool)), Samples(a, z, a, jnp.zeros(n, bool))
    obs_model = Observation(lambda s, act, s2: s, False, "state")
    model = make_reward_model("nail", estimator, obs_model, None, jnp.zeros(1), jnp.ones(1), 1, 1, hidden=(32, 32))
    params = _fit(model, expert, agent)
    grid = jnp.linspace(-1.0, 2.0, 7)[:, None]
    s = Samples(grid, jnp.zeros((7, 1)), grid, jnp.zeros(7, bool))
    r_adv = model.reward(params, s, None)
    np.testing.assert_allclose(r_adv, 0.5 - grid[:, 0], atol=0.35)
    gail = make_reward_model("gail", estimator, obs_model, None, jnp.zeros(1), jnp.ones(1), 1, 1, hidden=(32, 32))
    r = gail.reward(params, s, None)  # the adversarial rewards of the same ratio
    want = jax.nn.softplus(0.5 - grid[:, 0]) if estimator == "bce" else -1.0 - (grid[:, 0] - 0.5)
    np.testing.assert_allclose(r, want, atol=0.4)


def test_logit_penalty_adds_its_term_and_bounds_a_separating_classifiers_logits():
    """Expert at o = -2, agent at o = +2: BCE alone drives the logits up without bound; the drift penalty adds
    lam (E_q[l^2] + E_p[l^2]) / 2 to the loss and holds |l| near the root of sigmoid(-|l|) = lam |l| (2.65 at
    lam = 0.025)."""
    n = 256
    e, a, z = jnp.full((n, 1), -2.0), jnp.full((n, 1), 2.0), jnp.zeros((n, 1))
    expert, agent = Samples(e, z, e, jnp.zeros(n, bool)), Samples(a, z, a, jnp.zeros(n, bool))
    obs_model = Observation(lambda s, act, s2: s, False, "state")
    make = lambda lam: make_reward_model("nail", "bce", obs_model, None, jnp.zeros(1), jnp.ones(1), 1, 1,
                                         hidden=(32, 32), logit_penalty_weight=lam)
    plain, penalised = make(0.0), make(0.025)
    params = plain.init(jax.random.key(0))
    le, la = plain.reward(params, expert, None), plain.reward(params, agent, None)
    key = jax.random.key(1)
    np.testing.assert_allclose(penalised.loss(params, expert, agent, None, key)[0],
                               plain.loss(params, expert, agent, None, key)[0]
                               + 0.025 * 0.5 * (jnp.mean(le ** 2) + jnp.mean(la ** 2)), rtol=1e-6)
    both = Samples(jnp.array([[-2.0], [2.0]]), jnp.zeros((2, 1)), jnp.array([[-2.0], [2.0]]), jnp.zeros(2, bool))
    logits = lambda model: np.asarray(model.reward(_fit(model, expert, agent), both, None))  # [expert's, agent's]
    free, held = logits(plain), logits(penalised)
    assert free[0] > 8.0 and free[1] < -8.0, free  # the expert's logit up, the agent's down, and still moving
    assert 1.5 < held[0] < 4.0 and -4.0 < held[1] < -1.5, held


def _assert_learns(m, demos):
    expert, random_ = demos.metadata["expert_return_mean"], demos.metadata["random_return"]
    score = nj.stats.normalized_score(np.asarray(m.stochastic_return), expert, random_)  # [seeds, evals]
    assert np.all(np.isfinite(score))
    assert np.all(score[:, -1] > score[:, 0] + 0.5), score
    assert score[:, -1].mean() > 0.4, score  # random = 0, expert = 1
    assert np.all(score[:, 0] < 0.3), score  # no BC warm start: the first evaluation is about -2
    before, after = np.asarray(m.disc_loss_before)[:, 1:], np.asarray(m.disc_loss_after)[:, 1:]
    assert np.all(np.isfinite(after))
    assert np.mean(after) < np.mean(before), (before, after)  # each iteration's steps lower its objective


@pytest.mark.parametrize("algorithm", ["nail", "airl", "gail"])
def test_online_algorithm_improves_discriminator_and_return(algorithm, pointmass):
    env, demos = pointmass
    train = online.make_train(tiny_config(algorithm), env, demos)
    keys = jax.random.split(jax.random.key(0), 2)
    carry, m = jit_long_run(jax.vmap(train))(keys)
    _assert_learns(m, demos)
    assert np.all(np.asarray(m.env_steps)[:, -1] == 25 * 8 * 41)
    if algorithm != "gail":
        assert np.all(np.asarray(m.alpha)[:, 1:] == 1.0)  # NAIL's and AIRL's objectives have alpha = 1 exactly


def test_vmapped_seeds_equal_seeds_run_alone(pointmass):
    """Over a short horizon (RL amplifies float rounding chaotically over long runs, so compare early)."""
    env, demos = pointmass
    train = online.make_train(tiny_config("nail", iterations=2, eval_every=2, policy_steps=10), env, demos)
    keys = jax.random.split(jax.random.key(3), 2)
    carry, m = jax.jit(jax.vmap(train))(keys)
    carry1, m1 = jax.jit(train)(keys[1])
    flat = lambda t: jax.flatten_util.ravel_pytree(t)[0]
    seed1 = lambda t: flat(jax.tree.map(lambda x: x[1], t))
    np.testing.assert_allclose(flat(carry1.disc_params), seed1(carry.disc_params), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(flat(carry1.sac.policy_params), seed1(carry.sac.policy_params), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m1.stochastic_return, m.stochastic_return[1], rtol=1e-4, atol=1e-3)
    assert np.all(np.isnan(np.asarray(m.prior_weight)))  # w is bce-prior's alone; the other estimators log NaN


def test_planted_diverging_seed_is_frozen_and_others_continue(pointmass):
    """The divergence guard (nail_jax.divergence) online: a seed whose update turns non-finite keeps its last
    finite parameters and optimiser states, records the env step, and goes on collecting; the others are
    untouched."""
    env, demos = pointmass
    program = online.make_program(tiny_config("nail", iterations=2, eval_every=1, policy_steps=10), env, demos)
    # Plant: seed 1's critics are scaled so that their outputs overflow float32 (finite params, inf Q loss).
    m0, planted, (c_ref, m_ref), (c_bad, m_bad) = run_planted_divergence(program, lambda c, scale: c._replace(
        sac=c.sac.replace(q_params=scale_per_seed(c.sac.q_params, scale))))
    np.testing.assert_array_equal(m0.diverged_at, [-1, -1, -1])
    np.testing.assert_array_equal(m_bad.diverged_at, [-1, int(m0.env_steps[1]), -1])  # at its first iteration
    np.testing.assert_array_equal(m_ref.diverged_at, [-1, -1, -1])
    seed = lambda t, i: jax.tree.map(lambda x: x[i], t)
    learned = lambda c: (c.sac.policy_params, c.sac.q_params, c.sac.log_alpha, c.disc_params, c.pi_tilde_params)
    # the frozen seed kept its planted starting state and still collected (its env steps went on)
    for a, b in zip(jax.tree.leaves(seed(learned(c_bad), 1)), jax.tree.leaves(seed(learned(planted), 1))):
        np.testing.assert_array_equal(a, b)
    assert int(c_bad.sac.env_steps[1]) == int(c_ref.sac.env_steps[1]) > int(m0.env_steps[1])
    assert np.all(np.isfinite(np.asarray(m_bad.stochastic_return)))  # its policy stays usable
    for i in (0, 2):  # the healthy seeds are unaffected
        for a, b in zip(jax.tree.leaves(seed(learned(c_bad), i)), jax.tree.leaves(seed(learned(c_ref), i))):
            np.testing.assert_array_equal(a, b)


def test_deferred_evaluation_gives_the_in_loop_returns(pointmass):
    """With AIRL's disentangled reward f(s) + gamma h(s') - h(s), so that this variant's run is checked too."""
    env, demos = pointmass
    cfg = tiny_config("airl", iterations=2, eval_every=1, policy_steps=10, disentangled=True)
    carry, m = jax.jit(online.make_train(cfg, env, demos))(jax.random.key(5))
    _assert_finite(carry, m)
    _, m_late = jax.jit(online.make_train(dataclasses.replace(cfg, deferred_eval=True), env, demos))(jax.random.key(5))
    assert m.stochastic_return.shape == m_late.stochastic_return.shape == (3,)
    np.testing.assert_allclose(m_late.stochastic_return, m.stochastic_return, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(m_late.deterministic_return, m.deterministic_return, rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(m_late.env_steps, m.env_steps)


@pytest.mark.parametrize("kw", [
    dict(algorithm="nail", estimator="kliep", observation="state_transition", gradient_penalty_weight=1.0,
         entropy_floor=-1.0),
    dict(algorithm="gail", estimator="kliep", observation="state", logit_penalty_weight=1e-3),
], ids=["nail-kliep-transition-gp-floor",
        "gail-rkl-state-no-actions-logit-penalty"])  # (AIRL disentangled: the deferred-eval test)
def test_online_variants_run_and_stay_finite(kw, pointmass):
    env, demos = pointmass
    if kw.get("observation") == "state":
        t = demos.transitions
        demos = nj.Dataset(t._replace(action=None), demos.metadata)  # state-only: no expert actions at all
    cfg = tiny_config(iterations=4, eval_every=2, **kw)
    carry, m = jax.jit(online.make_train(cfg, env, demos))(jax.random.key(0))
    _assert_finite(carry, m)


def test_kl_weight_weighs_nails_prior_term_and_transfer_keeps_the_frozen_rewards_own_problem(pointmass):
    """kl_weight is the alpha on NAIL's log pi - log pi~ (SAC reports it, no entropy floor here); reward transfer
    trains on E[r_lb - log pi] with alpha 1; AIRL and GAIL, with no pi~ prior, refuse it."""
    env, demos = pointmass
    cfg = tiny_config("nail", iterations=1, eval_every=1, policy_steps=2, disc_steps=1, kl_weight=2.5)
    carry, m = jax.jit(online.make_train(cfg, env, demos))(jax.random.key(0))
    assert float(m.alpha[-1]) == 2.5
    frozen = (carry.disc_params, carry.pi_tilde_params)
    _, mt = jax.jit(online.make_transfer(cfg, env, demos))(jax.random.key(1), frozen)
    assert float(mt.alpha[-1]) == 1.0
    for algorithm in ("airl", "gail"):
        with pytest.raises(nj.ConfigError, match=f"kl_weight: expected 1 unless algorithm='nail'.*{algorithm}"):
            online.make_train(tiny_config(algorithm, kl_weight=2.0), env, demos)


def test_airl_floor_on_log_pi_tilde_enters_its_logits_only(pointmass):
    """prior_feature_floor for AIRL: the logits become nu_bar - max(log pi~, floor), so the loss is BCE on those and
    differs from the unfloored one exactly when some log pi~ lies below the floor; the reward SAC trains on stays
    nu_bar; a floored run trains to finite values; GAIL refuses the floor (it has no pi~ in its logits)."""
    env, demos = pointmass
    kw = dict(iterations=2, eval_every=2, policy_steps=3, disc_steps=2)
    plain = online.make_program(tiny_config("airl", **kw), env, demos)
    floored = online.make_program(tiny_config("airl", prior_feature_floor=-1.0, **kw), env, demos).reward_model
    key = jax.random.key(0)
    carry, _ = plain.init(key, plain.data)
    nu, pi_tilde = carry.disc_params, carry.pi_tilde_params
    t = demos.transitions
    e = Samples(t.obs[:64], t.action[:64], t.next_obs[:64], jnp.asarray(t.terminated[:64]))
    a = e._replace(action=jnp.clip(e.action[::-1] + 0.3, -1.0, 1.0))
    lp_e, lp_a = (nj.distributions.log_prob(b.action, *plain.algorithm.policy.apply(pi_tilde, b.obs)) for b in (e, a))
    assert np.any(np.concatenate([lp_e, lp_a]) < -1.0) and np.any(np.concatenate([lp_e, lp_a]) > -1.0)
    nu_e, nu_a = plain.reward_model.reward(nu, e, pi_tilde), plain.reward_model.reward(nu, a, pi_tilde)
    losses = []
    for model, floor in ((plain.reward_model, -np.inf), (floored, -1.0)):
        expected = nj.losses.bce_discriminator_loss(nu_e - np.maximum(lp_e, floor), nu_a - np.maximum(lp_a, floor))
        losses.append(float(model.loss(nu, e, a, pi_tilde, key)[0]))
        np.testing.assert_allclose(losses[-1], expected, rtol=1e-5)
        np.testing.assert_array_equal(model.reward(nu, a, pi_tilde), nu_a)
    assert abs(losses[1] - losses[0]) > 1e-3
    c, m = jax.jit(online.make_train(tiny_config("airl", prior_feature_floor=-1.0, **kw), env, demos))(key)
    _assert_finite(c, m)
    with pytest.raises(nj.ConfigError, match="prior_feature_floor: expected None unless estimator='bce-prior' or "
                                             "algorithm='airl'"):
        online.make_train(tiny_config("gail", prior_feature_floor=-1.0, **kw), env, demos)


def test_airl_entropy_weight_fixes_or_tunes_its_alpha_in_training_and_transfer(pointmass):
    """entropy_weight is AIRL's alpha on -log pi: None tunes it (SAC moves it off its initial 1 after a step), a number
    fixes it, in reward transfer too (the same RL step); NAIL and GAIL refuse it, and a tuned alpha refuses an
    entropy floor on top."""
    env, demos = pointmass
    cfg = tiny_config("airl", iterations=1, eval_every=1, policy_steps=2, disc_steps=1, entropy_weight=None)
    carry, m = jax.jit(online.make_train(cfg, env, demos))(jax.random.key(0))
    assert np.isfinite(float(m.alpha[-1])) and float(m.alpha[-1]) != 1.0
    frozen = (carry.disc_params, carry.pi_tilde_params)
    fixed = dataclasses.replace(cfg, entropy_weight=0.25)
    _, mt = jax.jit(online.make_transfer(fixed, env, demos))(jax.random.key(1), frozen)
    assert float(mt.alpha[-1]) == 0.25
    for algorithm in ("nail", "gail"):
        with pytest.raises(nj.ConfigError, match=f"entropy_weight: expected 1 unless algorithm='airl'.*{algorithm}"):
            online.make_train(tiny_config(algorithm, entropy_weight=0.5), env, demos)
    with pytest.raises(nj.ConfigError, match="entropy_floor: expected None when entropy_weight is None"):
        online.make_train(dataclasses.replace(cfg, entropy_floor=-2.0), env, demos)


def test_bce_prior_estimator_is_plain_nail_at_w_0_and_airl_at_w_1(pointmass):
    """NAIL's bce-prior logits nu(o) - w log pi~(a|s): at w = 0 its loss and policy step are plain NAIL's with
    the BCE estimator D = nu, at w = 1 AIRL's (Corollary AIRLisNAIL: the prior's (1 - w) log pi~ vanishes);
    floored, the feature is max(log pi~, floor) in r_lb, and a floor is refused for the other estimators; started
    at w = 1 (prior_weight_init), the program's first SAC step is AIRL's; trained, w moves off 0 and is logged, NaN
    for the other estimators; bounded below (prior_weight_min), w is projected back onto the bound."""
    env, demos = pointmass
    kw = dict(iterations=2, eval_every=2, policy_steps=3, disc_steps=2)
    prior = online.make_program(tiny_config("nail", estimator="bce-prior", **kw), env, demos)
    key = jax.random.key(0)
    t = demos.transitions
    e = Samples(t.obs[:64], t.action[:64], t.next_obs[:64], jnp.asarray(t.terminated[:64]))
    a = e._replace(action=jnp.clip(e.action[::-1] + 0.3, -1.0, 1.0))
    for w, other in ((0.0, "nail"), (1.0, "airl")):
        ref = online.make_program(tiny_config(other, **kw), env, demos)
        carry, _ = ref.init(key, ref.data)
        nu, pi_tilde = carry.disc_params, carry.pi_tilde_params
        params = {"nu": nu, "w": jnp.asarray(w)}
        np.testing.assert_allclose(prior.reward_model.loss(params, e, a, pi_tilde, key)[0],
                                   ref.reward_model.loss(nu, e, a, pi_tilde, key)[0], rtol=1e-6)
        np.testing.assert_allclose(prior.reward_model.reward(params, a, pi_tilde),
                                   ref.reward_model.reward(nu, a, pi_tilde))
        s_ref = jax.jit(ref.algorithm.update)(carry.sac, (nu, pi_tilde))[0]
        s_prior = jax.jit(prior.algorithm.update)(carry.sac, (params, pi_tilde))[0]
        flat = lambda s: jax.flatten_util.ravel_pytree((s.policy_params, s.q_params))[0]
        np.testing.assert_allclose(flat(s_prior), flat(s_ref), rtol=1e-5, atol=1e-6)
    r_lb = prior.reward_model.lower_bound_reward({"nu": nu, "w": jnp.asarray(0.25)}, a, pi_tilde)
    log_pi_tilde = prior.reward_model.log_prior(pi_tilde, a.obs, a.action)
    np.testing.assert_allclose(r_lb, ref.reward_model.reward(nu, a, pi_tilde) + 0.75 * log_pi_tilde, rtol=1e-5)
    # floored, the feature is max(log pi~, floor) in the logits and in the prior moved to the policy step
    floored = online.make_program(tiny_config("nail", estimator="bce-prior", prior_feature_floor=-1.0, **kw),
                                  env, demos).reward_model
    assert np.any(log_pi_tilde < -1.0) and np.any(log_pi_tilde > -1.0)
    np.testing.assert_allclose(floored.lower_bound_reward({"nu": nu, "w": jnp.asarray(0.25)}, a, pi_tilde),
                               ref.reward_model.reward(nu, a, pi_tilde) + log_pi_tilde
                               - 0.25 * np.maximum(log_pi_tilde, -1.0), rtol=1e-5)
    with pytest.raises(nj.ConfigError, match="prior_feature_floor.*bce-prior"):
        online.make_train(tiny_config("nail", prior_feature_floor=-1.0, **kw), env, demos)
    # started at w = 1, the program's first state and SAC step are AIRL's (ref, the loop's last); w 1 needs bce-prior
    start = online.make_program(tiny_config("nail", estimator="bce-prior", prior_weight_init=1.0, **kw), env, demos)
    c1, _ = start.init(key, start.data)
    assert c1.disc_params["w"].dtype == jnp.float32 and float(c1.disc_params["w"]) == 1.0
    np.testing.assert_array_equal(jax.flatten_util.ravel_pytree(c1.disc_params["nu"])[0],
                                  jax.flatten_util.ravel_pytree(nu)[0])
    np.testing.assert_allclose(flat(jax.jit(start.algorithm.update)(c1.sac, (c1.disc_params, pi_tilde))[0]),
                               flat(s_ref), rtol=1e-5, atol=1e-6)
    with pytest.raises(nj.ConfigError, match="prior_weight_init.*bce-prior"):
        online.make_train(tiny_config("nail", prior_weight_init=1.0, **kw), env, demos)
    # bounded below, w is projected onto [w_min, inf) after each discriminator step; it must start inside
    assert prior.reward_model.project is None
    bounded = tiny_config("nail", estimator="bce-prior", prior_weight_init=0.75, prior_weight_min=0.75, **kw)
    project = online.make_program(bounded, env, demos).reward_model.project
    assert [float(project({"nu": nu, "w": jnp.asarray(w)})["w"]) for w in (0.2, 0.75, 1.5)] == [0.75, 0.75, 1.5]
    _, mb = jax.jit(online.make_train(bounded, env, demos))(key)  # unbounded, this run's w falls to 0.7488
    assert np.all(np.asarray(mb.prior_weight)[1:] == np.float32(0.75))
    with pytest.raises(nj.ConfigError, match="prior_weight_init: expected >= prior_weight_min = 0.75"):
        online.make_train(dataclasses.replace(bounded, prior_weight_init=0.5), env, demos)
    with pytest.raises(nj.ConfigError, match="prior_weight_min.*bce-prior"):
        online.make_train(tiny_config("nail", prior_weight_min=0.5, **kw), env, demos)

    carry, m = jax.jit(online.make_train(prior.config, env, demos))(key)
    _assert_finite(carry, m)
    w = np.asarray(m.prior_weight)
    assert np.isnan(w[0]) and np.all(w[1:] != 0.0) and float(carry.disc_params["w"]) == w[-1]
    # (the other estimators log w as NaN: test_vmapped_seeds_equal_seeds_run_alone's plain NAIL run checks it)


def test_nail_policy_step_prior_is_exact_where_tanh_rounds_to_the_bound(pointmass):
    """The prior that NAIL's policy step weighs against log pi at its own samples is log pi~ of their pre-tanh
    value u (the change of variables that log pi uses too): at u = 0.3 it equals log pi~ of the action tanh(u); at
    u = 10, where tanh(u) rounds to 1 in float32 and the action's atanh is clipped to 7.25, it keeps the analytic
    value, which the action's log-prob misses by thousands of nats with pi~ narrow and centred at 10. The same
    for the bce-prior estimator's prior log pi~ - w log pi~."""
    env, demos = pointmass
    obs = jnp.asarray(demos.transitions.obs[:4])
    for estimator, w in (("bce", None), ("bce-prior", 0.5)):
        program = online.make_program(tiny_config("nail", estimator=estimator, iterations=2, eval_every=2), env, demos)
        carry, _ = program.init(jax.random.key(0), program.data)
        policy, model = program.algorithm.policy, program.reward_model
        flat = flax.traverse_util.flatten_dict(carry.pi_tilde_params)
        last = max(k for k in flat if k[-1] == "bias")  # the output layer: [mean, raw log-std]
        flat = {k: jnp.zeros_like(v) for k, v in flat.items()}
        flat[last] = jnp.concatenate([jnp.full(2, 10.0), jnp.full(2, -10.0)])
        pi_tilde = flax.traverse_util.unflatten_dict(flat)
        params = carry.disc_params if w is None else {"nu": carry.disc_params["nu"], "w": jnp.asarray(w)}
        scale = 1.0 if w is None else 1.0 - w
        for u, exact_by_action in ((0.3, True), (10.0, False)):
            u = jnp.full((4, 2), u)
            exact = nj.distributions.log_prob_from_pre_tanh(u, *policy.apply(pi_tilde, obs))
            by_action = model.log_prior(pi_tilde, obs, jnp.tanh(u))
            np.testing.assert_allclose(model.policy_prior(params, pi_tilde, obs, u), scale * exact, rtol=1e-5)
            if exact_by_action:
                np.testing.assert_allclose(by_action, exact, rtol=1e-3)
            else:
                assert np.all(np.isfinite(exact)) and np.all(exact - by_action > 1e3), (exact, by_action)


def test_entropy_floor_is_refused_for_gail(pointmass):
    env, demos = pointmass
    with pytest.raises(nj.ConfigError, match="entropy_floor.*GAIL"):
        online.make_train(tiny_config(algorithm="gail", entropy_floor=-1.0), env, demos)


def _assert_finite(carry, m):
    for f in ("stochastic_return", "q_loss", "reward_agent", "reward_expert"):
        assert np.all(np.isfinite(np.asarray(getattr(m, f))[1:])), f
    assert np.all(np.isfinite(jax.flatten_util.ravel_pytree(carry.disc_params)[0]))


def test_airl_needs_expert_actions(pointmass):
    env, demos = pointmass
    demos = nj.Dataset(demos.transitions._replace(action=None), demos.metadata)
    with pytest.raises(nj.DatasetError, match="observation='state'"):
        online.make_train(tiny_config("airl", observation="state"), env, demos)
    with pytest.raises(nj.ConfigError, match="estimator"):
        online.make_train(tiny_config("airl", estimator="kliep"), env, nj.load_demos("pointmass"))


def test_bc_warm_start_starts_near_the_expert(pointmass):
    """The first evaluation comes before any imitation step: with a BC warm start the policy already scores
    close to the expert there (BC solves the point mass; without one it scores about -2, as the learning
    tests assert of their first evaluation). BC needs the expert's actions."""
    env, demos = pointmass
    cfg = tiny_config("nail", iterations=1, eval_every=1, policy_steps=1, disc_steps=1, bc_steps=400, bc_lr=1e-3)
    expert, random_ = demos.metadata["expert_return_mean"], demos.metadata["random_return"]
    carry, m = jax.jit(online.make_train(cfg, env, demos))(jax.random.key(0))
    score = float(nj.stats.normalized_score(np.asarray(m.stochastic_return)[0], expert, random_))
    assert score > 0.8, score
    demos = nj.Dataset(demos.transitions._replace(action=None), demos.metadata)
    with pytest.raises(nj.DatasetError):
        online.make_train(dataclasses.replace(cfg, observation="state", bc_steps=10), env, demos)
    with pytest.raises(nj.ConfigError, match="bc_steps"):
        online.make_train(dataclasses.replace(cfg, bc_steps=-1), env, nj.load_demos("pointmass"))


@pytest.mark.parametrize("field, value, pattern", [
    ("sac.buffer_size", 0, "buffer_size: expected a positive integer, found 0"),
    ("sac.num_envs", -4, "num_envs: expected a positive integer, found -4"),
    ("sac.actor_lr", 0.0, "actor_lr: expected a positive learning rate"),
    ("sac.gamma", 1.5, r"gamma: expected a discount in \[0, 1\)"),
    ("sac.tau", 0.0, r"tau: expected a target-network step size in \(0, 1\]"),
    ("gradient_penalty_weight", -1.0, "gradient_penalty_weight: expected a non-negative weight"),
    ("logit_penalty_weight", float("nan"), "logit_penalty_weight: expected a non-negative weight, found nan"),
    ("warmup_steps", -1, "warmup_steps: expected an integer >= 0"),
    ("disc_hidden", (64, 0), "disc_hidden: expected a tuple of positive layer widths"),
    ("eval_every", 7, "eval_every: expected a divisor of iterations=40"),
    # NaN and inf are refused too: they used to run to a NaN return without a word
    ("disc_lr", float("inf"), "disc_lr: expected a positive learning rate, found inf"),
    ("sac.critic_lr", float("nan"), "critic_lr: expected a positive learning rate, found nan"),
    ("entropy_floor", float("nan"), "entropy_floor: expected a finite number, found nan"),
    ("sac.reward_scale", float("-inf"), "reward_scale: expected a finite number, found -inf"),
    ("sac.fixed_alpha", -1.0, "fixed_alpha: expected None or a non-negative temperature"),
    ("kl_weight", 0.5, "kl_weight: expected a weight >= 1 on KL"),
    ("entropy_weight", 0.0, r"entropy_weight: expected None \(tuned\) or a positive temperature"),
])
def test_online_config_errors_name_the_field_before_tracing(pointmass, field, value, pattern):
    """Every OnlineConfig field and its SACConfig's are range-checked by name (nail_jax.hyperparameters),
    including those that used to be taken silently (a zero buffer, a negative penalty, a discount of 1.5,
    an infinite learning rate, a NaN entropy floor)."""
    env, demos = pointmass
    cfg = tiny_config("nail")
    if field.startswith("sac."):
        cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, **{field[4:]: value}))
    else:
        cfg = dataclasses.replace(cfg, **{field: value})
    with pytest.raises(nj.ConfigError, match=pattern):
        online.make_train(cfg, env, demos)


def test_true_terminal_observation_reaches_the_buffer_and_the_discriminator():
    """CounterEnv terminates at t = 3: the stored s' of the terminal step must be the real 103, not the
    auto-reset 100, and it must be marked terminated (no bootstrap), not truncated."""
    env = CounterEnv(end=3)
    obs = np.stack([np.arange(100.0, 104.0)] * 4)[..., None]  # 4 expert episodes: 100 -> 103, terminated
    demos = nj.data.from_trajectories(obs, np.zeros((4, 3, 1)), terminated_last=np.ones(4, bool))
    cfg = tiny_config("nail", iterations=1, eval_every=1, rollout_length=7, warmup_steps=0, disc_steps=2,
                      policy_steps=2, episode_length=50, eval_episodes=1,
                      sac=SACConfig(num_envs=2, batch_size=8, buffer_size=64, hidden=(8,)))
    carry, _ = jax.jit(online.make_train(cfg, env, demos))(jax.random.key(0))
    buf = carry.sac.buffer
    n = int(buf.size)
    term = np.asarray(buf.data.terminated[:n])
    nxt, cur = np.asarray(buf.data.next_obs[:n, 0]), np.asarray(buf.data.obs[:n, 0])
    assert term.sum() == 4  # 7 steps of 2 envs: each env terminates at steps 3 and 6
    np.testing.assert_array_equal(nxt[term], 103.0)
    np.testing.assert_array_equal(nxt, cur + 1.0)  # every stored s' is the real successor
    assert not np.asarray(buf.data.truncated[:n]).any()


@pytest.mark.parametrize("mode", ["fixed_horizon", "truncate_termination"])
def test_fixed_horizon_and_truncated_termination_train_without_terminal_steps_and_evaluate_with_them(mode):
    """With fixed_horizon the training episodes of CounterEnv(end=3) run to the time limit (t = 5 here); with
    truncate_termination they end at the env's termination (t = 3) as at a time limit. Either way nothing in the
    buffer is terminated and the episodes' last steps are truncated; the evaluation episode (of reward 1 per
    step) still ends at the env's own termination, after 3 steps."""
    env = CounterEnv(end=3)
    obs = np.stack([np.arange(100.0, 104.0)] * 4)[..., None]
    demos = nj.data.from_trajectories(obs, np.zeros((4, 3, 1)), terminated_last=np.ones(4, bool))
    cfg = tiny_config("airl", iterations=1, eval_every=1, rollout_length=7, warmup_steps=0, disc_steps=2,
                      policy_steps=2, episode_length=5, eval_episodes=1, **{mode: True},
                      sac=SACConfig(num_envs=2, batch_size=8, buffer_size=64, hidden=(8,)))
    carry, m = jax.jit(online.make_train(cfg, env, demos))(jax.random.key(0))
    n = int(carry.sac.buffer.size)
    data = carry.sac.buffer.data
    last = 105.0 if mode == "fixed_horizon" else 103.0
    truncated = np.asarray(data.truncated[:n])
    assert not np.asarray(data.terminated[:n]).any() and truncated.any()
    np.testing.assert_array_equal(np.asarray(data.next_obs[:n, 0])[truncated], last)
    np.testing.assert_array_equal(np.asarray(data.next_obs[:n, 0]), np.asarray(data.obs[:n, 0]) + 1.0)
    np.testing.assert_array_equal(np.asarray(m.stochastic_return), 3.0)


def test_disc_window_draws_the_fresh_samples_until_older_ones_are_stored(pointmass):
    """With no warm-up, the first iteration's buffer holds only its own fresh segment, so a window of 3
    iterations clips to it and draws exactly what Algorithm 1's window of 1 draws; from the second iteration
    on it also draws the first one's transitions, and the discriminator differs."""
    env, demos = pointmass
    run = lambda w: jax.jit(online.make_train(tiny_config("nail", iterations=2, eval_every=1, warmup_steps=0,
                                                          disc_steps=3, policy_steps=2, disc_window=w),
                                              env, demos))(jax.random.key(0))[1]
    one, three = run(1), run(3)
    np.testing.assert_array_equal(one.disc_loss_after[:2], three.disc_loss_after[:2])
    assert one.disc_loss_after[2] != three.disc_loss_after[2]
    with pytest.raises(nj.ConfigError, match="disc_window"):
        online.make_train(tiny_config("nail", disc_window=0), env, demos)


def test_online_cli_writes_outputs_with_reward_transfer(tmp_path):
    from experiments.online_common import main

    out = tmp_path / "run"
    rc = main("airl", "", ["--env=pointmass", "--num-seeds=2", "--env-steps=4000", "--num-envs=8",
                           "--rollout-length=25", "--policy-steps=50", "--disc-steps=10", "--hidden", "32", "32",
                           "--batch-size=64", "--buffer-size=5000", "--eval-every=10", "--eval-episodes=4",
                           f"--output-dir={out}", "--transfer", "--disentangled", "--deferred-eval"])
    assert rc == 0  # (deferred evaluation here; the in-loop path is what the offline CLI tests run)
    for f in ("config.json", "metrics.csv", "curve.png", "summary.json", "policy.msgpack"):
        assert (out / f).stat().st_size > 0
    s = json.loads((out / "summary.json").read_text())
    assert s["env_steps"] == 200 * 21 and s["env_steps_per_s"] > 0 and s["gradient_updates_per_s"] > 0
    assert len(s["transfer"]["per_seed_final_return"]) == 2
    assert np.all(np.isfinite(s["transfer"]["per_seed_final_return"]))
    assert np.all(np.isfinite(s["per_seed_final_return"])) and not (out / "eval_snapshots").exists()
    header = (out / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("algorithm,env,seed,eval_index,env_steps,gradient_steps,return_stochastic")
    act = nj.io.load_policy(str(out / "policy.msgpack"), seed_index=0)
    a = act(np.zeros(4, np.float32), jax.random.key(0))
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)


def _cli_config(algorithm, *flags):
    """The OnlineConfig that the online CLI builds from these flags on the point mass (nothing is traced)."""
    from experiments.common import load_dataset
    from experiments.online_common import build_parser, make_config

    args = build_parser(algorithm, "").parse_args(["--env=pointmass", *flags])
    ds, name, env = load_dataset(args)
    return make_config(algorithm, args, name, ds, env.action_size)


def test_nail_cli_floors_the_entropy_at_minus_the_action_dimension_by_default(pointmass):
    def floor(algorithm, *flags):
        return _cli_config(algorithm, *flags).entropy_floor

    assert floor("nail") == -2.0 and floor("nail", "--entropy-floor=-0.5") == -0.5
    assert floor("nail", "--entropy-floor=none") is None and floor("airl") is None
    with pytest.raises(SystemExit):
        floor("nail", "--entropy-floor=low")
    # the floor's multiplier: log-parametrised unless asked, and the choice reaches the policy step's SAC
    assert _cli_config("nail").entropy_floor_multiplier == "log"
    config = _cli_config("nail", "--floor-multiplier=linear")
    assert online.make_program(config, *pointmass).algorithm.config.entropy_floor_multiplier == "linear"
    # the bce-prior weight's start: 0 unless asked; 1 reaches the estimator's initial parameters
    assert _cli_config("nail").prior_weight_init == 0.0
    config = _cli_config("nail", "--estimator=bce-prior", "--prior-weight-init=1")
    assert float(online.make_program(config, *pointmass).reward_model.init(jax.random.key(0))["w"]) == 1.0
    assert _cli_config("nail").prior_weight_min is None
    assert _cli_config("nail", "--estimator=bce-prior", "--prior-weight-init=1",
                       "--prior-weight-min=0.75").prior_weight_min == 0.75


def test_online_cli_passes_sac_flags_keeps_library_defaults_and_refuses_a_bad_tau():
    sac = _cli_config("airl", "--tau=0.01", "--critic-lr=1e-4").sac
    assert (sac.tau, sac.critic_lr) == (0.01, 1e-4)
    # Without the flags, the config keeps the library's own defaults (the parser reads them from the dataclasses).
    config, lib = _cli_config("airl"), nj.online.OnlineConfig()
    for field in ("tau", "actor_lr", "critic_lr", "batch_size", "buffer_size"):
        assert getattr(config.sac, field) == getattr(lib.sac, field), field
    assert (config.disc_lr, config.gradient_penalty_weight, config.logit_penalty_weight, config.disc_window) == (
        lib.disc_lr, lib.gradient_penalty_weight, lib.logit_penalty_weight, lib.disc_window)
    assert _cli_config("airl", "--logit-penalty=1e-5").logit_penalty_weight == 1e-5
    assert _cli_config("nail", "--disc-window=4").disc_window == 4
    assert _cli_config("nail").kl_weight == lib.kl_weight and _cli_config("nail", "--kl-weight=3").kl_weight == 3.0
    assert _cli_config("airl").entropy_weight == lib.entropy_weight
    assert _cli_config("airl", "--entropy-weight=0.1").entropy_weight == 0.1
    assert _cli_config("airl", "--entropy-weight=auto").entropy_weight is None
    assert _cli_config("airl").prior_feature_floor is None
    assert _cli_config("airl", "--prior-feature-floor=-10").prior_feature_floor == -10.0
    with pytest.raises(SystemExit):  # argparse's error: a temperature must be positive
        _cli_config("airl", "--entropy-weight=0")
    with pytest.raises(nj.ConfigError, match="tau: expected a target-network step size"):
        nj.online.train.check_config(_cli_config("airl", "--tau=1.5"))
