"""`make_train(config, env, demos) -> train(key)` for online NAIL (Algorithm 1), AIRL and GAIL.

One iteration, all on the device inside one compiled program:
  1. collect `rollout_length` steps of `num_envs` environments with the current policy (`lax.scan` over
     steps, `vmap` over environments), stored in the device-resident replay buffer;
  2. pi~ <- pi: the frozen snapshot of the policy that produced those samples;
  3. `disc_steps` discriminator steps, expert minibatches against minibatches of the fresh samples (or of
     the last `disc_window` iterations' samples);
  4. `policy_steps` soft actor-critic steps on the buffer, with the reward of the frozen discriminator and
     pi~ (NAIL's r_lb = log phi~ + log pi~, as r_adv with a KL(pi || pi~) term; AIRL's nu_bar; GAIL's
     reward), see `reward_models`.

`jax.jit(jax.vmap(train))(keys)` runs one seed per key. Reward transfer (`make_transfer`) runs the same
iteration with the reward frozen and a fresh policy, and reports that policy's true return.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from nail_jax import data as data_lib
from nail_jax import envs as envs_lib
from nail_jax import hyperparameters
from nail_jax import networks
from nail_jax.deferred import run_chunks
from nail_jax.divergence import all_finite, guard
from nail_jax.errors import ConfigError, describe
from nail_jax.offline import bc as bc_lib
from nail_jax.online import observations as obs_lib
from nail_jax.online.reward_models import RewardModel, Samples, make_reward_model
from nail_jax.precision import with_matmul_precision
from nail_jax.rl import absorbing as absorbing_lib
from nail_jax.rl import replay
from nail_jax.rl import sac as sac_lib
from nail_jax.rl.vec_env import Transition

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """An online imitation experiment. `sac` holds the policy step's settings (its `num_envs` parallel
    environments, buffer, learning rates); `policy_steps` overrides its updates per iteration."""

    algorithm: str = "nail"  # "nail" | "airl" | "gail"
    # nail: "bce" | "kliep" | "bce-prior" (BCE with a learned weight on -log pi~); gail: "bce" (JS) | "kliep"
    # (f-GAN reverse KL); airl: "bce"
    estimator: str = "bce"
    observation: Any = "state_action"  # "state_action" | "state" | "state_transition" | fn(obs, action, next_obs)
    disentangled: bool = False  # AIRL's nu_bar = f(s) + gamma h(s') - h(s)
    iterations: int = 100
    rollout_length: int = 50  # vectorised env steps per iteration: rollout_length * num_envs transitions
    warmup_steps: int = 50  # vectorised random-action steps that seed the buffer
    # Behavioural-cloning steps on the demonstrations before the first rollout (0: none). The paper's remedy
    # for distributions without overlapping support, under which a many-step discriminator gives sharp
    # boundaries without meaningful gradients (Sec. experiments, "Initialization"); it needs expert actions.
    bc_steps: int = 0
    bc_lr: float = 1e-4
    # Train in `envs.WithoutTermination(env)`: episodes end only at `episode_length`, so a negative learned
    # reward cannot be escaped by ending the episode. Evaluation still runs `env` itself, termination and all.
    fixed_horizon: bool = False
    # Train in `envs.TerminationAsTruncation(env)` instead: a terminated episode resets, its last step stored as
    # truncated, so SAC bootstraps from s' (an end is worth the critic's value there, not 0) and the agent never
    # goes on from a state the task ends in (on Brax ant, flipped with its torso below the floor, docs/online.md).
    truncate_termination: bool = False
    # DAC's absorbing states instead (nail_jax.rl.absorbing): termination stays, every observation gains an
    # absorbing indicator, a terminal transition of the agent or the expert leads into the absorbing state s_a,
    # which loops onto itself, and the discriminator learns the reward of being absorbed like any other. The
    # policy (and its saved file) takes (obs, 0); `nail_jax.load_policy` appends the 0 itself.
    absorbing: bool = False
    # NAIL / AIRL: keep the policy's entropy above this level with a tuned multiplier on -log pi (None: off).
    # NAIL's policy step regularises only towards pi~ (KL(pi || pi~)); the entropy is held up by the -log pi~
    # inside log q/p~, which an unstructured classifier stops representing once pi~ narrows, and then the
    # entropy collapses (docs/online.md). The floor is inactive wherever the policy stays above it, e.g. at an expert
    # whose entropy is higher. GAIL tunes its alpha toward sac.target_entropy instead.
    entropy_floor: float | None = None
    entropy_floor_multiplier: str = "log"  # its multiplier's parametrisation: see SACConfig
    disc_steps: int = 50
    # Iterations of agent transitions the discriminator draws from: 1 is Algorithm 1 (the fresh samples of pi~
    # alone); W > 1 draws from the last W iterations' rows of the replay buffer (the warm-up's random actions
    # too while fewer are stored), so phi~ estimates q over a mixture of the last W policies rather than over
    # pi~'s own distribution. Outside Algorithm 1; meant to damp the policy-discriminator cycle, it made NAIL
    # on halfcheetah no steadier (docs/online.md).
    disc_window: int = 1
    # NAIL: the weight lambda >= 1 on KL(pi || pi~) in the policy step, E[r_adv - lambda (log pi - log pi~)]
    # (1: Eq. lb_objective). It lowers J by (lambda - 1) E[KL(pi || pi~)], zero at pi = pi~, so the fixed points
    # stay; each step moves less far from pi~ (pi proportional to pi~ exp(Q/lambda), Q the soft Q of r_adv: a
    # proximal step of size 1/lambda). From lambda = 1/(1 - gamma) on, J_lambda is a true lower bound on
    # -KL(p^pi || q), which J itself is not in the step-based form (README "Theory, checked exactly"). Reward
    # transfer keeps 1: the frozen reward's own problem is E[r_lb - log pi].
    kl_weight: float = 1.0
    # AIRL: the temperature alpha on -log pi in the policy step, E[nu_bar - alpha log pi] (1: Corollary AIRLisNAIL's
    # entropy-regularised problem, whose fixed point is the expert), or None: tuned toward sac.target_entropy as
    # GAIL's is. AIRL's reward scale is the discriminator's logit scale, so at alpha = 1 that scale is the policy
    # step's inverse temperature; on Brax ant it kept the policies' entropy at -1.6 to 3.7 where SAC on the true
    # reward, its alpha tuned, runs at -8. alpha != 1 moves the fixed point: at q = p the reward is log pi_E, for
    # which the soft-optimal policy is pi_E^(1 / alpha) / Z, sharper than the expert for alpha < 1. There it did not
    # help: a lower alpha narrows pi~, the expert's actions grow improbable under it, and -log pi~ in the logits then
    # separates the classes without nu_bar (tuned, no ant seed walked; docs/online.md). Reward transfer trains with
    # the same alpha: the same RL step.
    entropy_weight: float | None = 1.0
    disc_batch_size: int = 256
    disc_lr: float = 3e-4
    disc_hidden: tuple = (256, 256)
    gradient_penalty_weight: float = 0.0
    # The weight of a drift penalty on the discriminator's logits (`losses.logit_penalty`; 0: off). Once expert and
    # agent separate (accuracy 1 on Brax ant), BCE no longer holds the logits' scale, which is AIRL's reward scale and
    # so the inverse temperature of its policy step: on ant it grew until SAC's critic broke on three of six seeds,
    # while a gradient penalty of 1 or 10 flattened the reward below the entropy's weight (docs/online.md).
    logit_penalty_weight: float = 0.0
    # The bce-prior estimator's feature log pi~(a|s), floored at this many nats (None: not floored). A narrow pi~
    # gives the expert's actions log pi~ of -46 to -2e5: gradients on w so heavy-tailed that Adam moves it by a
    # few percent of its learning rate per step (docs/online.md). Any function of (s, a) may be moved between the
    # reward and the policy step's prior (Lemma Q_relations), so the floor changes the estimator only.
    # AIRL: its logits become nu_bar - max(log pi~, floor). Once pi~ is narrow, -log pi~ alone separates the expert's
    # improbable actions from the agent's, the BCE saturates, and nu_bar is no longer trained to rank them (on Brax
    # ant the expert's nu_bar then fell below the agent's); floored, the separation beyond -floor nats must come from
    # nu_bar. At q = p the reward is max(log pi_E, floor), whose soft-optimal policy is max(pi_E, e^floor) / Z: the
    # expert with at most e^floor of density added anywhere (on ant's [-1, 1]^8 and a floor of -10, under 1.2% of
    # the mass). On ant at -10 it kept the expert's reward above the agent's on every seed, but did not raise the
    # score (docs/online.md).
    prior_feature_floor: float | None = None
    # The bce-prior estimator's weight w at initialisation: 0 starts from plain BCE logits, 1 from AIRL's
    # discriminator nu - log pi~ (Corollary AIRLisNAIL), whose policy step then starts as AIRL's (prior log pi~ -
    # w log pi~ = 0 unfloored); either way w is learned.
    prior_weight_init: float = 0.0
    # The bce-prior estimator's lower bound on w (None: unbounded), kept by projection after each discriminator step.
    # With pi near pi~ the policy step's objective E[nu + (1 - w) log pi~ - log pi] is entropy-regularised at
    # temperature w (iterating pi <- pi~^(1 - w) exp(nu) / Z has the fixed point exp(nu / w) / Z), so a classifier
    # that lowers w lowers the policy's entropy with it (docs/online.md). Every w gives a classifier of Algorithm 1's
    # family, so the bound restricts the estimator only; at 1 the family is AIRL's and above.
    prior_weight_min: float | None = None
    policy_steps: int = 800  # SAC gradient steps per iteration
    sac: sac_lib.SACConfig = sac_lib.SACConfig()
    eval_every: int = 1
    eval_episodes: int = 10
    episode_length: int = 1000
    matmul_precision: str = "float32"  # see nail_jax.precision
    # Evaluate every evaluation point after training, in one batched rollout (same keys; nail_jax.deferred).
    deferred_eval: bool = False

    @property
    def env_steps_per_iteration(self) -> int:
        """Transitions collected per iteration: rollout_length x num_envs."""
        return self.rollout_length * self.sac.num_envs


class ExpertData(NamedTuple):
    """Raw expert transitions on the device ([N, S], [N, A], [N, S], [N]) and their state statistics."""

    obs: Array
    action: Array
    next_obs: Array
    terminated: Array
    obs_mean: Array
    obs_std: Array


class OnlineCarry(NamedTuple):
    """The scanned state of online `train`: SAC's state (policy, critics, replay buffer, environments),
    the discriminator's parameters and optimiser state, the frozen snapshot pi~, the PRNG key, and the env
    step at which the seed diverged and its learned state was frozen (-1 while healthy).
    """
    sac: sac_lib.SACState
    disc_params: Any
    disc_opt: Any
    pi_tilde_params: Any
    key: Array
    diverged_at: Array  # -1 while the seed is healthy


# What the divergence guard freezes: every learned parameter and its optimiser state. The replay buffer, the
# environments and the key go on, so a frozen seed keeps collecting with its last finite policy.
_LEARNED_SAC_FIELDS = ("policy_params", "policy_opt", "q_params", "q_opt", "target_q_params", "log_alpha",
                       "alpha_opt")


def _learned(c: OnlineCarry):
    return {f: getattr(c.sac, f) for f in _LEARNED_SAC_FIELDS}, c.disc_params, c.disc_opt, c.pi_tilde_params


def _with_learned(c: OnlineCarry, learned) -> OnlineCarry:
    sac_fields, disc_params, disc_opt, pi_tilde = learned
    return c._replace(sac=c.sac.replace(**sac_fields), disc_params=disc_params, disc_opt=disc_opt,
                      pi_tilde_params=pi_tilde)


class OnlineMetrics(NamedTuple):
    """Per evaluation point, each [P] (or [seeds, P] under vmap): env and policy-gradient steps, returns,
    the discriminator objective before and after each iteration's steps, its accuracy, the learned
    reward on expert and agent transitions and its spread, SAC's Q loss, alpha and entropy, the bce-prior
    estimator's weight w, and the env step at which the seed diverged and was frozen (-1: healthy).
    """
    env_steps: Array
    gradient_steps: Array  # policy (SAC) gradient steps
    stochastic_return: Array
    deterministic_return: Array
    disc_loss_before: Array  # discriminator objective on its agent samples (see disc_window), before the steps
    disc_loss_after: Array  # ... and after them (NaN in reward transfer)
    disc_accuracy: Array
    reward_expert: Array  # mean learned reward on expert transitions
    reward_agent: Array  # mean learned reward on the fresh agent transitions
    reward_std: Array  # its spread over those agent transitions: ~0 means the reward has gone constant
    q_loss: Array
    alpha: Array
    entropy: Array
    prior_weight: Array  # NAIL's bce-prior estimator: its learned weight w on -log pi~ (NaN for the others)
    diverged_at: Array  # env step at which this seed diverged (and was frozen), -1 if it did not


def check_config(config: OnlineConfig) -> None:
    """Raise a ConfigError naming the field and the fix for any invalid `OnlineConfig` value."""
    hyperparameters.check(config, may_be_zero=("warmup_steps", "bc_steps"))
    hyperparameters.check(config.sac)
    if config.kl_weight != 1.0 and config.algorithm != "nail":
        raise ConfigError(describe("kl_weight", "1 unless algorithm='nail' (the weight on NAIL's KL(pi || pi~); "
                                   f"{config.algorithm} has no pi~ prior in its policy step)", config.kl_weight,
                                   "drop kl_weight or use algorithm='nail'"))
    if config.entropy_weight != 1.0 and config.algorithm != "airl":
        raise ConfigError(describe("entropy_weight", "1 unless algorithm='airl' (AIRL's temperature on -log pi; "
                                   "NAIL weighs its KL(pi || pi~) by kl_weight, GAIL tunes its alpha; this config's "
                                   f"algorithm is {config.algorithm!r})",
                                   config.entropy_weight, "drop entropy_weight or use algorithm='airl'"))
    if config.entropy_weight is None and config.entropy_floor is not None:
        raise ConfigError(describe("entropy_floor", "None when entropy_weight is None (a tuned alpha already holds "
                                   "the entropy at sac.target_entropy)", config.entropy_floor,
                                   "drop entropy_floor, or fix entropy_weight"))
    hyperparameters.check_divides(config.iterations, config.eval_every)
    prior_fields = (  # (field, its unset value, that value as the message writes it, what the field does, AIRL too)
        ("prior_feature_floor", None, "None", "it floors that estimator's feature log pi~, or AIRL's", True),
        ("prior_weight_init", 0.0, "0", "the initial weight of that estimator's feature log pi~", False),
        ("prior_weight_min", None, "None", "the lower bound on that estimator's weight on -log pi~", False))
    for name, unset, unset_text, role, airl_too in prior_fields:
        value = getattr(config, name)
        if value != unset and config.estimator != "bce-prior" and not (airl_too and config.algorithm == "airl"):
            where = "estimator='bce-prior' or algorithm='airl'" if airl_too else "estimator='bce-prior'"
            raise ConfigError(describe(name, f"{unset_text} unless {where} ({role})", value,
                                       f"drop {name} or use {where.replace(' or ', ', or ')}"))
    if config.prior_weight_min is not None and config.prior_weight_init < config.prior_weight_min:
        raise ConfigError(describe("prior_weight_init", f">= prior_weight_min = {config.prior_weight_min} (w starts "
                                   "inside its bound)", config.prior_weight_init,
                                   f"pass prior_weight_init={config.prior_weight_min} or lower prior_weight_min"))
    remedies = [n for n in ("fixed_horizon", "truncate_termination", "absorbing") if getattr(config, n)]
    if len(remedies) > 1:  # three remedies for the same bias: remove termination, bootstrap through it, price it
        raise ConfigError(describe(remedies[-1], f"False when {remedies[0]} is set (fixed_horizon removes "
                                   "termination, truncate_termination bootstraps through it, absorbing states "
                                   "price it)", True, f"choose one of {', '.join(remedies)}"))


def expert_data(dataset: data_lib.Dataset, act_dim: int) -> ExpertData:
    """Device arrays of the demonstrations; missing actions (state-only imitation) become NaN, so that any
    accidental use of them shows up as NaN rather than as silently wrong zeros."""
    t = dataset.transitions
    norm = data_lib.Normalizer.from_dataset(dataset)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    action = jnp.full((t.obs.shape[0], act_dim), jnp.nan) if t.action is None else f32(t.action)
    return ExpertData(f32(t.obs), action, f32(t.next_obs), jnp.asarray(t.terminated, bool),
                      f32(norm.mean), f32(norm.std))


def with_absorbing(d: ExpertData) -> ExpertData:
    """The demonstrations in DAC's observation space (nail_jax.rl.absorbing): states flagged as real, each
    terminal s' replaced by s_a, nothing terminated; the indicator is standardised by mean 0 and std 1."""
    flag = absorbing_lib.with_flag
    d = d._replace(obs=flag(d.obs), next_obs=flag(d.next_obs), obs_mean=flag(d.obs_mean),
                   obs_std=jnp.concatenate([d.obs_std, jnp.ones(1, d.obs_std.dtype)]))
    return absorbing_lib.into_absorbing(d)


