"""The mujoco backend (`nail_jax.envs.host_physics`): Brax's tasks with MuJoCo's C engine stepping them on the
host. Its steps must agree with MJX's, it must run Brax's MJX solver options, and a CLI run must go through
it end to end."""
import json

import jax
import numpy as np
import pytest

import nail_jax as nj
from experiments.common import run
from tests.test_cli import ALGO_FLAGS, TINY


@pytest.mark.slow
def test_benchmark_tiny_mode_shows_the_two_backends_agree(tmp_path, capsys):
    """Hopper, 10 random-action steps from the same reset states, MJX against the C engine: observations and
    rewards equal up to float32 rounding (2e-6 measured), and the expert's 20-step returns too."""
    from benchmarks.host_physics import main

    out = tmp_path / "host.json"
    main(["--tiny", "--out", str(out)])
    mjx, host = json.loads(out.read_text())["rows"]
    assert (mjx["backend"], host["backend"]) == ("mjx", "mujoco") and host["env_steps_per_s"] > 0
    assert host["first_steps_max_obs_diff"] < 1e-4 and host["first_steps_max_reward_diff"] < 1e-4, host
    assert abs(host["return_mean"] - mjx["return_mean"]) < 1e-2, (host, mjx)
    assert "| hopper | mujoco |" in capsys.readouterr().out


def test_ant_runs_brax_mjx_solver_options_and_resets_to_unit_quaternions():
    """Brax sets ant's MJX solver (Newton, 1 iteration, 4 line-search steps, no Euler damping) on its System,
    not on the MjModel it keeps: the C engine must run those. MJX's reset normalises the free joint's
    quaternion, which Brax's reset noise leaves off unit length: the C engine's reset must too."""
    env = nj.envs.make_env("ant", "mujoco")
    raw = env.unwrapped
    opt, sys_opt = raw.host_physics_model.opt, raw.sys.opt
    assert (opt.iterations, opt.ls_iterations, int(opt.solver)) == (1, 4, 2)
    assert opt.disableflags == int(sys_opt.disableflags) and raw.sys.mj_model.opt.iterations == 4  # Brax's own
    assert opt.timestep == raw.sys.mj_model.opt.timestep  # float64 kept where the two agree
    assert env.observation_size == 27 and env.action_size == 8
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 3))
    quat = np.asarray(states.pipeline_state.q)[:, 3:7]
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(states.obs)[:, :13], np.asarray(states.pipeline_state.q)[:, 2:])
    with pytest.raises(nj.errors.ConfigError, match="backend: expected one of"):
        nj.envs.make_env("ant", "mujocoo")


@pytest.mark.slow
def test_offline_cli_evaluates_on_the_mujoco_backend(tmp_path):
    out = tmp_path / "run"
    argv = ["--env=hopper", "--backend=mujoco", "--deferred-eval", f"--output-dir={out}"] + TINY + ALGO_FLAGS["bc"]
    assert run("bc", "", argv) == 0
    assert json.loads((out / "config.json").read_text())["backend"] == "mujoco"
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["per_seed_final_return"]) == 2 and np.all(np.isfinite(summary["per_seed_final_return"]))
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2 * 3 and "nan" not in ",".join(r.split(",")[5] for r in rows[1:])
