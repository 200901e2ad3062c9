"""Render a rollout of a trained policy to a GIF or MP4 with MuJoCo's renderer, headless.

    python -m experiments.render runs/onail-hopper                       # RUN_DIR/rollout.gif
    python -m experiments.render --policy nail_jax/demos/hopper_expert.msgpack --env=hopper --out hopper.mp4

The policy acts in the Brax environment (MJX, as in training and evaluation); each step's physics state
is drawn by `mujoco.Renderer` from the environment's MuJoCo model, with a camera tracking the torso. It
needs a headless OpenGL: MUJOCO_GL=egl (the default here) or osmesa. MP4 needs imageio with ffmpeg; GIF
needs only Pillow.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import nail_jax as nj  # noqa: E402
from experiments.argtypes import nonnegative_int, positive_int  # noqa: E402
from nail_jax.errors import NailError, describe  # noqa: E402


class Episode(NamedTuple):
    """One rollout: the physics states before each step (qpos [T, nq], qvel [T, nv]), the summed reward, and
    the qpos [nq] after the last step (the terminal state where the episode ended in a `done`)."""
    qpos: np.ndarray
    qvel: np.ndarray
    ret: float
    last_qpos: np.ndarray


def rollout_states(env, act, key, steps: int, deterministic: bool) -> Episode:
    """The `Episode` of one rollout of at most `steps` steps, stopped at the first `done`."""
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    k_reset, key = jax.random.split(key)
    state = reset(k_reset)
    qs, vs, ret = [], [], 0.0
    for _ in range(steps):
        key, k = jax.random.split(key)
        qs.append(np.asarray(state.pipeline_state.q))
        vs.append(np.asarray(state.pipeline_state.qd))
        state = step(state, act(state.obs, None if deterministic else k, deterministic))
        ret += float(state.reward)
        if float(state.done) > 0:
            break
    return Episode(np.stack(qs), np.stack(vs), ret, np.asarray(state.pipeline_state.q))


def render_frames(mj_model, qpos, qvel, width: int, height: int) -> list[np.ndarray]:
    """Render the MuJoCo states (qpos [T, nq], qvel [T, nv]) headlessly to T RGB frames [height, width, 3]."""
    import mujoco

    try:
        renderer = mujoco.Renderer(mj_model, height, width)
    except Exception as e:  # no GL context: say which variable to set
        raise NailError(f"render: MuJoCo could not open a headless OpenGL context with MUJOCO_GL="
                        f"{os.environ.get('MUJOCO_GL')!r} ({e}). Fix: install EGL (libegl1) or OSMesa "
                        "(libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa.") from e
    data = mujoco.MjData(mj_model)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    cam.distance, cam.elevation, cam.azimuth = 3.5, -15.0, 90.0
    frames = []
    for q, v in zip(qpos, qvel):
        data.qpos[:], data.qvel[:] = q, v
        mujoco.mj_forward(mj_model, data)
        renderer.update_scene(data, camera=cam)
        frames.append(renderer.render().copy())
    renderer.close()
    return frames


def write_video(frames: list[np.ndarray], path: str, fps: int) -> None:
    """Write `frames` to `path` atomically: MP4 through imageio-ffmpeg, otherwise a GIF through Pillow."""
    tmp = f"{path}.tmp{os.getpid()}{os.path.splitext(path)[1]}"
    if path.endswith(".mp4"):
        try:
            import imageio.v2 as imageio

            imageio.mimwrite(tmp, frames, fps=fps, format="FFMPEG")
        except Exception as e:
            raise NailError(f"render: writing MP4 needs imageio with ffmpeg ({e}). "
                            "Fix: pip install imageio[ffmpeg], or write a .gif") from e
    else:
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)


def main(argv=None) -> int:
    """Roll out a run's (or a policy file's) policy in its Brax env and write the video."""
    p = argparse.ArgumentParser(prog="python -m experiments.render", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", nargs="?", help="a run folder (its policy.msgpack and config.json)")
    p.add_argument("--policy", default=None, help="a policy .msgpack instead of RUN_DIR's")
    p.add_argument("--env", default=None, help="environment (default: the run's)")
    p.add_argument("--backend", default=None, help="Brax backend (default: the run's, else mjx)")
    p.add_argument("--seed-index", type=nonnegative_int, default=0, help="which seed's policy of a multi-seed run")
    p.add_argument("--steps", type=positive_int, default=300, help="rollout steps (stops early at termination)")
    p.add_argument("--deterministic", action="store_true", help="act with tanh(mean)")
    p.add_argument("--width", type=positive_int, default=320)
    p.add_argument("--height", type=positive_int, default=240)
    p.add_argument("--fps", type=positive_int, default=30)
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--out", default=None, help="output .gif or .mp4 (default RUN_DIR/rollout.gif)")
    args = p.parse_args(argv)
    try:
        cfg = {}
        if args.run_dir:
            path = os.path.join(args.run_dir, "config.json")
            if not os.path.isfile(path):
                raise NailError(describe("RUN_DIR", "a run folder holding config.json", f"no {path!r}",
                                         "pass the --output-dir of a run, or --policy and --env"))
            with open(path) as f:
                cfg = json.load(f)
        policy_path = args.policy or (args.run_dir and os.path.join(args.run_dir, "policy.msgpack"))
        env_name = args.env or cfg.get("env")
        if not policy_path or not env_name:
            raise NailError("render: expected a RUN_DIR, or --policy and --env. Fix: pass one of them.")
        if env_name not in nj.envs.BRAX_ENVS:
            raise NailError(f"render: expected a MuJoCo (Brax) environment among {list(nj.envs.BRAX_ENVS)}, "
                            f"found {env_name!r}, which has no MuJoCo model to draw.")
        env = nj.envs.make_env(env_name, args.backend or cfg.get("backend", "mjx"))
        act = nj.load_policy(policy_path, seed_index=args.seed_index)
        qpos, qvel, ret, _ = rollout_states(env, act, jax.random.key(args.seed), args.steps, args.deterministic)
        frames = render_frames(env.sys.mj_model, qpos, qvel, args.width, args.height)
        out = args.out or os.path.join(args.run_dir or ".", "rollout.gif")
        write_video(frames, out, args.fps)
    except NailError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}: {len(frames)} frames of {env_name}, return {ret:.1f} over those steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
