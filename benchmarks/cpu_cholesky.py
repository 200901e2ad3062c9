"""Cholesky on the CPU: jaxlib's LAPACK lowering against `nail_jax.envs.cpu_cholesky`'s, which MJX's physics
uses here since `make_env` installs it, for the factorisation alone and inside MJX rollouts of the Brax tasks.

    python benchmarks/cpu_cholesky.py                   # the op, then the four tasks' rollouts; table and JSON
    python benchmarks/cpu_cholesky.py --envs ant --num-envs 256
    python benchmarks/cpu_cholesky.py --tiny            # seconds (tests)

Each lowering runs in its own process (a lowering rule is global to a process), under `--timeout`: a process
that runs past it is recorded as hung, since jaxlib 0.10's LAPACK lowering can deadlock on a 2-core CPU (the
module docstring of `nail_jax/envs/cpu_cholesky.py` says why). The op: one jitted `jnp.linalg.cholesky` of
[batch, n, n] matrices, the sizes of MJX's mass matrices (hopper 6, halfcheetah and walker2d 9, ant 14). The
rollouts: `--steps` steps of `--num-envs` vmapped environments under uniformly random actions, one compiled
scan, compile time apart. A measurement, never a test: it prints a table and asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
from benchmarks.timing import compile_seconds, median_seconds
from experiments.argtypes import positive_int
from experiments.common import device_name
from nail_jax.io import atomic_write_json

LOWERINGS = ("lapack", "nail_jax")


def op_rows(sizes, batches, repeats):
    """Rows timing one jitted factorisation of [batch, n, n] symmetric positive-definite matrices."""
    rows = []
    for n in sizes:
        for batch in batches:
            a = jax.random.normal(jax.random.key(n), (batch, n, n))
            a = a @ jnp.swapaxes(a, -1, -2) + n * jnp.eye(n)
            compiled, compile_s = compile_seconds(jax.jit(jnp.linalg.cholesky), a)
            sec = median_seconds(lambda _: compiled(a), None, repeats)[1]
            rows.append(dict(kind="op", n=n, batch=batch, seconds=sec, matrices_per_s=batch / sec, compile_s=compile_s))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def rollout_rows(env_names, num_envs, steps, repeats):
    """Rows timing `steps` MJX steps of each env at each number of vmapped environments, random actions, in the
    CLIs' evaluation rollout (`nail_jax.envs.rollout_returns`)."""
    from nail_jax.envs import make_env, rollout_returns

    rows = []
    for name in env_names:
        env = make_env(name)

        def act(obs, key, size=env.action_size):
            return jax.random.uniform(key, (size,), minval=-1.0, maxval=1.0)

        for n in num_envs:
            key = jax.random.key(0)
            rollout = jax.jit(lambda k, env=env, act=act, n=n: rollout_returns(env, act, k, n, steps))
            compiled, compile_s = compile_seconds(rollout, key)
            sec = median_seconds(lambda _: compiled(key), None, repeats)[1]
            rows.append(dict(kind="rollout", env=name, num_envs=n, seconds=sec, env_steps_per_s=n * steps / sec,
                             compile_s=compile_s))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def worker(args):
    """One lowering's rows, as one JSON line on stdout."""
    if args.worker == "nail_jax":
        from nail_jax.envs import cpu_cholesky

        assert cpu_cholesky.install()
    rows = op_rows(args.sizes, args.batches, args.repeats) + rollout_rows(args.envs, args.num_envs, args.steps,
                                                                           args.repeats)
    print(json.dumps(rows))


def run_lowering(lowering, argv, timeout):
    """(rows, status) of a worker process for `lowering`; status "ok", "hung" (past `timeout`; the rows are those
    it finished) or "failed"."""
    env = dict(os.environ, NAIL_JAX_CPU_CHOLESKY="lapack" if lowering == "lapack" else "xla")
    try:
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", lowering] + argv,
                             capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired as e:  # keep the rows it finished: each went to stderr as one JSON line
        err = e.stderr.decode() if isinstance(e.stderr, bytes) else e.stderr or ""
        return [json.loads(line) for line in err.splitlines() if line.startswith('{"kind"')], "hung"
    if out.returncode != 0:
        print(out.stderr[-3000:], file=sys.stderr)
        return [], "failed"
    return json.loads(out.stdout.strip().splitlines()[-1]), "ok"


def key_of(row):
    return (row["kind"], row.get("n"), row.get("batch"), row.get("env"), row.get("num_envs"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=positive_int, nargs="+", default=[6, 9, 14], help="matrix sizes n of the op")
    p.add_argument("--batches", type=positive_int, nargs="+", default=[16, 256, 2048], help="matrices per call")
    p.add_argument("--envs", nargs="*", default=["ant", "halfcheetah", "hopper", "walker2d"])
    p.add_argument("--num-envs", type=positive_int, nargs="+", default=[16, 256])
    p.add_argument("--steps", type=positive_int, default=50, help="MJX steps per timed rollout")
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--timeout", type=positive_int, default=1800, help="seconds before a lowering counts as hung")
    p.add_argument("--out", default="benchmarks/results/cpu_cholesky.json")
    p.add_argument("--tiny", action="store_true", help="the op at one small size, no rollouts (tests)")
    p.add_argument("--worker", choices=LOWERINGS, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.tiny:
        args.sizes, args.batches, args.envs, args.repeats = [3], [4], [], 1
    if args.worker:
        return worker(args)

    passed = ["--sizes", *map(str, args.sizes), "--batches", *map(str, args.batches), "--envs", *args.envs,
              "--num-envs", *map(str, args.num_envs), "--steps", str(args.steps), "--repeats", str(args.repeats)]
    results = dict(device=device_name(), jax=jax.__version__, args=vars(args), status={}, rows=[])
    by_lowering = {}
    for lowering in LOWERINGS:
        rows, results["status"][lowering] = run_lowering(lowering, passed, args.timeout)
        by_lowering[lowering] = {key_of(r): r for r in rows}
        results["rows"] += [dict(r, lowering=lowering) for r in rows]
        atomic_write_json(args.out, results)

    print(f"device: {results['device']}, jax {results['jax']}; status: {results['status']}")
    print(f"{'what':<28} {'LAPACK':>14} {'nail_jax':>14} {'ratio':>7}   (matrices/s or env steps/s)")
    for key in dict.fromkeys(list(by_lowering["lapack"]) + list(by_lowering["nail_jax"])):
        rate = "matrices_per_s" if key[0] == "op" else "env_steps_per_s"
        vals = [by_lowering[lw].get(key, {}).get(rate) for lw in LOWERINGS]
        what = f"op n={key[1]} batch={key[2]}" if key[0] == "op" else f"{key[3]} x {key[4]} envs"
        ratio = f"{vals[1] / vals[0]:.2f}x" if None not in vals else "-"
        print(f"{what:<28} " + " ".join(f"{v:>14,.0f}" if v is not None else f"{'-':>14}" for v in vals)
              + f" {ratio:>7}")
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
