"""Interruption: a run killed mid-way resumes from its checkpoint to the same result as an uninterrupted
run; SIGTERM checkpoints and exits cleanly; outputs are never half-written."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from flax import serialization

from experiments.common import run
from experiments.resume import load_resume_checkpoint, restore_metrics
from nail_jax import checkpoint
from nail_jax.errors import NailError
from nail_jax.versions import library_versions

ARGS = ["--env=pointmass", "--num-seeds=2", "--num-demos=4", "--iterations=12", "--eval-every=1",
        "--eval-episodes=2", "--episode-length=20", "--hidden", "16", "16", "--batch-size=16",
        "--critic-steps=50", "--actor-steps=600", "--bc-max-steps=100", "--bc-patience=2"]


def _chunks_done(path):
    try:
        with open(path, "rb") as f:
            return serialization.msgpack_restore(f.read())["extra"]["chunks_done"]
    except Exception:
        return 0


def _start(out, args=ARGS):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "experiments.onail", f"--output-dir={out}"] + args,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _wait_for_checkpoint(proc, path, at_least, timeout=240):
    t0 = time.time()
    while _chunks_done(path) < at_least:
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout
        time.sleep(0.2)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert run("onail", "", [f"--output-dir={out}"] + ARGS) == 0
    return out


def _same_results(a, b):
    ra = (a / "metrics.csv").read_text()
    rb = (b / "metrics.csv").read_text()
    assert ra == rb
    assert (a / "policy.msgpack").read_bytes() == (b / "policy.msgpack").read_bytes()


def test_resume_points_the_run_at_its_folder_however_the_folder_was_spelled(tmp_path):
    """config.json keeps the flags as typed: `--output-dir D` (two tokens), `--output-dir=D`, or an
    abbreviation argparse took (`--output D`, `--overw`). A resume drops them and their value, and only them
    (`--seed 3` and a negative `--entropy-floor -6` stay), and points the run at the folder it resumes."""
    from experiments.common import build_parser
    from experiments.resume import resume_argv

    run_dir = str(tmp_path)
    rest = ["--env=pointmass", "--seed", "3", "--critic-steps=5"]
    for spelled in (["--output-dir", "old"], ["--output-dir=old"], ["--output", "old", "--overw"],
                    ["--overwrite", "--output-d=old"]):
        argv = rest[:2] + spelled + rest[2:]
        (tmp_path / "config.json").write_text(json.dumps({"algorithm": "onail", "argv": argv}))
        parser = build_parser("onail", "")
        resumed = resume_argv(run_dir, "onail", parser)
        assert resumed == rest + [f"--output-dir={run_dir}"], (spelled, resumed)
        assert parser.parse_args(resumed).output_dir == run_dir
    from experiments.online_common import build_parser as online_parser

    argv = ["--env=pointmass", "--entropy-floor", "-6", "--output-dir", "old"]
    (tmp_path / "config.json").write_text(json.dumps({"algorithm": "nail", "argv": argv}))
    assert resume_argv(run_dir, "nail", online_parser("nail", "")) == argv[:3] + [f"--output-dir={run_dir}"]


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path, reference):
    out = tmp_path / "run"
    proc = _start(out)
    _wait_for_checkpoint(proc, out / "checkpoint.msgpack", 2)
    proc.kill()  # SIGKILL: no chance to clean up
    proc.wait()
    assert not (out / "summary.json").exists() and _chunks_done(out / "checkpoint.msgpack") < 12
    assert run("onail", "", ["--resume", str(out)]) == 0
    _same_results(reference, out)
    assert json.loads((out / "summary.json").read_text())["num_seeds"] == 2


@pytest.mark.slow
def test_killed_run_of_several_datasets_resumes_to_the_uninterrupted_result(tmp_path):
    # One compiled call for 2 and 4 demos: its checkpoint holds both members' seeds on one flat axis, and the
    # resumed run must write each member's folder as the uninterrupted run does.
    args = [a for a in ARGS if not a.startswith("--num-demos")] + ["--num-demos", "2", "4"]
    ref, out = tmp_path / "ref", tmp_path / "run"
    assert run("onail", "", [f"--output-dir={ref}", "--keep-eval-policies"] + args) == 0
    for member in ("2demos", "4demos"):  # each member's points in its own folder, with its own normaliser
        kept = sorted((ref / member / "eval_policies").iterdir())
        last, final = (serialization.msgpack_restore(f.read_bytes())
                       for f in (kept[-1], ref / member / "policy.msgpack"))
        assert len(kept) == 13 and not (ref / "eval_policies").exists()
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(last), jax.tree.leaves(final)))
    proc = _start(out, args)
    _wait_for_checkpoint(proc, out / "checkpoint.msgpack", 2)
    proc.kill()
    proc.wait()
    assert not (out / "summary.json").exists() and _chunks_done(out / "checkpoint.msgpack") < 12
    assert run("onail", "", ["--resume", str(out)]) == 0
    for member in ("2demos", "4demos"):
        _same_results(ref / member, out / member)
    members = json.loads((out / "summary.json").read_text())["members"]
    assert [members[m]["num_demos"] for m in ("2demos", "4demos")] == [2, 4]
    assert members == json.loads((ref / "summary.json").read_text())["members"]


@pytest.mark.slow
def test_sigterm_checkpoints_and_exits_cleanly(tmp_path, reference):
    out = tmp_path / "run"
    proc = _start(out)
    _wait_for_checkpoint(proc, out / "checkpoint.msgpack", 1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "--resume" in err and not (out / "summary.json").exists()
    rows = (out / "metrics.csv").read_text().splitlines()  # the partial curve: a header, then seeds x evaluations
    assert len(rows) >= 1 + 2 * 2 and rows[0].startswith("algorithm,env,seed,eval_index"), rows[:3]
    assert run("onail", "", ["--resume", str(out)]) == 0
    _same_results(reference, out)


def test_checkpoint_errors(tmp_path):
    import jax.numpy as jnp

    with pytest.raises(NailError, match="no file"):
        checkpoint.load(str(tmp_path / "none.msgpack"), {})
    checkpoint.save(str(tmp_path / "c.msgpack"), {"w": jnp.ones(3)})
    blob = (tmp_path / "c.msgpack").read_bytes()
    (tmp_path / "t.msgpack").write_bytes(blob[:-5])
    with pytest.raises(NailError, match="truncated"):
        checkpoint.load(str(tmp_path / "t.msgpack"), {"w": jnp.ones(3)})
    with pytest.raises(NailError, match="expected shape"):
        checkpoint.load(str(tmp_path / "c.msgpack"), {"w": jnp.ones(4)})
    with pytest.raises(NailError, match="expected 2 arrays .* found 1: it was written by another configuration, "
                                        "another version of nail_jax"):  # e.g. a carry that gained a field
        checkpoint.load(str(tmp_path / "c.msgpack"), {"w": jnp.ones(3), "diverged_at": jnp.zeros(())})
    assert run("onail", "", ["--resume", str(tmp_path / "nowhere")]) == 2


def test_resume_names_the_library_versions_that_changed(tmp_path, reference, capsys):
    """A run records its library versions; a resume whose checkpoint no longer fits names the library that
    changed since and the pin that restores it (MJX 4.2 added arrays to the environment state that 4.1's
    checkpoints lack); one that still fits warns that the rest may differ."""
    import jax.numpy as jnp

    assert json.loads((reference / "config.json").read_text())["versions"] == library_versions()
    path = str(tmp_path / "c.msgpack")
    checkpoint.save(path, {"w": jnp.ones(3)})
    recorded = dict(library_versions(), **{"mujoco-mjx": "0.0.1"})
    grown = {"w": jnp.ones(3), "mjx_field": jnp.zeros(())}
    with pytest.raises(NailError, match=r"started with other library versions \(mujoco-mjx 0\.0\.1 -> .*Fix: pip "
                                        r"install mujoco-mjx==0\.0\.1, then resume again, or start the run afresh"):
        load_resume_checkpoint(checkpoint.load, path, grown, recorded)
    with pytest.raises(NailError, match="another configuration"):  # nothing recorded (an older run): as before
        load_resume_checkpoint(checkpoint.load, path, grown, None)
    capsys.readouterr()
    carry, _ = load_resume_checkpoint(checkpoint.load, path, {"w": jnp.ones(3)}, recorded)
    np.testing.assert_array_equal(carry["w"], np.ones(3))
    assert "warning: resuming on other library versions than the run started with (mujoco-mjx 0.0.1 ->" in \
        capsys.readouterr().err
    load_resume_checkpoint(checkpoint.load, path, {"w": jnp.ones(3)}, library_versions())
    assert capsys.readouterr().err == ""

    # Through the CLI: a checkpoint that fits resumes with one warning; one that does not fails before compiling.
    run_dir = tmp_path / "run"
    shutil.copytree(reference, run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    (run_dir / "config.json").write_text(json.dumps(dict(cfg, versions=recorded)))
    assert run("onail", "", ["--resume", str(run_dir)]) == 0
    assert capsys.readouterr().err.count("warning: resuming on other library versions") == 1
    checkpoint.save(str(run_dir / "checkpoint.msgpack"), {"w": jnp.ones(3)})
    assert run("onail", "", ["--resume", str(run_dir)]) == 2
    out, err = capsys.readouterr()
    assert "mujoco-mjx 0.0.1 ->" in err and "compiled in" not in out, (out, err)


def test_interrupted_online_run_resumes_and_extends_to_the_uninterrupted_result(tmp_path, monkeypatch, capsys):
    """An online run's checkpoint holds the replay buffer, the environments' states, the discriminator, pi~
    and the keys: a run of 800 env steps stopped by SIGTERM after its first evaluation and resumed with
    `--env-steps=1200` must write the uninterrupted 1200-step run's curve and policy byte for byte (the length
    sets only how many chunks run), and record the new length for a plain resume. (The signal is sent from
    inside the run's first write of metrics.csv, so the stop falls at the same evaluation every time.)"""
    from experiments import common
    from experiments.online_common import main

    args = ["--env=pointmass", "--num-seeds=2", "--env-steps=1200", "--num-envs=4", "--rollout-length=25",
            "--warmup-steps=25", "--policy-steps=20", "--disc-steps=4", "--hidden", "16", "16", "--batch-size=32",
            "--buffer-size=2000", "--eval-every=4", "--eval-episodes=2"]
    ref, out = tmp_path / "ref", tmp_path / "run"
    assert main("nail", "", [f"--output-dir={ref}"] + args) == 0
    write, sent = common.nio.atomic_write_text, []

    def write_then_signal(path, text):
        write(path, text)
        if path.endswith("metrics.csv") and not sent:
            sent.append(path)
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(common.nio, "atomic_write_text", write_then_signal)
    short = [a.replace("--env-steps=1200", "--env-steps=800") for a in args]
    assert main("nail", "", [f"--output-dir={out}"] + short) == 130
    monkeypatch.undo()
    assert _chunks_done(out / "checkpoint.msgpack") == 1 and not (out / "summary.json").exists()
    capsys.readouterr()
    assert main("nail", "", ["--resume", str(out), "--env-steps", "1200"]) == 0
    assert "resuming from evaluation 1/3" in capsys.readouterr().out
    _same_results(ref, out)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train_config"]["iterations"] == 12 and "--env-steps 1200" in cfg["command"]
    assert [(c["at_evaluation"], c["iterations_before"], c["iterations_after"]) for c in cfg["length_changes"]] == \
        [(1, 8, 12)] and "--env-steps=800" in cfg["length_changes"][0]["command_before"]
    assert main("nail", "", ["--resume", str(out), "--env-steps=400"]) == 2  # shorter than what was trained
    assert "expected --env-steps of at least 1200, the length of the 3 evaluation intervals this run has " \
           "trained, found a length of 400. Fix: pass --env-steps=1200 or more" in capsys.readouterr().err


def test_a_resume_takes_only_a_new_length_and_pins_the_evaluation_cadence(tmp_path, reference, capsys):
    """Beside --resume, only the length (online --env-steps, offline --iterations) and the per-process
    --distributed flags are taken; any other flag is refused by name, since the checkpoint holds a state of
    the recorded flags. A new length keeps the run's own --eval-every, whose online default would follow it.
    A recorded configuration that the recorded flags no longer give (a default changed since) is refused
    before compiling."""
    import nail_jax as nj
    from experiments import online_common
    from experiments.resume import resume_argv

    argv = ["--env=pointmass", "--env-steps=800", "--num-envs=4", "--rollout-length=25", "--output-dir=old"]
    (tmp_path / "config.json").write_text(json.dumps({"algorithm": "nail", "argv": argv,
                                                      "train_config": {"eval_every": 2}}))
    parser = online_common.build_parser("nail", "")
    run_dir = str(tmp_path)
    longer = resume_argv(run_dir, "nail", parser, ["--resume", run_dir, "--env-st", "1600", "--process-id=1"])
    assert longer == argv[:1] + argv[2:4] + ["--eval-every=2", "--env-st", "1600", "--process-id=1",
                                             f"--output-dir={run_dir}"]
    args = parser.parse_args(longer)
    config = online_common.make_config("nail", args, "pointmass", nj.load_demos("pointmass"), 2)
    assert (config.iterations, config.eval_every) == (16, 2)  # unpinned, 1600 steps would evaluate every 1
    assert resume_argv(run_dir, "nail", parser, ["--resume", run_dir]) == argv[:4] + [f"--output-dir={run_dir}"]
    with pytest.raises(NailError, match=r"expected no flags but the run's length \(--env-steps\) beside --resume, "
                                        r"found --seed 3 --hidden 8 8: .* Fix: drop them"):
        resume_argv(run_dir, "nail", parser, ["--seed", "3", "--resume", run_dir, "--hidden", "8", "8"])

    run_dir = tmp_path / "run"
    shutil.copytree(reference, run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    cfg["train_config"]["algo"]["critic_lr"] *= 2
    (run_dir / "config.json").write_text(json.dumps(cfg))
    capsys.readouterr()
    assert run("onail", "", ["--resume", str(run_dir), "--iterations=13"]) == 2
    out, err = capsys.readouterr()
    assert "now give another configuration than the run started with (algo.critic_lr: " in err, err
    assert "compiled in" not in out
    # A finished run extended by one evaluation keeps its curve and adds the point.
    cfg["train_config"]["algo"]["critic_lr"] /= 2
    (run_dir / "config.json").write_text(json.dumps(cfg))
    assert run("onail", "", ["--resume", str(run_dir), "--iterations=13"]) == 0
    assert "resuming from evaluation 12/13" in capsys.readouterr().out
    before, after = ((d / "metrics.csv").read_text().splitlines() for d in (reference, run_dir))
    assert len(after) == len(before) + 2 and set(before) < set(after)  # 2 seeds
    assert json.loads((run_dir / "summary.json").read_text())["gradient_steps"] == \
        json.loads((reference / "summary.json").read_text())["gradient_steps"] + 650


def test_a_checkpoint_written_before_a_metric_was_added_restores_it_as_nan():
    from nail_jax.online import OnlineMetrics
    point = {f: np.arange(4.0) for f in OnlineMetrics._fields if f != "prior_weight"}  # a 4-seed point of old
    m = restore_metrics(OnlineMetrics, point)
    assert np.all(np.isnan(m.prior_weight)) and m.prior_weight.shape == (4,)
    np.testing.assert_array_equal(m.entropy, np.arange(4.0))
