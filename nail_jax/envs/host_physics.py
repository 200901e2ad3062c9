"""Brax's MuJoCo tasks with their physics stepped by MuJoCo's C engine on the host: `backend="mujoco"`.

Why: on a CPU, MJX is slow. A walker2d step of 200 environments took 215 ms on the 2-core CPU machine
(1.07 ms an environment), the C engine 4.7 ms on two threads (24 us an environment); a 1000-step
evaluation of 10 seeds x 20 episodes drops from minutes to seconds, and so does the rollout's compile
(XLA has no solver to compile). On a GPU keep MJX: its batch of thousands costs about what one costs.

Only the physics changes. The task's own code (reset noise, observation, reward, termination) is Brax's,
unchanged: `pipeline_init` and `pipeline_step` are replaced by a `jax.pure_callback` into `mujoco.mj_forward`
and `mujoco.mj_step` on the same MjModel, with Brax's solver options for MJX copied onto it (ant's one
Newton iteration, for example). The pipeline state carries what these tasks read (`q`, `qd`, the body
frames `x.pos` / `x.rot`) and the solver's warm start, which MJX carries too, so one step matches MJX's
to float32 rounding (tests/test_host_physics.py); over an episode the chaotic dynamics grow that rounding
into a different trajectory, as a larger batch does on MJX (docs/reliability.md, "Determinism").

Differences a user may meet: the callback runs on the host, so this backend serves CPU runs (on a GPU each
step would copy the states to the host and back); MuJoCo's C engine resets an environment whose state has
diverged (with a warning) where MJX would carry NaN; only tasks without actuator activations are supported
(the four here have none); with seeds sharded over several devices (`--devices`), XLA gathers every shard's
states to one device for the callback (it warns of a "full rematerialization"), which gives the same results.
"""
from __future__ import annotations

import copy
import enum
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from nail_jax.errors import ConfigError

Array = jax.Array

# Brax's MJX solver options that a task may set on its System (ant: Newton, 1 iteration, 4 line-search
# steps, no Euler damping) without touching the MjModel it keeps; the C engine must run with them.
_OPTION_FIELDS = ("timestep", "iterations", "ls_iterations", "tolerance", "ls_tolerance", "impratio", "gravity",
                  "density", "viscosity", "magnetic", "wind", "jacobian", "cone", "disableflags", "enableflags",
                  "integrator", "solver")


@struct.dataclass
class Frames:
    """Body frames in the world, the world body excluded (as Brax's `x`)."""
    pos: Array  # [num_bodies - 1, 3]
    rot: Array  # [num_bodies - 1, 4] quaternions (w, x, y, z)


@struct.dataclass
class HostPhysicsState:
    """The pipeline state of a host-physics task: what Brax's MuJoCo tasks read, and the warm start."""
    q: Array  # [nq]
    qd: Array  # [nv]
    x: Frames
    qacc_warmstart: Array  # [nv] the constraint solver's warm start, carried from step to step as MJX does


class _Engine:
    """MuJoCo's C engine on a batch of states: one MjData per worker thread, the batch split among them
    (mj_step releases the GIL, so the threads run in parallel)."""

    def __init__(self, mj_model, n_frames: int, threads: int):
        self.model, self.n_frames, self.threads = mj_model, n_frames, threads
        self.nbody = mj_model.nbody
        self._local = threading.local()
        # Always worker threads, never the caller's: run on XLA's callback thread itself, mj_step crashed
        # with a segmentation fault (seen with batches too small to split); on the pool's threads it does not.
        self._pool = ThreadPoolExecutor(threads)

    def _data(self):
        import mujoco

        d = getattr(self._local, "data", None)
        if d is None:
            d = self._local.data = mujoco.MjData(self.model)
        return d

    def run(self, q, qd, warm, ctrl, step: bool):
        """From states q [..., nq], qd [..., nv], warm [..., nv] and controls ctrl [..., nu]: with `step`,
        n_frames steps at constant control, else only the forward pass of the given state (quaternions
        normalised, as MJX's init returns them). Returns (q, qd, warm, xpos [..., nbody - 1, 3],
        xquat [..., nbody - 1, 4]) in float32."""
        import mujoco

        lead = q.shape[:-1]
        q, qd, warm, ctrl = (np.asarray(a, np.float64).reshape(-1, a.shape[-1]) for a in (q, qd, warm, ctrl))
        B = q.shape[0]
        out = (np.empty_like(q), np.empty_like(qd), np.empty_like(warm),
               np.empty((B, self.nbody - 1, 3)), np.empty((B, self.nbody - 1, 4)))

        def work(lo, hi):
            d, m = self._data(), self.model
            for b in range(lo, hi):
                d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = q[b], qd[b], warm[b]
                if step:
                    d.ctrl[:] = ctrl[b]
                    mujoco.mj_step(m, d, self.n_frames)
                else:
                    mujoco.mj_normalizeQuat(m, d.qpos)
                    mujoco.mj_forward(m, d)
                for o, v in zip(out, (d.qpos, d.qvel, d.qacc_warmstart, d.xpos[1:], d.xquat[1:])):
                    o[b] = v

        edges = np.linspace(0, B, min(self.threads, B) + 1).astype(int)
        for f in [self._pool.submit(work, lo, hi) for lo, hi in zip(edges[:-1], edges[1:])]:
            f.result()
        return tuple(o.reshape(lead + o.shape[1:]).astype(np.float32) for o in out)


