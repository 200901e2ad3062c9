import os

# Tests run on the CPU; keep XLA from grabbing all cores' worth of threads per process.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Headless MuJoCo rendering uses EGL where the library exists (it must be chosen before mujoco is first
# imported); elsewhere the render test skips with the reason.
import ctypes.util  # noqa: E402

if ctypes.util.find_library("EGL"):
    os.environ.setdefault("MUJOCO_GL", "egl")
