"""Pieces shared by the offline algorithms: the batch and state pytrees, networks, device-side sampling,
and the Donsker-Varadhan critic step that serves both ONAIL (against a frozen pi~) and ValueDice."""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from nail_jax import distributions, hyperparameters, losses, networks
from nail_jax.errors import ConfigError, describe
from nail_jax.precision import network_dtype

Array = jax.Array
Metrics = dict


class FrozenPolicyOutputs(NamedTuple):
    """(mean, log_std) of the frozen pi~ at a batch's obs [B, A], next_obs [B, A] and init_obs [B0, A],
    each a pair: computed once per iteration for the whole dataset and gathered with the batch (see
    `nail_jax.offline.train.run_iteration`), instead of one pi~ forward per gradient step."""

    obs: tuple[Array, Array]
    next_obs: tuple[Array, Array]
    init_obs: tuple[Array, Array]


class Batch(NamedTuple):
    """One minibatch of expert transitions. Every field [B, d] (terminated [B])."""

    obs: Array
    action: Array
    next_obs: Array
    init_obs: Array  # states s0 of the (1 - gamma) E[Q(s0, a0)] term
    terminated: Array | None = None  # optional; a terminated transition has no continuation value
    # Optional: pi~'s outputs at these states, exactly what the step would compute itself (O-NAIL only).
    pi_tilde: FrozenPolicyOutputs | None = None


@struct.dataclass
class OfflineState:
    """Pytree training state of every offline algorithm. Fields an algorithm does not use are None.

    `step` counts gradient steps; the algorithm's phase schedule (critic / actor, pi~ refresh) is a pure
    function of it, so an outside loop needs to know nothing about the algorithm.
    """

    step: Array
    policy_params: Any
    policy_opt_state: Any
    critic_params: Any = None
    critic_opt_state: Any = None
    pi_tilde_params: Any = None  # the frozen reference policy pi~ (ONAIL)
    # The policy network's pure apply(params, obs) -> (mean, log_std); static, like flax's TrainState.apply_fn.
    policy_apply: Callable = struct.field(pytree_node=False, default=None)

    def act(self, obs: Array, key: Array | None = None, deterministic: bool = False) -> Array:
        """An action in [-1, 1]^A of the current policy at (normalised) observations obs [..., S]:
        a reparameterised sample, or tanh(mean) when `deterministic` (or no key is given)."""
        mean, log_std = self.policy_apply(self.policy_params, obs)
        if deterministic or key is None:
            return distributions.mode(mean)
        return distributions.sample(key, mean, log_std)[0]


class Phase(NamedTuple):
    """One phase of an offline iteration: `num_steps` applications of `step(state, batch, key)` -> (state,
    metrics), scanned (e.g. O-NAIL's N_Q critic steps, then its N_pi actor steps).
    """
    name: str
    num_steps: int
    step: Callable[[OfflineState, Batch, Array], tuple[OfflineState, Metrics]]
    # OfflineState fields the step reads but never updates (O-NAIL's critic during its actor phase). Under
    # bf16 activations they are cast to bf16 once per phase instead of once per step (see `run_iteration`).
    frozen: tuple[str, ...] = ()


class Algorithm(NamedTuple):
    """What an offline algorithm is: an init, the phases of one iteration, and a hook run after each
    iteration (ONAIL's pi~ <- pi). Built by each algorithm's `make_algorithm(config, obs_dim, act_dim)`."""

    name: str
    config: Any
    init: Callable[..., OfflineState]
    phases: tuple[Phase, ...]
    end_of_iteration: Callable[[OfflineState], OfflineState]
    policy: networks.TanhGaussianPolicy
    critic: networks.QCritic | None
    # The parameters of a policy that stays frozen for a whole iteration (O-NAIL's pi~), whose outputs the
    # steps read from `Batch.pi_tilde` when it is given; None for algorithms without one.
    frozen_policy: Callable[[OfflineState], Any] | None = None

    @property
    def steps_per_iteration(self) -> int:
        """Gradient steps of one outer iteration: the sum over phases (N_Q + N_pi for O-NAIL)."""
        return sum(p.num_steps for p in self.phases)

    def policy_apply(self, params, obs: Array) -> tuple[Array, Array]:
        """(mean, log_std) of pi(.|obs) for parameters `params`; obs [..., S]."""
        return self.policy.apply(params, obs)

    def act(self, params, obs: Array, key: Array, deterministic: bool = False) -> Array:
        """An action in [-1, 1]^A for (normalised) observations obs [..., S]."""
        mean, log_std = self.policy.apply(params, obs)
        if deterministic:
            return distributions.mode(mean)
        return distributions.sample(key, mean, log_std)[0]


