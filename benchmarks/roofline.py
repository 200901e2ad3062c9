"""Roofline of the fused ONAIL update: floating-point work per step, the device's measured matmul rate,
and the fraction of it that `offline_throughput.py` achieved.

    python benchmarks/roofline.py --throughput benchmarks/results/offline_throughput.json \
        --out benchmarks/results/roofline.json

The work of one step is computed two ways: from the layer sizes (a dense layer costs 2*in*out FLOPs per
sample forward, and as much again for each of its weight and input gradients), and from XLA's own cost
analysis of the compiled single-seed step. The matmul rate is timed on square float32 matmuls at each
matmul precision, and on the batched [seeds, batch, hidden] x [seeds, hidden, hidden] shape that the
vmapped networks actually issue.

The memory side: the step's traffic per seed-update, by XLA's cost analysis of the vmapped step compiled for
this device ("bytes accessed") and by a floor that no fusion within a step avoids (`floor_bytes`: the updated
network's gradient and Adam state, the other network's parameters, the minibatch), against the device's
bandwidth measured on an in-place x + 1; their quotient is the seed-updates/s that the bandwidth allows. The
model assumes that the traffic goes to device memory, true on a GPU at hundreds of seeds (a step's working set
is gigabytes, its L2 cache 50 MB), not on a CPU, whose caches hold a small step. A measurement, never a test.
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



def network_sizes(obs_dim: int, act_dim: int, hidden) -> tuple[list[int], list[int]]:
    """Layer widths of O-NAIL's policy (obs -> hidden -> tanh-Gaussian mean and log std) and critic
    ((obs, act) -> hidden -> Q)."""
    h = list(hidden)
    return [obs_dim] + h + [2 * act_dim], [obs_dim + act_dim] + h + [1]


def compiled_cost(fn, *args) -> dict:
    """XLA's cost analysis of jitted `fn` compiled for `args` ({} where the backend gives none)."""
    cost = fn.lower(*args).compile().cost_analysis()
    return (cost[0] if isinstance(cost, (list, tuple)) else cost) or {}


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
    pi_sizes, q_sizes = network_sizes(obs_dim, act_dim, hidden)
    f_pi, f_q = dense_flops(pi_sizes), dense_flops(q_sizes)
    tabulated = table_rows_per_step is not None
    f_pi_tilde = 0 if tabulated else f_pi  # pi~'s forward per batch row, inside the step
    table = table_rows_per_step * f_pi if tabulated else 0
    critic = batch * (2 * f_pi_tilde + 3 * 3 * f_q) + table
    actor = batch * (3 * f_pi + f_pi_tilde + 2 * f_q) + table
    return {"policy_forward_per_sample": f_pi, "critic_forward_per_sample": f_q, "critic_step": critic,
            "actor_step": actor}


def xla_flops(obs_dim: int, act_dim: int, hidden, batch: int) -> dict:
    """XLA's cost-analysis FLOPs of the compiled single-seed critic and actor steps."""
    from benchmarks.offline_throughput import synthetic_data

    alg = nj.make_algorithm("onail", obs_dim, act_dim, hidden=tuple(hidden), batch_size=batch)
    state = alg.init(jax.random.key(0))
    d = synthetic_data(4096, obs_dim, act_dim)
    out = {}
    for phase in alg.phases:
        step = lambda s, k, phase=phase: phase.step(s, sample_batch(d, k, batch), k)
        cost = compiled_cost(jax.jit(step), state, jax.random.key(1))
        out[f"{phase.name}_step"] = float(cost.get("flops", float("nan")))
    return out


def mlp_params(sizes) -> int:
    """Parameters (weights and biases) of an MLP with layer widths `sizes` = [in, h1, ..., out]."""
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))


# Per parameter of the updated network and step, in float32: the gradient written and read back, and Adam's
# parameter, first and second moments each read and written.
OPTIMIZER_ACCESSES = 8


