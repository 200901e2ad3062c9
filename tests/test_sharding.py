"""Seed-axis sharding over 4 simulated CPU devices equals the single-device run, in the library and through the
CLI's --devices (one fresh process for both, since the device count is fixed when JAX starts)."""
import json
import os
import subprocess
import sys

import pytest

SCRIPT = r"""
import json, sys
import jax, numpy as np
import nail_jax as nj
from nail_jax import sharding as sh
assert jax.device_count() == 4, jax.devices()
ds = nj.data.select_trajectories(nj.load_demos("pointmass"), 4, seed=0)
env = nj.envs.make_env("pointmass")
cfg = nj.TrainConfig(algorithm="onail", algo=nj.ONAILConfig(hidden=(16, 16), batch_size=8, critic_steps=10, actor_steps=20),
                     bc=nj.BCConfig(hidden=(16, 16), batch_size=8, max_steps=100, eval_interval_steps=50),
                     iterations=2, eval_every=1, eval_episodes=2, episode_length=20)
train = nj.make_train(cfg, ds, env)
keys = jax.random.split(jax.random.key(0), 4)
s1, m1 = sh.run_seeds(train, keys, num_devices=1)
# run_seeds(num_devices=4) before its fetch: the output leaves really live on 4 devices
mesh = sh.seed_mesh(sh.choose_devices(4, 4))
out = jax.jit(jax.vmap(train), out_shardings=sh.seed_sharding(mesh))(sh.shard_seeds(keys, mesh))
n_dev = len(out[1].stochastic_return.sharding.device_set)
s4, m4 = sh.to_host(out)
# the CLI's --devices in the same process: 1 and 4 devices, and a count that does not divide the seeds
from experiments.common import run
args = ["--env=pointmass", "--num-seeds=4", "--num-demos=4", "--iterations=2", "--eval-episodes=2",
        "--episode-length=20", "--hidden", "16", "16", "--batch-size=8", "--critic-steps=10",
        "--actor-steps=20", "--bc-max-steps=100"]
cli = {}
for n in (1, 4, 3):
    out_dir = f"{sys.argv[1]}/d{n}"
    cli[n] = run("onail", "", [f"--devices={n}", f"--output-dir={out_dir}"] + args)
    if cli[n] == 0:
        cli[n] = json.load(open(f"{out_dir}/summary.json"))
print(json.dumps({"n_dev": n_dev,
                  "max_abs_diff": float(np.max(np.abs(m4.stochastic_return - m1.stochastic_return))),
                  "param_diff": float(max(np.max(np.abs(a - b)) for a, b in zip(jax.tree.leaves(s4.policy_params), jax.tree.leaves(s1.policy_params)))),
                  "default_devices": len(sh.choose_devices(10)), "finite": bool(np.all(np.isfinite(m4.stochastic_return))), "cli": cli}))
"""


def _env():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"  # keeps conftest's flags
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.getcwd() + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.slow
def test_sharded_seeds_and_the_devices_flag_equal_single_device(tmp_path):
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True, env=_env())
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["n_dev"] == 4 and r["finite"]
    assert r["max_abs_diff"] < 1e-3 and r["param_diff"] < 1e-4, r
    assert r["default_devices"] == 2  # 10 seeds over 4 devices: the largest count that divides them
    one, four, three = (r["cli"][str(n)] for n in (1, 4, 3))
    assert four["device"].endswith("x4")
    a, b = one["per_seed_final_return"], four["per_seed_final_return"]
    assert max(abs(x - y) for x, y in zip(a, b)) < 1e-3
    assert three == 2 and "devices: expected a divisor of num_seeds=4" in out.stderr
