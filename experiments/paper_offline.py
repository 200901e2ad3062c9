"""The paper's offline experiment: BC vs ValueDice vs O-NAIL on ant, hopper, walker2d and halfcheetah from
1, 4, 16 and 50 demonstrations, 10 seeds each (vmapped in one call per configuration), plus the "many
updates" ablation of O-NAIL (N_pi / N_Q = 1 / 5 against the paper's 10000 / 1000), by default at 50 demos.

    python -m experiments.paper_offline --out runs/paper                     # the whole grid (GPU)
    python -m experiments.paper_offline --out runs/paper --time-budget-s 1500  # as much as fits in 25 min
    python -m experiments.paper_offline --out runs/paper --report docs/results # figures + tables only
    python -m experiments.paper_offline --preset smoke --envs pointmass --out /tmp/paper   # seconds, CPU

Every configuration is one run of the shared CLI driver in OUT/<method>-<env>-<demos>demos[-ablation]/
(config.json, metrics.csv, summary.json, checkpoints). The grid resumes per configuration: a finished one
(summary.json) is skipped, a started one (config.json) continues from its last checkpoint with --resume,
so the grid completes across separate GPU sessions; --time-budget-s stops starting new configurations
once the budget is spent. Environments without bundled demonstrations are skipped with a warning.

With --group-demos (the default) the pending numbers of demos of one method and environment train in one
compiled call (`python -m experiments.onail --num-demos 16 50 ...`, their datasets padded and stacked,
every member's seeds vmapped together, each member trained as it would be alone): one compile instead of
one per configuration, and 20-40 seeds per step instead of 10, which a GPU runs at a higher rate. The call
lives in OUT/groups/<method>-<env>-<k1>-<k2>...demos/; its members' run folders are moved to their
configurations' folders when it finishes.

The report keeps its own record, so that results outlive the grid folder (a GPU machine or a fresh checkout
loses it): every finished configuration's config.json, summary.json and metrics.csv are copied to
REPORT/runs/<name>/, and a later report reads them back for configurations that are no longer under OUT
(OUT's copy wins). Rows of the previous REPORT/results.json with neither are carried forward as they are.

Hyperparameters are the paper's (see `experiments.common.PAPER` and the algorithm configs); evaluation is
the mean of 10 stochastic rollouts, as in the paper.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import time

import numpy as np

import nail_jax as nj
from experiments.argtypes import nonnegative_int, positive_int
from experiments.plot import read_metrics
from nail_jax import io as nio

METHODS = ("bc", "valuedice", "onail")
ENVS = ("ant", "hopper", "walker2d", "halfcheetah")
DEMOS = (1, 4, 16, 50)

# Per preset and method: the CLI flags beyond env / demos / seeds.
PRESETS = {
    "paper": {
        # The figures show BC as the 95% band of its final returns, so 5 evaluation points suffice (not 21):
        # on a CPU the deferred rollout of 21 points x 10 seeds x 10 episodes alone takes about 15 min.
        "bc": ["--eval-every=50"],
        "valuedice": [],
        "onail": [],
        "onail-few-updates": ["--critic-steps=5", "--actor-steps=1", "--iterations=200000", "--eval-every=2000"],
    },
    "smoke": {  # seconds on a CPU: the same pipeline, tiny numbers
        "bc": ["--iterations=4", "--eval-every=2", "--actor-steps=50", "--hidden", "32", "32", "--batch-size=64"],
        "valuedice": ["--iterations=60", "--eval-every=30", "--bc-max-steps=100", "--hidden", "32", "32",
                      "--batch-size=64"],
        "onail": ["--iterations=4", "--eval-every=2", "--critic-steps=20", "--actor-steps=100", "--bc-max-steps=100",
                  "--hidden", "32", "32", "--batch-size=64"],
        "onail-few-updates": ["--iterations=20", "--eval-every=10", "--critic-steps=5", "--actor-steps=1",
                              "--bc-max-steps=100", "--hidden", "32", "32", "--batch-size=64"],
    },
}


def config_name(module: str, env: str, demos, variant: str) -> str:
    """The folder name of a configuration, e.g. onail-hopper-16demos[-few-updates], or with several numbers
    of demos that of their joint run, e.g. onail-hopper-16-50demos."""
    ks = "-".join(map(str, demos)) if isinstance(demos, (list, tuple)) else str(demos)
    return f"{module}-{env}-{ks}demos" + ("-few-updates" if variant == "onail-few-updates" else "")


def configurations(methods, envs, demos, ablation_demos):
    """(name, cli_module, env, num_demos, variant) of every configuration, in running order; the O-NAIL
    few-updates ablation runs at the numbers of demos in `ablation_demos`."""
    for env in envs:
        for k in demos:
            for m in methods:
                yield config_name(m, env, k, m), m, env, k, m
            if k in ablation_demos and "onail" in methods:
                yield config_name("onail", env, k, "onail-few-updates"), "onail", env, k, "onail-few-updates"


def pending_runs(args):
    """The grid's runs still to do, in order: (name, cli module, env, numbers of demos, variant, folder).

    A configuration started alone (its folder holds config.json) resumes alone. With --group-demos the
    others of one method, variant and environment form one run of several datasets (`--num-demos K1 K2 ...`,
    one compiled call for all of them) in OUT/groups/<method>-<env>-<K1>-<K2>...demos[-variant]/, whose
    members are moved to their configurations' folders when it finishes."""
    ablation_demos = args.ablation_demos if args.ablation else []
    groups = {}
    for name, module, env, k, variant in configurations(args.methods, args.envs, args.num_demos, ablation_demos):
        if env != "pointmass" and not os.path.exists(nj.data.bundled_path(env)):
            print(f"skip {name}: no bundled demonstrations for {env!r} (train them with "
                  f"python -m experiments.make_experts --env={env} --trainer=sac)", file=sys.stderr)
            continue
        out = os.path.join(args.out, name)
        if os.path.exists(os.path.join(out, "summary.json")):
            continue
        if not args.group_demos or os.path.exists(os.path.join(out, "config.json")):
            groups[name] = (name, module, env, [k], variant, out)
            continue
        group = groups.setdefault((module, env, variant), [module, env, [], variant])
        group[2].append(k)
    for key, g in groups.items():
        if isinstance(key, str):
            yield g
            continue
        module, env, ks, variant = g
        name = config_name(module, env, ks if len(ks) > 1 else ks[0], variant)
        yield name, module, env, ks, variant, os.path.join(args.out, *(["groups"] if len(ks) > 1 else []), name)


