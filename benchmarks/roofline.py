"""Roofline of the fused ONAIL update: floating-point work per step, the device's measured matmul rate,
and the fraction of it that `offline_throughput.py` achieved.

    python benchmarks/roofline.py --throughput benchmarks/results/offline_throughput.json \
        --out benchmarks/results/roofline.json

The work of one step is computed two ways: from the layer sizes (a dense layer costs 2*in*out FLOPs per
sample forward, and as much again for each of its weight and input gradients), and from XLA's own cost
analysis of the compiled single-seed step. The matmul rate is timed on square float32 matmuls at each
matmul precision, and on the batched [seeds, batch, hidden] x [seeds, hidden, hidden] shape that the
vmapped networks actually issue. A measurement, never a test.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
import nail_jax as nj
from benchmarks.problem import add_problem_flags, shrink_to_tiny
from benchmarks.timing import median_seconds
from experiments.argtypes import positive_int
from experiments.common import device_kind
from nail_jax.io import atomic_write_json
from nail_jax.offline.train import sample_batch
from nail_jax.precision import with_matmul_precision



def dense_flops(sizes) -> int:
    """Forward FLOPs per sample of an MLP with layer widths `sizes` = [in, h1, ..., out]."""
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def analytic_flops(obs_dim: int, act_dim: int, hidden, batch: int, table_rows_per_step: float | None = None) -> dict:
    """FLOPs of one ONAIL critic step and one actor step (B = B0 = batch), from layer sizes.

    critic step: pi~ forward at s' and s0 (no gradient); Q forward at (s,a), (s',a'), (s0,a0) and its
                 backward, weight gradients plus hidden-layer input gradients (~2x forward);
    actor step:  pi forward + backward (~3x), pi~ forward, Q forward and its backward to the action input
                 only (Q's weights are frozen: ~2x forward in total).
    With pi~ tables (`table_rows_per_step` = table rows per iteration / steps per iteration) no step runs
    pi~; each pays instead its share of the once-per-iteration table forward.
    """
    h = list(hidden)
    f_pi = dense_flops([obs_dim] + h + [2 * act_dim])
    f_q = dense_flops([obs_dim + act_dim] + h + [1])
    tabulated = table_rows_per_step is not None
    f_pi_tilde = 0 if tabulated else f_pi  # pi~'s forward per batch row, inside the step
    table = table_rows_per_step * f_pi if tabulated else 0
    critic = batch * (2 * f_pi_tilde + 3 * 3 * f_q) + table
    actor = batch * (3 * f_pi + f_pi_tilde + 2 * f_q) + table
    return {"policy_forward_per_sample": f_pi, "critic_forward_per_sample": f_q, "critic_step": critic,
            "actor_step": actor}


def xla_flops(obs_dim: int, act_dim: int, hidden, batch: int) -> dict:
    """XLA's cost-analysis FLOPs of the compiled single-seed critic and actor steps."""
    alg = nj.make_algorithm("onail", obs_dim, act_dim, hidden=tuple(hidden), batch_size=batch)
    state = alg.init(jax.random.key(0))
    rng = np.random.default_rng(0)
    f = lambda *s: jnp.asarray(rng.normal(size=s).astype(np.float32))
    from nail_jax.offline.train import DeviceData
    d = DeviceData(f(4096, obs_dim), jnp.tanh(f(4096, act_dim)), f(4096, obs_dim), jnp.zeros(4096, bool),
                   f(4096, obs_dim), f(8, obs_dim), f(8, act_dim))
    out = {}
    for phase in alg.phases:
        step = lambda s, k, phase=phase: phase.step(s, sample_batch(d, k, batch), k)
        cost = jax.jit(step).lower(state, jax.random.key(1)).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        out[f"{phase.name}_step"] = float(cost.get("flops", float("nan"))) if cost else float("nan")
    return out


BF16_INPUTS = "bf16 inputs"  # not a matmul precision: bfloat16 operands (the rate compute_dtype=bfloat16 can reach)


def matmul_rates(n: int, seeds: int, batch: int, hidden: int, precisions) -> list[dict]:
    """Measured TFLOP/s of an n x n x n matmul and of the vmapped layer shape, per matmul precision.
    Ten matmuls are chained inside one jitted call so that launch overhead does not dominate."""
    rows = []
    k1, k2 = jax.random.split(jax.random.key(0))
    shapes = {"square": ((n, n), (n, n)), "vmapped layer": ((seeds, batch, hidden), (seeds, hidden, hidden))}
    for shape_name, (sa, sb) in shapes.items():
        a = jax.random.normal(k1, sa, jnp.float32) / np.sqrt(sa[-1])
        b = jax.random.normal(k2, sb, jnp.float32) / np.sqrt(sb[-2])
        flops = 10 * 2 * np.prod(sa) * sb[-1]
        for p in precisions:
            def chain(a, b):
                for _ in range(10):
                    a = jnp.matmul(a, b)
                return a
            if p == BF16_INPUTS:  # bf16 arrays, as networks with compute_dtype="bfloat16" multiply
                fn, args_ = jax.jit(chain), (a.astype(jnp.bfloat16), b.astype(jnp.bfloat16))
            else:
                fn, args_ = jax.jit(with_matmul_precision(chain, p)), (a, b)
            s = median_seconds(lambda _: fn(*args_), None, 5)[1]
            rows.append({"shape": shape_name, "dims": [list(sa), list(sb)], "precision": p,
                         "tflops": flops / s / 1e12})
    return rows


def main(argv=None):
    """Count the FLOPs, time the device's matmul rates, report the achieved fraction; returns the report."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--throughput", default="benchmarks/results/offline_throughput.json",
                   help="offline_throughput.py's JSON (same device), for the achieved fraction")
    # the problem offline_throughput.py timed; its N_Q and N_pi weigh the FLOP mix
    add_problem_flags(p, critic_steps=100, actor_steps=1000, role="timed")
    p.add_argument("--matmul-size", type=positive_int, default=8192)
    p.add_argument("--seeds", type=positive_int, default=256)
    p.add_argument("--out", default="benchmarks/results/roofline.json")
    p.add_argument("--tiny", action="store_true", help="a seconds-long smoke run")
    args = p.parse_args(argv)
    if args.tiny:
        shrink_to_tiny(args)  # offline_throughput.py --tiny's problem
        args.matmul_size, args.seeds = 256, 2

    dev_name = device_kind()
    fl = analytic_flops(args.obs_dim, args.act_dim, args.hidden, args.batch_size)
    fx = xla_flops(args.obs_dim, args.act_dim, args.hidden, args.batch_size)
    steps = args.critic_steps + args.actor_steps
    mix_of = lambda f: (args.critic_steps * f["critic_step"] + args.actor_steps * f["actor_step"]) / steps
    mix = mix_of(fl)
    fl_tables = analytic_flops(args.obs_dim, args.act_dim, args.hidden, args.batch_size,
                               table_rows_per_step=3 * args.dataset_size / steps)
    mix_tables = mix_of(fl_tables)
    precisions = ["float32", "tensorfloat32", "default", "bfloat16", BF16_INPUTS]
    rates = matmul_rates(args.matmul_size, args.seeds, args.batch_size, args.hidden[0], precisions)
    result = {"device": dev_name, "jax": jax.__version__, "args": vars(args), "analytic_flops": fl,
              "xla_flops": fx, "flops_per_update": mix, "analytic_flops_with_pi_tilde_tables": fl_tables,
              "flops_per_update_with_pi_tilde_tables": mix_tables, "matmul": rates, "achieved": []}

    print(f"device: {dev_name}")
    print(f"FLOPs per step (layer sizes / XLA cost analysis): critic {fl['critic_step'] / 1e6:.1f} M / "
          f"{fx.get('critic_step', float('nan')) / 1e6:.1f} M, actor {fl['actor_step'] / 1e6:.1f} M / "
          f"{fx.get('actor_step', float('nan')) / 1e6:.1f} M; iteration mix {mix / 1e6:.1f} M per update "
          f"({mix_tables / 1e6:.1f} M with pi~ tables)")
    print(f"{'matmul shape':<14} {'precision':<13} {'TFLOP/s':>8}")
    for r in rates:
        print(f"{r['shape']:<14} {r['precision']:<13} {r['tflops']:>8.1f}")

    if os.path.exists(args.throughput):
        with open(args.throughput) as f:
            tp = json.load(f)
        if tp.get("device") != dev_name:
            print(f"note: {args.throughput} was measured on {tp.get('device')}, not {dev_name}")
        peak = {r["precision"]: r["tflops"] for r in rates if r["shape"] == "square"}
        layer = {r["precision"]: r["tflops"] for r in rates if r["shape"] == "vmapped layer"}
        print(f"{'seeds':>6} {'mode':<30} {'seed-upd/s':>11} {'TFLOP/s':>8} {'of square peak':>15} "
              f"{'of vmapped-layer rate':>22}")
        for row in tp["rows"]:
            if row["algorithm"] != "onail" or not row["mode"].startswith("fused"):
                continue
            tf = row["rate"] * (mix_tables if row.get("pi_tilde_tables") else mix) / 1e12
            prec = BF16_INPUTS if row.get("compute_dtype") == "bfloat16" else row.get("precision", "default")
            frac = tf / peak[prec] if prec in peak else float("nan")
            frac_layer = tf / layer[prec] if prec in layer else float("nan")
            result["achieved"].append({"seeds": row["seeds"], "mode": row["mode"], "rate": row["rate"],
                                       "tflops": tf, "fraction_of_peak": frac, "fraction_of_vmapped_layer": frac_layer,
                                       "peak_precision": prec})
            print(f"{row['seeds']:>6} {row['mode']:<30} {row['rate']:>11,.0f} {tf:>8.1f} {frac:>15.1%} "
                  f"{frac_layer:>22.1%}")
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
