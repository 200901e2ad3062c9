"""Ecosystem: the Gymnasium adapter (check_env), Gymnasium demonstration collection and evaluation,
Minari and D4RL datasets, orbax checkpoints with resume, loggers, the plot report and rendering."""
import csv
import io
import json
import os
import shutil

import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import nail_jax as nj
from nail_jax import data_formats
from nail_jax.envs.gymnasium import JaxEnv, collect_demonstrations, evaluate, from_env_action, to_env_action


def test_jax_env_passes_gymnasium_check_env():
    env = JaxEnv("pointmass")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (4,)
    for _ in range(99):
        _, _, term, trunc, _ = env.step(np.zeros(2))
        assert not (term or trunc)
    assert env.step(np.zeros(2))[3]  # the 100th step hits the time limit: truncated, not terminated


def test_action_maps_between_box_and_unit_interval():
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 1.0])
    a = np.array([0.5, -1.0])
    np.testing.assert_allclose(to_env_action(a, low, high), [1.0, 0.0])
    np.testing.assert_allclose(from_env_action(to_env_action(a, low, high), low, high), a, atol=1e-6)


def test_collect_save_load_round_trip_keeps_terminated_apart(tmp_path):
    # Pendulum's actions live in [-2, 2]: the dataset stores them in [-1, 1]; it only truncates
    ds = collect_demonstrations("Pendulum-v1", lambda o, k: np.array([0.5]), num_episodes=2, seed=1)
    assert len(ds) == 400 and ds.transitions.truncated.sum() == 2 and not ds.transitions.terminated.any()
    np.testing.assert_allclose(ds.transitions.action, 0.5)
    path = tmp_path / "pendulum.npz"
    nj.data.save(ds, str(path))
    back = nj.data.load(str(path))
    for f in ("obs", "action", "next_obs", "terminated", "truncated", "reward"):
        np.testing.assert_array_equal(getattr(back.transitions, f), getattr(ds.transitions, f))
    np.testing.assert_allclose(back.metadata["trajectory_returns"], ds.metadata["trajectory_returns"])
    # an environment that terminates: CartPole-like termination through the JAX env adapter is covered by
    # the online tests; here a Gymnasium env that ends early
    ds2 = collect_demonstrations("MountainCarContinuous-v0", lambda o, k: np.array([1.0]) * np.sign(o[1] + 1e-6),
                                 num_episodes=1, seed=0, max_steps=400)
    t = ds2.transitions
    assert t.terminated[-1] != t.truncated[-1] and t.terminated.sum() + t.truncated.sum() == 1


def test_evaluate_a_saved_policy_in_gymnasium(tmp_path):
    pm = nj.envs.PointMass()
    policy = nj.networks.TanhGaussianPolicy(2, (8,))
    params = policy.init(jax.random.key(0), np.zeros((1, 4)))
    path = tmp_path / "policy.msgpack"
    nj.io.save_policy(str(path), params, nj.Normalizer.identity(4), 2, (8,))
    act = nj.load_policy(str(path))
    r = evaluate(JaxEnv("pointmass"), act, num_episodes=3, deterministic=True)
    assert r.shape == (3,) and np.all(np.isfinite(r)) and np.all(r < 0)
    expert = evaluate(JaxEnv("pointmass"), lambda o, k, d: pm.expert_action(o), num_episodes=3)
    assert expert.mean() > r.mean()  # the PD expert beats an untrained policy


