import os
import subprocess
import sys

import pytest

# Tests run on the CPU; keep XLA from grabbing all cores' worth of threads per process.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Headless MuJoCo rendering uses EGL where the library exists (it must be chosen before mujoco is first
# imported); elsewhere the render test skips with the reason.
import ctypes.util  # noqa: E402

if ctypes.util.find_library("EGL"):
    os.environ.setdefault("MUJOCO_GL", "egl")

# Compiling dominates the suite's time on a CPU, and unit tests run programs for milliseconds: skip LLVM's
# optimisation passes (about a third less CPU time measured on the two slowest tests; results keep their
# semantics). Subprocesses that the tests start inherit the flags.
_FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join([_flags] + [f for f in _FAST_COMPILE if f.split("=")[0] not in _flags]).strip()

# XLA's legacy CPU fusion emitters compile these programs about a third faster than its default MLIR ones
# (the whole suite on 2 cores: 7 min 50 s against 10 min 28 s). An XLA that no longer has the flag aborts on
# it, so one fresh process tries it first, once per session (xdist's workers inherit the result).
LEGACY_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
if LEGACY_EMITTERS.split("=")[0] not in os.environ["XLA_FLAGS"] and "NAIL_JAX_TESTS_XLA_PROBED" not in os.environ:
    _probe_flags = f"{os.environ['XLA_FLAGS']} {LEGACY_EMITTERS}"
    _probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], capture_output=True,
                            env=dict(os.environ, XLA_FLAGS=_probe_flags))
    os.environ["NAIL_JAX_TESTS_XLA_PROBED"] = "1"
    if _probe.returncode == 0:
        os.environ["XLA_FLAGS"] = _probe_flags

# Several tests compile the very same program in different processes (a run, its killed twin, its
# resumption; xdist workers). A compilation cache shared by them, empty at the start of a fresh checkout,
# compiles each such program once.
_cache = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, ".pytest_cache", "jax-compilation-cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.normpath(_cache))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook; without xdist, -n does not exist
def pytest_xdist_auto_num_workers(config):
    """`-n auto` (README's test command) starts one worker more than the cores this process may use. Each
    test's time is mostly compiling, and a worker leaves its core idle between compiles (process starts,
    subprocesses' imports, file I/O): on 2 cores with an empty compilation cache the suite took 8 min 48 s
    with 3 workers against 10 min 49 s with 2 (`python -m pytest -q -n 2`, then `-n 3`, on quiet cores)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores + 1
