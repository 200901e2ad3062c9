"""`make_train(config, dataset, env) -> train(key)`: a whole offline experiment as one pure function.

BC warm start with early stopping, then the algorithm's iterations fused with `lax.scan` (each phase of
an iteration is itself a scan), with the paper's evaluation rollouts in the environment every
`eval_every` iterations. `jax.jit(jax.vmap(train))(keys)` runs many seeds in one call; minibatches are
drawn on the device as indices into device-resident arrays, so no host transfer happens inside.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from nail_jax import data as data_lib
from nail_jax import envs as envs_lib
from nail_jax import hyperparameters
from nail_jax.deferred import run_chunks
from nail_jax.divergence import all_finite, guard
from nail_jax.errors import ConfigError, describe
from nail_jax.precision import network_dtype, with_matmul_precision
from nail_jax.offline import bc
from nail_jax.offline.api import ALGORITHMS, make_algorithm
from nail_jax.offline.common import Algorithm, Batch, FrozenPolicyOutputs, OfflineState, Phase, make_config

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A whole offline experiment. `algo` holds the algorithm's hyperparameters (None = paper defaults),
    `bc` those of BC (the warm start of ONAIL / ValueDice, or the method itself)."""

    algorithm: str = "onail"
    algo: Any = None
    bc: bc.BCConfig = bc.BCConfig()
    iterations: int = 100  # ONAIL: N_Q + N_pi steps each; ValueDice: 5 + 1; BC: validation blocks
    eval_every: int = 1  # iterations between evaluations
    eval_episodes: int = 10
    episode_length: int = 1000
    init_states: str = "all"  # s0: "all" expert states (O-NAIL) or the "first" state of each trajectory
    bc_warm_start: bool = True
    split_seed: int = 0  # the train/validation split of trajectories
    # Performance knobs (benchmarks/offline_throughput.py measures them: docs/benchmarks.md); none changes the maths.
    matmul_precision: str = "float32"  # see nail_jax.precision: "float32" | "tensorfloat32" | "bfloat16" | "default"
    scan_unroll: int = 1  # gradient steps per iteration of each phase's lax.scan loop
    pi_tilde_tables: bool | None = None  # O-NAIL: tabulate pi~ once per iteration (None: when it pays off)
    # Evaluate after training instead of at each evaluation point: the policy and PRNG key of every point are
    # kept and all points are rolled out in one batched rollout. The returns equal those of in-loop evaluation;
    # on a GPU, where a 1000-step MJX rollout costs about the same for 10 or 10,000 environments (the steps
    # are sequential and latency-bound), this makes evaluation almost free.
    deferred_eval: bool = False

    def resolved_algo(self):
        """The algorithm's own config (`algo`, or its defaults when None), checked against `algorithm`."""
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(describe("algorithm", f"one of {sorted(ALGORITHMS)}", repr(self.algorithm),
                                       "check the spelling"))
        if self.algorithm == "bc":
            return self.bc
        return self.algo if self.algo is not None else make_config(ALGORITHMS[self.algorithm][0], {})


class DeviceData(NamedTuple):
    """Normalised expert arrays on the device, and the normaliser the evaluation applies to env states.

    The counts are None for one dataset (every row is used). Datasets of different sizes (numbers of
    demonstrations, `stack_device_data`) are padded to the longest and stacked along a leading member axis;
    their counts then say how many leading rows are real, so that minibatches and the validation NLL use
    those only and every member trains as it would alone.
    """

    obs: Array  # [N, S]
    action: Array  # [N, A]
    next_obs: Array  # [N, S]
    terminated: Array  # [N]
    init_obs: Array  # [M, S]
    val_obs: Array  # [V, S]
    val_action: Array  # [V, A]
    obs_mean: Array | None = None  # [S], the training split's statistics (evaluation normalises env states)
    obs_std: Array | None = None  # [S]
    num_train: Array | None = None  # [] int32: real rows of obs / action / next_obs / terminated
    num_init: Array | None = None  # [] int32: real rows of init_obs
    num_val: Array | None = None  # [] int32: real rows of val_obs / val_action


class EvalMetrics(NamedTuple):
    """What `train` returns per evaluation point, each [P] (or [seeds, P] under vmap): gradient steps so
    far, stochastic and deterministic returns (NaN until deferred evaluation fills them), the last
    iteration's mean critic and actor losses, BC's validation NLL, and the divergence step (-1: healthy).
    """
    gradient_steps: Array
    stochastic_return: Array
    deterministic_return: Array
    critic_loss: Array  # mean over the last iteration's critic phase (NaN if none)
    actor_loss: Array  # mean over the last iteration's actor / BC phase
    bc_val_nll: Array
    diverged_at: Array  # gradient step at which this seed diverged (and was frozen), -1 if it did not


