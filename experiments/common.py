"""The shared driver of the CLIs: offline (experiments.onail, .valuedice, .bc) and, through
`experiments.online_common`, online (experiments.nail, .airl, .gail).

It loads the demonstrations, builds the program (`nail_jax.make_program` or its online twin), compiles the vmapped init and chunk
functions ahead of time (so compile time is reported apart), runs chunk by chunk with a progress bar,
and writes config.json, metrics.csv, curve.png, summary.json and policy.msgpack atomically.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import io
import os
import platform
import shlex
import shutil
import sys
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

import nail_jax as nj
from experiments.argtypes import nonnegative_int, positive_int
from experiments.resume import (check_length, check_same_config, load_resume_checkpoint, read_run_config,
                               restore_metrics, resume_argv)
from nail_jax import io as nio
from nail_jax.errors import NailError
from nail_jax.stats import mean_ci95, normalized_score
from nail_jax.versions import library_versions, version_changes

PAPER = {
    "onail": dict(iterations=100, eval_every=1),
    "valuedice": dict(iterations=200_000, eval_every=2_000),  # 6 steps each: 1.2M steps, eval every 12k
    "bc": dict(iterations=200, eval_every=10),  # validation blocks of 500 steps: up to 100k steps
}
# The flags that map one-to-one onto a config field take that field's default (BC's also serve the O-NAIL and
# ValueDice warm start), so the CLI and the library cannot drift apart.
_BC = nj.BCConfig()


BACKEND_HELP = ("Brax physics backend: mjx (default); mujoco, the same tasks stepped by MuJoCo's C engine on the host, "
                "for CPU runs (rollouts several times faster, compiled in seconds: benchmarks/host_physics.py); "
                "or Brax's generalized, positional, spring")

def add_shared_arguments(p: argparse.ArgumentParser) -> None:
    """The flags every CLI (offline and online) takes: data, evaluation, seeds, outputs, devices."""
    p.add_argument("--env", default=None,
                   help=f"environment name ({', '.join(nj.envs.ENV_NAMES)}) whose bundled demonstrations to use, "
                        "or a path to a dataset .npz (nail_jax, O-NAIL or ValueDice format)")
    p.add_argument("--num-seeds", type=positive_int, default=10, help="seeds trained in one vmapped call")
    p.add_argument("--num-demos", type=positive_int, nargs="+", default=None,
                   help="expert trajectories to use (default: all). Offline, several numbers (e.g. 1 4 16 50) train "
                        "one run per number in one compiled call, written to OUTPUT_DIR/<k>demos/")
    p.add_argument("--eval-episodes", type=positive_int, default=10,
                   help="rollouts per evaluation (stochastic and deterministic)")
    p.add_argument("--episode-length", type=positive_int, default=None,
                   help="steps per evaluation rollout (default: the env's, 1000 for Brax)")
    p.add_argument("--backend", default="mjx", choices=list(nj.envs.BRAX_BACKENDS), help=BACKEND_HELP)
    p.add_argument("--eval-env", default=None,
                   help="environment to evaluate a dataset file's policy in (default: the one the file records)")
    p.add_argument("--hidden", type=positive_int, nargs="+", default=[256, 256],
                   help="hidden layer widths of all networks")
    p.add_argument("--gamma", type=float, default=0.99, help="discount")
    p.add_argument("--seed", type=nonnegative_int, default=0,
                   help="base seed: selects demos and derives the per-seed keys")
    p.add_argument("--matmul-precision", choices=list(nj.precision.MATMUL_PRECISIONS), default="float32",
                   help="matmul input precision; parameters stay float32. Default float32 (exact); tensorfloat32 "
                        "doubles O-NAIL's GPU throughput (see README, Benchmarks); 'default' is the backend's choice")
    p.add_argument("--deferred-eval", action="store_true",
                   help="roll out every evaluation point's policy in one batch after training (the same keys; "
                        "the same returns up to rounding, which MuJoCo's dynamics can grow into evaluation noise; "
                        "on a GPU much faster, since MJX rollouts are latency-bound); the progress bar then shows "
                        "the loss")
    p.add_argument("--keep-eval-policies", action="store_true",
                   help="also write every evaluation point's policy (all seeds, policy.msgpack's format) to "
                        "OUTPUT_DIR/eval_policies/NNNNN.msgpack as it is reached, for nail_jax.io.load_policy, "
                        "experiments.render or a look at what a dip in the curve was")
    p.add_argument("--output-dir", default=None, help="run folder (default runs/<algorithm>-<env>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in --output-dir")
    p.add_argument("--checkpoint-format", choices=["msgpack", "orbax"], default="msgpack",
                   help="checkpoint after every evaluation as one msgpack file or as an orbax checkpoint directory")
    p.add_argument("--tensorboard", action="store_true", help="also log each evaluation to OUTPUT_DIR/tensorboard")
    p.add_argument("--wandb", action="store_true", help="also log each evaluation to Weights & Biases (if installed)")
    p.add_argument("--devices", type=positive_int, default=None,
                   help="devices to shard the seeds over (default: all local devices that divide --num-seeds)")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first, for one run over several hosts (arguments are "
                        "detected on Slurm, Open MPI and TPU; elsewhere pass the three flags below)")
    p.add_argument("--coordinator-address", default=None, help="host:port of process 0, with --distributed")
    p.add_argument("--num-processes", type=positive_int, default=None, help="number of processes, with --distributed")
    p.add_argument("--process-id", type=nonnegative_int, default=None, help="this process's index, with --distributed")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="continue the run in DIR from its last checkpoint, with the flags it was started with; "
                        "beside it, only --env-steps (online) or --iterations (offline), to change its length")


def build_parser(algorithm: str, doc: str) -> argparse.ArgumentParser:
    """The argument parser of `python -m experiments.<algorithm>`: the shared flags plus the iteration and
    step counts, defaulting to the paper's hyperparameters for `algorithm`.
    """
    p = argparse.ArgumentParser(prog=f"python -m experiments.{algorithm}", description=doc,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_shared_arguments(p)
    d = PAPER[algorithm]
    p.add_argument("--iterations", type=positive_int, default=d["iterations"],
                   help="outer iterations" + (" (validation blocks of --actor-steps BC steps)" if algorithm == "bc"
                                             else " (each: --critic-steps then --actor-steps)"))
    if algorithm != "bc":
        p.add_argument("--critic-steps", type=positive_int, default=None,
                       help="N_Q critic steps per iteration (paper default)")
    p.add_argument("--actor-steps", type=positive_int, default=None,
                   help="N_pi actor steps per iteration (paper default)" if algorithm != "bc"
                   else f"BC steps between validation checks ({_BC.eval_interval_steps})")
    p.add_argument("--eval-every", type=positive_int, default=d["eval_every"], help="iterations between evaluations")
    p.add_argument("--batch-size", type=positive_int, default=_BC.batch_size, help="minibatch size")
    if algorithm != "bc":
        p.add_argument("--actor-lr", type=float, default=None, help="policy learning rate (paper default)")
        p.add_argument("--critic-lr", type=float, default=None, help="critic learning rate (paper default)")
        algo = nj.offline.ALGORITHMS[algorithm][0]  # its config class: ONAILConfig or ValueDiceConfig
        p.add_argument("--gradient-penalty", type=float, default=algo.gradient_penalty_weight,
                       help="critic gradient-penalty weight")
        p.add_argument("--bc-max-steps", type=positive_int, default=_BC.max_steps,
                       help="max BC warm-start steps (early stopping)")
        p.add_argument("--compute-dtype", choices=list(nj.precision.COMPUTE_DTYPES), default="float32",
                       help="dtype of the policy and critic activations; parameters and losses stay float32")
    else:
        p.add_argument("--lr", type=float, default=_BC.lr, help="BC learning rate")
        p.add_argument("--weight-decay", type=float, default=_BC.weight_decay, help="AdamW weight decay")
    p.add_argument("--bc-patience", type=positive_int, default=_BC.patience,
                   help="validation checks without improvement before BC stops")
    p.add_argument("--init-states", choices=["all", "first"], default="all",
                   help="s0 of the critic: all expert states (O-NAIL) or the first state of each trajectory")
    p.add_argument("--scan-unroll", type=positive_int, default=nj.TrainConfig.scan_unroll,
                   help="gradient steps per lax.scan loop trip")
    return p


def resolve_dataset(args) -> tuple[nj.Dataset, str]:
    """The dataset that --env names (a bundled env name, or a dataset path / Minari folder) and the name of
    the environment to evaluate in; a clear error for an unknown name or a dataset without an env.
    """
    if os.path.sep in args.env or args.env.endswith((".npz", ".hdf5", ".h5")) or os.path.isdir(args.env):
        ds = nj.data.load(args.env)
        env_name = args.eval_env or ds.metadata.get("env")
        if env_name is None:
            raise NailError(f"dataset {args.env!r} records no environment (metadata 'env'). Fix: pass --eval-env=NAME.")
        return ds, env_name
    if args.env not in nj.envs.ENV_NAMES:
        raise nj.ConfigError(f"env: expected one of {list(nj.envs.ENV_NAMES)} or a dataset path, found {args.env!r}. "
                             "Fix: check the spelling, or pass --env=/path/to/dataset.npz")
    if args.eval_env not in (None, args.env):  # the bundled demos are of their own env: say so, not ignore it
        raise nj.ConfigError(nj.errors.describe(
            "--eval-env", f"no other environment than the bundled demos' own ({args.env!r})", repr(args.eval_env),
            "drop --eval-env, or pass --env=/path/to/dataset.npz to evaluate a dataset in another environment"))
    return nj.load_demos(args.env), args.env


def make_config(algorithm: str, args, ds: nj.Dataset) -> nj.TrainConfig:
    """The `TrainConfig` of an offline CLI run: the paper's defaults for `algorithm`, overridden by the
    flags that were passed (BC: --iterations validation blocks of --actor-steps steps each).
    """
    hidden = tuple(args.hidden)
    bc_kwargs = dict(hidden=hidden, batch_size=args.batch_size, patience=args.bc_patience)
    if algorithm == "bc":
        bc_kwargs.update(lr=args.lr, weight_decay=args.weight_decay,
                         eval_interval_steps=_BC.eval_interval_steps if args.actor_steps is None else args.actor_steps)
        bc_kwargs["max_steps"] = args.iterations * bc_kwargs["eval_interval_steps"]
        algo = None
    else:
        bc_kwargs["max_steps"] = args.bc_max_steps
        overrides = dict(hidden=hidden, batch_size=args.batch_size, gamma=args.gamma,
                         gradient_penalty_weight=args.gradient_penalty, compute_dtype=args.compute_dtype)
        for flag, field in (("critic_steps", "critic_steps"), ("actor_steps", "actor_steps"),
                            ("actor_lr", "actor_lr"), ("critic_lr", "critic_lr")):
            if getattr(args, flag) is not None:
                overrides[field] = getattr(args, flag)
        algo = nj.offline.common.make_config(nj.offline.ALGORITHMS[algorithm][0], overrides)
    bc_cfg = nj.offline.common.make_config(nj.BCConfig, bc_kwargs)
    episode_length = args.episode_length or ds.metadata.get("episode_length") or nj.envs.default_episode_length(
        ds.metadata.get("env", ""))  # --episode-length is positive_int, so `or` only skips None
    return nj.TrainConfig(algorithm=algorithm, algo=algo, bc=bc_cfg, iterations=args.iterations,
                          eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                          episode_length=int(episode_length), init_states=args.init_states, split_seed=args.seed,
                          matmul_precision=args.matmul_precision, scan_unroll=args.scan_unroll,
                          deferred_eval=args.deferred_eval)


def prepare_output_dir(path: str, overwrite: bool) -> None:
    """Create the output folder, refusing (with the fix) to overwrite a finished or started run unless
    `overwrite`.
    """
    if os.path.exists(os.path.join(path, "summary.json")) or os.path.exists(os.path.join(path, "config.json")):
        if not overwrite:
            raise NailError(f"output dir {path!r} already holds a run (config.json/summary.json). "
                            "Fix: pass --overwrite to replace it, or choose another --output-dir.")
    os.makedirs(path, exist_ok=True)


def device_kind() -> str:
    """'CPU', or the kind of the first device, e.g. 'NVIDIA H100 80GB HBM3': the benchmarks' `device` field,
    by which roofline.py matches a throughput record to its own run."""
    d = jax.devices()[0]
    return "CPU" if d.platform == "cpu" else getattr(d, "device_kind", "")


def device_name() -> str:
    """'CPU', or the platform and kind of the first device, e.g. 'GPU NVIDIA H100 80GB HBM3': the CLIs'
    `device` field (summary.json)."""
    d = jax.devices()[0]
    return "CPU" if d.platform == "cpu" else f"{d.platform.upper()} {device_kind()}".strip()


@functools.cache  # the host does not change within a process; a grouped run writes several summaries
def cpu_name() -> str:
    """The host CPU's model and the cores this process may use, e.g. 'AMD EPYC, 2 cores'. CPU timings vary with
    it, and so may the last digits of XLA's CPU results (its code depends on the host's vector units), so run
    records keep it beside `device_name()`."""
    model = ""
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "")
    except OSError:  # not Linux
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{model or platform.processor() or platform.machine()}, {cores} cores"


class Experiment(NamedTuple):
    """What a CLI's setup hands the shared driver. `program` has init(key, data), chunk(carry, data),
    num_chunks, data, normalizer, algorithm.policy and policy_params(carry), as both nail_jax.make_program
    (offline) and nail_jax.online.make_program do."""

    program: Any
    dataset: nj.Dataset
    env_name: str
    train_config: dict  # recorded in config.json
    metrics_cls: type  # the program's metrics NamedTuple
    x_field: str  # the metric on the learning curve's x axis
    summary: Callable[..., dict]  # (metrics [seeds, evals], wall_s, carry) -> extra summary.json entries
    finish: Callable[..., dict] | None = None  # (carry, out) -> more summary entries, after training (transfer)


def run(algorithm: str, doc: str, argv=None, parser=None, setup=None) -> int:
    """Parse, set up (default: the offline `setup_offline`), then `drive`. Returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = parser or build_parser(algorithm, doc)
    setup = setup or setup_offline
    args = parser.parse_args(argv)
    try:
        if args.resume:
            argv = resume_argv(args.resume, algorithm, parser, argv)
            args = parser.parse_args(argv)
            args.resume = True
        elif args.env is None:
            parser.error("--env is required (or --resume DIR)")
        return drive(algorithm, args, argv, setup)
    except NailError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


