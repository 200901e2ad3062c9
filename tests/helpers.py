"""Small synthetic datasets, and ways to run long programs at full optimisation, for the tests."""
import os
import re
import subprocess
import sys

import jax
import numpy as np

from nail_jax import data

# fresh processes run from the repository's root, which `python -m` puts on their path
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def synthetic_dataset(num_traj=6, T=20, obs_dim=4, act_dim=2, seed=0, env="pointmass") -> data.Dataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(num_traj, T + 1, obs_dim)).astype(np.float32)
    act = np.tanh(rng.normal(size=(num_traj, T, act_dim))).astype(np.float32)
    rew = rng.normal(size=(num_traj, T)).astype(np.float32)
    meta = {"env": env, "expert_return_mean": 1.0, "random_return": 0.0, "episode_length": T}
    return data.from_trajectories(obs, act, rew, metadata=meta)


def jit_long_run(fun, **kwargs):
    """`jax.jit` at XLA's full backend optimisation, for the tests whose program runs for seconds (learning
    runs, MJX rollouts). conftest compiles everything else at level 0, which suits programs that run for
    milliseconds but made, e.g., the online NAIL learning test's program run 45 s instead of 11 s."""
    return jax.jit(fun, compiler_options={"xla_backend_optimization_level": 2}, **kwargs)


def run_module_long(module, args, **kwargs) -> subprocess.CompletedProcess:
    """`python -m module *args` in a fresh process at XLA's full backend optimisation (for CLI runs that
    train for seconds; see `jit_long_run`), with the rest of conftest's environment. Output is captured."""
    flags = re.sub(r"--xla_backend_optimization_level=\S+", "", os.environ.get("XLA_FLAGS", "")).split()
    env = dict(os.environ, XLA_FLAGS=" ".join(flags + ["--xla_backend_optimization_level=2"]))
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, env=env, cwd=_ROOT,
                          **kwargs)
