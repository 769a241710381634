"""Renders one episode of a Brax-MJX task to an mp4 with MuJoCo's offscreen renderer.

The rollout runs jitted on the accelerator and records only qpos/qvel; frames are then rendered on
the host from the task's MjModel (OSMesa on CPU machines, EGL on GPU ones).
"""

from __future__ import annotations

import copy
import importlib
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

PolicyFn = Callable[[jax.Array, jax.Array], jax.Array]  # (obs [1, obs], key) -> action [1, act]


def _gl_backend() -> str:
    """Chooses MUJOCO_GL (unless set) and makes mujoco honour it.

    mujoco fixes its GL backend when first imported, and brax imports it long before any video is
    asked for, usually with MUJOCO_GL unset (glfw, which needs a display). So the choice is made
    here and mujoco's GL module is reloaded if it was loaded under another value.
    """
    gpu = jax.default_backend() in ("gpu", "cuda", "rocm")
    os.environ.setdefault("MUJOCO_GL", "egl" if gpu else "osmesa")
    wanted = os.environ["MUJOCO_GL"].lower().strip()
    from mujoco.rendering.classic import gl_context

    if getattr(gl_context, "_MUJOCO_GL", wanted) != wanted:
        importlib.reload(gl_context)  # Renderer looks up gl_context.GLContext at construction
    return wanted


def _make_renderer(model: Any, width: int, height: int) -> Any:
    import mujoco

    backend = _gl_backend()
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise RuntimeError(
            "offscreen rendering needs libosmesa6 (apt-get install libosmesa6) or MUJOCO_GL=egl "
            f"(MUJOCO_GL={backend}: {type(e).__name__}: {first})"
        ) from None


def _rollout(env: Any, policy_fn: PolicyFn, max_steps: int) -> Callable[[jax.Array], Any]:
    """A jitted (key) -> (qpos [T+1, nq], qvel [T+1, nv], frames) of one episode, stopped at the
    first done (or non-finite physics); rows past `frames` are padding."""
    brax_step = jax.vmap(env.brax_env.step)

    def run(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        k_reset, k_pi = jax.random.split(key)
        physics = env.reset(k_reset, 1).physics
        ps = physics.pipeline_state
        qpos = jnp.zeros((max_steps + 1, ps.qpos.shape[-1]), ps.qpos.dtype).at[0].set(ps.qpos[0])
        qvel = jnp.zeros((max_steps + 1, ps.qvel.shape[-1]), ps.qvel.dtype).at[0].set(ps.qvel[0])

        def cond(carry: tuple) -> jax.Array:
            t, _, done, _, _, _ = carry
            return (t < max_steps) & ~done

        def body(carry: tuple) -> tuple:
            t, physics, _, key, qpos, qvel = carry
            key, k_act = jax.random.split(key)
            action = policy_fn(physics.obs, k_act)
            # The raw brax step, not env.step: VecEnv.step auto-resets a finished episode, which
            # would replace the terminal pose we want as the last frame.
            # Cast back to the carry's dtypes: brax returns weak-typed Python-float reward/done.
            new = brax_step(physics, action)
            physics = jax.tree.map(lambda ref, x: jnp.asarray(x, ref.dtype), physics, new)
            ps = physics.pipeline_state
            finite = jnp.isfinite(ps.qpos).all() & jnp.isfinite(ps.qvel).all()
            done = (physics.done[0] > 0.5) | ~finite
            qpos = qpos.at[t + 1].set(jnp.where(finite, ps.qpos[0], qpos[t]))
            qvel = qvel.at[t + 1].set(jnp.where(finite, ps.qvel[0], qvel[t]))
            return t + 1, physics, done, key, qpos, qvel

        init = (jnp.zeros((), jnp.int32), physics, jnp.zeros((), bool), k_pi, qpos, qvel)
        steps, _, _, _, qpos, qvel = jax.lax.while_loop(cond, body, init)
        return qpos, qvel, steps + 1

    return jax.jit(run)


def render_episode(
    env: Any,
    policy_fn: PolicyFn,
    key: jax.Array,
    *,
    out: Path,
    max_steps: int | None = None,
    width: int = 320,
    height: int = 240,
    fps: int | None = None,
    camera: str | int | None = None,
) -> int:
    """Renders one episode of `env` under `policy_fn` to the mp4 `out`; returns the frame count.

    Frames are the initial state plus one per env step, so an episode of T steps (T <= max_steps,
    default env.episode_length) gives T + 1 frames; it stops at the first done. fps defaults to
    the task's control rate, round(1 / dt). camera: a name or id from the MJCF, or None for the
    model's "track" camera if it has one, else MuJoCo's default free camera.
    """
    import imageio.v2 as imageio
    import mujoco

    brax_env = getattr(env, "brax_env", None)
    if brax_env is None:
        raise ValueError("video needs a MuJoCo task")
    max_steps = int(env.episode_length if max_steps is None else max_steps)
    if max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    if width < 2 or height < 2 or width % 2 or height % 2:
        # H.264 in yuv420p halves the chroma resolution, so ffmpeg rejects odd sizes.
        raise ValueError(f"video size must be even and >= 2, got {width}x{height}")
    fps = int(round(1.0 / float(brax_env.dt))) if fps is None else int(fps)
    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")

    model = brax_env.sys.mj_model
    if model.vis.global_.offwidth < width or model.vis.global_.offheight < height:
        # The offscreen framebuffer (640x480 unless the MJCF says otherwise) bounds the size.
        model = copy.deepcopy(model)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    if camera is None:
        has_track = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0
        camera = "track" if has_track else -1
    cam_names = [model.camera(i).name for i in range(model.ncam)]
    if isinstance(camera, str) and camera not in cam_names:
        raise ValueError(f"unknown camera {camera!r}; this model has {cam_names or 'none'}")
    if isinstance(camera, int) and not -1 <= camera < model.ncam:
        raise ValueError(f"camera id {camera} out of range: -1 (free) to {model.ncam - 1}")
    data = mujoco.MjData(model)

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part.mp4")  # renamed at the end: no half-written video
    # The GL context first: a missing OSMesa/EGL should fail before the rollout compiles.
    renderer = _make_renderer(model, width, height)
    try:
        qpos, qvel, frames = jax.device_get(_rollout(env, policy_fn, max_steps)(key))
        frames = int(frames)
        writer = imageio.get_writer(
            tmp, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1
        )
        try:
            with warnings.catch_warnings():
                # ffmpeg is started (fork+exec, no Python in the child) at the first frame; JAX's
                # generic warning about forking a multithreaded process does not apply to it.
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
                for t in range(frames):
                    data.qpos[:] = np.asarray(qpos[t], np.float64)
                    data.qvel[:] = np.asarray(qvel[t], np.float64)
                    mujoco.mj_forward(model, data)
                    renderer.update_scene(data, camera=camera)
                    writer.append_data(renderer.render())
        finally:
            writer.close()
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        renderer.close()
    tmp.replace(out)
    return frames