class _StopFlag:
    """SIGINT / SIGTERM set a flag; the run stops after the chunk in flight, checkpoints, and exits."""

    def __init__(self):
        self.signum = None

    def __call__(self, signum, frame):
        self.signum = signum

    def install(self):
        """Route SIGINT and SIGTERM here, keeping the previous handlers; returns self."""
        import signal

        self.previous = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def restore(self):
        """Put the previous SIGINT and SIGTERM handlers back."""
        import signal

        for s, h in self.previous.items():
            signal.signal(s, h)


def load_dataset(args, several: bool = False):
    """(selected demos, env name, env), validated against the environment. With `several` and more than one
    --num-demos, the demos are a list with one dataset per number (`member_names` names them)."""
    ds_all, env_name = resolve_dataset(args)
    env = nj.envs.make_env(env_name, args.backend)
    if args.backend == "mujoco" and env_name in nj.envs.BRAX_ENVS and jax.default_backend() != "cpu":
        print(f"warning: --backend=mujoco steps the physics on the host, so on this {jax.default_backend()} "
              "every step copies the states off the device and back; --backend=mjx keeps them there", file=sys.stderr)
    nj.data.validate(ds_all, env.observation_size, env.action_size, name=os.path.basename(args.env))
    if args.num_seeds < 1:
        raise nj.ConfigError(f"num_seeds: expected a positive integer, found {args.num_seeds}. Fix: pass --num-seeds >= 1")
    counts = args.num_demos or [None]
    if len(counts) > 1 and not several:
        raise nj.ConfigError(f"num_demos: expected one number for this run, found {counts}. Fix: pass one "
                             "--num-demos (several are taken by the offline CLIs only)")
    if len(set(counts)) < len(counts):
        raise nj.ConfigError(f"num_demos: expected distinct numbers, found {counts}. Fix: pass each number once")
    chosen = [ds_all if k is None else nj.data.select_trajectories(ds_all, k, args.seed) for k in counts]
    return (chosen if len(chosen) > 1 else chosen[0]), env_name, env