class Carry(NamedTuple):
    """The scanned state of offline `train`: the algorithm's state, the PRNG key, the BC warm-start steps
    taken, and the step at which the seed diverged and was frozen (-1 while healthy).
    """
    state: Any  # OfflineState, or bc.EarlyStoppingState for BC
    key: Array
    bc_steps: Array
    diverged_at: Array  # -1 while the seed is healthy


class TrainProgram(NamedTuple):
    """The pieces of `train`, exposed so that a driver (the CLIs) can run chunk by chunk with a progress
    bar and checkpoints: carry, m0 = init(key, data); then carry, m = chunk(carry, data), num_chunks times."""

    init: Callable[[Array, DeviceData], tuple[Carry, EvalMetrics]]
    chunk: Callable[[Carry, DeviceData], tuple[Carry, EvalMetrics]]
    num_chunks: int
    data: DeviceData
    normalizer: data_lib.Normalizer
    algorithm: Algorithm
    config: TrainConfig

    # (policy params, key, data) -> (stochastic, deterministic) return; data gives the observation normaliser
    evaluate: Callable[[Any, Array, DeviceData], tuple[Array, Array]]
    init_eval_key: Callable[[Array], Array]  # the evaluation key `init(key)` uses
    chunk_eval_key: Callable[[Carry], Array]  # the evaluation key `chunk(carry)` uses
    # 0: one dataset. G > 0: `data` stacks G datasets along a leading member axis (`stack_device_data`) and
    # `normalizer` is a tuple of their G normalisers; init and chunk take one member's data.
    members: int = 0

    def policy_params(self, carry: Carry):
        """The policy's parameters in a carry: BC's best on the validation NLL, else the current ones."""
        return carry.state.best_params if self.config.algorithm == "bc" else carry.state.policy_params


def prepare_data(config: TrainConfig, dataset: data_lib.Dataset) -> tuple[DeviceData, data_lib.Normalizer]:
    """Split by trajectory, standardise with the training split's statistics, and move to the device."""
    train_ds, val_ds = data_lib.split_by_trajectory(dataset, config.bc.val_fraction, config.split_seed)
    norm = data_lib.Normalizer.from_dataset(train_ds)
    t = train_ds.transitions
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    dd = DeviceData(
        obs=f32(norm.normalize(t.obs)),
        action=f32(t.action),
        next_obs=f32(norm.normalize(t.next_obs)),
        terminated=jnp.asarray(t.terminated),
        init_obs=f32(norm.normalize(data_lib.initial_states(train_ds, config.init_states))),
        val_obs=f32(norm.normalize(val_ds.transitions.obs)),
        val_action=f32(val_ds.transitions.action),
        obs_mean=f32(norm.mean),
        obs_std=f32(norm.std),
    )
    return dd, norm


# Each count field of `DeviceData` and the array whose real rows it counts.
ROW_COUNTS = {"num_train": "obs", "num_init": "init_obs", "num_val": "val_obs"}


def stack_device_data(members: list[DeviceData]) -> DeviceData:
    """Several datasets' `DeviceData` (e.g. 1, 4, 16 and 50 demonstrations of one environment) as one, each
    array padded with zeros to the longest member's rows and stacked along a new leading member axis [G, ...],
    with each member's real row counts set, so that one program can vmap over members as over seeds."""

    def pad(x, n):
        return jnp.concatenate([x, jnp.zeros((n - x.shape[0],) + x.shape[1:], x.dtype)]) if x.shape[0] < n else x

    fields = {}
    for f in DeviceData._fields:
        if f in ROW_COUNTS:
            fields[f] = jnp.asarray([getattr(m, ROW_COUNTS[f]).shape[0] for m in members], jnp.int32)
        elif f in ("obs_mean", "obs_std"):
            fields[f] = jnp.stack([getattr(m, f) for m in members])
        else:
            n = max(getattr(m, f).shape[0] for m in members)
            fields[f] = jnp.stack([pad(getattr(m, f), n) for m in members])
    return DeviceData(**fields)


def real_rows(d: DeviceData, field: str) -> Array | int:
    """How many leading rows of `field`'s arrays are real: the count of a stacked member, else all of them."""
    count = getattr(d, next(c for c, f in ROW_COUNTS.items() if f == field))
    return getattr(d, field).shape[0] if count is None else count