def collect_members(group_dir: str, root: str, module: str, env: str, ks, variant: str) -> list[str]:
    """Move a finished several-dataset run's member folders (group_dir/<k>demos) to their configurations'
    folders under `root`; returns their names."""
    names = []
    for k in ks:
        name = config_name(module, env, k, variant)
        src, dst = os.path.join(group_dir, f"{k}demos"), os.path.join(root, name)
        if os.path.isdir(src):
            if os.path.isdir(dst):  # an unfinished earlier start of the same configuration (no summary.json)
                import shutil
                shutil.rmtree(dst)
            os.replace(src, dst)
        names.append(name)
    return names


def run_grid(args) -> list[dict]:
    """Run the grid's pending runs in order through the CLI driver (`pending_runs`), resuming started ones,
    until --time-budget-s is spent; returns the names of the configurations this call finished.
    """
    from experiments.common import run

    done = []
    t_start = time.perf_counter()
    for name, module, env, ks, variant, out in list(pending_runs(args)):
        several = len(ks) > 1
        if several and os.path.exists(os.path.join(out, "summary.json")):  # finished; its members not moved yet
            done += collect_members(out, args.out, module, env, ks, variant)
            continue
        if args.time_budget_s is not None and time.perf_counter() - t_start > args.time_budget_s:
            print(f"time budget of {args.time_budget_s:.0f} s spent; stopping before {name} "
                  f"(run the same command again to continue)")
            break
        if os.path.exists(os.path.join(out, "config.json")):
            argv = ["--resume", out]
        else:
            argv = [f"--env={env}", "--num-demos", *map(str, ks), f"--num-seeds={args.num_seeds}",
                    f"--seed={args.seed}", f"--output-dir={out}"] + \
                (["--deferred-eval"] if args.deferred_eval else []) + PRESETS[args.preset][variant] + args.extra
        print(f"== {name}: python -m experiments.{module} {' '.join(argv)}", flush=True)
        rc = run(module, "", argv)
        if rc != 0:
            print(f"{name} stopped with exit status {rc}; rerun to resume it", file=sys.stderr)
            return done
        done += collect_members(out, args.out, module, env, ks, variant) if several else [name]
    return done


