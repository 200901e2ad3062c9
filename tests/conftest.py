import os

# Tests run on the CPU; keep XLA from grabbing all cores' worth of threads per process.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