def member_names(datasets) -> list[str]:
    """The run folders' names of a several-dataset run's members, OUTPUT_DIR/<k>demos/, in order."""
    return [f"{d.num_trajectories}demos" for d in datasets]


def diverged_seeds(metrics, step: str, what: str = "seeds") -> dict:
    """{seed: the step at which it diverged} of a finished run's metrics ([seeds, points] `diverged_at`, -1
    while healthy), for summary.json; warns on stderr when it is not empty. `step` names the unit."""
    out = {str(i): int(d) for i, d in enumerate(np.asarray(metrics.diverged_at)[:, -1]) if d >= 0}
    if out:
        print(f"warning: {what} diverged and were frozen at their last finite state (seed: {step}): {out}. "
              f"Fix: lower the learning rates, or add a gradient penalty", file=sys.stderr)
    return out


def divergence_warning(before, after, evaluation: int) -> str | None:
    """The warning for the seeds that diverged between two evaluation points' metrics (`diverged_at`, [seeds],
    -1 while healthy), or None if none did."""
    now = np.asarray(after.diverged_at) >= 0
    newly = np.flatnonzero(now & (np.asarray(before.diverged_at) < 0))
    if not newly.size:
        return None
    rest = ("every seed has now diverged, so the rest of the run changes nothing: stop it and lower the learning "
            "rates" if now.all() else "the others go on")
    return (f"warning: seed(s) {newly.tolist()} diverged (non-finite loss or parameters) before evaluation "
            f"{evaluation} and were frozen at their last finite state; {rest}")


