"""Where the time of the fused offline update goes: a device profile of `offline_throughput.py`'s fused
program, summarised per XLA op (matmuls, fusions of elementwise work, the optimiser, sampling).

    python benchmarks/profile_offline.py --seeds 256 --out benchmarks/results/profile   # on the GPU
    python benchmarks/profile_offline.py --seeds 256 --trace-json-only --out DIR        # small enough to copy back
    python benchmarks/profile_offline.py --summarise benchmarks/results/profile         # anywhere, no jax needed
    python benchmarks/profile_offline.py --tiny --out /tmp/profile                      # seconds on a CPU

The first form traces one timed call (after an untimed warm-up) with `jax.profiler` and writes the trace
(`*.xplane.pb` for xprof / TensorBoard, and the trace viewer's `*.trace.json.gz`) under --out together with
the call's wall time. The third reads the JSON and prints, per op category and for the costliest kernels,
the device time per gradient step: what `benchmarks/roofline.py` cannot see, since it counts only matmul
FLOPs.
A measurement, never a test.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Neither has jax: --summarise runs where jax is not installed; the library is imported by `trace` alone.
from benchmarks.problem import add_problem_flags, shrink_to_tiny  # noqa: E402
from experiments.argtypes import positive_int  # noqa: E402
COMPUTE_DTYPES = ("float32", "bfloat16")
MATMUL_PRECISIONS = ("default", "float32", "tensorfloat32", "bfloat16")


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)  # atomic, like nail_jax.io.atomic_write_json


def trace(args) -> dict:
    """Compile the fused program, warm it up, then trace one call into args.out; returns the run's record."""
    import jax

    from benchmarks.offline_throughput import algorithm, make_fused, synthetic_data
    from experiments.common import device_kind

    alg = algorithm(args.algorithm, args.obs_dim, args.act_dim, args.hidden, args.batch_size, args.critic_steps,
                    args.actor_steps, args.compute_dtype)
    d = synthetic_data(args.dataset_size, args.obs_dim, args.act_dim)
    compile_s, run, mem = make_fused(alg, d, args.seeds, 1, args.precision)
    untraced_s = run()
    os.makedirs(args.out, exist_ok=True)
    with jax.profiler.trace(args.out):
        traced_s = run()
    steps = alg.steps_per_iteration
    rec = {"device": device_kind(), "jax": jax.__version__, "algorithm": args.algorithm,
           "seeds": args.seeds, "compute_dtype": args.compute_dtype, "precision": args.precision,
           "phases": {p.name: p.num_steps for p in alg.phases}, "steps": steps, "compile_s": compile_s,
           "call_s": untraced_s, "traced_call_s": traced_s, "program_bytes": mem,
           "seed_updates_per_s": steps * args.seeds / untraced_s}
    _write_json(os.path.join(args.out, "run.json"), rec)
    if args.trace_json_only:  # the raw XSpace is the large file; the trace viewer's JSON suffices for --summarise
        for path in glob.glob(os.path.join(args.out, "**", "*.xplane.pb"), recursive=True):
            os.remove(path)
    print(json.dumps(rec))
    return rec


CATEGORIES = [  # (category, regex on the kernel / op name), first match wins
    ("matmul", r"dot|gemm|cublas|nvjet|cutlass|custom-call|triton_gemm|matmul"),
    ("dtype convert", r"convert"),
    ("random bits / sampling", r"threefry|rng|random|iota|gather|dynamic-slice"),
    ("reduction", r"reduce"),
    ("copy / transpose", r"copy|transpose|bitcast"),
    ("loop fusion (elementwise)", r"fusion"),
]


def categorise(name: str) -> str:
    """The CATEGORIES bucket of a kernel or HLO op, from its name."""
    for cat, pat in CATEGORIES:
        if re.search(pat, name.lower()):
            return cat
    return "other"


def summarise(trace_dir: str, top: int = 25) -> dict:
    """Device time per gradient step of a trace written by `trace`, from the trace viewer's events
    (`*.trace.json.gz`), grouped by device line ("XLA Ops" where the profiler derives it, else the GPU
    streams' kernels), per op category and for the costliest names. Needs neither jax nor xprof."""
    import gzip

    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True))
    if not paths:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir}: run this script without --summarise first")
    run_path = os.path.join(trace_dir, "run.json")
    rec = json.load(open(run_path)) if os.path.exists(run_path) else {"steps": 1}
    steps = rec.get("steps", 1)
    d = json.load(gzip.open(paths[-1]))
    events = d["traceEvents"] if isinstance(d, dict) else d
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e.get("tid")): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    lines: dict = {}
    for e in events:
        if e.get("ph") != "X" or not procs.get(e["pid"], "").startswith("/device:"):
            continue
        line = threads.get((e["pid"], e.get("tid")), "?")
        line = "XLA Ops" if "XLA Ops" in line else ("kernels" if "Stream" in line else line)
        per = lines.setdefault(line, {})
        per[e["name"]] = per.get(e["name"], 0.0) + float(e.get("dur", 0.0))
    out = {"run": rec, "lines": {}}
    for line, per in lines.items():
        total = sum(per.values())
        cats: dict = {}
        for n, us in per.items():
            c = categorise(n)
            cats[c] = cats.get(c, 0.0) + us
        out["lines"][line] = {"per_step_us": total / steps,
                              "categories": {k: v / steps for k, v in sorted(cats.items(), key=lambda kv: -kv[1])},
                              "top": [(n, us / steps) for n, us in sorted(per.items(), key=lambda kv: -kv[1])[:top]]}
        print(f"== {line}: {total / steps:.1f} us per step over {steps} steps ({len(per)} distinct names)")
        for k, v in out["lines"][line]["categories"].items():
            print(f"  {k:<28} {v:>9.1f} us/step  {100 * v * steps / total:5.1f}%")
        for n, us in out["lines"][line]["top"]:
            print(f"  {us:>8.1f} us/step  {n[:120]}")
    return out


def main(argv=None):
    """Trace the fused program (default) or --summarise an existing trace; returns the record."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algorithm", default="onail", choices=["onail", "valuedice", "bc"])
    p.add_argument("--seeds", type=positive_int, default=256)
    add_problem_flags(p, critic_steps=10, actor_steps=100, role="traced")
    p.add_argument("--precision", default="float32", choices=MATMUL_PRECISIONS)
    p.add_argument("--compute-dtype", default="float32", choices=COMPUTE_DTYPES)
    p.add_argument("--out", default="benchmarks/results/profile", help="trace folder")
    p.add_argument("--trace-json-only", action="store_true",
                   help="keep only the trace viewer's *.trace.json.gz (small enough to copy off a rented machine)")
    p.add_argument("--summarise", metavar="DIR", default=None, help="summarise the trace in DIR instead")
    p.add_argument("--json", default=None, help="with --summarise: also write the summary here")
    p.add_argument("--tiny", action="store_true", help="a seconds-long smoke run")
    args = p.parse_args(argv)
    if args.summarise:
        out = summarise(args.summarise)
        if args.json:
            _write_json(args.json, out)
        return out
    if args.tiny:
        shrink_to_tiny(args)
        args.seeds = 2
    t = time.perf_counter()
    rec = trace(args)
    print(f"trace written under {args.out} in {time.perf_counter() - t:.1f} s")
    return rec


if __name__ == "__main__":
    main()