def _callback(engine: _Engine, q, qd, warm, ctrl, step: bool) -> HostPhysicsState:
    nb = engine.nbody - 1
    lead = q.shape[:-1]
    shapes = tuple(jax.ShapeDtypeStruct(s, jnp.float32) for s in
                   (q.shape, qd.shape, qd.shape, lead + (nb, 3), lead + (nb, 4)))
    q, qd, warm, xpos, xquat = jax.pure_callback(
        lambda *a: engine.run(*a, step=step), shapes, q, qd, warm, ctrl, vmap_method="broadcast_all")
    return HostPhysicsState(q=q, qd=qd, x=Frames(pos=xpos, rot=xquat), qacc_warmstart=warm)


def host_physics(brax_env, threads: int | None = None):
    """A copy of the Brax MuJoCo task `brax_env` (built for the MJX backend, unwrapped) whose physics runs
    on MuJoCo's C engine through a host callback, on `threads` threads (default: the machine's cores, at
    most 8). Its `reset` and `step` are the task's own and stay jit- and vmap-able."""
    system = brax_env.sys
    mj_model = getattr(system, "mj_model", None)
    if mj_model is None:
        raise ConfigError(f"{type(brax_env).__name__} has no MjModel; the mujoco backend needs a Brax MuJoCo "
                          "task built with backend='mjx'")
    if mj_model.na:
        raise ConfigError(f"{type(brax_env).__name__} has {mj_model.na} actuator activations, which the mujoco "
                          "backend does not carry; use --backend=mjx")
    model = copy.deepcopy(mj_model)
    for name in _OPTION_FIELDS:
        value = getattr(system.opt, name)
        value = np.asarray(int(value) if isinstance(value, enum.Enum) else value)
        if np.array_equal(value, np.asarray(getattr(model.opt, name)).astype(value.dtype)):
            continue  # keep the model's value: float64 where Brax's System holds it in float32
        setattr(model.opt, name, value.item() if value.ndim == 0 else value)
    n_frames = int(round(float(brax_env.dt) / float(system.opt.timestep)))
    assert math.isclose(n_frames * float(system.opt.timestep), float(brax_env.dt), rel_tol=1e-5)
    engine = _Engine(model, n_frames, threads or min(8, os.cpu_count() or 1))
    nu, nv = model.nu, model.nv

    def pipeline_init(q, qd, act=None, ctrl=None):
        if act is not None and jnp.size(act):
            raise ConfigError("the mujoco backend carries no actuator activations")
        zeros = jnp.zeros(q.shape[:-1] + (nv,), jnp.float32)
        return _callback(engine, q, qd, zeros, jnp.zeros(q.shape[:-1] + (nu,), jnp.float32), step=False)

    def pipeline_step(state: HostPhysicsState, action):
        return _callback(engine, state.q, state.qd, state.qacc_warmstart, action, step=True)

    env = copy.copy(brax_env)
    env.pipeline_init, env.pipeline_step = pipeline_init, pipeline_step
    env.host_physics_model = model  # the MjModel the C engine steps, Brax's MJX solver options on it
    return env