def setup_offline(algorithm: str, args) -> Experiment:
    """The `Experiment` of an offline CLI run: dataset, evaluation env, config, the chunked program and
    its summary fields (BC return, gradient steps, seed-updates/s, diverged seeds).
    """
    ds, env_name, env = load_dataset(args, several=True)
    config = make_config(algorithm, args, ds[0] if isinstance(ds, list) else ds)
    program = nj.make_program(config, ds, env)

    def summary(metrics, wall_s, carry):
        bc_returns = metrics.stochastic_return[:, 0] if algorithm != "bc" else None
        out = {"bc_return_mean": None if bc_returns is None else mean_ci95(bc_returns)[0],
               "gradient_steps": int(metrics.gradient_steps[:, -1].max()),
               "seed_updates_per_s": float(metrics.gradient_steps[:, -1].sum() / wall_s),
               "diverged_seeds": diverged_seeds(metrics, "gradient step")}
        return out

    return Experiment(program, ds, env_name, dataclasses.asdict(config), nj.offline.train.EvalMetrics,
                      "gradient_steps", summary)


class CompiledProgram(NamedTuple):
    """The compiled vmapped `init` and `chunk` of a program, the carry's sharded shape, and where the
    compile time went (seconds): tracing and lowering both, then XLA's compiles."""

    init: Any
    chunk: Any
    carry_shape: Any
    lower_s: float
    total_s: float
    concurrent: bool


def data_axis(program) -> int | None:
    """The vmapped axis of the data that `seed_inputs` hands the seeds: None (shared by every seed), or 0 for a
    program of several datasets (`members`), whose data is repeated per seed."""
    return 0 if getattr(program, "members", 0) else None


def seed_inputs(args, program):
    """(mesh, keys, data) of a CLI run: the devices its --num-seeds seeds are split over (--devices), one PRNG
    key per seed from --seed, sharded along that mesh, and the program's data replicated on it.

    A program of G datasets (`members`) runs G x --num-seeds rows: member g's seeds are rows
    g * num_seeds ... (g + 1) * num_seeds - 1, with the same keys as a run of that dataset alone, and its
    data repeated on each of those rows."""
    from nail_jax import sharding as sh

    G = max(1, getattr(program, "members", 0))
    mesh = sh.seed_mesh(sh.choose_devices(G * args.num_seeds, args.devices))
    keys = jax.random.split(jax.random.key(args.seed), args.num_seeds)
    if data_axis(program) is None:
        return mesh, sh.shard_seeds(keys, mesh), sh.replicate(program.data, mesh)
    rows = jax.tree.map(lambda x: np.repeat(np.asarray(x), args.num_seeds, axis=0), program.data)
    return mesh, sh.shard_seeds(jax.numpy.concatenate([keys] * G), mesh), sh.shard_seeds(rows, mesh)


def carry_shape_of(program, keys, data):
    """The ShapeDtypeStructs of `jax.vmap(program.init)(keys, data)`'s carry (seeds first), from tracing
    alone: the template a checkpoint is read into."""
    return jax.eval_shape(jax.vmap(program.init, in_axes=(0, data_axis(program))), keys, data)[0]


def compile_program(program, keys, data, mesh, concurrent: bool = False) -> CompiledProgram:
    """Compile `jax.vmap(program.init)` and `jax.vmap(program.chunk)` (state donated) ahead of time, with
    every output split over `mesh` along its leading seed axis (the data vmapped along `data_axis`).

    XLA releases the GIL while it compiles, so `concurrent=True` runs the two compiles in two threads at
    once: wall time is then tracing plus the longer compile instead of their sum. It gained nothing where
    measured (`benchmarks/compile_time.py`; H100: 80.6 s against 76.1 s sequential, most of it XLA's
    autotuning, which runs kernels on the one GPU; 2-core CPU: 22.7 s against 24.1 s), so the default
    is sequential.
    """
    from concurrent.futures import ThreadPoolExecutor

    from nail_jax import sharding as sh

    # Every output (carry and metrics) has the seed axis first, so it stays split over the devices.
    seed_sharding = sh.seed_sharding(mesh)
    axes = (0, data_axis(program))
    init_fn = jax.jit(jax.vmap(program.init, in_axes=axes), out_shardings=seed_sharding)
    chunk_fn = jax.jit(jax.vmap(program.chunk, in_axes=axes), donate_argnums=0, out_shardings=seed_sharding)
    t0 = time.perf_counter()
    carry_shape = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=seed_sharding),
                               jax.eval_shape(init_fn, keys, data)[0])  # init_fn's trace, reused by lower
    lowered = [init_fn.lower(keys, data), chunk_fn.lower(carry_shape, data)]
    lower_s = time.perf_counter() - t0
    if concurrent:
        with ThreadPoolExecutor(len(lowered)) as pool:
            init_c, chunk_c = pool.map(lambda lo: lo.compile(), lowered)
    else:
        init_c, chunk_c = (lo.compile() for lo in lowered)
    return CompiledProgram(init_c, chunk_c, carry_shape, lower_s, time.perf_counter() - t0, concurrent)