@pytest.mark.parametrize("flag,value", [("--num-demos", "0"), ("--actor-steps", "-5"), ("--seed", "-1")])
def test_gymnasium_example_refuses_bad_flags_by_name(flag, value, capsys):
    import importlib.util
    path = os.path.join(os.path.dirname(__file__), os.pardir, "examples", "gymnasium_hopper.py")
    spec = importlib.util.spec_from_file_location("gymnasium_hopper_example", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    with pytest.raises(SystemExit) as e:  # refused while parsing, before any demo is collected
        example.main([flag, value])
    assert e.value.code == 2 and f"argument {flag}: expected a" in capsys.readouterr().err


def test_minari_export_and_load_round_trip(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = nj.load_demos("pointmass")
    out = data_formats.export_minari(ds, "nail_jax/pointmass-expert-v0")
    back = nj.data.load(out)  # a Minari folder through the generic loader
    for f in ("obs", "action", "next_obs", "terminated", "truncated", "reward", "episode_id"):
        np.testing.assert_array_equal(getattr(back.transitions, f), getattr(ds.transitions, f))
    assert data_formats.load_minari("nail_jax/pointmass-expert-v0").num_trajectories == 50  # by id
    with pytest.raises(nj.DatasetError, match="exists"):
        data_formats.export_minari(ds, "nail_jax/pointmass-expert-v0")
    minari = pytest.importorskip("minari")  # Minari's own loader reads what we wrote
    m = minari.load_dataset("nail_jax/pointmass-expert-v0")
    assert m.total_episodes == 50 and m.total_steps == len(ds)
    ep = next(m.iterate_episodes())
    first = ds.transitions.episode_id == 0
    np.testing.assert_allclose(ep.observations[:-1], ds.transitions.obs[first])
    np.testing.assert_allclose(ep.actions, ds.transitions.action[first])
    with pytest.raises(nj.DatasetError, match="Minari dataset"):
        data_formats.load_minari("nail_jax/absent-v0")


def _write_d4rl(path, with_next: bool):
    import h5py

    rng = np.random.default_rng(0)
    n = 10
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[3] = True  # episode 0: rows 0-3, ends by termination
    timeouts[9] = True  # episode 1: rows 4-9, ends by the time limit
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["actions"] = np.tanh(rng.normal(size=(n, 2))).astype(np.float32)
        f["rewards"] = np.arange(n, dtype=np.float32)
        f["terminals"], f["timeouts"] = terminals, timeouts
        if with_next:
            f["next_observations"] = obs + 1
    return obs


def test_d4rl_hdf5_mapping(tmp_path):
    obs = _write_d4rl(tmp_path / "a.hdf5", with_next=True)
    ds = nj.data.load(str(tmp_path / "a.hdf5"))
    t = ds.transitions
    assert len(ds) == 10 and t.terminated[3] and t.truncated[9] and t.terminated.sum() == 1
    np.testing.assert_array_equal(t.next_obs, obs + 1)
    np.testing.assert_allclose(ds.metadata["trajectory_returns"], [0 + 1 + 2 + 3, sum(range(4, 10))])
    # without next_observations: s' is the next row; the time-limited last row has no successor and is
    # dropped, so row 8 becomes its episode's (truncated) end
    obs = _write_d4rl(tmp_path / "b.hdf5", with_next=False)
    t = nj.data.load(str(tmp_path / "b.hdf5")).transitions
    assert len(t.obs) == 9
    np.testing.assert_array_equal(t.next_obs[:3], obs[1:4])
    np.testing.assert_array_equal(t.next_obs[4:8], obs[5:9])
    assert t.terminated[3] and t.truncated[8] and t.truncated.sum() == 1
    (tmp_path / "bad.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(nj.DatasetError, match="truncated or not hdf5"):
        nj.data.load(str(tmp_path / "bad.hdf5"))


ARGS = ["--env=pointmass", "--num-seeds=2", "--num-demos=4", "--iterations=2", "--eval-every=1",
        "--eval-episodes=2", "--episode-length=20", "--hidden", "16", "--batch-size=16", "--critic-steps=5",
        "--actor-steps=20", "--bc-max-steps=20", "--bc-patience=2"]


def test_orbax_resume_equals_uninterrupted_and_loggers(tmp_path):
    """Run 2 iterations with orbax checkpoints and TensorBoard; then make the folder look as if the run
    had been killed after iteration 1 (its last checkpoint step and outputs removed) and resume it."""
    from experiments.common import run

    out = tmp_path / "run"
    assert run("onail", "", [f"--output-dir={out}", "--checkpoint-format=orbax", "--tensorboard"] + ARGS) == 0
    ref_csv, ref_policy = (out / "metrics.csv").read_text(), (out / "policy.msgpack").read_bytes()
    steps = sorted(int(d) for d in os.listdir(out / "checkpoint.orbax") if d.isdigit())
    assert steps == [1, 2]
    assert any(f.startswith("events") for f in os.listdir(out / "tensorboard"))
    shutil.rmtree(out / "checkpoint.orbax" / "2")
    for f in ("metrics.csv", "summary.json", "policy.msgpack", "curve.png"):
        os.remove(out / f)
    assert run("onail", "", ["--resume", str(out)]) == 0
    assert (out / "metrics.csv").read_text() == ref_csv
    assert (out / "policy.msgpack").read_bytes() == ref_policy

    # the plot report over this run
    from experiments.plot import main as plot

    assert plot([str(out), "--out", str(tmp_path / "report")]) == 0
    scores = json.loads((tmp_path / "report" / "scores.json").read_text())
    assert scores["aggregate"][0]["algorithm"] == "onail" and (tmp_path / "report" / "curves.png").stat().st_size
    # an ablation's view: the same run under two labels, cut after its first evaluation
    ab = ["--out", str(tmp_path / "ab")]
    assert plot([str(out), str(out), "--labels", "b arm", "a arm", "--last-eval", "1"] + ab) == 0
    per_env = json.loads((tmp_path / "ab" / "scores.json").read_text())["per_env"]
    assert [t["algorithm"] for t in per_env] == ["b arm", "a arm"]  # in the order given, not sorted
    rows = csv.DictReader(io.StringIO(ref_csv))
    first = np.mean([float(r["normalized_score"]) for r in rows if r["eval_index"] == "1"])
    assert per_env[0]["final_score"] == pytest.approx(first) and per_env[0]["final_score"] == per_env[1]["final_score"]
    # a many-seed run set against a shorter one on their shared seeds: only seed 0 is kept
    assert plot([str(out), "--first-seeds", "1", "--last-eval", "1"] + ab) == 0
    seed0 = [float(r["normalized_score"]) for r in csv.DictReader(io.StringIO(ref_csv))
             if r["eval_index"] == "1" and r["seed"] == "0"]
    per_env = json.loads((tmp_path / "ab" / "scores.json").read_text())["per_env"]
    assert per_env[0]["seeds"] == 1 and per_env[0]["final_score"] == pytest.approx(seed0[0])
    with pytest.raises(SystemExit):
        plot([str(out), "--last-eval", "5"] + ab)  # the run has evaluations 0..2 only
    with pytest.raises(SystemExit):
        plot([str(out), "--first-seeds", "3"] + ab)  # the run has 2 seeds
    with pytest.raises(SystemExit):
        plot([str(out), "--labels", "a", "b"] + ab)


def test_iqm_and_bootstrap():
    x = np.array([0.0, 1.0, 2.0, 3.0, 100.0, 5.0, 6.0, 7.0])
    assert nj.stats.iqm(x) == pytest.approx(np.mean([2.0, 3.0, 5.0, 6.0]))  # the outlier 100 is ignored
    v, lo, hi = nj.stats.bootstrap_ci(np.random.default_rng(0).normal(0.5, 0.1, size=(20, 3)))
    assert lo < v < hi and 0.4 < v < 0.6


@pytest.mark.slow
def test_brax_gymnasium_adapter_and_headless_render(tmp_path, capsys):
    env = JaxEnv("hopper", backend="mujoco", episode_length=50)  # the adapter is backend-agnostic; compiles in seconds
    check_env(env, skip_render_check=True)
    try:
        import mujoco

        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except Exception as e:
        pytest.skip(f"no headless OpenGL (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}")
    from experiments import render

    assert render.main([str(tmp_path / "nowhere")]) == 2  # a folder without a run: a one-line error
    assert "RUN_DIR: expected a run folder holding config.json" in capsys.readouterr().err
    act = nj.load_policy(nj.data.bundled_path("hopper").replace(".npz", "_expert.msgpack"))
    qpos, qvel, _, _ = render.rollout_states(env._env, act, jax.random.key(0), 5, True)
    frames = render.render_frames(env._env.sys.mj_model, qpos, qvel, 64, 48)
    assert len(frames) == 5 and frames[0].shape == (48, 64, 3) and frames[0].std() > 0
    render.write_video(frames, str(tmp_path / "r.gif"), 10)
    assert (tmp_path / "r.gif").stat().st_size > 0
