"""Behavioural cloning: maximum likelihood of expert actions, with early stopping that really restores
the best parameters (O-NAIL's reference restore was a no-op)."""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from nail_jax import distributions, losses, networks
from nail_jax.offline.common import Algorithm, OfflineState, Phase, hidden_tuple, init_networks, policy_gradient_step


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """BC hyperparameters; defaults are O-NAIL's warm start (Adam 1e-4, batch 256, 10% validation)."""

    hidden: tuple = (256, 256)
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 0.0  # AdamW decoupled decay; > 0 is the strong offline baseline of arXiv 2202.02468
    max_steps: int = 100_000
    eval_interval_steps: int = 500  # validation NLL is measured every this many steps
    patience: int = 20  # validation checks without improvement before stopping
    val_fraction: float = 0.1


def make_optimizer(config: BCConfig) -> optax.GradientTransformation:
    """BC's optimiser: Adam at `config.lr`, or AdamW when `config.weight_decay` > 0."""
    if config.weight_decay > 0:
        return optax.adamw(config.lr, weight_decay=config.weight_decay)
    return optax.adam(config.lr)


def nll(policy: networks.TanhGaussianPolicy, params, obs, action, num_rows=None) -> jax.Array:
    """Mean negative log-likelihood -E[log pi(a|s)] of actions [B, A] at states [B, S]; with `num_rows`
    (a count, possibly traced) over the first `num_rows` rows only, the rest being padding."""
    lp = distributions.log_prob(action, *policy.apply(params, obs))
    weights = None if num_rows is None else (jnp.arange(lp.shape[0]) < num_rows).astype(lp.dtype)
    return losses.bc_nll_loss(lp, weights)


def make_algorithm(config: BCConfig, obs_dim: int, act_dim: int) -> Algorithm:
    """Behavioural cloning as an offline `Algorithm`: one phase of maximum-likelihood steps on the expert's
    (s, a), minimising -E_q[log pi(a|s)] (bc_nll_loss) with the tanh-Gaussian policy. Batches: obs [B, S],
    action [B, A].
    """
    policy = networks.TanhGaussianPolicy(act_dim, hidden_tuple(config.hidden))
    opt = make_optimizer(config)

    def init(key, policy_params=None) -> OfflineState:
        return init_networks(policy, None, opt, None, obs_dim, act_dim, key, policy_params)

    step = policy_gradient_step(opt, lambda p, s, b, k: nll(policy, p, b.obs, b.action))
    return Algorithm("bc", config, init, (Phase("bc", 1, step),), lambda s: s, policy, None)


@struct.dataclass
class EarlyStoppingState:
    """BC training with early stopping as a pytree, so many seeds stop independently under vmap."""

    train: OfflineState
    best_params: Any
    best_val_nll: jax.Array
    checks_since_best: jax.Array
    stopped: jax.Array
    steps_taken: jax.Array


def init_early_stopping(train: OfflineState) -> EarlyStoppingState:
    """Early-stopping state around BC's training state: best parameters so far (the initial ones), best
    validation NLL +inf, no bad evaluations, not stopped, no steps taken.
    """
    return EarlyStoppingState(train, train.policy_params, jnp.asarray(jnp.inf), jnp.zeros((), jnp.int32),
                              jnp.zeros((), bool), jnp.zeros((), jnp.int32))


def make_block(alg: Algorithm, sample_batch, val_obs, val_action, num_val=None):
    """One validation block: `eval_interval_steps` BC steps (skipped once stopped), then a validation
    check that keeps the best parameters. `sample_batch(key) -> Batch` samples on device; `num_val` (None:
    all) is how many leading validation rows are real (see `nll`)."""
    config: BCConfig = alg.config
    step = alg.phases[0].step

    def block(es: EarlyStoppingState, key) -> tuple[EarlyStoppingState, jax.Array]:
        def body(train, k):
            k_b, k_s = jax.random.split(k)
            new, _ = step(train, sample_batch(k_b), k_s)
            return new.replace(step=new.step + 1), None

        trained, _ = jax.lax.scan(body, es.train, jax.random.split(key, config.eval_interval_steps))
        # A stopped seed keeps its state; the select costs one pass over the parameters.
        train = jax.tree.map(lambda new, old: jnp.where(es.stopped, old, new), trained, es.train)
        val = nll(alg.policy, train.policy_params, val_obs, val_action, num_val)
        improved = (val < es.best_val_nll) & ~es.stopped
        best = jax.tree.map(lambda new, old: jnp.where(improved, new, old), train.policy_params, es.best_params)
        since = jnp.where(improved, 0, es.checks_since_best + jnp.where(es.stopped, 0, 1))
        return EarlyStoppingState(
            train=train,
            best_params=best,
            best_val_nll=jnp.where(improved, val, es.best_val_nll),
            checks_since_best=since,
            stopped=es.stopped | (since >= config.patience),
            steps_taken=es.steps_taken + jnp.where(es.stopped, 0, config.eval_interval_steps),
        ), val

    return block


def scan_while(body, carry, keys: jax.Array, running) -> tuple[Any, jax.Array]:
    """`carry = body(carry, keys[i])` for i = 0, 1, ... while `running(carry)`, at most len(keys) times;
    returns (carry, blocks run).

    Equals `lax.scan` over all the keys whenever a carry that is no longer running is a fixed point of `body`
    (an early-stopped BC state, a diverged seed: `make_block` and the divergence guard leave both as they
    are), but ends early: under `vmap` over seeds the loop runs until no seed is running, so BC costs the
    steps of its slowest seed instead of always `max_steps` (with the paper's patience, seeds on hopper
    stopped after 52k-83k of the 100k steps)."""
    n = keys.shape[0]

    def cond(c):
        i, x = c
        return (i < n) & running(x)

    def step(c):
        i, x = c
        return i + 1, body(x, keys[i])

    i, carry = jax.lax.while_loop(cond, step, (jnp.zeros((), jnp.int32), carry))
    return carry, i


def num_blocks(config: BCConfig) -> int:
    """How many validation blocks of `eval_interval_steps` BC runs at most (`max_steps` in all, at least 1)."""
    return max(1, config.max_steps // config.eval_interval_steps)