def drive(algorithm: str, args, argv, setup) -> int:
    """The shared run loop: compile ahead of time, run chunk by chunk with a progress bar (plain lines off a
    terminal), checkpoint after every evaluation, stop cleanly on SIGINT/SIGTERM, resume, and write the outputs."""
    from experiments.progress import progress
    from nail_jax import checkpoint
    from nail_jax import sharding as sh

    if args.distributed:
        jax.distributed.initialize(args.coordinator_address, args.num_processes, args.process_id)
    is_main = jax.process_index() == 0
    exp = setup(algorithm, args)
    program, ds, env_name = exp.program, exp.dataset, exp.env_name
    out = args.output_dir or os.path.join("runs", f"{algorithm}-{env_name}")
    orbax_ckpt = args.checkpoint_format == "orbax"
    ckpt_path = os.path.join(out, "checkpoint.orbax" if orbax_ckpt else "checkpoint.msgpack")
    if not args.resume:
        prepare_output_dir(out, args.overwrite)

    mesh, keys, data = seed_inputs(args, program)
    n_dev = mesh.devices.size
    device = device_name() + (f" x{n_dev}" if n_dev > 1 else "")
    command = "python -m experiments." + algorithm + " " + " ".join(shlex.quote(a) for a in argv)
    members = ds if isinstance(ds, list) else [ds]
    run_config = {
        "algorithm": algorithm, "env": env_name, "dataset": args.env, "num_seeds": args.num_seeds,
        "num_demos": [d.num_trajectories for d in members] if len(members) > 1 else ds.num_trajectories,
        "seed": args.seed, "backend": args.backend, "device": device, "num_devices": n_dev,
        "command": command, "argv": argv, "train_config": exp.train_config, "versions": library_versions()}
    if not args.resume and is_main:
        nio.atomic_write_json(os.path.join(out, "config.json"), run_config)
    print(f"{algorithm} on {env_name}: " + ", ".join(f"{d.num_trajectories} demos ({len(d)} transitions)"
                                                     for d in members) +
          f"; {args.num_seeds} seeds{' each' if len(members) > 1 else ''}, device {device}" +
          (f" (seeds sharded over {n_dev} devices)" if n_dev > 1 else ""))
    recorded = read_run_config(out) if args.resume else {}
    recorded_versions = recorded.get("versions")
    extended = bool(args.resume) and check_same_config(out, recorded.get("train_config", {}), exp.train_config)
    if version_changes(recorded_versions) and not orbax_ckpt:
        # Where a library changed since the run started, find out whether its checkpoint still fits from the
        # traced shapes alone, before minutes of compiling that an unfitting checkpoint would waste.
        load_resume_checkpoint(checkpoint.load, ckpt_path, carry_shape_of(program, keys, data), recorded_versions,
                               warn=False)

    deferred = bool(getattr(program.config, "deferred_eval", False))
    snap_dir = os.path.join(out, "eval_snapshots")
    finished = os.path.exists(os.path.join(out, "summary.json"))
    if args.resume and deferred and finished and not os.path.isdir(snap_dir):
        raise NailError(f"--resume: expected the evaluation snapshots of a --deferred-eval run in {snap_dir!r}, "
                        "found none: the run finished and removed them, and its evaluations cannot go on without "
                        "them. Fix: start a new run of the length you want (--overwrite, or another --output-dir).")
    compiled = compile_program(program, keys, data, mesh)
    init_c, chunk_c, carry_shape, compile_s = compiled.init, compiled.chunk, compiled.carry_shape, compiled.total_s
    print(f"compiled in {compile_s:.1f} s (tracing {compiled.lower_s:.1f} s, then init and chunk "
          f"{'at once' if compiled.concurrent else 'one after the other'})")

    snap_params = jax.jit(jax.vmap(program.policy_params))
    keep_policies = getattr(args, "keep_eval_policies", False)

    def keep_point(i):  # after point i's snapshot, if deferred, has been taken: its parameters are fetched once
        if keep_policies:  # gathered by every process (to_host is collective), written by the main one
            params = snapshots[-1][0] if deferred else sh.to_host(snap_params(carry))
            save_eval_policy(out, i, exp, members, params, is_main)

    if deferred:  # the policy and evaluation key of every evaluation point, [seeds, ...] each, on the host
        chunk_key = jax.jit(jax.vmap(lambda c: jax.random.key_data(program.chunk_eval_key(c))))
        # One file per evaluation point, written once: keeping them in the checkpoint would rewrite all of
        # them after every evaluation (quadratic: 14 GB of writes for a paper-sized O-NAIL run).
        snap_path = lambda i: os.path.join(snap_dir, f"{i:05d}.msgpack")
        snap_template = (jax.eval_shape(snap_params, carry_shape),
                         jax.ShapeDtypeStruct((keys.shape[0], 2), np.uint32))

        def write_snapshot(i, snap):
            if is_main:
                os.makedirs(snap_dir, exist_ok=True)
                checkpoint.save(snap_path(i), snap)
    t0 = time.perf_counter()
    if args.resume:
        carry, extra = load_resume_checkpoint(checkpoint.load_orbax if orbax_ckpt else checkpoint.load, ckpt_path,
                                              carry_shape, recorded_versions)
        carry = sh.shard_seeds(carry, mesh)
        history = [restore_metrics(exp.metrics_cls, h) for h in extra["history"]]
        done, prior_wall = int(extra["chunks_done"]), float(extra["wall_time_s"])
        if extended:  # the new length is recorded once it is known to hold what was trained
            check_length(done, program.num_chunks, program.config.eval_every,
                         getattr(program.config, "env_steps_per_iteration", None))
            changes = recorded.get("length_changes", []) + [{
                "at_evaluation": done, "iterations_before": recorded["train_config"]["iterations"],
                "iterations_after": program.config.iterations, "command_before": recorded.get("command")}]
            if is_main:  # a plain --resume from here on goes on with the new length
                nio.atomic_write_json(os.path.join(out, "config.json"), dict(
                    recorded, command=command, argv=argv, train_config=exp.train_config, length_changes=changes))
        snapshots = [checkpoint.load(snap_path(i), snap_template)[0]
                     for i in range(done + 1)] if deferred else []
        print(f"resuming from evaluation {done}/{program.num_chunks} in {out}" +
              (f" (its length changed from {recorded['train_config']['iterations'] // program.config.eval_every}"
               " evaluations)" if extended else ""))
    else:
        carry, m0 = init_c(keys, data)
        history, done, prior_wall = [sh.to_host(m0)], 0, 0.0
        snapshots = [(sh.to_host(snap_params(carry)), np.asarray(jax.vmap(
            lambda k: jax.random.key_data(program.init_eval_key(k)))(keys)))] if deferred else []
        if deferred:
            if is_main:  # an overwritten run's snapshots and saved returns are not this run's
                shutil.rmtree(snap_dir, ignore_errors=True)
            write_snapshot(0, snapshots[0])
        keep_point(0)

    def save_checkpoint(n_done):
        host_carry = sh.to_host(carry)
        if not is_main:
            return
        extra = {"chunks_done": n_done, "wall_time_s": prior_wall + time.perf_counter() - t0,
                 "history": [{k: np.asarray(v) for k, v in h._asdict().items()} for h in history]}
        if orbax_ckpt:
            checkpoint.save_orbax(ckpt_path, host_carry, extra, step=n_done)
        else:
            checkpoint.save(ckpt_path, host_carry, extra)

    from nail_jax.loggers import Loggers

    references = members[0].metadata.get("expert_return_mean"), members[0].metadata.get("random_return")
    loggers = Loggers(out, args.tensorboard and is_main, args.wandb and is_main, exp.train_config,
                      f"{algorithm}-{env_name}")
    stop = _StopFlag().install()
    try:
        with progress(program.num_chunks, done, algorithm) as bar:
            for i in range(done, program.num_chunks):
                k_eval = np.asarray(chunk_key(carry)) if deferred else None
                carry, m = chunk_c(carry, data)
                m = sh.to_host(m)  # the only host transfer: one small record per evaluation
                history.append(m)
                warning = divergence_warning(history[-2], m, i + 1)
                if is_main and warning:  # said at once: a long GPU run need not be read to its end to see it
                    bar.write(warning, file=sys.stderr)
                if deferred:
                    snapshots.append((sh.to_host(snap_params(carry)), k_eval))
                    write_snapshot(i + 1, snapshots[-1])  # before the checkpoint that counts it
                keep_point(i + 1)
                save_checkpoint(i + 1)
                if is_main:  # the curve so far, readable while it runs and after a kill, without the checkpoint
                    nio.atomic_write_text(os.path.join(out, "metrics.csv"), metrics_csv(
                        algorithm, env_name, stack_points(history), *references))
                step = int(np.max(getattr(m, exp.x_field)))
                loggers.log(m, step, {} if deferred else {"normalized_score/mean": float(np.nanmean(
                    normalized_score(m.stochastic_return, *references)))})
                if deferred:  # no return yet: show a loss
                    bar.set_postfix(**progress_loss(m))
                else:
                    bar.set_postfix(ret=f"{np.nanmean(m.stochastic_return):.1f}")
                bar.update()
                if stop.signum is not None:
                    print(f"\ninterrupted (signal {stop.signum}) after evaluation {i + 1}/{program.num_chunks}; "
                          f"checkpoint saved. Resume with: python -m experiments.{algorithm} --resume {out}",
                          file=sys.stderr)
                    return 130
        eval_compile_s = earlier_eval_s = 0.0
        if deferred:  # resumable by one process only: every process must roll out the same points
            alone = jax.process_count() == 1
            history, eval_compile_s, earlier_eval_s = evaluate_snapshots(
                program, snapshots, history, mesh, data, snap_dir if alone else None, stop if alone else None)
    except EvaluationInterrupted as e:
        print(f"\ninterrupted (signal {e.signum}) during the deferred evaluation, after {e.done} of its {e.total} "
              f"points; their returns are saved. Resume with: python -m experiments.{algorithm} --resume {out}",
              file=sys.stderr)
        return 130
    finally:
        stop.restore()
        loggers.close()
    jax.block_until_ready(carry)
    # run time, with an interrupted evaluation's rollouts; compiles are reported apart
    wall_s = prior_wall + earlier_eval_s + time.perf_counter() - t0 - eval_compile_s
    compile_s += eval_compile_s

    metrics = stack_points(history)
    carry = sh.to_host(carry)
    if is_main and len(members) == 1:
        write_outputs(out, algorithm, env_name, ds, exp, carry, metrics, wall_s, compile_s, device,
                      program.normalizer)
    elif is_main:
        write_member_outputs(out, algorithm, env_name, members, exp, carry, metrics, wall_s, compile_s, device,
                             run_config)
    if is_main:
        if deferred:  # their returns are in metrics.csv and the final policy in policy.msgpack
            shutil.rmtree(snap_dir, ignore_errors=True)
    return 0


