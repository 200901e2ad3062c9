"""The expert pipeline in miniature on the point mass: SAC training, the saved expert, demonstrations with
their metadata, and regeneration from the saved parameters."""
import json

import numpy as np

from experiments.make_experts import main
from nail_jax import data


def test_sac_expert_pipeline_and_regeneration(tmp_path):
    out = tmp_path / "experts"
    common = ["--env=pointmass", "--num-trajectories=3", "--episode-length=50", f"--output-dir={out}"]
    assert main(common + ["--trainer=sac", "--env-steps=10200", "--num-envs=2", "--eval-every=100",
                          "--updates-per-iteration=3"]) == 0
    log = [json.loads(line) for line in (out / "pointmass_sac_log.jsonl").read_text().splitlines()]
    # 100 iterations of 2 env steps after the 10,000-step warm-up, 3 gradient steps each
    assert len(log) == 2 and log[-1]["env_steps"] == 10200 and log[-1]["gradient_steps"] == 300
    ds = data.load(str(out / "pointmass.npz"))
    m = ds.metadata
    assert m["expert_training"]["trainer"] == "sac" and m["expert_training"]["train_env_steps"] == 10200
    assert m["num_trajectories"] == 3 and len(ds) == 150 and "random_return" in m
    np.testing.assert_allclose(np.bincount(ds.transitions.episode_id, weights=ds.transitions.reward),
                               m["trajectory_returns"], rtol=1e-5)
    # regenerate from the shipped parameters, same seed: the same demonstrations
    regen = tmp_path / "regen.npz"
    assert main(common + [f"--from-params={out / 'pointmass_expert.msgpack'}", f"--output={regen}"]) == 0
    again = data.load(str(regen))
    for a, b in zip(ds.transitions, again.transitions):
        np.testing.assert_array_equal(a, b)


def test_training_record_splits_a_resumed_log_by_device():
    """An expert trained partly on a GPU and resumed on a CPU says how many steps and seconds ran where."""
    from experiments.make_experts import device_segments

    log = [{"env_steps": 5, "wall_s": 40.0, "device": "H100"}, {"env_steps": 10, "wall_s": 50.0, "device": "H100"},
           {"env_steps": 15, "wall_s": 900.0, "device": "CPU"}, {"env_steps": 20, "wall_s": 1900.0},
           {"env_steps": 25, "wall_s": 1910.0, "device": "H100"}]
    assert device_segments(log) == [
        {"device": "H100", "chunks": 2, "env_steps": 10, "wall_s": 50.0},
        {"device": "CPU", "chunks": 2, "env_steps": 10, "wall_s": 1850.0},
        {"device": "H100", "chunks": 1, "env_steps": 5, "wall_s": 10.0}]


def test_make_experts_errors_are_one_line(tmp_path, capsys):
    """Bad input to the expert CLI gives the other CLIs' one-line `error:` and status 2, not a traceback."""
    assert main(["--env=antt"]) == 2
    assert "error: env: expected one of" in capsys.readouterr().err
    assert main(["--env=hopper", f"--from-params={tmp_path / 'none.msgpack'}"]) == 2
    assert "error: policy: expected" in capsys.readouterr().err