def read_results(root: str) -> list[dict]:
    """One row per finished configuration under `root` (its summary.json and config.json): method,
    variant, env, demos, device, wall and compile time, final returns and normalised scores.
    """
    rows = []
    for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        s_path = os.path.join(root, name, "summary.json")
        if not os.path.exists(s_path):
            continue
        with open(s_path) as f:
            s = json.load(f)
        with open(os.path.join(root, name, "config.json")) as f:
            c = json.load(f)
        rows.append({"name": name, "algorithm": s["algorithm"], "variant": "few-updates" if "few-updates" in name
                     else "paper", "env": s["env"], "num_demos": s["num_demos"], "num_seeds": s["num_seeds"],
                     "normalized_score": s["normalized_score"], "normalized_score_ci95": s["normalized_score_ci95"],
                     "final_return_mean": s["final_return_mean"], "final_return_ci95": s["final_return_ci95"],
                     "wall_time_s": s["wall_time_s"], "compile_time_s": s["compile_time_s"], "device": s["device"],
                     "shared_by": len(s.get("members", [name])), "command": c["command"],
                     "path": os.path.join(root, name)})
    return rows


ARCHIVED = ("config.json", "summary.json", "metrics.csv")


def gather_results(root: str, out: str) -> list[dict]:
    """The report's rows: the finished configurations under `root`, whose small files (`ARCHIVED`) are first
    copied to out/runs/<name>/; then those archived earlier under out/runs and no longer under `root`; then
    rows of an earlier out/results.json that have neither (path None: no curves). Sorted by name.
    """
    rows = {r["name"]: r for r in read_results(root)}
    archive = os.path.join(out, "runs")
    for name, r in rows.items():
        for f in ARCHIVED:
            with open(os.path.join(r["path"], f), "rb") as src:
                nio.atomic_write_bytes(os.path.join(archive, name, f), src.read())
    for r in read_results(archive):
        rows.setdefault(r["name"], r)
    previous = os.path.join(out, "results.json")
    if os.path.exists(previous):
        with open(previous) as f:
            for r in json.load(f):
                rows.setdefault(r["name"], {**r, "path": None})
    return [rows[k] for k in sorted(rows)]


def _curves(run_dir: str):
    """(gradient steps [E], mean over seeds; stochastic returns [seeds, E]) of one finished configuration."""
    m = read_metrics(run_dir, "return_stochastic")
    return m["x_seeds"].mean(0), m["values"]


def _expert_return(rows: list[dict]) -> float | None:
    """The expert's mean return that one environment's runs normalise by (from the first run record that
    has one), or None where only carried-forward rows are left."""
    for r in rows:
        if r["path"] is not None:
            with open(os.path.join(r["path"], "summary.json")) as f:
                return json.load(f).get("expert_return")
    return None


def verdict(a: tuple[float, float], b: tuple[float, float]) -> str:
    """'wins' / 'loses' when the 95% intervals (mean, half-width) of a and b do not overlap, else 'ties'."""
    if a[0] - a[1] > b[0] + b[1]:
        return "wins"
    if a[0] + a[1] < b[0] - b[1]:
        return "loses"
    return "ties"


def final_scores(rows) -> dict[tuple[str, int, str], tuple[float, float]]:
    """(env, demos, arm) -> (mean, 95% half-width) of the final normalised score, for report rows; the arm is
    the algorithm, or "onail-few" for the N_pi / N_Q = 1 / 5 ablation."""
    return {(r["env"], r["num_demos"], r["algorithm"] + ("-few" if r["variant"] == "few-updates" else "")):
            (r["normalized_score"], r["normalized_score_ci95"]) for r in rows}


def comparison_table(rows: list[dict]) -> list[str]:
    """Markdown rows: per env and number of demos, O-NAIL's final normalised score against BC, ValueDice
    and O-NAIL with few updates (N_pi / N_Q = 1 / 5), judged by non-overlapping 95% intervals."""
    score = final_scores(rows)
    others = (("bc", "BC"), ("valuedice", "ValueDice"), ("onail-few", "O-NAIL 1/5 updates"))
    lines = ["| env | demos | O-NAIL vs " + " | O-NAIL vs ".join(n for _, n in others) + " |",
             "|---|---|" + "---|" * len(others)]
    for env, k in sorted({(e, k) for e, k, m in score if m == "onail"}):
        o = score[(env, k, "onail")]
        cells = [f"{verdict(o, score[(env, k, m)])} ({o[0]:.2f} vs {score[(env, k, m)][0]:.2f})"
                 if (env, k, m) in score else "not run" for m, _ in others]
        lines.append(f"| {env} | {k} | " + " | ".join(cells) + " |")
    return lines


