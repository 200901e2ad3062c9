"""Range checks of hyperparameter dataclasses, by field name, shared by every config of the library.

One rule per kind of field, so that `ONAILConfig`, `BCConfig`, `TrainConfig`, `OnlineConfig`, `SACConfig`
and `PPOConfig` refuse the same nonsense with the same message: a learning rate is positive, a count of
steps, samples or environments is a positive integer, a discount lies in [0, 1), layer widths are positive,
a penalty weight is non-negative, a seed is a non-negative integer, and every other real-valued field (an
entropy floor or target, a reward scale) is finite: NaN and inf never reach a traced program, where they
would turn a whole run into NaN without a word. A value that a rule rejects raises a ConfigError naming the
field, the value found and the fix (`nail_jax.errors.describe`), before anything is traced.
"""
from __future__ import annotations

import dataclasses
import math

from nail_jax.errors import ConfigError, describe
from nail_jax.precision import check_matmul_precision, network_dtype

# Integer fields that must be >= 1 besides every `*_steps` field: sizes, counts and periods.
COUNTS = frozenset({
    "batch_size", "disc_batch_size", "buffer_size", "num_envs", "episode_length", "updates_per_iteration",
    "iterations", "eval_every", "eval_episodes", "rollout_length", "scan_unroll", "patience", "unroll_length",
    "num_minibatches", "epochs", "disc_window",
})

# Real-valued fields with a range besides the learning rates, gamma, tau and the non-negative weights (a weight
# named here, kl_weight, takes this range instead): name -> (lower bound, whether the bound itself is allowed,
# upper bound, what it is, an example).
RANGES = {
    "init_alpha": (0.0, False, math.inf, "a positive temperature (it is learned as log alpha)", "init_alpha=1.0"),
    "fixed_alpha": (0.0, True, math.inf, "None or a non-negative temperature", "fixed_alpha=1.0"),
    "entropy_weight": (0.0, False, math.inf, "None (tuned) or a positive temperature on -log pi",
                       "entropy_weight=1.0"),
    "clip_eps": (0.0, False, math.inf, "a positive clipping range", "clip_eps=0.3"),
    "max_grad_norm": (0.0, False, math.inf, "a positive gradient norm", "max_grad_norm=1.0"),
    "min_obs_std": (0.0, False, math.inf, "a positive standard deviation", "min_obs_std=1e-3"),
    "gae_lambda": (0.0, True, 1.0, "a GAE lambda in [0, 1]", "gae_lambda=0.95"),
    "kl_weight": (1.0, True, math.inf, "a weight >= 1 on KL(pi || pi~) (1 is NAIL's own objective; less would "
                  "weigh the KL below it)", "kl_weight=1.0"),
}


def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_int_at_least(value, minimum: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum  # True is no count


def check_count(name: str, value, minimum: int = 1) -> None:
    """Raise a ConfigError unless `value` is an integer >= `minimum` (1: a positive count; 0: may be off)."""
    if not _is_int_at_least(value, minimum):
        if minimum == 1:
            raise ConfigError(describe(name, "a positive integer", value, f"pass {name} >= 1"))
        raise ConfigError(describe(name, f"an integer >= {minimum}", value, f"pass {minimum} or more"))


def check_seed(name: str, value) -> None:
    """Raise a ConfigError unless `value` is an integer >= 0: numpy's generators, which draw the demos and the
    train/validation split, refuse negative seeds."""
    if not _is_int_at_least(value, 0):
        raise ConfigError(describe(name, "a non-negative integer", value, "pass 0 or more"))


def check_divides(iterations: int, eval_every: int) -> None:
    """Evaluation points fall every `eval_every` iterations, so it must divide `iterations`."""
    if iterations % eval_every:
        raise ConfigError(describe("eval_every", f"a divisor of iterations={iterations}", eval_every,
                                   "choose iterations as a multiple of eval_every"))


def check(config, may_be_zero: tuple[str, ...] = ()) -> None:
    """Check every field of the dataclass `config` whose name has a rule; `may_be_zero` names counts for
    which 0 means "off" (e.g. OnlineConfig's `warmup_steps`, `bc_steps`). Fields without a rule (nested
    configs, names of algorithms, optional floats) are the owner's to check."""
    for field in dataclasses.fields(config):
        name, v = field.name, getattr(config, field.name)
        if name in may_be_zero:
            check_count(name, v, minimum=0)
        elif name.endswith("_steps") or name in COUNTS:
            check_count(name, v)
        elif name.endswith("_lr") or name == "lr":
            if not (_is_real(v) and v > 0):
                raise ConfigError(describe(name, "a positive learning rate", v, f"pass e.g. {name}=1e-4"))
        elif name == "gamma":
            if not (_is_real(v) and 0.0 <= v < 1.0):
                raise ConfigError(describe("gamma", "a discount in [0, 1)", v, "pass e.g. gamma=0.99"))
        elif name == "tau":
            if not (_is_real(v) and 0.0 < v <= 1.0):
                raise ConfigError(describe("tau", "a target-network step size in (0, 1]", v, "pass e.g. tau=0.005"))
        elif name.endswith("hidden"):
            if not (len(v) >= 1 and all(isinstance(h, int) and h > 0 for h in v)):
                raise ConfigError(describe(name, "a tuple of positive layer widths", v, "pass e.g. (256, 256)"))
        elif name in RANGES:
            low, low_ok, high, what, example = RANGES[name]
            if not (v is None and name in ("fixed_alpha", "entropy_weight")) and not (
                    _is_real(v) and (v >= low if low_ok else v > low) and v <= high):
                raise ConfigError(describe(name, what, v, f"pass e.g. {example}"))
        elif name.endswith("_weight") or name.endswith("_cost") or name == "weight_decay":
            if not (_is_real(v) and v >= 0):
                raise ConfigError(describe(name, "a non-negative weight", v, f"pass {name}=0 to disable"))
        elif name == "seed" or name.endswith("_seed"):
            check_seed(name, v)
        elif name == "compute_dtype":
            network_dtype(v)  # raises, naming the choices
        elif name == "matmul_precision":
            check_matmul_precision(v)
        elif isinstance(v, float) and not math.isfinite(v):  # entropy floors and targets, reward scales
            raise ConfigError(describe(name, "a finite number", v, f"pass a finite {name}"))