def sample_batch(d: DeviceData, key: Array, batch_size: int, tables: FrozenPolicyOutputs | None = None) -> Batch:
    """A uniform minibatch, drawn on the device (with replacement); with `tables` (the frozen policy's
    outputs at every dataset state, from `frozen_policy_tables`) the batch also carries their rows."""
    k1, k2 = jax.random.split(key)
    i = jax.random.randint(k1, (batch_size,), 0, real_rows(d, "obs"))
    j = jax.random.randint(k2, (batch_size,), 0, real_rows(d, "init_obs"))
    pi_tilde = None
    if tables is not None:
        rows = lambda t, r: (t[0][r], t[1][r])
        pi_tilde = FrozenPolicyOutputs(rows(tables.obs, i), rows(tables.next_obs, i), rows(tables.init_obs, j))
    return Batch(d.obs[i], d.action[i], d.next_obs[i], d.init_obs[j], d.terminated[i], pi_tilde)


TABLE_CHUNK = 4096  # rows per policy forward when tabulating: bounds the activations' memory under vmap


def frozen_policy_tables(alg: Algorithm, state: OfflineState, d: DeviceData) -> FrozenPolicyOutputs:
    """The frozen policy's (mean, log_std) at every obs, next_obs [N, A] and init_obs [M, A] of the data."""
    params = alg.frozen_policy(state)
    table = lambda x: jax.lax.map(lambda o: alg.policy.apply(params, o), x, batch_size=min(TABLE_CHUNK, x.shape[0]))
    return FrozenPolicyOutputs(table(d.obs), table(d.next_obs), table(d.init_obs))


def tables_pay_off(alg: Algorithm, d: DeviceData, batch_size: int) -> bool:
    """Whether tabulating the frozen policy once per iteration (2N + M rows) costs less than the forwards it
    saves: at least `batch_size` rows per gradient step (O-NAIL's actor step reads pi~ at B states, its
    critic step at 2B). True for the paper's 1000 + 10000 steps, false for the 5 + 1 ablation."""
    if alg.frozen_policy is None:
        return False
    return alg.steps_per_iteration * batch_size > 2 * d.obs.shape[0] + d.init_obs.shape[0]


def uses_pi_tilde_tables(alg: Algorithm, d: DeviceData, batch_size: int, forced: bool | None = None) -> bool:
    """Whether `run_iteration` tabulates the frozen policy: `forced` if given (and the algorithm has one),
    else `tables_pay_off`."""
    if forced is None:
        return tables_pay_off(alg, d, batch_size)
    return forced and alg.frozen_policy is not None


def cast_frozen_fields(alg: Algorithm, phase: Phase, state: OfflineState) -> tuple[OfflineState, dict]:
    """`state` with the phase's `frozen` fields cast to the networks' compute dtype (bf16 under
    `compute_dtype='bfloat16'`), and the originals to restore after the phase.

    The networks cast their float32 parameters to bf16 at every call; a field the phase never updates
    can be cast once for all its steps, with the same rounding, so the steps' values are unchanged (on an
    H100 the per-step cast of O-NAIL's frozen critic was ~10% of an actor step). A no-op in float32.
    """
    dtype = network_dtype(getattr(alg.config, "compute_dtype", "float32"))
    if dtype is None or not phase.frozen:
        return state, {}
    held = {f: getattr(state, f) for f in phase.frozen}
    cast = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
    return state.replace(**{f: jax.tree.map(cast, v) for f, v in held.items()}), held


def run_iteration(alg: Algorithm, state: OfflineState, key: Array, d: DeviceData, batch_size: int,
                  unroll: int = 1, pi_tilde_tables: bool | None = None, cast_frozen: bool = True):
    """One iteration: each phase as a `lax.scan` of its steps (`unroll` steps per loop trip, which lets
    XLA fuse across steps and saves loop overhead), then the end-of-iteration hook.

    For an algorithm with a policy frozen through the iteration (O-NAIL's pi~), its outputs at every dataset
    state are computed once, here, and gathered with each batch: the same values the steps would compute
    (the policy's layers act row by row), without a pi~ forward per step. `pi_tilde_tables` forces this on
    or off; None (default) decides by `tables_pay_off` (see `uses_pi_tilde_tables`). `cast_frozen` casts
    each phase's frozen fields to the compute dtype once per phase (`cast_frozen_fields`).
    Returns the state and the mean loss of each phase."""
    use = uses_pi_tilde_tables(alg, d, batch_size, pi_tilde_tables)
    tables = frozen_policy_tables(alg, state, d) if use else None
    phase_losses = []
    for phase, k in zip(alg.phases, jax.random.split(key, len(alg.phases))):
        def body(s, kk, phase=phase):
            k_b, k_s = jax.random.split(kk)
            s, m = phase.step(s, sample_batch(d, k_b, batch_size, tables), k_s)
            return s, m["loss"]

        state, held = cast_frozen_fields(alg, phase, state) if cast_frozen else (state, {})
        state, ls = jax.lax.scan(body, state, jax.random.split(k, phase.num_steps),
                                 unroll=max(1, min(unroll, phase.num_steps)))
        state = state.replace(**held)
        phase_losses.append(ls.mean())
    state = alg.end_of_iteration(state)
    return state.replace(step=state.step + alg.steps_per_iteration), phase_losses