def floor_bytes(obs_dim: int, act_dim: int, hidden, batch: int, compute_itemsize: int = 4,
                tables: bool = False) -> dict:
    """A lower bound on the memory traffic of one ONAIL step of one seed: what no fusion within a step can
    avoid, since the next step needs it in memory. The updated network's gradient and float32 Adam state
    (`OPTIMIZER_ACCESSES` x 4 bytes per parameter), the other network's parameters read once at the compute
    dtype, and the minibatch rows read (with pi~ tables, also the gathered (mean, log_std) rows).

    critic step: Q updated; pi read (a' at s', a0 at s0); rows s, a, s', s0 (and pi~ at s', s0).
    actor step:  pi updated; Q read (frozen); rows s (and pi~ at s).
    Activations are left out: a step whose layers all fused could keep them on chip."""
    n_pi, n_q = (mlp_params(sizes) for sizes in network_sizes(obs_dim, act_dim, hidden))
    table_row = 4 * 2 * act_dim if tables else 0
    critic = 4 * OPTIMIZER_ACCESSES * n_q + compute_itemsize * n_pi + batch * (4 * (3 * obs_dim + act_dim)
                                                                              + 2 * table_row)
    actor = 4 * OPTIMIZER_ACCESSES * n_pi + compute_itemsize * n_q + batch * (4 * obs_dim + table_row)
    return {"policy_params": n_pi, "critic_params": n_q, "critic_step": critic, "actor_step": actor}


def xla_step_costs(alg, d, seeds: int, batch: int, tables: bool) -> dict:
    """XLA's cost analysis of one step of each phase vmapped over `seeds`, compiled for this device as
    `run_iteration` runs it: frozen fields already cast to the compute dtype (once per phase, outside the
    step), pi~ gathered from its tables if `tables`. {"<phase>_step": {"flops", "bytes"}}: "bytes" is XLA's
    "bytes accessed", each fused kernel's operands and outputs counted once, i.e. its estimate of the
    step's memory traffic."""
    from nail_jax.offline.train import cast_frozen_fields, frozen_policy_tables

    states = jax.eval_shape(jax.vmap(alg.init), jax.random.split(jax.random.key(0), seeds))
    tab = jax.eval_shape(jax.vmap(lambda s: frozen_policy_tables(alg, s, d)), states) if tables else None
    keys = jax.random.split(jax.random.key(1), seeds)
    out = {}
    for phase in alg.phases:
        cast = jax.eval_shape(jax.vmap(lambda s, phase=phase: cast_frozen_fields(alg, phase, s)[0]), states)

        def step(s, t, k, phase=phase):
            k_b, k_s = jax.random.split(k)
            return phase.step(s, sample_batch(d, k_b, batch, t), k_s)[0]

        cost = compiled_cost(jax.jit(jax.vmap(step, in_axes=(0, 0 if tables else None, 0))), cast, tab, keys)
        out[f"{phase.name}_step"] = {"flops": float(cost.get("flops", float("nan"))),
                                     "bytes": float(cost.get("bytes accessed", float("nan")))}
    return out