def make_config(config_cls, overrides: dict):
    """config_cls(**overrides), with unknown keys reported by name."""
    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(describe("hyperparameters", f"names among {sorted(names)}", unknown, "check the spelling"))
    cfg = config_cls(**overrides)
    hyperparameters.check(cfg)
    return cfg


def dummy_inputs(obs_dim: int, act_dim: int) -> tuple[Array, Array]:
    """Zero obs [1, S] and action [1, A], to initialise the policy and critic networks."""
    return jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))


def sample_actions(policy: networks.TanhGaussianPolicy, params, obs: Array, key: Array):
    """Reparameterised (action, pre_tanh, log_prob, mean, log_std) of pi_params at obs [B, S]."""
    mean, log_std = policy.apply(params, obs)
    a, u, logp = distributions.sample(key, mean, log_std)
    return a, u, logp, mean, log_std


def dv_terms(policy, critic, critic_params, policy_params, batch: Batch, key: Array,
             sampler_outputs: tuple[tuple[Array, Array], tuple[Array, Array]] | None = None):
    """Q(s,a), Q(s',a'), Q(s0,a0) with a' ~ pi(.|s'), a0 ~ pi(.|s0) for the parameters given.

    ONAIL passes pi~ as `policy_params` and differentiates in the critic; ValueDice passes the current
    policy and differentiates in both. `sampler_outputs`, if given, are the policy's ((mean, log_std) at s',
    (mean, log_std) at s0), precomputed; the samples are then the same. Returns (q_expert [B], q_next [B],
    q_init [B0], a0 [B0, A]).
    """
    k_next, k_init = jax.random.split(key)
    B = batch.next_obs.shape[0]
    if sampler_outputs is None:
        # One policy forward on [s'; s0] and one critic forward on [(s,a); (s',a'); (s0,a0)] below: the matmuls
        # are row-independent, so this equals separate calls, but each layer is one 2-3x taller matmul
        # (fewer, better-shaped kernels; the step is bound by the small per-seed matmuls and their traffic).
        mean, log_std = policy.apply(policy_params, jnp.concatenate([batch.next_obs, batch.init_obs], 0))
        sampler_outputs = (mean[:B], log_std[:B]), (mean[B:], log_std[B:])
    (mean_n, log_std_n), (mean_0, log_std_0) = sampler_outputs
    a_next = distributions.sample(k_next, mean_n, log_std_n)[0]
    a_init = distributions.sample(k_init, mean_0, log_std_0)[0]
    q = critic.apply(critic_params, jnp.concatenate([batch.obs, batch.next_obs, batch.init_obs], 0),
                     jnp.concatenate([batch.action, a_next, a_init], 0))
    return q[:B], q[B:2 * B], q[2 * B:], a_init


def not_terminated(batch: Batch) -> Array | None:
    """1 - terminated as float32 [B] (the bootstrap mask of the DV terms), or None when the batch has no
    termination flags.
    """
    return None if batch.terminated is None else 1.0 - batch.terminated.astype(jnp.float32)


