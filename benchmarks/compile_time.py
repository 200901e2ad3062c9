"""Compile time of a whole CLI program (vmapped `init` and `chunk`, as `experiments.common.drive` compiles
them), cold, in a fresh process per variant, so no in-memory or persistent cache helps (but the one that
`autotune-cache` fills on purpose).

    python benchmarks/compile_time.py                      # O-NAIL hopper, 10 seeds: README's compile target
    python benchmarks/compile_time.py --variants sequential concurrent --out compile.json
    python benchmarks/compile_time.py --algorithm bc -- --env=pointmass --num-seeds=2   # CLI flags after --

Variants: `sequential` (init, then chunk: the CLIs' default), `concurrent` (both compiles in two threads)
and, on a GPU, `concurrent` with XLA flags that trade kernel search for compile time
(`no-autotune`: --xla_gpu_autotune_level=0; `no-triton-gemm`: --xla_gpu_enable_triton_gemm=false;
`autotune-1`, sequential: --xla_gpu_autotune_level=1, the kernel search without its correctness checks;
`autotune-cache`, sequential: two processes sharing a fresh --xla_gpu_per_fusion_autotune_cache_dir, the
first filling it, the second reusing its kernel choices, and, with `--cache-other-flags`, a third process
compiling a different program, such as another environment's, from the same cache). The
step counts of the default flags are scan lengths, so they do not change what is compiled. A measurement,
never a test: it prints a table and asserts nothing about time.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

DEFAULT_FLAGS = ["--env=hopper", "--num-seeds=10", "--iterations=2", "--eval-every=1", "--critic-steps=10",
                 "--actor-steps=10", "--bc-max-steps=100", "--eval-episodes=2", "--episode-length=50"]
VARIANTS = {  # name: (concurrent, extra XLA_FLAGS)
    "sequential": (False, ""),
    "concurrent": (True, ""),
    "no-autotune": (True, "--xla_gpu_autotune_level=0"),
    "no-triton-gemm": (True, "--xla_gpu_enable_triton_gemm=false"),
    # Level 1 still times candidate kernels but skips the default level 4's buffer initialisation, its
    # re-initialisation before each candidate and the check of each against the reference kernel.
    "autotune-1": (False, "--xla_gpu_autotune_level=1"),
    # XLA's autotuning is most of a GPU compile. It keys its results per fusion and device, so a cache
    # filled by one run serves the next, and any other program with the same fusions: the kernels stay
    # the tuned ones, which turning autotuning off would give up.
    "autotune-cache": (False, "--xla_gpu_per_fusion_autotune_cache_dir={cache}"),
}
GPU_ONLY = {name for name, (_, flags) in VARIANTS.items() if "--xla_gpu" in flags}


def measure(algorithm: str, flags: list[str], concurrent: bool) -> dict:
    """In this process: build the CLI's program from `flags`, compile it once; lowering and total seconds."""
    from experiments import common

    if algorithm in ("nail", "airl", "gail"):
        from experiments import online_common as oc
        args = oc.build_parser(algorithm, "").parse_args(flags)
        exp = oc.setup(algorithm, args)
    else:
        args = common.build_parser(algorithm, "").parse_args(flags)
        exp = common.setup_offline(algorithm, args)
    mesh, keys, data = common.seed_inputs(args, exp.program)
    c = common.compile_program(exp.program, keys, data, mesh, concurrent)
    return {"lower_s": c.lower_s, "total_s": c.total_s, "device": common.device_name()}


def main(argv=None) -> int:
    """Compile the CLI program once per variant, each in a fresh process; print the table, write the rows to
    --out after each one, and return 0 if any variant was measured (1 if none was)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algorithm", default="onail", help="which CLI's program (onail, valuedice, bc, nail, airl, gail)")
    p.add_argument("--variants", nargs="+", default=None, choices=sorted(VARIANTS),
                   help="default: all (the GPU-only ones only on a GPU)")
    p.add_argument("--out", default=None, help="also write the rows as JSON here")
    p.add_argument("--cache-other-flags", default=None, metavar="FLAGS",
                   help="autotune-cache: also compile the CLI program of these flags (one string, e.g. "
                        "'--env=walker2d --num-seeds=10') from the filled cache")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)  # one measurement, in a fresh process
    p.add_argument("flags", nargs="*", help="the CLI's flags (after --); default: README's compile command")
    args = p.parse_args(argv)
    flags = args.flags or DEFAULT_FLAGS
    if args.child:
        print("RESULT " + json.dumps(measure(args.algorithm, flags, VARIANTS[args.child][0])), flush=True)
        return 0

    import jax
    on_gpu = jax.devices()[0].platform == "gpu"
    names = args.variants or [v for v in VARIANTS if on_gpu or v not in GPU_ONLY]
    rows = []
    print(f"{'variant':<22} {'tracing s':>10} {'total s':>10}   device   (total: tracing, then XLA's compiles)")

    def child(name: str, row_name: str, child_flags: list[str], xla_flags: str) -> None:
        env = dict(os.environ)
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla_flags).strip()
        env["JAX_ENABLE_COMPILATION_CACHE"] = "false"  # XLA's autotune cache is apart from JAX's
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--algorithm", args.algorithm,
                               "--child", name, "--", *child_flags], env=env, capture_output=True, text=True)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not lines:
            print(f"{row_name:<22} failed (exit {proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
            return
        r = json.loads(lines[-1][len("RESULT "):])
        rows.append({"variant": row_name, "xla_flags": xla_flags, "algorithm": args.algorithm,
                     "flags": child_flags, **r})
        print(f"{row_name:<22} {r['lower_s']:>10.1f} {r['total_s']:>10.1f}   {r['device']}", flush=True)
        if args.out:  # after every row, so that a run stopped early keeps what it measured
            from nail_jax.io import atomic_write_json
            atomic_write_json(args.out, rows)

    for name in names:
        xla_flags = VARIANTS[name][1]
        if "{cache}" not in xla_flags:
            child(name, name, flags, xla_flags)
            continue
        with tempfile.TemporaryDirectory() as cache:
            xla_flags = xla_flags.format(cache=cache)
            child(name, f"{name}-fill", flags, xla_flags)
            child(name, f"{name}-reuse", flags, xla_flags)
            if args.cache_other_flags:
                child(name, f"{name}-other", args.cache_other_flags.split(), xla_flags)
    return 0 if rows else 1


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    sys.exit(main())