def memory_bandwidth(nbytes: int, repeats: int = 5) -> float:
    """Measured bytes/s of the device's memory: a jitted x + 1 over a float32 array of `nbytes` (read once,
    written once), in place (the input donated, so that no call allocates, as the training loop's steps
    don't)."""
    x = jnp.zeros(nbytes // 4, jnp.float32)
    f = jax.jit(lambda x: x + 1.0, donate_argnums=0)
    return 2 * x.nbytes / median_seconds(f, x, repeats)[1]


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


def row_setting(row: dict, default_tables: bool) -> tuple[str, bool]:
    """(compute dtype, pi~ tables) of a throughput JSON row (older rows name neither: float32, the default)."""
    tables = row.get("pi_tilde_tables")
    return row.get("compute_dtype") or "float32", default_tables if tables is None else bool(tables)


def memory_traffic(args, tp: dict | None) -> dict:
    """The memory side of the roofline at `args.seeds` seeds: the measured bandwidth and, per (compute dtype,
    pi~ tables) setting that the throughput JSON's fused O-NAIL rows used (float32 with the library's table
    choice always), the bytes per seed-update by XLA's cost analysis and by `floor_bytes`, weighted by the
    timed iteration's N_Q / N_pi, and the seed-updates/s that the bandwidth allows at each."""
    from benchmarks.offline_throughput import algorithm, synthetic_data
    from nail_jax.offline.train import uses_pi_tilde_tables

    d = synthetic_data(args.dataset_size, args.obs_dim, args.act_dim)
    make = lambda dtype: algorithm("onail", args.obs_dim, args.act_dim, args.hidden, args.batch_size,
                                   args.critic_steps, args.actor_steps, dtype)
    default_tables = uses_pi_tilde_tables(make("float32"), d, args.batch_size)
    settings = {("float32", default_tables)}
    for row in (tp or {}).get("rows", []):
        if row["algorithm"] == "onail" and row["mode"].startswith("fused"):
            settings.add(row_setting(row, default_tables))
    bw = memory_bandwidth(args.bandwidth_bytes)
    steps = args.critic_steps + args.actor_steps
    mix = lambda c, a: (args.critic_steps * c + args.actor_steps * a) / steps
    rows = []
    for dtype, tables in sorted(settings):
        cost = xla_step_costs(make(dtype), d, args.seeds, args.batch_size, tables)
        floor = floor_bytes(args.obs_dim, args.act_dim, args.hidden, args.batch_size,
                            2 if dtype == "bfloat16" else 4, tables)
        per_update = mix(cost["critic_step"]["bytes"], cost["actor_step"]["bytes"]) / args.seeds
        floor_update = mix(floor["critic_step"], floor["actor_step"])
        rows.append({"compute_dtype": dtype, "pi_tilde_tables": tables, "xla_steps": cost, "floor_bytes": floor,
                     "bytes_per_update": per_update, "floor_bytes_per_update": floor_update,
                     "bandwidth_bound_rate": bw / per_update, "floor_bound_rate": bw / floor_update})
    return {"bandwidth_bytes_per_s": bw, "seeds": args.seeds, "default_tables": default_tables, "rows": rows}


def traffic_row(traffic: dict, row: dict, seeds: int) -> dict | None:
    """The `memory_traffic` row of a throughput row's setting, or None where it ran at another seed count."""
    if row["seeds"] != seeds:
        return None
    key = row_setting(row, traffic["default_tables"])
    return next(t for t in traffic["rows"] if (t["compute_dtype"], t["pi_tilde_tables"]) == key)


def main(argv=None):
    """Count the FLOPs, time the device's matmul rates, report the achieved fraction; returns the report."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--throughput", default="benchmarks/results/offline_throughput.json",
                   help="offline_throughput.py's JSON (same device), for the achieved fraction")
    # the problem offline_throughput.py timed; its N_Q and N_pi weigh the FLOP mix
    add_problem_flags(p, critic_steps=100, actor_steps=1000, role="timed")
    p.add_argument("--matmul-size", type=positive_int, default=8192)
    p.add_argument("--seeds", type=positive_int, default=256)
    p.add_argument("--bandwidth-bytes", type=positive_int, default=2**30,
                   help="size of the array whose x + 1 times the memory bandwidth")
    p.add_argument("--out", default="benchmarks/results/roofline.json")
    p.add_argument("--tiny", action="store_true", help="a seconds-long smoke run")
    args = p.parse_args(argv)
    if args.tiny:
        shrink_to_tiny(args)  # offline_throughput.py --tiny's problem
        args.matmul_size, args.seeds, args.bandwidth_bytes = 256, 2, 2**23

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
    tp = None
    if os.path.exists(args.throughput):
        with open(args.throughput) as f:
            tp = json.load(f)
    traffic = memory_traffic(args, tp)
    result = {"device": dev_name, "jax": jax.__version__, "args": vars(args), "analytic_flops": fl,
              "xla_flops": fx, "flops_per_update": mix, "analytic_flops_with_pi_tilde_tables": fl_tables,
              "flops_per_update_with_pi_tilde_tables": mix_tables, "matmul": rates, "memory": traffic,
              "achieved": []}

    print(f"device: {dev_name}")
    print(f"FLOPs per step (layer sizes / XLA cost analysis): critic {fl['critic_step'] / 1e6:.1f} M / "
          f"{fx.get('critic_step', float('nan')) / 1e6:.1f} M, actor {fl['actor_step'] / 1e6:.1f} M / "
          f"{fx.get('actor_step', float('nan')) / 1e6:.1f} M; iteration mix {mix / 1e6:.1f} M per update "
          f"({mix_tables / 1e6:.1f} M with pi~ tables)")
    print(f"{'matmul shape':<14} {'precision':<13} {'TFLOP/s':>8}")
    for r in rates:
        print(f"{r['shape']:<14} {r['precision']:<13} {r['tflops']:>8.1f}")

    bw = traffic["bandwidth_bytes_per_s"]
    print(f"memory bandwidth (x + 1 over {args.bandwidth_bytes / 2**20:.0f} MiB): {bw / 1e9:.1f} GB/s; per seed-update at "
          f"{args.seeds} seeds:")
    print(f"{'compute dtype':<14} {'pi~ tables':<10} {'XLA bytes':>10} {'floor bytes':>12} {'XLA-bound rate':>15} "
          f"{'floor-bound rate':>17}")
    for t in traffic["rows"]:
        print(f"{t['compute_dtype']:<14} {str(t['pi_tilde_tables']):<10} {t['bytes_per_update'] / 1e6:>8.2f} M "
              f"{t['floor_bytes_per_update'] / 1e6:>10.2f} M {t['bandwidth_bound_rate']:>15,.0f} "
              f"{t['floor_bound_rate']:>17,.0f}")

    if tp is not None:
        if tp.get("device") != dev_name:
            print(f"note: {args.throughput} was measured on {tp.get('device')}, not {dev_name}")
        peak = {r["precision"]: r["tflops"] for r in rates if r["shape"] == "square"}
        layer = {r["precision"]: r["tflops"] for r in rates if r["shape"] == "vmapped layer"}
        print(f"{'seeds':>6} {'mode':<30} {'seed-upd/s':>11} {'TFLOP/s':>8} {'of square peak':>15} "
              f"{'of vmapped-layer rate':>22} {'of XLA bytes / bw':>18}")
        for row in tp["rows"]:
            if row["algorithm"] != "onail" or not row["mode"].startswith("fused"):
                continue
            tf = row["rate"] * (mix_tables if row.get("pi_tilde_tables") else mix) / 1e12
            prec = BF16_INPUTS if row.get("compute_dtype") == "bfloat16" else row.get("precision", "default")
            frac = tf / peak[prec] if prec in peak else float("nan")
            frac_layer = tf / layer[prec] if prec in layer else float("nan")
            t = traffic_row(traffic, row, args.seeds)
            frac_bw = row["rate"] * t["bytes_per_update"] / bw if t else float("nan")
            result["achieved"].append({"seeds": row["seeds"], "mode": row["mode"], "rate": row["rate"],
                                       "tflops": tf, "fraction_of_peak": frac, "fraction_of_vmapped_layer": frac_layer,
                                       "peak_precision": prec, "fraction_of_bandwidth": frac_bw})
            print(f"{row['seeds']:>6} {row['mode']:<30} {row['rate']:>11,.0f} {tf:>8.1f} {frac:>15.1%} "
                  f"{frac_layer:>22.1%} {frac_bw:>18.1%}")
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
