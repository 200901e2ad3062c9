"""Offline update throughput: seed-updates/s, compile time and peak device memory for ONAIL, ValueDice
and BC, at the paper's network and batch sizes with ant's dims (27 / 8), swept over vmapped seeds.

The same work is measured three ways:
  (a) fused: the library's path, one jitted call of `lax.scan` over the steps of an iteration, `vmap` over seeds;
  (b) loop:  a Python loop calling a jitted single-seed `update` once per step and seed, as a typical port
             of the reference code would run;
  (c) sequential: the fused single-seed program run once per seed, one after another.

    python benchmarks/offline_throughput.py                  # full sweep, prints a table, writes JSON
    python benchmarks/offline_throughput.py --tiny           # seconds on a CPU (used by the tests)

This is a measurement, never a test: it asserts nothing about speed.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
import nail_jax as nj
from benchmarks.problem import add_problem_flags, shrink_to_tiny
from benchmarks.timing import compile_seconds
from experiments.argtypes import nonnegative_int, positive_int
from experiments.common import cpu_name, device_kind
from nail_jax.io import atomic_write_json
from nail_jax.offline.train import DeviceData, run_iteration, sample_batch, uses_pi_tilde_tables
from nail_jax.precision import COMPUTE_DTYPES, MATMUL_PRECISIONS, with_matmul_precision


def synthetic_data(n: int, obs_dim: int, act_dim: int, seed: int = 0) -> DeviceData:
    """Random device-resident expert data of `n` transitions at the given dims (throughput does not depend
    on the values): obs / next_obs / init states [n, S], tanh-bounded actions [n, A], 64 validation pairs.
    """
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.normal(size=s).astype(np.float32))
    return DeviceData(f(n, obs_dim), jnp.tanh(f(n, act_dim)), f(n, obs_dim), jnp.zeros(n, bool), f(n, obs_dim),
                      f(64, obs_dim), jnp.tanh(f(64, act_dim)))


def algorithm(name: str, obs_dim: int, act_dim: int, hidden, batch: int, critic_steps: int, actor_steps: int,
              compute_dtype: str = "float32"):
    """The library's offline `Algorithm` `name` at the benchmark's sizes (ONAIL also gets N_Q and N_pi)."""
    kw = dict(hidden=tuple(hidden), batch_size=batch)
    if name != "bc":
        kw.update(compute_dtype=compute_dtype)
    if name == "onail":
        kw.update(critic_steps=critic_steps, actor_steps=actor_steps)
    return nj.make_algorithm(name, obs_dim, act_dim, **kw)


def peak_memory_bytes():
    """The device's process-wide peak of allocated bytes so far (never reset), or None where the backend
    keeps no statistics (the CPU).
    """
    stats = jax.devices()[0].memory_stats()
    return None if not stats else stats.get("peak_bytes_in_use")


def program_memory_bytes(compiled):
    """Device memory one compiled program needs (arguments + outputs + temporaries, less donated buffers):
    unlike the process-wide peak, it belongs to this row alone."""
    try:
        m = compiled.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                   - m.alias_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


class Variant(NamedTuple):
    """One "make it fast" row: `make_fused`'s options, each left at the library's default unless named."""

    mode: str
    precision: str
    unroll: int = 1
    dtype: str = "float32"
    tables: bool | None = None  # None: the library decides (`uses_pi_tilde_tables`)
    cast_frozen: bool = True


def make_fused(alg, d: DeviceData, seeds: int, iterations: int, precision: str = "float32", unroll: int = 1,
               tables: bool | None = None, cast_frozen: bool = True):
    """Compile the fused path (`iterations` iterations in one call, vmapped over `seeds`, the state donated),
    with the library's matmul precision, scan unroll, pi~-table and frozen-cast options (`run_iteration`'s).
    Returns (compile_s, run, program_bytes) where run() executes one call to completion and returns its
    seconds."""
    batch = alg.config.batch_size

    def run_iterations(state, key):
        def body(s, k):
            return run_iteration(alg, s, k, d, batch, unroll, tables, cast_frozen)[0], None
        return jax.lax.scan(body, state, jax.random.split(key, iterations))[0]

    fn = jax.jit(with_matmul_precision(jax.vmap(run_iterations), precision), donate_argnums=0)
    holder = {"states": jax.jit(jax.vmap(alg.init))(jax.random.split(jax.random.key(0), seeds)), "i": 0}
    compiled, compile_s = compile_seconds(fn, holder["states"], jax.random.split(jax.random.key(0), seeds))

    def run():
        holder["i"] += 1
        keys = jax.random.split(jax.random.key(holder["i"]), seeds)
        jax.block_until_ready(keys)
        t = time.perf_counter()
        holder["states"] = jax.block_until_ready(compiled(holder["states"], keys))
        return time.perf_counter() - t

    run()  # warm-up
    return compile_s, run, program_memory_bytes(compiled)


def time_loop(name, alg_kwargs, d: DeviceData, seeds: int, steps: int, precision: str = "float32"):
    """seed-updates/s of a Python loop over steps and seeds calling a jitted single-seed update."""
    init, update = nj.make_update_fn(name, d.obs.shape[1], d.action.shape[1], **alg_kwargs)
    update = jax.jit(with_matmul_precision(update, precision))
    sample = jax.jit(lambda k: sample_batch(d, k, alg_kwargs["batch_size"]))
    states = [init(jax.random.key(i)) for i in range(seeds)]
    key = jax.random.key(0)

    def loop(key, steps):
        for t in range(steps):
            for i in range(seeds):
                key, kb, ku = jax.random.split(key, 3)
                states[i], m = update(states[i], sample(kb), ku)
        jax.block_until_ready(states)
        return key

    key = loop(key, 2)  # compiles update, sampling and the eager key splits
    t0 = time.perf_counter()
    loop(key, steps)
    return steps * seeds / (time.perf_counter() - t0)


def main(argv=None):
    """Run the sweep of the module docstring, print its table and write the JSON to --out (after each row)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algorithms", nargs="+", default=["onail", "valuedice", "bc"])
    p.add_argument("--seeds", type=positive_int, nargs="+", default=[1, 8, 64, 256])
    add_problem_flags(p, critic_steps=100, actor_steps=1000, role="timed")
    p.add_argument("--fused-steps", type=positive_int, default=2200,
                   help="approximate gradient steps per timed fused call")
    p.add_argument("--loop-steps", type=positive_int, default=50, help="steps per seed timed in the Python loop")
    p.add_argument("--loop-max-seeds", type=nonnegative_int, default=64, help="largest seed count timed in the loop")
    p.add_argument("--sequential-max-seeds", type=nonnegative_int, default=8,
                   help="largest seed count run one after another")
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--precision", default="float32", choices=MATMUL_PRECISIONS,
                   help="matmul precision of the sweep (the library's default: float32)")
    p.add_argument("--compute-dtype", default="float32", choices=COMPUTE_DTYPES,
                   help="network compute dtype of the sweep's ONAIL and ValueDice (the library's default: float32)")
    p.add_argument("--variant-precisions", nargs="*", default=["tensorfloat32", "bfloat16"], choices=MATMUL_PRECISIONS,
                   help="extra fused ONAIL rows at the largest seed count, one per matmul precision")
    p.add_argument("--variant-dtypes", nargs="*", default=["bfloat16"], choices=COMPUTE_DTYPES,
                   help="extra fused ONAIL rows at the largest seed count, one per network compute dtype")
    p.add_argument("--variant-unrolls", type=positive_int, nargs="*", default=[2, 4],
                   help="extra fused ONAIL rows at the largest seed count, one per scan unroll")
    p.add_argument("--variant-no-tables", action="store_true",
                   help="an extra fused ONAIL row at the largest seed count without the per-iteration pi~ tables")
    p.add_argument("--variant-cast-per-step", action="store_true",
                   help="extra fused ONAIL rows, one per --variant-dtypes, with the frozen critic cast to the compute "
                        "dtype at every actor step instead of once per phase (the library's default)")
    p.add_argument("--out", default="benchmarks/results/offline_throughput.json")
    p.add_argument("--tiny", action="store_true", help="a seconds-long smoke run")
    args = p.parse_args(argv)
    if args.tiny:
        shrink_to_tiny(args)
        args.seeds, args.fused_steps, args.loop_steps = [1, 2], 12, 3
        args.loop_max_seeds, args.sequential_max_seeds, args.repeats = 2, 2, 1
        args.variant_precisions, args.variant_unrolls = args.variant_precisions[:1], args.variant_unrolls[:1]
        args.variant_dtypes = args.variant_dtypes[:1]

    d = synthetic_data(args.dataset_size, args.obs_dim, args.act_dim)
    results = {"device": device_kind(), "jax": jax.__version__,
               "host": platform.node(), "cpu": cpu_name(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "args": vars(args), "rows": []}

    def save():
        atomic_write_json(args.out, results)

    print(f"device: {results['device']}, jax {jax.__version__}, host CPU {results['cpu']}")
    header = (f"{'algorithm':<10} {'seeds':>6} {'mode':<24} {'seed-updates/s':>15} {'compile s':>10} "
              f"{'program MiB':>11} {'process peak MiB':>16}")
    print(header)

    def report(r):
        results["rows"].append(r)
        peak = "" if r["peak_bytes"] is None else f"{r['peak_bytes'] / 2**20:.0f}"
        comp = "" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        prog = "" if r.get("program_bytes") is None else f"{r['program_bytes'] / 2**20:.0f}"
        print(f"{r['algorithm']:<10} {r['seeds']:>6} {r['mode']:<24} {r['rate']:>15,.0f} {comp:>10} {prog:>11} "
              f"{peak:>16}", flush=True)
        save()

    for name in args.algorithms:
        alg = algorithm(name, args.obs_dim, args.act_dim, args.hidden, args.batch_size, args.critic_steps,
                        args.actor_steps, args.compute_dtype)
        iterations = max(1, args.fused_steps // alg.steps_per_iteration)
        alg_kwargs = dict(hidden=tuple(args.hidden), batch_size=args.batch_size)
        if name != "bc":
            alg_kwargs.update(compute_dtype=args.compute_dtype)
        if name == "onail":
            alg_kwargs.update(critic_steps=args.critic_steps, actor_steps=args.actor_steps)
        single_run = None
        for seeds in args.seeds:
            compile_s, run, mem = make_fused(alg, d, seeds, iterations, args.precision)
            steps = iterations * alg.steps_per_iteration
            rows = [dict(mode="fused", rate=steps * seeds / float(np.median([run() for _ in range(args.repeats)])),
                         compile_s=compile_s, program_bytes=mem)]
            if seeds == 1:
                single_run = run
            if seeds <= args.loop_max_seeds:
                rows.append(dict(mode="loop", rate=time_loop(name, alg_kwargs, d, seeds, args.loop_steps, args.precision), compile_s=None))
            if seeds <= args.sequential_max_seeds and single_run is not None:
                total = sum(single_run() for _ in range(seeds))  # the single-seed program once per seed
                rows.append(dict(mode="sequential", rate=steps * seeds / total, compile_s=None))
            for r in rows:
                r.update(algorithm=name, seeds=seeds, peak_bytes=peak_memory_bytes(), precision=args.precision,
                         unroll=1, compute_dtype=getattr(alg.config, "compute_dtype", "float32"),
                         pi_tilde_tables=uses_pi_tilde_tables(alg, d, args.batch_size))
                report(r)
        if name != "onail":
            continue
        # The "make it fast" knobs, each measured alone against the default row above.
        seeds = max(args.seeds)
        base = args.compute_dtype
        variants = ([Variant(f"fused precision={p_}", p_, dtype=base) for p_ in args.variant_precisions]
                    + [Variant(f"fused dtype={t}", "default", dtype=t) for t in args.variant_dtypes]
                    + [Variant(f"fused unroll={u}", args.precision, unroll=u, dtype=base)
                       for u in args.variant_unrolls])
        if args.variant_no_tables:
            variants.append(Variant("fused pi~ tables off", args.precision, dtype=base, tables=False))
        if args.variant_cast_per_step:
            variants += [Variant(f"fused dtype={t} cast/step", "default", dtype=t, cast_frozen=False)
                         for t in args.variant_dtypes]
        for v in variants:
            v_alg = alg if v.dtype == base else algorithm(
                name, args.obs_dim, args.act_dim, args.hidden, args.batch_size, args.critic_steps, args.actor_steps,
                v.dtype)
            compile_s, run, mem = make_fused(v_alg, d, seeds, iterations, v.precision, v.unroll, v.tables,
                                             v.cast_frozen)
            steps = iterations * alg.steps_per_iteration
            rate = steps * seeds / float(np.median([run() for _ in range(args.repeats)]))
            report(dict(mode=v.mode, rate=rate, compile_s=compile_s, program_bytes=mem, algorithm=name,
                        seeds=seeds, peak_bytes=peak_memory_bytes(), precision=v.precision, unroll=v.unroll,
                        compute_dtype=v.dtype, cast_frozen_once=v.cast_frozen,
                        pi_tilde_tables=uses_pi_tilde_tables(v_alg, d, args.batch_size, v.tables)))
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
