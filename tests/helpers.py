"""Small synthetic datasets, and ways to run long programs at full optimisation, for the tests."""
import os
import re
import subprocess
import sys

import jax
import numpy as np

from nail_jax import data
from tests.conftest import LEGACY_EMITTERS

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
    """`jax.jit` at XLA's full backend optimisation, for the tests whose program runs for seconds (the
    learning runs). conftest compiles everything else at level 0, which suits programs that run for
    milliseconds but made, e.g., the online NAIL learning test's program run 45 s instead of 11 s."""
    return jax.jit(fun, compiler_options={"xla_backend_optimization_level": 2}, **kwargs)


# conftest's legacy CPU fusion emitters, where this XLA has them; `DEFAULT_EMITTERS` (compiler_options for one
# jit) undoes them for the tests that hold two different programs to float32 rounding: the default emitters
# round a scan and a while loop over the same BC steps alike (1e-6 after 1500 steps), the legacy ones do not
# (1e-4).
DEFAULT_EMITTERS = {"xla_cpu_use_fusion_emitters": True} if LEGACY_EMITTERS in os.environ.get("XLA_FLAGS", "") else {}


def run_module_long(module, args, **kwargs) -> subprocess.CompletedProcess:
    """`python -m module *args` in a fresh process at XLA's full backend optimisation (for CLI runs that
    train for seconds; see `jit_long_run`), with the rest of conftest's environment. Output is captured."""
    flags = re.sub(r"--xla_backend_optimization_level=\S+", "", os.environ.get("XLA_FLAGS", "")).split()
    env = dict(os.environ, XLA_FLAGS=" ".join(flags + ["--xla_backend_optimization_level=2"]))
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, env=env, cwd=_ROOT,
                          **kwargs)


def run_planted_divergence(program, plant, num_seeds=3):
    """The divergence guard's test bench, offline and online alike: init `num_seeds` seeds of `program`
    (vmapped), let `plant(carry, scale)` make seed 1 overflow float32 by scaling some weights by
    `scale` ([seeds]: 1e19 for seed 1, 1 elsewhere), then run every chunk from the planted and from the
    untouched carry. Returns (m0, planted carry, (reference carry, metrics), (planted run's carry, metrics))."""
    init = jax.jit(jax.vmap(program.init, in_axes=(0, None)))
    chunk = jax.jit(jax.vmap(program.chunk, in_axes=(0, None)))
    carry, m0 = init(jax.random.split(jax.random.key(0), num_seeds), program.data)
    planted = plant(carry, np.where(np.arange(num_seeds) == 1, 1e19, 1.0).astype(np.float32))
    c_ref, c_bad = carry, planted
    for _ in range(program.num_chunks):
        c_ref, m_ref = chunk(c_ref, program.data)
        c_bad, m_bad = chunk(c_bad, program.data)
    return m0, planted, (c_ref, m_ref), (c_bad, m_bad)


def scale_per_seed(tree, scale):
    """Every leaf of `tree` ([seeds, ...]) times `scale` [seeds], broadcast over the trailing axes."""
    return jax.tree.map(lambda x: x * scale.reshape((-1,) + (1,) * (x.ndim - 1)), tree)