def make_program(config: TrainConfig, dataset: data_lib.Dataset, env=None) -> TrainProgram:
    """Build the init/chunk functions of an experiment; `make_train` fuses them into `train(key)`.

    `dataset` may be a list of datasets of one environment (say 1, 4, 16 and 50 demonstrations): the
    program's data then stacks them (`members`), so that one compiled program trains every member's seeds
    at once, each member as it would train alone (its own minibatches, validation split and normaliser)."""
    algo_config = config.resolved_algo()
    for cfg in (config, config.bc, algo_config):
        if cfg is not None:
            hyperparameters.check(cfg)
    hyperparameters.check_divides(config.iterations, config.eval_every)
    several = isinstance(dataset, (list, tuple))
    datasets = list(dataset) if several else [dataset]
    if not datasets:
        raise ConfigError(describe("dataset", "a dataset or a non-empty list of them", "an empty list",
                                   "pass at least one dataset"))
    prepared = []
    for ds in datasets:
        data_lib.validate(ds, getattr(env, "observation_size", datasets[0].obs_dim),
                          getattr(env, "action_size", datasets[0].act_dim))
        prepared.append(prepare_data(config, ds))
    obs_dim, act_dim = datasets[0].obs_dim, datasets[0].act_dim
    batch_size = algo_config.batch_size
    smallest = min(dd.obs.shape[0] for dd, _ in prepared)
    if batch_size > smallest:
        raise ConfigError(describe("batch_size", f"at most the {smallest} training transitions", batch_size,
                                   "lower batch_size or use more demonstrations"))
    if several:
        d, norm = stack_device_data([dd for dd, _ in prepared]), tuple(n for _, n in prepared)
    else:
        (d, norm), = prepared
    alg = make_algorithm(config.algorithm, obs_dim, act_dim, config=algo_config)
    bc_alg = alg if config.algorithm == "bc" else make_algorithm("bc", obs_dim, act_dim, config=config.bc)
    nan = jnp.full((), jnp.nan)

    def evaluate(params, key, dd: DeviceData):
        if env is None:
            return nan, nan
        r = envs_lib.evaluate(env, alg.policy_apply, params, data_lib.Normalizer(dd.obs_mean, dd.obs_std), key,
                              config.eval_episodes, config.episode_length)
        return r.stochastic_return, r.deterministic_return

    def evaluate_in_loop(params, key, dd):
        return (nan, nan) if config.deferred_eval else evaluate(params, key, dd)

    def bc_block_fn(dd: DeviceData):
        return bc.make_block(bc_alg, lambda k: sample_batch(dd, k, config.bc.batch_size), dd.val_obs, dd.val_action,
                             dd.num_val)

    def bc_fit(key, dd: DeviceData):
        k_init, k_run = jax.random.split(key)
        es = bc.init_early_stopping(bc_alg.init(k_init))
        block = bc_block_fn(dd)
        es, _ = bc.scan_while(lambda e, k: block(e, k)[0], es, jax.random.split(k_run, bc.num_blocks(config.bc)),
                              lambda e: ~e.stopped)
        return es

    def metrics(dd, steps, params, key, critic_loss=nan, actor_loss=nan, val=nan, diverged=None):
        r_s, r_d = evaluate_in_loop(params, key, dd)
        return EvalMetrics(jnp.asarray(steps, jnp.int32), r_s, r_d, critic_loss, actor_loss, val, diverged)

    if config.algorithm == "bc":

        def init(key, dd):
            k_init, k_eval, k_carry = jax.random.split(key, 3)
            es = bc.init_early_stopping(bc_alg.init(k_init))
            zero, healthy = jnp.zeros((), jnp.int32), jnp.full((), -1, jnp.int32)
            return Carry(es, k_carry, zero, healthy), metrics(dd, 0, es.best_params, k_eval, diverged=healthy)

        def chunk(carry: Carry, dd):
            k_next, k_run, k_eval = jax.random.split(carry.key, 3)
            block = bc_block_fn(dd)

            def body(c, k):
                es, div = c
                new, val = block(es, k)
                ok = all_finite(new.train.policy_params) & jnp.isfinite(val)
                return guard(es, new, div, es.steps_taken, ok)

            # A stopped or diverged seed is a fixed point of `body`, so the chunk ends once every seed is one.
            running = lambda c: ~c[0].stopped & (c[1] < 0)
            (es, div), _ = bc.scan_while(body, (carry.state, carry.diverged_at),
                                         jax.random.split(k_run, config.eval_every), running)
            m = metrics(dd, es.steps_taken, es.best_params, k_eval, val=es.best_val_nll, diverged=div)
            return Carry(es, k_next, carry.bc_steps, div), m

    else:

        def init(key, dd):
            k_bc, k_init, k_eval, k_carry = jax.random.split(key, 4)
            if config.bc_warm_start:
                es = bc_fit(k_bc, dd)
                state, steps, val = alg.init(k_init, es.best_params), es.steps_taken, es.best_val_nll
            else:
                state, steps, val = alg.init(k_init), jnp.zeros((), jnp.int32), nan
            healthy = jnp.full((), -1, jnp.int32)
            return Carry(state, k_carry, steps, healthy), metrics(dd, steps, state.policy_params, k_eval, val=val,
                                                                  diverged=healthy)

        def chunk(carry: Carry, dd):
            k_next, k_run, k_eval = jax.random.split(carry.key, 3)

            def body(c, k):
                s, div = c
                new, phase_losses = run_iteration(alg, s, k, dd, batch_size, config.scan_unroll,
                                                   config.pi_tilde_tables)
                losses = jnp.stack(phase_losses)
                # A non-finite loss or parameter freezes this seed only; the other seeds go on.
                ok = all_finite((new.policy_params, new.critic_params)) & jnp.all(jnp.isfinite(losses))
                s, div = guard(s, new, div, carry.bc_steps + s.step, ok)
                return (s, div), losses

            (state, div), ls = jax.lax.scan(body, (carry.state, carry.diverged_at),
                                            jax.random.split(k_run, config.eval_every))
            m = metrics(dd, carry.bc_steps + state.step, state.policy_params, k_eval, ls[-1, 0], ls[-1, -1],
                        diverged=div)
            return Carry(state, k_next, carry.bc_steps, div), m

    # The keys the evaluations inside init / chunk draw (their splits above), for deferred evaluation.
    init_eval_key = lambda key: jax.random.split(key, 3 if config.algorithm == "bc" else 4)[-2]
    chunk_eval_key = lambda carry: jax.random.split(carry.key, 3)[2]
    init = with_matmul_precision(init, config.matmul_precision)
    chunk = with_matmul_precision(chunk, config.matmul_precision)
    return TrainProgram(init, chunk, config.iterations // config.eval_every, d, norm, alg, config,
                        with_matmul_precision(evaluate, config.matmul_precision), init_eval_key, chunk_eval_key,
                        len(datasets) if several else 0)


def make_train(config: TrainConfig, dataset: data_lib.Dataset, env=None) -> Callable:
    """A pure `train(key) -> (final_state, metrics)` of the whole experiment (PureJaxRL style).

    `metrics` is an `EvalMetrics` with a leading axis of 1 + iterations / eval_every evaluation points
    (the first right after the BC warm start). `jax.jit(jax.vmap(train))(keys)` runs one seed per key;
    seed i of a vmapped run equals seed i run alone. Given a list of G datasets, every output gains a
    member axis [G, ...] after the seed axis. The dataset is closed over as device constants; the CLIs use
    `make_program` instead, which passes it as an argument.
    """
    program = make_program(config, dataset, env)

    deferred = config.deferred_eval and env is not None

    def train_one(key: Array, data: DeviceData):
        carry, m0 = program.init(key, data)
        carry, metrics = run_chunks(program, key, carry, m0, deferred, data)
        return carry.state, metrics

    def train(key: Array):
        if program.members:  # one run per stacked dataset, all with this key
            return jax.vmap(train_one, in_axes=(None, 0))(key, program.data)
        return train_one(key, program.data)

    train.program = program
    return train