class OnlineProgram(NamedTuple):
    """init(key, data) -> (carry, metrics); chunk(carry, data) -> (carry, metrics), num_chunks times (each
    chunk = eval_every iterations, then an evaluation). The same shape as the offline TrainProgram, so
    one CLI driver serves both."""

    init: Callable
    chunk: Callable
    num_chunks: int
    data: ExpertData
    normalizer: data_lib.Normalizer
    algorithm: sac_lib.SAC  # the policy step; exposes .policy (act_dim, hidden), as the offline Algorithm does
    config: OnlineConfig
    reward_model: RewardModel
    iteration: Callable  # (carry, data) -> (carry, stats): one iteration without evaluation (benchmarks)
    evaluate: Callable  # (policy params, key, data) -> (stochastic, deterministic) return; data unused
    init_eval_key: Callable  # the evaluation key `init(key)` uses
    chunk_eval_key: Callable  # the evaluation key `chunk(carry)` uses

    def policy_params(self, carry: OnlineCarry):
        """The SAC policy's parameters in a carry."""
        return carry.sac.policy_params


def _samples(x: ExpertData | Transition) -> Samples:
    """The discriminator's view of expert data or agent transitions: (s, a, s', terminated)."""
    return Samples(x.obs, x.action, x.next_obs, x.terminated)


