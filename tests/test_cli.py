"""Tiny end-to-end runs of each offline CLI on the CPU, and the CLI's error messages."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from experiments.common import run
from nail_jax import data
from tests.helpers import synthetic_dataset

TINY = ["--num-seeds=2", "--num-demos=4", "--iterations=2", "--eval-every=1", "--eval-episodes=2",
        "--episode-length=20", "--hidden", "16", "16", "--batch-size=16", "--bc-patience=2"]
ALGO_FLAGS = {
    "onail": ["--critic-steps=10", "--actor-steps=20", "--bc-max-steps=100"],
    "valuedice": ["--bc-max-steps=100"],
    "bc": ["--actor-steps=50"],
}
SUMMARY_FIELDS = {"algorithm", "env", "num_seeds", "num_demos", "per_seed_final_return", "final_return_mean",
                  "final_return_ci95", "expert_return", "random_return", "normalized_score", "wall_time_s",
                  "compile_time_s", "device"}


@pytest.mark.parametrize("algorithm", ["onail", "valuedice", "bc"])
def test_cli_tiny_run_writes_all_outputs(tmp_path, algorithm, capsys):
    out = tmp_path / "run"
    rc = run(algorithm, "", ["--env=pointmass", f"--output-dir={out}"] + TINY + ALGO_FLAGS[algorithm])
    assert rc == 0
    for f in ("config.json", "metrics.csv", "curve.png", "summary.json", "policy.msgpack"):
        assert (out / f).stat().st_size > 0, f
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_FIELDS <= set(summary)
    assert summary["algorithm"] == algorithm and summary["num_seeds"] == 2 and summary["num_demos"] == 4
    assert len(summary["per_seed_final_return"]) == 2 and np.isfinite(summary["final_return_mean"])
    assert summary["device"] == "CPU" and summary["compile_time_s"] > 0 and summary["cpu"].endswith(" cores")
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("algorithm,env,seed,eval_index,gradient_steps,return_stochastic,return_deterministic")
    assert len(rows) == 1 + 2 * 3  # 2 seeds x (initial + 2 evaluations)
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr()
    assert "compiled in" in printed.out and "device CPU" in printed.out
    # off a terminal, progress is one plain line per evaluation, not a bar's carriage returns
    lines = [ln for ln in printed.err.splitlines() if ln.startswith(f"{algorithm} ")]
    assert [ln.split()[1] for ln in lines] == ["1/2", "2/2"] and "\r" not in printed.err, printed.err
    # the run refuses to overwrite itself without --overwrite
    assert run(algorithm, "", ["--env=pointmass", f"--output-dir={out}"] + TINY + ALGO_FLAGS[algorithm]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_saved_policy_loads_and_acts(tmp_path):
    from nail_jax.io import load_policy

    out = tmp_path / "run"
    assert run("bc", "", ["--env=pointmass", f"--output-dir={out}"] + TINY + ALGO_FLAGS["bc"]) == 0
    act = load_policy(str(out / "policy.msgpack"), seed_index=1)
    a = np.asarray(act(np.zeros(4, np.float32), deterministic=True))
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)
    # the wrong file, a seed the run lacks, a cut copy: errors that name the problem and the fix
    from nail_jax.errors import NailError

    with pytest.raises(NailError, match=r"seed_index: expected an integer in \[0, 2\).*Fix: pass --seed-index"):
        load_policy(str(out / "policy.msgpack"), seed_index=2)
    with pytest.raises(NailError, match="policy: expected a file written by .*Fix: pass a run's policy.msgpack, not"):
        load_policy(str(out / "checkpoint.msgpack"))
    (tmp_path / "cut.msgpack").write_bytes((out / "policy.msgpack").read_bytes()[:100])
    with pytest.raises(NailError, match="policy: expected a complete msgpack file, found an unreadable .*Fix:"):
        load_policy(str(tmp_path / "cut.msgpack"))
    with pytest.raises(NailError, match="policy: expected .* to exist, found no file"):
        load_policy(str(tmp_path / "none.msgpack"))


def _write(tmp_path, name, ds):
    path = str(tmp_path / name)
    data.save(ds, path)
    return path


@pytest.mark.parametrize("case, pattern", [
    ("obs_dim", "dim 4 \\(the environment's observation size\\), found dim 5"),
    ("nan", "expected finite values"),
    ("action_bounds", "values in \\[-1, 1\\]"),
    ("unknown_env", "env: expected one of"),
    ("too_many_demos", "num_demos: expected 1 <= num_demos <= 6"),
    ("eval_env_of_bundled_demos", "--eval-env: expected no other environment than the bundled demos' own"),
])
def test_cli_errors_name_the_problem(tmp_path, capsys, case, pattern):
    ds = synthetic_dataset(num_traj=6, obs_dim=4)
    env_arg = None
    extra = []
    if case == "obs_dim":
        env_arg = _write(tmp_path, "d.npz", synthetic_dataset(obs_dim=5))
    elif case == "nan":
        obs = ds.transitions.obs.copy()
        obs[2, 2] = np.nan
        env_arg = _write(tmp_path, "d.npz", data.Dataset(ds.transitions._replace(obs=obs), ds.metadata))
    elif case == "action_bounds":
        act = ds.transitions.action * 3.0
        env_arg = _write(tmp_path, "d.npz", data.Dataset(ds.transitions._replace(action=act), ds.metadata))
    elif case == "unknown_env":
        env_arg = "antt"
    elif case == "eval_env_of_bundled_demos":  # used to be ignored without a word
        env_arg, extra = "pointmass", ["--eval-env=ant"]
    elif case == "too_many_demos":
        env_arg = _write(tmp_path, "d.npz", ds)
        extra = ["--num-demos=7"]
    rc = run("onail", "", [f"--env={env_arg}", f"--output-dir={tmp_path / 'out'}"] + extra)
    assert rc == 2
    err = capsys.readouterr().err
    assert "Fix:" in err
    import re
    assert re.search(pattern, err), err


@pytest.mark.parametrize("flag", ["--num-envs=0", "--rollout-length=-3", "--env-steps=0", "--eval-every=0",
                                  "--episode-length=0"])
def test_online_cli_refuses_counts_below_one_when_parsing(tmp_path, capsys, flag):
    """Count flags are checked as they are parsed: --num-envs=0 used to end in a ZeroDivisionError, and
    --env-steps=0 or --eval-every=0 silently ran the defaults."""
    from experiments.online_common import build_parser

    with pytest.raises(SystemExit) as e:
        run("nail", "", ["--env=pointmass", f"--output-dir={tmp_path / 'out'}", flag],
            parser=build_parser("nail", ""))
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag.split('=')[0]}: expected a positive integer, found '{flag.split('=')[1]}'" in err
    assert "Fix: pass 1 or more" in err and not (tmp_path / "out").exists()


@pytest.mark.parametrize("module, flag", [("onail", "--seed=-1"), ("onail", "--hidden=0"), ("bc", "--bc-patience=0"),
                                          ("nail", "--disc-steps=0"), ("nail", "--warmup-steps=-1"),
                                          ("paper_offline", "--seed=-1"), ("make_experts", "--seed=-2"),
                                          ("offline_throughput", "--seeds=0"), ("profile_offline", "--seeds=0")])
def test_cli_refuses_bad_seeds_and_counts_when_parsing(tmp_path, capsys, module, flag):
    """Every CLI's and benchmark's seed (numpy refuses negative ones deep inside the loader) and count flags are
    checked by argparse: a one-line error naming the flag, status 2, nothing written."""
    from benchmarks import offline_throughput, profile_offline
    from experiments import common, make_experts, online_common, paper_offline

    name, value = flag.split("=")
    parse = {"onail": common.build_parser("onail", "").parse_args, "bc": common.build_parser("bc", "").parse_args,
             "nail": online_common.build_parser("nail", "").parse_args, "make_experts": make_experts.main,
             "paper_offline": lambda argv: paper_offline.main(["--out", str(tmp_path / "out")] + argv[1:]),
             "offline_throughput": lambda argv: offline_throughput.main(argv[1:] + ["--out", str(tmp_path / "out")]),
             "profile_offline": lambda argv: profile_offline.main(argv[1:] + ["--out", str(tmp_path / "out")])}[module]
    with pytest.raises(SystemExit) as e:
        parse(["--env=pointmass", flag])
    assert e.value.code == 2
    what = "a non-negative integer" if value.startswith("-") else "a positive integer"
    err = capsys.readouterr().err
    assert f"argument {name}: expected {what}, found '{value}'. Fix: pass" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("algorithm", ["onail", "valuedice", "bc"])
def test_offline_cli_without_flags_keeps_the_library_defaults(algorithm):
    import nail_jax as nj
    from experiments import common

    config = common.make_config(algorithm, common.build_parser(algorithm, "").parse_args(["--env=pointmass"]),
                                nj.load_demos("pointmass"))
    bc = nj.BCConfig()
    fields = ["batch_size", "patience", "lr", "weight_decay", "eval_interval_steps"]
    fields += ["max_steps"] if algorithm != "bc" else []  # BC's max_steps is --iterations blocks of steps
    for field in fields:
        assert getattr(config.bc, field) == getattr(bc, field), field
    assert config.scan_unroll == nj.TrainConfig.scan_unroll
    if algorithm != "bc":
        algo = nj.offline.ALGORITHMS[algorithm][0]()
        for field in ("batch_size", "gamma", "gradient_penalty_weight", "critic_lr", "actor_lr"):
            assert getattr(config.algo, field) == getattr(algo, field), field


def test_cli_help_describes_every_flag():
    out = subprocess.run([sys.executable, "-m", "experiments.onail", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for flag in ("--env", "--num-seeds", "--num-demos", "--iterations", "--critic-steps", "--actor-steps",
                 "--eval-every", "--backend", "--output-dir", "--seed"):
        assert flag in out


def test_offline_benchmark_and_roofline_tiny_modes_write_their_tables(tmp_path, capsys):
    from benchmarks.offline_throughput import main
    from benchmarks.roofline import analytic_flops, floor_bytes, main as roofline, xla_flops

    out = tmp_path / "bench.json"
    # one sweep in bf16 with a float32 variant: both dtypes' rows for the roofline below, from one set of compiles
    main(["--tiny", "--algorithms", "onail", "--compute-dtype", "bfloat16", "--variant-dtypes", "float32",
          "--out", str(out)])
    saved = json.loads(out.read_text())
    modes = {(r["algorithm"], r["seeds"], r["mode"]) for r in saved["rows"]}
    assert ("onail", 2, "fused") in modes and ("onail", 2, "loop") in modes and ("onail", 2, "sequential") in modes
    assert ("onail", 2, "fused precision=tensorfloat32") in modes and ("onail", 2, "fused unroll=2") in modes
    assert all(r["rate"] > 0 for r in saved["rows"]) and saved["device"] == "CPU" and saved["cpu"].endswith(" cores")
    assert saved["xla_flags"] == os.environ.get("XLA_FLAGS", "")  # which XLA flags the rates were measured under
    assert "seed-updates/s" in capsys.readouterr().out
    # --compute-dtype sets the sweep's dtype, and the variants that name no dtype of their own keep it
    assert {(r["seeds"], r["mode"], r["compute_dtype"]) for r in saved["rows"]} == {
        *((s, m, "bfloat16") for s in (1, 2) for m in ("fused", "loop", "sequential")),
        *((2, m, "bfloat16") for m in ("fused precision=tensorfloat32", "fused unroll=2")),
        (2, "fused dtype=float32", "float32")}

    r = roofline(["--tiny", "--throughput", str(out), "--out", str(tmp_path / "roofline.json")])
    assert all(row["tflops"] > 0 for row in r["matmul"]) and r["achieved"]
    # the memory side: every setting the throughput rows used, XLA's traffic above the no-fusion-can-avoid floor
    mem = r["memory"]
    assert mem["bandwidth_bytes_per_s"] > 0 and {(t["compute_dtype"], t["pi_tilde_tables"]) for t in mem["rows"]} \
        >= {("float32", mem["default_tables"]), ("bfloat16", mem["default_tables"])}
    assert all(t["bytes_per_update"] > t["floor_bytes_per_update"] > 0 for t in mem["rows"])
    assert all(a["fraction_of_bandwidth"] > 0 for a in r["achieved"] if a["seeds"] == 2)
    # hand count at ant's dims: pi 27-256-256-16 and Q 35-256-256-1 with biases; the actor step reads its
    # gradient and Adam state 8 x 4 B per policy parameter, the frozen critic once, 256 states of 27 floats
    fb = floor_bytes(27, 8, [256, 256], 256)
    assert (fb["policy_params"], fb["critic_params"]) == (77_072, 75_265)
    assert fb["actor_step"] == 32 * 77_072 + 4 * 75_265 + 256 * 4 * 27
    assert floor_bytes(27, 8, [256, 256], 256, 2, tables=True)["actor_step"] == \
        32 * 77_072 + 2 * 75_265 + 256 * 4 * (27 + 16)
    # At the paper's sizes the layer-size FLOPs agree with XLA's own count of the compiled steps (the model
    # ignores elementwise work, a few percent there; it dominates only in tiny networks).
    f, fx = analytic_flops(27, 8, [256, 256], 256), xla_flops(27, 8, [256, 256], 256)
    for k in ("critic_step", "actor_step"):
        assert abs(f[k] - fx[k]) / fx[k] < 0.05
    assert f["policy_forward_per_sample"] == 2 * (27 * 256 + 256 * 256 + 256 * 16)  # hand count, ant dims
    assert f["critic_forward_per_sample"] == 2 * (35 * 256 + 256 * 256 + 256)
    # with the pi~ tables no step runs pi~ (one forward per batch row in the actor step, two in the critic step)
    ft = analytic_flops(27, 8, [256, 256], 256, table_rows_per_step=0.0)
    assert f["actor_step"] - ft["actor_step"] == 256 * f["policy_forward_per_sample"]
    assert f["critic_step"] - ft["critic_step"] == 2 * 256 * f["policy_forward_per_sample"]


def test_profile_tiny_mode_writes_a_trace_it_can_summarise(tmp_path):
    from benchmarks.profile_offline import main

    rec = main(["--tiny", "--trace-json-only", "--out", str(tmp_path)])
    assert rec["seed_updates_per_s"] > 0 and rec["steps"] == 6
    assert json.loads((tmp_path / "run.json").read_text())["phases"] == {"critic": 2, "actor": 4}
    assert list(tmp_path.rglob("*.trace.json.gz")) and not list(tmp_path.rglob("*.xplane.pb"))
    out = main(["--summarise", str(tmp_path)])  # the CPU's trace has no device lines, but it must parse
    assert out["run"]["steps"] == 6


def test_online_benchmark_tiny_mode_writes_its_table(tmp_path, capsys):
    from benchmarks.online_throughput import main

    out = tmp_path / "online.json"
    main(["--tiny", "--algorithms", "nail", "--seeds", "2", "--out", str(out)])
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert {r["mode"] for r in rows} == {"full"} and result["args"]["modes"] == ["full"]  # the record says what ran
    assert all(r["env_steps_per_s"] > 0 and r["updates_per_s"] > 0 and r["compile_s"] > 0 for r in rows)
    assert all(r["eval_s"] > 0 and r["eval_episodes"] == 2 for r in rows)  # tiny mode times an evaluation too
    assert "env steps/s" in capsys.readouterr().out


def test_cpu_cholesky_benchmark_tiny_mode_times_both_lowerings(tmp_path, capsys):
    from benchmarks.cpu_cholesky import main

    out = tmp_path / "cholesky.json"
    main(["--tiny", "--out", str(out)])
    result = json.loads(out.read_text())
    assert result["status"] == {"lapack": "ok", "nail_jax": "ok"}
    assert {(r["lowering"], r["kind"], r["n"], r["batch"]) for r in result["rows"]} == {
        ("lapack", "op", 3, 4), ("nail_jax", "op", 3, 4)}
    assert all(r["matrices_per_s"] > 0 and r["compile_s"] > 0 for r in result["rows"])
    assert "op n=3 batch=4" in capsys.readouterr().out


def test_benchmark_timer_threads_the_state_and_refuses_no_repeats():
    from benchmarks.timing import median_seconds

    calls = []
    state, sec = median_seconds(lambda s: calls.append(s) or s + 1, 0, repeats=3)
    assert calls == [0, 1, 2, 3] and state == 4 and sec >= 0  # one warm-up, then each call gets the last state
    with pytest.raises(ValueError, match="at least one"):
        median_seconds(lambda s: s, 0, repeats=0)


def test_online_benchmark_refuses_no_repeats_before_compiling(capsys):
    from benchmarks.online_throughput import main

    with pytest.raises(SystemExit):
        main(["--tiny", "--repeats", "0"])
    assert "--repeats must be 1 or more" in capsys.readouterr().err


def test_paper_grid_runs_resumes_per_configuration_and_reports(tmp_path, capsys):
    from experiments.paper_offline import main

    out, rep = tmp_path / "grid", tmp_path / "report"
    argv = ["--preset", "smoke", "--envs", "pointmass", "absent_env", "--methods", "bc", "--num-demos", "4",
            "--num-seeds", "2", "--no-ablation", "--out", str(out)]
    assert main(argv) == 0
    assert (out / "bc-pointmass-4demos" / "summary.json").exists()
    assert "skip bc-absent_env-4demos" in capsys.readouterr().err  # no bundled demos: skipped, named
    mtime = (out / "bc-pointmass-4demos" / "summary.json").stat().st_mtime
    assert main(argv + ["--report", str(rep)]) == 0  # finished configurations are not rerun
    assert (out / "bc-pointmass-4demos" / "summary.json").stat().st_mtime == mtime
    rows = json.loads((rep / "results.json").read_text())
    assert rows[0]["algorithm"] == "bc" and rows[0]["num_demos"] == 4 and (rep / "pointmass.png").exists()
    assert (rep / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| pointmass | 4 | bc | 2 |" in (rep / "results.md").read_text()

    # Two pending numbers of demos train in one call (--group-demos, the default): 1 and 2 here, next to 4.
    capsys.readouterr()
    grouped = argv[:8] + ["1", "2", "4"] + argv[9:]
    assert main(grouped) == 0
    assert "== bc-pointmass-1-2demos: python -m experiments.bc --env=pointmass --num-demos 1 2 " in \
        capsys.readouterr().out
    for k in (1, 2):  # each member is a complete run folder of its own configuration
        s = json.loads((out / f"bc-pointmass-{k}demos" / "summary.json").read_text())
        assert s["num_demos"] == k and s["members"] == ["1demos", "2demos"] and s["num_seeds"] == 2
        assert (out / f"bc-pointmass-{k}demos" / "metrics.csv").exists()
    assert (out / "bc-pointmass-4demos" / "summary.json").stat().st_mtime == mtime
    assert main(grouped + ["--report", str(rep)]) == 0
    assert "| pointmass | 2 | bc | 2 |" in (rep / "results.md").read_text()
    assert "(one call for 2)" in (rep / "results.md").read_text()
    rows = [r for r in json.loads((rep / "results.json").read_text()) if r["num_demos"] == 4]

    # The report outlives the grid folder: its archived run files and its earlier rows come back.
    assert (rep / "runs" / "bc-pointmass-4demos" / "metrics.csv").exists()
    legacy = {**rows[0], "name": "bc-pointmass-16demos", "num_demos": 16, "final_return_mean": -1.5}
    (rep / "results.json").write_text(json.dumps(rows + [legacy]))
    shutil.rmtree(out)
    assert main(["--report-only", "--out", str(out), "--report", str(rep)]) == 0
    again = {r["name"]: r for r in json.loads((rep / "results.json").read_text())}
    assert again["bc-pointmass-4demos"] == rows[0] and again["bc-pointmass-16demos"]["final_return_mean"] == -1.5
    assert "| pointmass | 16 | bc | 2 |" in (rep / "results.md").read_text()


def test_paper_comparison_judges_by_non_overlapping_intervals():
    from experiments.paper_offline import comparison_table, configurations, verdict

    names = [c[0] for c in configurations(["bc", "valuedice", "onail"], ["hopper"], [1, 4, 16, 50], [50])]
    assert len(names) == 13 and [n for n in names if "few-updates" in n] == ["onail-hopper-50demos-few-updates"]

    assert verdict((0.9, 0.05), (0.7, 0.1)) == "wins" and verdict((0.7, 0.1), (0.9, 0.05)) == "loses"
    assert verdict((0.8, 0.1), (0.75, 0.1)) == "ties"
    row = lambda m, v, sc: {"env": "hopper", "num_demos": 4, "algorithm": m, "variant": v,
                            "normalized_score": sc, "normalized_score_ci95": 0.02}
    lines = comparison_table([row("onail", "paper", 0.9), row("bc", "paper", 0.5), row("onail", "few-updates", 0.95)])
    assert lines[2] == "| hopper | 4 | wins (0.90 vs 0.50) | not run | loses (0.90 vs 0.95) |"


def test_deferred_eval_cli_fills_every_evaluation_and_survives_resume(tmp_path, capsys, monkeypatch):
    # (that the returns equal in-loop evaluation is tested on make_train in test_offline)
    import experiments.common as common

    flags = ["--env=pointmass", "--deferred-eval"] + TINY + ALGO_FLAGS["onail"]
    late = tmp_path / "late"
    assert run("onail", "", [f"--output-dir={late}"] + flags) == 0
    assert "evaluation points x 2 seeds in one rollout" in capsys.readouterr().out
    rows = [r.split(",") for r in (late / "metrics.csv").read_text().strip().splitlines()[1:]]
    assert len(rows) == 2 * 3 and np.all(np.isfinite([[float(x) for x in r[5:8]] for r in rows]))
    assert not (late / "eval_snapshots").exists()  # removed once their returns are written
    assert run("onail", "", ["--resume", str(late), "--iterations=6"]) == 2  # so it cannot be extended
    assert "found none: the run finished and removed them" in capsys.readouterr().err

    class StopAfterFirstChunk:  # as if SIGTERM arrived during the first chunk
        signum = 15

        def install(self):
            return self

        def restore(self):
            pass

    cut = tmp_path / "cut"
    with monkeypatch.context() as m:
        m.setattr(common, "_StopFlag", StopAfterFirstChunk)
        assert run("onail", "", [f"--output-dir={cut}", "--keep-eval-policies"] + flags) == 130
    assert sorted(p.name for p in (cut / "eval_snapshots").iterdir()) == ["00000.msgpack", "00001.msgpack"]
    assert sorted(p.name for p in (cut / "eval_policies").iterdir()) == ["00000.msgpack", "00001.msgpack"]
    monkeypatch.setattr(common, "CPU_DEFERRED_EVAL_ENVS", 4)  # one point (2 seeds x 2 episodes) per rollout

    class StopOnceAPointIsEvaluated(StopAfterFirstChunk):  # as if SIGTERM arrived during the deferred rollouts
        @property
        def signum(self):
            return 15 if list((cut / "eval_snapshots").glob("returns-*.npz")) else None

    with monkeypatch.context() as m:
        m.setattr(common, "_StopFlag", StopOnceAPointIsEvaluated)
        capsys.readouterr()
        assert run("onail", "", ["--resume", str(cut)]) == 130  # trains the last chunk, then stops mid-evaluation
    assert "during the deferred evaluation, after 1 of its 3 points" in capsys.readouterr().err
    assert not (cut / "summary.json").exists()
    assert [p.name for p in (cut / "eval_snapshots").glob("returns-*.npz")] == ["returns-00000-00000.npz"]
    assert run("onail", "", ["--resume", str(cut)]) == 0  # reads the saved snapshots and returns back
    printed = capsys.readouterr().out
    assert "2 of 3 evaluation points left" in printed and "in 2 rollouts of 1 points" in printed
    assert (cut / "metrics.csv").read_text() == (late / "metrics.csv").read_text()
    # a fresh run over it (--overwrite) must not take an earlier run's saved returns for its own
    (cut / "eval_snapshots").mkdir()
    zeros = np.zeros((2, 3))
    np.savez(cut / "eval_snapshots" / "returns-00000-00002.npz", points=np.arange(3), stochastic=zeros,
             deterministic=zeros, seconds=1.0)
    assert run("onail", "", [f"--output-dir={cut}", "--overwrite"] + flags) == 0
    assert (cut / "metrics.csv").read_text() == (late / "metrics.csv").read_text()

    # --keep-eval-policies (kept through the resume): every point's policy, loadable as policy.msgpack is
    from nail_jax.io import load_policy

    assert sorted(p.name for p in (cut / "eval_policies").iterdir()) == [f"0000{i}.msgpack" for i in range(3)]
    obs = np.linspace(-1, 1, 2 * 4, dtype=np.float32).reshape(2, 4)  # point mass: 4-dim states
    mode = lambda path, seed: np.asarray(load_policy(str(path), seed)(obs, deterministic=True))
    for seed in (0, 1):
        np.testing.assert_array_equal(mode(cut / "eval_policies" / "00002.msgpack", seed),
                                      mode(cut / "policy.msgpack", seed))
        assert not np.allclose(mode(cut / "eval_policies" / "00000.msgpack", seed), mode(cut / "policy.msgpack", seed))


def test_concurrent_compile_gives_the_same_program_and_the_benchmark_times_the_variants(tmp_path, capsys):
    import jax

    from benchmarks.compile_time import main
    from experiments import common
    from nail_jax import sharding as sh

    flags = ["--env=pointmass"] + TINY + ALGO_FLAGS["bc"]
    args = common.build_parser("bc", "").parse_args(flags)
    program = common.setup_offline("bc", args).program
    mesh = sh.seed_mesh(sh.choose_devices(2, None))
    keys = jax.random.split(jax.random.key(0), 2)
    outs = []
    for concurrent in (False, True):
        c = common.compile_program(program, keys, program.data, mesh, concurrent)
        assert c.concurrent == concurrent and c.total_s >= c.lower_s > 0
        carry, _ = c.init(keys, program.data)
        outs.append(jax.tree.map(np.asarray, c.chunk(carry, program.data)[1]))
    jax.tree.map(np.testing.assert_array_equal, *outs)

    out = tmp_path / "compile.json"
    other = " ".join(["--env=pointmass"] + TINY + ALGO_FLAGS["bc"] + ["--num-seeds=1"])  # last one wins
    # (the sequential compile is the one measured in-process above; each variant costs a fresh process)
    assert main(["--algorithm", "bc", "--variants", "autotune-cache",
                 "--cache-other-flags", other, "--out", str(out), "--"] + flags) == 0
    rows = json.loads(out.read_text())
    assert [r["variant"] for r in rows] == ["autotune-cache-fill", "autotune-cache-reuse", "autotune-cache-other"]
    assert all(r["total_s"] > r["lower_s"] > 0 and r["device"] == "CPU" for r in rows)
    assert rows[-1]["flags"] == other.split() and "autotune_cache_dir=" in rows[-1]["xla_flags"]
    assert "total s" in capsys.readouterr().out


def test_device_strings_of_benchmarks_and_summaries_agree_on_a_gpu(monkeypatch):
    """roofline.py matches a throughput JSON to its own run by `device_kind()`; summaries carry `device_name()`."""
    import types

    import jax

    from experiments.common import device_kind, device_name

    assert device_kind() == device_name() == "CPU"
    gpu = types.SimpleNamespace(platform="gpu", device_kind="NVIDIA H100 80GB HBM3")
    monkeypatch.setattr(jax, "devices", lambda *a: [gpu])
    assert device_kind() == "NVIDIA H100 80GB HBM3" and device_name() == "GPU NVIDIA H100 80GB HBM3"


def test_divergence_is_reported_when_it_happens_and_in_the_summary(capsys):
    """The CLIs' divergence reports: a warning once per newly diverged seed while the run goes on (saying when
    every seed is lost), and summary.json's {seed: step} map with a warning at the end."""
    from collections import namedtuple

    from experiments.common import divergence_warning, diverged_seeds

    M = namedtuple("M", "diverged_at")
    healthy, one, both = M(np.array([-1, -1])), M(np.array([-1, 640])), M(np.array([320, 640]))
    assert divergence_warning(healthy, healthy, 1) is None and divergence_warning(one, one, 2) is None
    assert divergence_warning(healthy, one, 3).startswith("warning: seed(s) [1] diverged")
    assert "before evaluation 3" in divergence_warning(healthy, one, 3)
    assert divergence_warning(healthy, one, 3).endswith("the others go on")
    assert "seed(s) [0]" in divergence_warning(one, both, 4) and "every seed has now diverged" in \
        divergence_warning(one, both, 4)
    history = M(np.array([[-1, -1, -1], [-1, -1, 640]]))  # [seeds, evaluation points]
    assert diverged_seeds(history, "env step") == {"1": 640}
    assert "(seed: env step): {'1': 640}. Fix: lower the learning rates" in capsys.readouterr().err
    assert diverged_seeds(M(np.full((2, 3), -1)), "gradient step") == {} and not capsys.readouterr().err
