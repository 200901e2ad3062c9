"""The versions of the libraries whose code shapes a run's state and numbers, for config.json and resume.

A checkpoint holds the whole training carry, Brax's environment state included, so its layout depends on
more than nail_jax: MuJoCo MJX 4.2 added arrays to its `Data` that 4.1 did not have, and a carry written
under one cannot be read under the other. Runs record these versions when they start; a resume compares
them with the installed ones, to name the change when a checkpoint no longer fits and to warn when one
still fits but the numbers may differ from an uninterrupted run.
"""
from __future__ import annotations

from importlib import metadata

# Distributions, as pip names them: the project, JAX and its compiler, the networks and optimisers, and
# the physics (absent ones are recorded as None: the point-mass tasks need no Brax).
LIBRARIES = ("nail_jax", "jax", "jaxlib", "flax", "optax", "brax", "mujoco", "mujoco-mjx")


def library_versions() -> dict[str, str | None]:
    """{distribution: installed version, or None where it is not installed} for every name in LIBRARIES."""
    out = {}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def version_changes(recorded: dict | None, installed: dict | None = None) -> dict[str, tuple]:
    """{library: (recorded version, installed version)} for the libraries whose installed version differs
    from `recorded` (a run's config.json "versions"); {} when nothing was recorded (runs from before
    versions were kept)."""
    if not recorded:
        return {}
    installed = library_versions() if installed is None else installed
    return {name: (recorded[name], installed.get(name)) for name in sorted(recorded)
            if recorded[name] != installed.get(name)}


def describe_changes(changes: dict[str, tuple]) -> str:
    """"mujoco 4.1.0 -> 4.2.0; mujoco-mjx 4.1.0 -> 4.2.0" for `version_changes`' result."""
    return "; ".join(f"{name} {old} -> {new}" for name, (old, new) in changes.items())


def pin_command(changes: dict[str, tuple]) -> str:
    """`pip install name==version ...` that restores the recorded versions of the changed libraries ("" when
    none can be pinned: nail_jax itself, or a library the run did not have)."""
    pins = [f"{name}=={old}" for name, (old, _) in changes.items() if name != "nail_jax" and old]
    return "pip install " + " ".join(pins) if pins else ""