def _sample(x: ExpertData | Transition, key: Array, n: int) -> Samples:
    i = jax.random.randint(key, (n,), 0, x.obs.shape[0])
    return jax.tree.map(lambda v: v[i], _samples(x))


def make_program(config: OnlineConfig, env, demos: data_lib.Dataset, transfer: bool = False) -> OnlineProgram:
    """The init/chunk pieces of `make_train` (transfer=False) or of `make_transfer` (transfer=True, where
    init takes (key, data, frozen) with frozen = (disc_params, pi_tilde_params) of a finished run)."""
    check_config(config)
    obs_model = obs_lib.make_observation(config.observation)
    # AIRL's logits (and NAIL's bce-prior ones) need log pi~ at the expert's actions; the others read them
    # only through o.
    needs_actions = (obs_model.uses_action or config.algorithm == "airl" or config.estimator == "bce-prior"
                     or (config.bc_steps > 0 and not transfer))
    data_lib.validate(demos, env.observation_size, env.action_size, "demonstrations", require_actions=needs_actions)
    d = expert_data(demos, env.action_size)
    # With absorbing states both the learner and the evaluation see (obs, indicator); the expert's self-loops
    # join its minibatches at the rate of one per terminal transition, as the agent's do (mix_self_loops).
    expert_absorbing = int(d.terminated.sum()) if config.absorbing else 0
    if config.absorbing:
        env, d = absorbing_lib.WithAbsorbingIndicator(env), with_absorbing(d)
    obs_dim, act_dim = env.observation_size, env.action_size
    policy = networks.rl_policy(config.sac, act_dim)
    model = make_reward_model(config.algorithm, config.estimator, obs_model, policy, d.obs_mean, d.obs_std,
                              obs_dim, act_dim, config.disc_hidden, config.sac.gamma, config.disentangled,
                              config.gradient_penalty_weight, config.absorbing, config.prior_feature_floor,
                              config.prior_weight_init, config.prior_weight_min, config.logit_penalty_weight)
    # NAIL and AIRL solve the entropy-regularised problem E[r - log pi] exactly (alpha = 1); GAIL tunes alpha.
    # NAIL's alpha weighs log pi - log pi~, i.e. KL(pi || pi~), so kl_weight is its alpha; AIRL's is entropy_weight.
    alpha = config.sac.fixed_alpha if model.entropy_alpha is None else model.entropy_alpha
    if model.log_prior is not None and not transfer:
        alpha = alpha * config.kl_weight
    if config.algorithm == "airl":
        alpha = None if config.entropy_weight is None else alpha * config.entropy_weight
    if config.entropy_floor is not None and alpha is None:
        raise ConfigError(describe("entropy_floor", "None for GAIL, whose alpha is tuned toward sac.target_entropy",
                                   config.entropy_floor, "set sac.target_entropy instead"))
    sac_cfg = dataclasses.replace(config.sac, episode_length=config.episode_length,
                                  updates_per_iteration=config.policy_steps, fixed_alpha=alpha,
                                  entropy_floor=config.entropy_floor,
                                  entropy_floor_multiplier=config.entropy_floor_multiplier, absorbing=config.absorbing)
    reward_of = model.transfer_reward if transfer else model.reward

    def reward_fn(b: Transition, aux):
        disc_params, pi_tilde = aux
        return reward_of(disc_params, _samples(b), pi_tilde)

    def log_prior(obs, pre_tanh, aux):
        return model.policy_prior(*aux, obs, pre_tanh)

    log_prior_fn = log_prior if model.policy_prior is not None else None

    train_env = (envs_lib.WithoutTermination(env) if config.fixed_horizon
                 else envs_lib.TerminationAsTruncation(env) if config.truncate_termination else env)
    sac = sac_lib.make_sac(sac_cfg, train_env, reward_fn, log_prior_fn)
    disc_opt = optax.adam(config.disc_lr)
    project = model.project or (lambda p: p)
    identity = data_lib.Normalizer(jnp.zeros(obs_dim), jnp.ones(obs_dim))  # the policy sees raw states
    nan = jnp.full((), jnp.nan)

    def evaluate(params, key, dd=None):  # dd, the expert data, is unused: the policy sees raw states
        r = envs_lib.evaluate(env, policy.apply, params, identity, key, config.eval_episodes, config.episode_length)
        return r.stochastic_return, r.deterministic_return

    def fresh_sac(key):
        state = sac.init(key)
        if config.warmup_steps:
            state = jax.lax.scan(lambda s, _: (sac.collect(s, random_actions=True)[0], None), state, None,
                                 length=config.warmup_steps)[0]
        return state

    def bc_warm_start(params, key, dd: ExpertData):
        """`bc_steps` Adam steps on the expert's negative log-likelihood -E_q[log pi(a|s)] (bc_nll_loss)."""
        opt = optax.adam(config.bc_lr)

        def step(c, k):
            p, o = c
            b = _sample(dd, k, config.sac.batch_size)
            loss, g = jax.value_and_grad(bc_lib.nll, argnums=1)(policy, p, b.obs, b.action)
            u, o = opt.update(g, o, p)
            return (optax.apply_updates(p, u), o), loss

        return jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, config.bc_steps))[0][0]

    def iteration(carry: OnlineCarry, dd: ExpertData):
        k_disc, k_r, k_next = jax.random.split(carry.key, 3)
        s, segment = jax.lax.scan(lambda s, _: sac.collect(s), carry.sac, None, length=config.rollout_length)
        agent = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), segment)  # [T * N, ...]
        disc_params, disc_state, pi_tilde = carry.disc_params, carry.disc_opt, carry.pi_tilde_params
        B = config.disc_batch_size
        window = config.disc_window * config.env_steps_per_iteration  # the fresh segment is the newest rows
        if config.absorbing:  # the window's rows into s_a, for its self-loops' share of the agent minibatches
            recent, valid = replay.recent(s.buffer, window)
            window_absorbing, window_rows = absorbing_lib.count_absorbing(recent.next_obs, valid), valid.sum()

        def disc_loss(p, k):
            k_e, k_a, k_gp = jax.random.split(k, 3)
            a = replay.sample_recent(s.buffer, k_a, B, window)  # window 1: the same draws as from `agent`
            e = _sample(dd, k_e, B)
            if config.absorbing:
                e = absorbing_lib.mix_self_loops(e, jax.random.fold_in(k_e, 1), expert_absorbing, dd.obs.shape[0])
                a = absorbing_lib.mix_self_loops(a, jax.random.fold_in(k_a, 1), window_absorbing, window_rows)
            return model.loss(p, e, _samples(a), pi_tilde, k_gp)

        if transfer:
            before = after = acc = nan
        else:
            pi_tilde = s.policy_params  # Algorithm 1: the ratio is estimated for the policy that sampled
            before = disc_loss(disc_params, k_disc)[1]["objective"]

            def disc_step(c, k):
                p, o = c
                (_, m), g = jax.value_and_grad(disc_loss, has_aux=True)(p, k)
                u, o = disc_opt.update(g, o, p)
                return (project(optax.apply_updates(p, u)), o), m

            (disc_params, disc_state), dm = jax.lax.scan(disc_step, (disc_params, disc_state),
                                                         jax.random.split(k_disc, config.disc_steps))
            after, acc = disc_loss(disc_params, k_disc)[1]["objective"], dm["accuracy"][-1]
        s, sm = sac.update(s, (disc_params, pi_tilde))
        k_re, k_ra = jax.random.split(k_r)
        r_e = reward_of(disc_params, _sample(dd, k_re, B), pi_tilde)
        r_a = reward_of(disc_params, _sample(agent, k_ra, B), pi_tilde)
        w = nan if model.logit_prior_weight is None else model.logit_prior_weight(disc_params)
        stats = (before, after, acc, r_e.mean(), r_a.mean(), r_a.std(), sm["q_loss"], sm["alpha"], sm["entropy"], w)
        new = OnlineCarry(s, disc_params, disc_state, pi_tilde, k_next, carry.diverged_at)
        # A non-finite loss or parameter freezes this seed's learning only; the other seeds go on.
        ok = all_finite(_learned(new)) & jnp.isfinite(sm["q_loss"]) & jnp.isfinite(sm["pi_loss"])
        learned, div = guard(_learned(carry), _learned(new), carry.diverged_at, carry.sac.env_steps, ok)
        return _with_learned(new, learned)._replace(diverged_at=div), stats

    def metrics(carry: OnlineCarry, key, stats=None):
        r_s, r_d = (nan, nan) if config.deferred_eval else evaluate(carry.sac.policy_params, key)
        stats = (nan,) * 10 if stats is None else stats
        iterations_done = (carry.sac.env_steps - config.warmup_steps * sac_cfg.num_envs) // config.env_steps_per_iteration
        return OnlineMetrics(carry.sac.env_steps, iterations_done * config.policy_steps, r_s, r_d, *stats,
                             carry.diverged_at)

    def init(key, dd: ExpertData, frozen=None):
        k_sac, k_disc, k_eval, k_carry = jax.random.split(key, 4)
        s = fresh_sac(k_sac)
        if frozen is None:
            if config.bc_steps:  # a key of its own would shift every other draw of the run
                s = s.replace(policy_params=bc_warm_start(s.policy_params, jax.random.fold_in(k_disc, 1), dd))
            disc_params = model.init(k_disc)
            pi_tilde = s.policy_params
        else:
            disc_params, pi_tilde = frozen
        carry = OnlineCarry(s, disc_params, disc_opt.init(disc_params), pi_tilde, k_carry,
                            jnp.full((), -1, jnp.int32))
        return carry, metrics(carry, k_eval)

    def chunk(carry: OnlineCarry, dd: ExpertData):
        k_eval, k_next = jax.random.split(carry.key)
        carry, stats = jax.lax.scan(lambda c, _: iteration(c, dd), carry._replace(key=k_next), None,
                                    length=config.eval_every)
        stats = jax.tree.map(lambda x: x[-1], stats)
        return carry, metrics(carry, k_eval, stats)

    init = with_matmul_precision(init, config.matmul_precision)
    chunk = with_matmul_precision(chunk, config.matmul_precision)
    # The keys the evaluations inside init / chunk draw (their splits above), for deferred evaluation.
    init_eval_key = lambda key: jax.random.split(key, 4)[2]
    chunk_eval_key = lambda carry: jax.random.split(carry.key)[0]
    return OnlineProgram(init, chunk, config.iterations // config.eval_every, d, identity, sac, config, model,
                         with_matmul_precision(iteration, config.matmul_precision),
                         with_matmul_precision(evaluate, config.matmul_precision), init_eval_key, chunk_eval_key)