def make_dv_critic_step(policy, critic, critic_opt: optax.GradientTransformation, gamma: float,
                        sampling_params: Callable[[OfflineState], Any],
                        gradient_penalty_weight: float = 0.0, orthogonal_weight: float = 0.0,
                        sampler_is_frozen: bool = False):
    """One Adam step on the DV critic loss (Eq. nail_critic) with actions from `sampling_params(state)`:
    pi~ for ONAIL, the current pi for ValueDice. The policy is not touched. With `sampler_is_frozen` (ONAIL)
    the step reads the sampler's outputs from `batch.pi_tilde` when the batch carries them."""

    def step(state: OfflineState, batch: Batch, key: Array):
        k_terms, k_gp = jax.random.split(key)
        sampler = jax.lax.stop_gradient(sampling_params(state))
        cached = None
        if sampler_is_frozen and batch.pi_tilde is not None:
            cached = jax.lax.stop_gradient((batch.pi_tilde.next_obs, batch.pi_tilde.init_obs))

        def loss_fn(critic_params):
            q_e, q_n, q_0, a_init = dv_terms(policy, critic, critic_params, sampler, batch, k_terms, cached)
            gp = 0.0
            if gradient_penalty_weight > 0.0:
                real = jnp.concatenate([batch.obs, batch.action], -1)
                fake = jnp.concatenate([batch.init_obs, a_init], -1)
                S = batch.obs.shape[-1]
                q_single = lambda x: critic.apply(critic_params, x[:S], x[S:])
                gp = losses.gradient_penalty(q_single, real, fake, k_gp)
            loss = losses.dv_critic_loss(q_e, q_n, q_0, gamma, not_terminated(batch),
                                         gradient_penalty=gp, gradient_penalty_weight=gradient_penalty_weight)
            if orthogonal_weight > 0.0:
                loss = loss + orthogonal_weight * losses.orthogonal_regularizer(critic_params)
            return loss

        loss, grads = jax.value_and_grad(loss_fn)(state.critic_params)
        updates, opt_state = critic_opt.update(grads, state.critic_opt_state, state.critic_params)
        return state.replace(critic_params=optax.apply_updates(state.critic_params, updates),
                             critic_opt_state=opt_state), {"loss": loss}

    return step


def policy_gradient_step(policy_opt, loss_fn):
    """Wrap `loss_fn(policy_params, state, batch, key)` into an Adam step on the policy only."""

    def step(state: OfflineState, batch: Batch, key: Array):
        loss, grads = jax.value_and_grad(loss_fn)(state.policy_params, state, batch, key)
        updates, opt_state = policy_opt.update(grads, state.policy_opt_state, state.policy_params)
        return state.replace(policy_params=optax.apply_updates(state.policy_params, updates),
                             policy_opt_state=opt_state), {"loss": loss}

    return step


def init_networks(policy, critic, policy_opt, critic_opt, obs_dim, act_dim, key, policy_params=None):
    """Fresh parameters and optimiser states; `policy_params` (e.g. from BC) replaces the policy's."""
    k_pi, k_q = jax.random.split(key)
    obs, act = dummy_inputs(obs_dim, act_dim)
    if policy_params is None:
        policy_params = policy.init(k_pi, obs)
    critic_params = critic.init(k_q, obs, act) if critic is not None else None
    return OfflineState(
        policy_apply=policy.apply,
        step=jnp.zeros((), jnp.int32),
        policy_params=policy_params,
        policy_opt_state=policy_opt.init(policy_params),
        critic_params=critic_params,
        critic_opt_state=critic_opt.init(critic_params) if critic is not None else None,
    )


def check_batch(batch: Batch, obs_dim: int, act_dim: int) -> None:
    """Shapes [B, S], [B, A], [B, S], [B0, S] and floating dtypes, checked at trace time."""
    chex.assert_rank([batch.obs, batch.action, batch.next_obs, batch.init_obs], 2)
    chex.assert_type([batch.obs, batch.action, batch.next_obs, batch.init_obs], float)
    chex.assert_equal_shape([batch.obs, batch.next_obs])
    chex.assert_axis_dimension(batch.obs, 1, obs_dim)
    chex.assert_axis_dimension(batch.init_obs, 1, obs_dim)
    chex.assert_axis_dimension(batch.action, 1, act_dim)
    chex.assert_equal_shape_prefix([batch.obs, batch.action], 1)


def hidden_tuple(hidden: Sequence[int]) -> tuple[int, ...]:
    """The hidden-layer widths as a tuple of ints (flax modules and frozen configs need a hashable tuple)."""
    return tuple(int(h) for h in hidden)


def actor_critic(config, act_dim: int):
    """The policy, Q critic and their Adam optimisers that ONAIL and ValueDice share (config fields
    `hidden`, `actor_lr`, `critic_lr`, `compute_dtype`)."""
    hidden = hidden_tuple(config.hidden)
    dtype = network_dtype(config.compute_dtype)
    return (networks.TanhGaussianPolicy(act_dim, hidden, dtype=dtype), networks.QCritic(hidden, dtype=dtype),
            optax.adam(config.actor_lr), optax.adam(config.critic_lr))
