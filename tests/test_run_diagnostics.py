"""The docs/ scripts that read a finished online run back (docs/run_checkpoint.py and the diagnostics built on it)
on a tiny NAIL run of the point mass, so that they cannot rot: the run's state comes back whole,
docs/prior_tail.py's decomposition of the policy step's prior matches the formula its docstring states, and
docs/reward_features.py reads the agent's latest rows; and docs/episode_lengths.py's account of an episode's end."""
import sys
from pathlib import Path

import numpy as np

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_prior_tail_reads_a_bce_prior_run_and_its_prior_is_the_floored_formula(tmp_path, monkeypatch, capsys):
    from experiments.online_common import main

    monkeypatch.syspath_prepend(str(DOCS))
    import prior_tail
    import prior_weight
    import run_checkpoint

    out = tmp_path / "run"
    # A feature floor of 0 nats sits inside the tiny policy's spread of log pi~, so both branches of the floor occur.
    rc = main("nail", "", ["--env=pointmass", "--num-seeds=2", "--env-steps=2000", "--num-envs=8",
                           "--rollout-length=25", "--policy-steps=20", "--disc-steps=5", "--hidden", "16", "16",
                           "--batch-size=32", "--buffer-size=2000", "--eval-every=5", "--eval-episodes=2",
                           "--estimator=bce-prior", "--prior-weight-init=1", "--prior-feature-floor=0",
                           "--prior-weight-min=0.5", f"--output-dir={out}"])
    assert rc == 0
    run = run_checkpoint.load(str(out))
    assert run.env_step == 8 * 25 * 10 + 8 * run.experiment.program.config.warmup_steps
    terms = prior_tail.seed_terms(run, rows=256)
    assert len(terms) == 2
    for t in terms:
        w, lp = float(t["w"]), t["lp"]
        assert w >= 0.5 and 0.0 < float(t["below"]) < 1.0
        # prior = log pi~ - w max(log pi~, floor): (1 - w) log pi~ above the floor, log pi~ + w |floor| below
        np.testing.assert_allclose(t["prior"], np.where(lp < 0.0, lp, (1.0 - w) * lp), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(t["unfloored"], (1.0 - w) * lp, rtol=1e-6)
        assert np.isfinite(t["q_err"]) and np.all(np.isfinite(t["penalty"])) and np.all(np.isfinite(t["q_next"]))
    prior_weight.main([str(out)])
    printed = capsys.readouterr().out
    assert "seed 0: w = " in printed and "seed 1: w = " in printed
    # docs/reward_features.py on the same run: the agent's latest rows, and r's change per feature set to the
    # expert's mean, which moving nothing (a feature already at the expert's mean) would leave at 0
    import reward_features

    d = run.experiment.program.data
    for t in reward_features.seed_terms(run, rows=64):
        assert t["obs"].shape == (64, 4) and t["gain"].shape == (4,) and np.all(np.isfinite(t["gain"]))
        np.testing.assert_allclose(t["z_agent"], (t["obs"].mean(0) - d.obs_mean) / d.obs_std, rtol=1e-4, atol=1e-4)
        assert np.isfinite(np.corrcoef(t["r_agent"], t["true_reward"])[0, 1])
        assert t["lp_agent"].shape == (64,) and t["lp_expert"].shape == (64,) and np.all(np.isfinite(t["lp_agent"]))
    reward_features.main([str(out), "", "64"])
    printed = capsys.readouterr().out
    assert "seed 1: r on the agent's rows" in printed and "log pi~(a|s): median" in printed
    for m in ("prior_tail", "prior_weight", "reward_features", "run_checkpoint"):
        sys.modules.pop(m)


def test_episode_lengths_names_which_side_of_the_healthy_range_an_episode_ended(monkeypatch):
    from types import SimpleNamespace

    monkeypatch.syspath_prepend(str(DOCS))
    import episode_lengths

    env = SimpleNamespace(unwrapped=SimpleNamespace(_healthy_z_range=(0.2, 1.0)))
    q = np.zeros(15)
    for z, side in [(1.04, "above"), (0.13, "below"), (0.6, "inside")]:
        q[2] = z  # ant's free joint: x, y, z
        assert f"torso z {z:.3f}: {side}" in episode_lengths.end_cause(env, "ant", q)
    q[1] = 0.5  # hopper's torso height is its rootz, qpos[1]
    assert ": below the healthy range" in episode_lengths.end_cause(
        SimpleNamespace(unwrapped=SimpleNamespace(_healthy_z_range=(0.7, float("inf")))), "hopper", q)