def _fuse(program: OnlineProgram) -> Callable:
    def run(key, frozen=None):
        carry, m0 = program.init(key, program.data, frozen)
        return run_chunks(program, key, carry, m0, program.config.deferred_eval, program.data)

    return run


def make_train(config: OnlineConfig, env, demos: data_lib.Dataset) -> Callable:
    """A pure `train(key) -> (final OnlineCarry, OnlineMetrics)` of a whole online run.

    The metrics have a leading axis of 1 + iterations / eval_every evaluation points (the first before any
    training). `jax.jit(jax.vmap(train))(keys)` runs one seed per key; seed i of a vmapped run equals seed i
    run alone. The expert data is closed over as device constants.
    """
    program = make_program(config, env, demos)
    run = _fuse(program)

    def train(key: Array):
        return run(key)

    train.program = program
    return train


def make_transfer(config: OnlineConfig, env, demos: data_lib.Dataset) -> Callable:
    """Reward transfer (the IRL claim): `transfer(key, frozen) -> (carry, metrics)` trains a fresh policy
    from scratch, with the same soft actor-critic step, on the frozen learned reward of a finished run,
    frozen = (carry.disc_params, carry.pi_tilde_params): AIRL's nu_bar (or f(s) when disentangled), NAIL's
    r_lb with its frozen pi~, GAIL's reward. Its metrics report the new policy's true return."""
    program = make_program(config, env, demos, transfer=True)
    run = _fuse(program)

    def transfer(key: Array, frozen):
        return run(key, frozen)

    transfer.program = program
    return transfer