def stack_points(records: list):
    """Per-evaluation-point pytrees (each leaf [seeds, ...]) as one pytree whose leaves are [seeds, points,
    ...]: the metric history, or the policies and keys of deferred evaluation points."""
    return jax.tree.map(lambda *xs: np.stack(xs, axis=1), *records)


def progress_loss(m) -> dict:
    """The first finite loss among the metrics' fields, for the progress bar while returns are deferred:
    the actor loss (O-NAIL, ValueDice), BC's validation NLL, or the discriminator objective (online)."""
    for field in ("actor_loss", "bc_val_nll", "disc_loss_after"):
        v = np.asarray(getattr(m, field, np.nan))
        if not np.all(np.isnan(v)):
            return {field: f"{float(np.nanmean(v)):.3g}"}
    return {}


# On a CPU, at most this many environments per deferred rollout: one rollout of every point at once (2,100
# hopper environments for 21 points x 10 seeds x 10 episodes) ran for half an hour on 2 cores and then hung
# in XLA's CPU runtime; batches of points bound the program and show progress. A GPU takes them all at once.
CPU_DEFERRED_EVAL_ENVS = 400


def evaluate_snapshots(program, snapshots, history, mesh, data, saved_dir=None, stop=None):
    """Fill the returns of every evaluation point (NaN under `deferred_eval`) from batched rollouts of their
    policies: [seeds, points] environments at once (on a CPU, groups of points of at most
    CPU_DEFERRED_EVAL_ENVS environments, all run by one compiled program). `data` is the seeds' data as
    `seed_inputs` gives it.

    With `saved_dir` (a run of one process), each group's returns are written there as it finishes and the
    points whose returns are already there are not rolled out again, so a run killed during a long CPU
    evaluation resumes it; with `stop` (a `_StopFlag`), a signal between two groups raises
    `EvaluationInterrupted`."""
    from nail_jax import sharding as sh
    from nail_jax.deferred import evaluate_points

    E, S = len(snapshots), np.asarray(snapshots[0][1]).shape[0]
    returns, earlier_s = load_saved_returns(saved_dir, S) if saved_dir is not None else ({}, 0.0)
    todo = [e for e in range(E) if e not in returns]
    filled = lambda: [h._replace(stochastic_return=returns[e][0], deterministic_return=returns[e][1])
                      for e, h in enumerate(history)]
    if returns:
        print(f"resuming the deferred evaluation: {len(todo)} of {E} evaluation points left")
    if not todo:
        return filled(), 0.0, earlier_s
    per_point = S * program.config.eval_episodes
    group = len(todo) if jax.devices()[0].platform != "cpu" else max(
        1, min(len(todo), CPU_DEFERRED_EVAL_ENVS // per_point))
    n_groups = -(-len(todo) // group)
    # the last group is padded with repeats of its last point
    padded = [snapshots[e] for e in todo] + [snapshots[todo[-1]]] * (n_groups * group - len(todo))

    def group_args(g):
        part = padded[g * group:(g + 1) * group]
        return (sh.shard_seeds(stack_points([p for p, _ in part]), mesh),
                sh.shard_seeds(jax.random.wrap_key_data(stack_points([k for _, k in part])), mesh))

    t = time.perf_counter()
    rollout = jax.vmap(lambda p, k, d: evaluate_points(program, p, k, d), in_axes=(0, 0, data_axis(program)))
    compiled = jax.jit(rollout).lower(*group_args(0), data).compile()
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    for g in range(n_groups):
        t_g = time.perf_counter()
        r_s, r_d = (np.asarray(x)[:, :len(todo) - g * group] for x in compiled(*group_args(g), data))
        points = todo[g * group:(g + 1) * group]
        returns.update({e: (r_s[:, j], r_d[:, j]) for j, e in enumerate(points)})
        if saved_dir is not None and n_groups > 1:
            nio.atomic_write(os.path.join(saved_dir, f"returns-{points[0]:05d}-{points[-1]:05d}.npz"),
                             lambda f: np.savez(f, points=np.asarray(points), stochastic=r_s, deterministic=r_d,
                                                seconds=time.perf_counter() - t_g))
        if n_groups > 1:
            print(f"  evaluation points {points[0] + 1}-{points[-1] + 1} of {E} done "
                  f"({time.perf_counter() - t:.0f} s)", flush=True)
        if stop is not None and stop.signum is not None and g + 1 < n_groups:
            raise EvaluationInterrupted(stop.signum, len(returns), E)
    where = "one rollout" if n_groups == 1 else f"{n_groups} rollouts of {group} points"
    print(f"evaluated {len(todo)} evaluation points x {S} seeds in {where}: "
          f"{time.perf_counter() - t:.1f} s + compile {compile_s:.1f} s")
    return filled(), compile_s, earlier_s


class EvaluationInterrupted(Exception):
    """A signal stopped a deferred evaluation between two of its rollouts; the returns of `done` of its `total`
    points are saved (`load_saved_returns`), and a resume rolls out only the rest."""

    def __init__(self, signum: int, done: int, total: int):
        super().__init__(f"signal {signum} after {done} of {total} evaluation points")
        self.signum, self.done, self.total = signum, done, total


def load_saved_returns(saved_dir: str, num_seeds: int) -> tuple[dict, float]:
    """({point: (stochastic [seeds], deterministic [seeds])}, seconds their rollouts took) from the
    `returns-*.npz` files an interrupted deferred evaluation left in `saved_dir`; a file that cannot be read
    or does not fit the run is skipped (its points are rolled out again)."""
    import glob

    returns, seconds = {}, 0.0
    for path in sorted(glob.glob(os.path.join(saved_dir, "returns-*.npz"))):
        try:
            with np.load(path) as z:
                points, r_s, r_d, t = z["points"], z["stochastic"], z["deterministic"], float(z["seconds"])
            if r_s.shape != r_d.shape or r_s.shape != (num_seeds, len(points)):
                raise ValueError(f"returns of shape {r_s.shape} for {len(points)} points and {num_seeds} seeds")
        except Exception as e:  # written atomically, so only a foreign or stale file lands here
            print(f"warning: ignoring {path} ({e}); its evaluation points are rolled out again", file=sys.stderr)
            continue
        returns.update({int(e): (r_s[:, j], r_d[:, j]) for j, e in enumerate(points)})
        seconds += t
    return returns, seconds


CSV_NAMES = {"stochastic_return": "return_stochastic", "deterministic_return": "return_deterministic"}


def final_scores(final, expert, random_) -> dict:
    """summary.json's score fields from the final stochastic returns [seeds]: each seed's, their mean and 95%
    t-interval, and the same for the normalised score (ret - random) / (expert - random)."""
    mean, ci = mean_ci95(final)
    norm_mean, norm_ci = mean_ci95(normalized_score(final, expert, random_))
    return {"per_seed_final_return": np.asarray(final).tolist(), "final_return_mean": mean, "final_return_ci95": ci,
            "normalized_score": norm_mean, "normalized_score_ci95": norm_ci}


def metrics_csv(algorithm: str, env_name: str, metrics, expert, random_) -> str:
    """One row per seed and evaluation: every metric field, with the normalised score after the returns.

    `seed` is the row's index i in the run's seed axis (key i of `jax.random.split(jax.random.key(--seed),
    --num-seeds)`), not --seed itself; `eval_index` 0 is the first point: after the
    BC warm start where the method has one, before any other training."""
    fields = list(metrics._fields)
    cols = [CSV_NAMES.get(f, f) for f in fields]
    at = cols.index("return_deterministic") + 1
    cols.insert(at, "normalized_score")
    rows = io.StringIO()
    w = csv.writer(rows)
    w.writerow(["algorithm", "env", "seed", "eval_index"] + cols)
    S, E = metrics.stochastic_return.shape
    for s in range(S):
        for e in range(E):
            vals = []
            for f in fields:
                v = np.asarray(getattr(metrics, f))[s, e]
                vals.append(int(v) if np.issubdtype(v.dtype, np.integer) else f"{float(v):.6g}")
            vals.insert(at, f"{float(normalized_score(metrics.stochastic_return[s, e], expert, random_)):.6g}")
            w.writerow([algorithm, env_name, s, e] + vals)
    return rows.getvalue()


def write_member_outputs(out, algorithm, env_name, members, exp: Experiment, carry, metrics, wall_s, compile_s,
                         device, run_config: dict) -> None:
    """The outputs of a run of several datasets: each member's complete run folder OUTPUT_DIR/<k>demos/
    (its config.json, then `write_outputs` on its rows of the carry and metrics), and OUTPUT_DIR/summary.json
    with every member's score. Wall and compile time are those of the one call that trained them all."""
    names = member_names(members)
    S = metrics.stochastic_return.shape[0] // len(members)
    scores = {}
    for g, (name, ds) in enumerate(zip(names, members)):
        rows = lambda tree: member_rows(tree, g, len(members))
        path = os.path.join(out, name)
        os.makedirs(path, exist_ok=True)
        nio.atomic_write_json(os.path.join(path, "config.json"), {
            **run_config, "num_demos": ds.num_trajectories, "member_of": out, "members": names})
        summary = write_outputs(path, algorithm, env_name, ds, exp, rows(carry), rows(metrics), wall_s, compile_s,
                                device, exp.program.normalizer[g], {"member_of": out, "members": names})
        scores[name] = {k: summary[k] for k in ("num_demos", "normalized_score", "normalized_score_ci95",
                                                "final_return_mean", "final_return_ci95")}
    nio.atomic_write_json(os.path.join(out, "summary.json"), {
        "algorithm": algorithm, "env": env_name, "members": scores, "num_seeds": S, "wall_time_s": wall_s,
        "compile_time_s": compile_s, "device": device, "cpu": cpu_name(),
        "seed_updates_per_s": float(np.asarray(metrics.gradient_steps)[:, -1].sum() / wall_s)})


def member_rows(tree, g: int, num_members: int):
    """Member g's rows of a pytree whose leading axis holds `num_members` groups of seeds, member by member
    (the layout `seed_inputs` gives a run of several datasets)."""
    S = jax.tree.leaves(tree)[0].shape[0] // num_members
    return jax.tree.map(lambda x: x[g * S:(g + 1) * S], tree)


def save_run_policy(path: str, exp: Experiment, params, normalizer) -> None:
    """policy.msgpack's format: a run's policy parameters (leaves [seeds, ...]) with the normaliser that
    standardises their states, readable by `nail_jax.io.load_policy`."""
    policy = exp.program.algorithm.policy
    # An online run with absorbing states trained its policy on (obs, indicator); the reader appends the 0.
    absorbing = {"absorbing": True} if getattr(exp.program.config, "absorbing", False) else {}
    nio.save_policy(path, params, normalizer, policy.act_dim, policy.hidden,
                    {"num_seeds": int(jax.tree.leaves(params)[0].shape[0]), "env": exp.env_name,
                     "log_std_max": float(policy.log_std_max), **absorbing})


def save_eval_policy(out: str, i: int, exp: Experiment, members: list, params, is_main: bool = True) -> None:
    """Evaluation point i's policy of every seed (`params` on the host, leaves [seeds, ...]) as
    OUT/eval_policies/{i:05d}.msgpack, written by the main process only; a run of several datasets writes
    each member's in its own folder."""
    if not is_main:
        return
    n = len(members)
    norms = exp.program.normalizer if n > 1 else [exp.program.normalizer]
    dirs = [os.path.join(out, name) for name in member_names(members)] if n > 1 else [out]
    for g, (d, norm) in enumerate(zip(dirs, norms)):
        os.makedirs(os.path.join(d, "eval_policies"), exist_ok=True)
        save_run_policy(os.path.join(d, "eval_policies", f"{i:05d}.msgpack"), exp, member_rows(params, g, n), norm)


def write_outputs(out, algorithm, env_name, ds, exp: Experiment, carry, metrics, wall_s, compile_s, device,
                  normalizer, extra: dict | None = None) -> dict:
    """Write a finished run's outputs, each atomically: metrics.csv, curve.png, summary.json (returns,
    normalised score with 95% CI, wall and compile time, device, and `extra`) and policy.msgpack, whose
    states are standardised by `normalizer`. Returns the summary.
    """
    expert = ds.metadata.get("expert_return_mean")
    random_ = ds.metadata.get("random_return")
    nio.atomic_write_text(os.path.join(out, "metrics.csv"), metrics_csv(algorithm, env_name, metrics, expert, random_))

    final = metrics.stochastic_return[:, -1]
    S = final.shape[0]
    band = metrics.stochastic_return[:, 0] if exp.x_field == "gradient_steps" and algorithm != "bc" else None
    steps = np.asarray(getattr(metrics, exp.x_field)).mean(0)
    png = nj.plotting.learning_curve_png(steps, metrics.stochastic_return, algorithm,
                                         f"{algorithm} on {env_name} ({ds.num_trajectories} demos)", band, expert,
                                         xlabel=exp.x_field.replace("_", " "))
    nio.atomic_write_bytes(os.path.join(out, "curve.png"), png)

    program = exp.program
    save_run_policy(os.path.join(out, "policy.msgpack"), exp, program.policy_params(carry), normalizer)
    summary = {
        "algorithm": algorithm, "env": env_name, "num_seeds": int(S), "num_demos": ds.num_trajectories,
        **final_scores(final, expert, random_),
        "per_seed_final_return_deterministic": metrics.deterministic_return[:, -1].tolist(),
        "expert_return": expert, "random_return": random_,
        "wall_time_s": wall_s, "compile_time_s": compile_s, "device": device, "cpu": cpu_name(),
    }
    summary.update(exp.summary(metrics, wall_s, carry))
    if exp.finish is not None:
        summary.update(exp.finish(carry, out))
    summary.update(extra or {})
    nio.atomic_write_json(os.path.join(out, "summary.json"), summary)
    print(f"final return {summary['final_return_mean']:.2f} +- {summary['final_return_ci95']:.2f} (95% CI over {S} "
          f"seeds); normalised score "
          f"{summary['normalized_score']:.3f}; run {wall_s:.1f} s + compile {compile_s:.1f} s on {device}")
    print(f"wrote {out}/{{config.json, metrics.csv, curve.png, summary.json, policy.msgpack}}")
    return summary