# The summary figure's arms: (final_scores arm, label, colour, marker), drawn left to right at each number of demos.
SUMMARY_ARMS = (("bc", "BC", "C2", "s"), ("valuedice", "ValueDice", "C1", "^"), ("onail", "O-NAIL", "C0", "o"),
                ("onail-few", "O-NAIL, N_π / N_Q = 1 / 5", "C0", "x"))


def summary_figure(rows: list[dict]):
    """The whole grid at a glance: one panel per environment, the final normalised score (mean and 95%
    interval over seeds, 0 = random, 1 = expert) of every arm against the number of demos. Unlike the
    per-environment figures it needs only the report rows, so carried-forward rows are drawn too."""
    score = final_scores(rows)
    envs = sorted({e for e, _, _ in score})
    ks = sorted({k for _, k, _ in score})
    fig, axes = nj.plotting.pyplot().subplots(1, len(envs), figsize=(4.0 * len(envs), 3.4), dpi=100, squeeze=False,
                                              sharey=True)
    width = 0.6 / len(SUMMARY_ARMS)  # the arms sit side by side around each number of demos
    for ax, env in zip(axes[0], envs):
        for i, (arm, label, color, marker) in enumerate(SUMMARY_ARMS):
            pts = [(j, *score[(env, k, arm)]) for j, k in enumerate(ks) if (env, k, arm) in score]
            if not pts:
                continue
            x, m, h = (np.array(v) for v in zip(*pts))
            ax.errorbar(x + (i - (len(SUMMARY_ARMS) - 1) / 2) * width, m, yerr=h, color=color, marker=marker,
                        ls="none", capsize=2, ms=5, label=label)
        ax.axhline(0.0, color="k", ls=":", lw=0.8)  # the random policy
        ax.axhline(1.0, color="k", ls="--", lw=0.8)  # the expert
        ax.set_xticks(range(len(ks)), [str(k) for k in ks])
        ax.set_xlabel("demonstrations")
        ax.set_title(env)
    axes[0][0].set_ylabel("final normalised score (95% CI)")
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def report(root: str, out: str) -> None:
    """docs/results-style outputs: one Figure-1-like PNG per environment, summary.png (`summary_figure`),
    results.json / results.csv, and a markdown table of final normalised scores with wall times."""
    rows = gather_results(root, out)
    if not rows:
        raise SystemExit(f"error: no finished configurations under {root!r} or {out!r}/runs. Fix: run the grid "
                         "first.")
    envs = sorted({r["env"] for r in rows})
    for env in envs:
        ks = sorted({r["num_demos"] for r in rows if r["env"] == env})
        fig, axes = nj.plotting.pyplot().subplots(1, len(ks), figsize=(4.5 * len(ks), 3.5), dpi=100, squeeze=False)
        expert = _expert_return([r for r in rows if r["env"] == env])
        for ax, k in zip(axes[0], ks):
            sel = [r for r in rows if r["env"] == env and r["num_demos"] == k]
            for r in sel:
                if r["algorithm"] == "bc":  # summary.json's final mean and CI: mean_ci95 of the last evaluation
                    m, h = r["final_return_mean"], r["final_return_ci95"]
                    ax.axhspan(m - h, m + h, color="C2", alpha=0.3, label="BC 95% CI")
                    ax.axhline(m, color="C2", lw=1)
                    continue
                if r["path"] is None:  # carried forward from an earlier report: no curves left to draw
                    continue
                color = {"onail": "C0", "valuedice": "C1"}[r["algorithm"]]
                ls = ":" if r["variant"] == "few-updates" else "-"
                label = {"onail": "O-NAIL", "valuedice": "ValueDice"}[r["algorithm"]] + (
                    " (1/5 updates)" if ls == ":" else "")
                X, R = _curves(r["path"])
                for y in R:  # the paper's thin line per seed, faint so that the means read at a glance
                    ax.plot(X, y, color=color, lw=0.5, ls=ls, alpha=0.3)
                ax.plot(X, R.mean(0), color=color, lw=2, ls=ls, label=f"{label}, mean of {len(R)} seeds")
            if expert is not None:
                ax.axhline(expert, color="k", ls="--", lw=1, label="expert")
            ax.set_title(f"{env}, {k} demo" + ("s" if k != 1 else ""))
            ax.set_xlabel("gradient steps")
            ax.set_ylabel("return (stochastic)")
            ax.legend(fontsize=7)
        fig.tight_layout()
        nio.atomic_write_bytes(os.path.join(out, f"{env}.png"), nj.plotting.figure_png(fig))
    table = [{k: v for k, v in r.items() if k != "path"} for r in rows]
    nio.atomic_write_bytes(os.path.join(out, "summary.png"), nj.plotting.figure_png(summary_figure(table)))
    nio.atomic_write_json(os.path.join(out, "results.json"), table)
    lines = ["| env | demos | method | seeds | final normalised score (mean ± 95% CI) | wall / compile | device |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(table, key=lambda r: (r["env"], r["num_demos"], r["algorithm"], r["variant"])):
        meth = r["algorithm"] + (" (N_π/N_Q = 1/5)" if r["variant"] == "few-updates" else "")
        shared = r.get("shared_by", 1)  # one call trained several numbers of demos: its times are theirs together
        lines.append(f"| {r['env']} | {r['num_demos']} | {meth} | {r['num_seeds']} | {r['normalized_score']:.3f} ± "
                     f"{r['normalized_score_ci95']:.3f} | {r['wall_time_s']:.0f} s / {r['compile_time_s']:.0f} s"
                     f"{f' (one call for {shared})' if shared > 1 else ''} | {r['device']} |")
    lines += ["", *comparison_table(table)]
    nio.atomic_write_text(os.path.join(out, "results.md"), "\n".join(lines) + "\n")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=[k for k in table[0] if k != "command"], extrasaction="ignore")
    w.writeheader()
    w.writerows(table)
    nio.atomic_write_text(os.path.join(out, "results.csv"), buf.getvalue())
    print("\n".join(lines))
    print(f"wrote {out}/{{{', '.join(e + '.png' for e in envs)}, summary.png, results.md, results.json, results.csv}}")


