"""Learning curves and a final-score table across runs and algorithms.

    python -m experiments.plot runs/onail-hopper runs/valuedice-hopper runs/bc-hopper --out report
    python -m experiments.plot runs/a runs/b --labels "no penalty" "penalty 10" --last-eval 6 --out report

Each RUN_DIR is a folder written by any CLI (offline or online: metrics.csv, summary.json). Runs of the
same algorithm (or, with --labels, the same label) on the same environment are pooled. Writes
REPORT/curves.png (one panel per environment: mean normalised score +- 95% CI over seeds against steps, one
line per algorithm) and REPORT/scores.md / scores.json: per algorithm and environment the final normalised
score (mean +- 95% t-interval; with --last-eval, the score at that evaluation), and per algorithm the
interquartile mean over all seeds and environments with a stratified-bootstrap 95% CI, in the manner of
rliable.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
from collections import defaultdict

import numpy as np

import nail_jax as nj
from experiments.argtypes import nonnegative_int, positive_int
from nail_jax import io as nio
from nail_jax.stats import bootstrap_ci, mean_ci95


def read_metrics(path: str, column: str = "normalized_score") -> dict:
    """{'algorithm', 'env', 'x_name', 'x_seeds' [seeds, E], 'values' [seeds, E], 'path'} of one run folder's
    metrics.csv: `column` per seed and evaluation, against env steps (online runs) or gradient steps (offline
    runs), each seed's own (BC warm starts differ in length per seed; a plot's axis is their mean)."""
    csv_path = os.path.join(path, "metrics.csv")
    if not os.path.exists(csv_path):
        raise SystemExit(f"error: {path!r} holds no metrics.csv. Fix: pass folders written by experiments.* CLIs.")
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"error: {csv_path!r} is empty (an unfinished run?). Fix: finish or --resume the run.")
    x_name = "env_steps" if "env_steps" in rows[0] else "gradient_steps"
    seeds = sorted({int(r["seed"]) for r in rows})
    evals = sorted({int(r["eval_index"]) for r in rows})
    values = np.full((len(seeds), len(evals)), np.nan)
    x = np.zeros((len(seeds), len(evals)))
    for r in rows:
        s, e = seeds.index(int(r["seed"])), evals.index(int(r["eval_index"]))
        values[s, e] = float(r[column])
        x[s, e] = float(r[x_name])
    return {"algorithm": rows[0]["algorithm"], "env": rows[0]["env"], "x_name": x_name, "x_seeds": x,
            "values": values, "path": path}


def main(argv=None) -> int:
    """Plot the runs' learning curves per environment and tabulate their final scores (curves.png,
    scores.md, scores.json under --out).
    """
    p = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR")
    p.add_argument("--out", default="report", help="folder for curves.png, scores.md and scores.json")
    p.add_argument("--labels", nargs="+", metavar="LABEL",
                   help="one per RUN_DIR: pool runs by label instead of by algorithm, for variants of one "
                        "algorithm (an ablation); the table's 'algorithm' column then holds the label")
    p.add_argument("--last-eval", type=nonnegative_int, metavar="E",
                   help="cut every run after its evaluation E (0 = before training), so that runs of "
                        "different lengths are compared at the same point")
    p.add_argument("--first-seeds", type=positive_int, metavar="N",
                   help="keep the first N seeds of every run (seed index < N), so that a run of many seeds is "
                        "compared with a shorter one on the seeds they share (the same warm starts)")
    args = p.parse_args(argv)
    if args.labels is not None and len(args.labels) != len(args.runs):
        p.error(f"--labels: {len(args.labels)} labels for {len(args.runs)} RUN_DIRs. Fix: give one label per "
                "RUN_DIR, in the same order (quote labels that hold spaces).")
    runs = [read_metrics(r) for r in args.runs]
    if args.first_seeds is not None:
        short = [r["path"] for r in runs if r["values"].shape[0] < args.first_seeds]
        if short:
            p.error(f"--first-seeds {args.first_seeds}: {short} hold fewer seeds. Fix: pass a smaller "
                    "--first-seeds.")
        for r in runs:  # the x-axis too: the kept seeds' own step counts
            r["x_seeds"], r["values"] = r["x_seeds"][:args.first_seeds], r["values"][:args.first_seeds]
    if args.last_eval is not None:
        short = [r["path"] for r in runs if r["values"].shape[1] <= args.last_eval]
        if short:
            p.error(f"--last-eval {args.last_eval}: {short} stop before that evaluation. Fix: pass a smaller "
                    "--last-eval or finish those runs.")
        for r in runs:
            r["x_seeds"], r["values"] = r["x_seeds"][:, :args.last_eval + 1], r["values"][:, :args.last_eval + 1]
    names = args.labels or [r["algorithm"] for r in runs]
    groups = defaultdict(list)
    for name, r in zip(names, runs):
        groups[(r["env"], name)].append(r)
    envs = sorted({k[0] for k in groups})
    algs = list(dict.fromkeys(names)) if args.labels else sorted(set(names))

    fig, axes = nj.plotting.pyplot().subplots(1, len(envs), figsize=(5 * len(envs), 3.8), dpi=110, squeeze=False)
    table, final_by_alg = [], defaultdict(dict)
    for ax, env in zip(axes[0], envs):
        for i, alg in enumerate(algs):
            rs = groups.get((env, alg))
            if not rs:
                continue
            n_e = min(r["values"].shape[1] for r in rs)  # pooled runs are cut to their common length
            sc = np.concatenate([r["values"][:, :n_e] for r in rs])
            x = rs[0]["x_seeds"][:, :n_e].mean(0)
            st = np.array([mean_ci95(sc[:, e]) for e in range(n_e)])
            ax.plot(x, st[:, 0], color=f"C{i}", lw=2, label=f"{alg} ({sc.shape[0]} seeds)")
            ax.fill_between(x, st[:, 0] - st[:, 1], st[:, 0] + st[:, 1], color=f"C{i}", alpha=0.2)
            m, h = mean_ci95(sc[:, -1])
            table.append({"env": env, "algorithm": alg, "seeds": int(sc.shape[0]), "final_score": m, "ci95": h})
            final_by_alg[alg][env] = sc[:, -1]
        ax.axhline(1.0, color="k", ls="--", lw=1)
        ax.set_title(env)
        # From any run of this panel: the last label may have none here.
        x_name = next(g[0]["x_name"] for (e, _), g in groups.items() if e == env)
        ax.set_xlabel(x_name.replace("_", " "))
        ax.set_ylabel("normalised score")
        ax.legend(fontsize=8)
    fig.tight_layout()
    nio.atomic_write_bytes(os.path.join(args.out, "curves.png"), nj.plotting.figure_png(fig))

    aggregate = []
    for alg in algs:
        per_env = final_by_alg[alg]
        n = min(len(v) for v in per_env.values())
        mat = np.stack([v[:n] for v in per_env.values()], axis=1)  # [seeds, envs]
        value, lo, hi = bootstrap_ci(mat)
        aggregate.append({"algorithm": alg, "envs": sorted(per_env), "seeds": n, "iqm": value, "ci_low": lo,
                          "ci_high": hi})
    lines = ["| env | algorithm | seeds | final normalised score (mean ± 95% CI) |", "|---|---|---|---|"]
    lines += [f"| {t['env']} | {t['algorithm']} | {t['seeds']} | {t['final_score']:.3f} ± {t['ci95']:.3f} |"
              for t in table]
    lines += ["", "| algorithm | environments | IQM of final normalised score | 95% bootstrap CI |", "|---|---|---|---|"]
    lines += [f"| {a['algorithm']} | {', '.join(a['envs'])} | {a['iqm']:.3f} | [{a['ci_low']:.3f}, {a['ci_high']:.3f}] |"
              for a in aggregate]
    nio.atomic_write_text(os.path.join(args.out, "scores.md"), "\n".join(lines) + "\n")
    nio.atomic_write_json(os.path.join(args.out, "scores.json"), {"per_env": table, "aggregate": aggregate,
                                                                  "runs": [r["path"] for r in runs]})
    print("\n".join(lines))
    print(f"wrote {args.out}/{{curves.png, scores.md, scores.json}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