def main(argv=None) -> int:
    """Run the grid (or as much as --time-budget-s allows) unless --report-only, then write the --report."""
    p = argparse.ArgumentParser(prog="python -m experiments.paper_offline", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/paper", help="grid folder, one sub-folder per configuration")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--envs", nargs="+", default=list(ENVS))
    p.add_argument("--num-demos", type=positive_int, nargs="+", default=list(DEMOS))
    p.add_argument("--num-seeds", type=positive_int, default=10)
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--no-ablation", dest="ablation", action="store_false",
                   help="skip the O-NAIL N_pi/N_Q = 1/5 ablation")
    p.add_argument("--ablation-demos", type=positive_int, nargs="+", default=[max(DEMOS)],
                   help="numbers of demos at which the ablation runs (default: 50 only; it costs as much as "
                        "a ValueDice configuration)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    p.add_argument("--no-deferred-eval", dest="deferred_eval", action="store_false",
                   help="evaluate inside the training loop (default: every evaluation point after training, in "
                        "one batched rollout: the same returns up to rounding, and on a GPU about 11 s saved per "
                        "evaluation)")
    p.add_argument("--group-demos", action=argparse.BooleanOptionalAction, default=True,
                   help="train the pending numbers of demos of one method and environment in one compiled call "
                        "(their seeds vmapped together: fewer compiles, and more seeds per step fill a GPU)")
    p.add_argument("--time-budget-s", type=float, default=None, help="start no configuration after this long")
    p.add_argument("--report", metavar="DIR", default=None, help="write figures and tables to DIR after the grid")
    p.add_argument("--report-only", action="store_true", help="only write the --report from finished runs")
    p.add_argument("extra", nargs=argparse.REMAINDER, help="after --, flags passed to every CLI run")
    args = p.parse_args(argv)
    args.extra = [a for a in args.extra if a != "--"]
    if not args.report_only:
        # Configurations of one environment and method share their evaluation program (its shapes do not
        # depend on the number of demos), so a persistent cache compiles it once.
        import jax
        from jax.experimental.compilation_cache import compilation_cache

        saved = {k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir",
                                                     "jax_persistent_cache_min_compile_time_secs")}
        jax.config.update("jax_compilation_cache_dir", os.path.join(args.out, ".jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
        compilation_cache.reset_cache()  # (re)initialised with this directory at the next compile
        try:
            done = run_grid(args)
        finally:  # main() may run inside another program (the tests): leave its JAX config as it was
            for k, v in saved.items():
                jax.config.update(k, v)
            compilation_cache.reset_cache()
        print(f"{len(done)} configurations finished under {args.out} by this call")
    if args.report or args.report_only:
        report(args.out, args.report or os.path.join(args.out, "report"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
