"""render_episode: a few OSMesa frames of inverted_pendulum written to an mp4 and read back."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from fpdrl_mjx.video import _gl_backend, render_episode


@pytest.fixture(scope="module")
def pendulum():
    return envs.make("inverted_pendulum")


def zero_policy(env):
    return lambda obs, key: jnp.zeros((obs.shape[0], env.action_size), jnp.float32)


# Reading the mp4 back starts ffmpeg via subprocess, which JAX warns about (needlessly: fork+exec).
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
def test_renders_initial_frame_plus_one_per_step(tmp_path: Path, pendulum):
    import imageio.v3 as iio

    out = tmp_path / "videos" / "episode.mp4"
    n = render_episode(
        pendulum, zero_policy(pendulum), jax.random.PRNGKey(0), out=out, max_steps=5,
        width=64, height=48,
    )  # fmt: skip
    # The zero policy keeps the pendulum up for well over 5 steps: 5 steps + the initial frame.
    assert n == 6
    assert out.is_file() and out.stat().st_size > 0
    assert not list(out.parent.glob("*.part*"))
    frames = iio.imread(out)
    assert frames.shape == (6, 48, 64, 3) and frames.dtype == np.uint8
    assert frames.max() > 50 and frames.std() > 5  # the pole and rail, not a black screen


def test_rejects_toy_envs_and_bad_arguments(tmp_path: Path, pendulum):
    out = tmp_path / "v.mp4"
    policy = zero_policy(pendulum)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="^video needs a MuJoCo task$"):
        render_episode(envs.make("point"), policy, key, out=out)
    with pytest.raises(ValueError, match="even"):
        render_episode(pendulum, policy, key, out=out, width=63)
    with pytest.raises(ValueError, match="unknown camera 'nope'"):
        render_episode(pendulum, policy, key, out=out, camera="nope")
    assert not out.exists()


def test_missing_gl_library_is_one_clear_line(tmp_path: Path, pendulum, monkeypatch):
    import mujoco

    def no_gl(*args, **kwargs):
        raise ImportError("Unable to load OpenGL library\nlong details")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    with pytest.raises(RuntimeError) as err:
        render_episode(
            pendulum, zero_policy(pendulum), jax.random.PRNGKey(0), out=tmp_path / "v.mp4"
        )
    msg = str(err.value)
    assert msg.startswith("offscreen rendering needs libosmesa6 (apt-get install libosmesa6)")
    assert "MUJOCO_GL=egl" in msg and "\n" not in msg


def test_gl_backend_is_reloaded_if_mujoco_chose_another():
    from mujoco.rendering.classic import gl_context

    if os.environ.get("MUJOCO_GL") != "osmesa":
        pytest.skip("checks the OSMesa backend")
    from mujoco.osmesa import GLContext as OSMesaContext

    # As if mujoco had been imported (by brax) while MUJOCO_GL was unset: it picked glfw.
    gl_context._MUJOCO_GL = "glfw"
    assert _gl_backend() == "osmesa"
    assert gl_context._MUJOCO_GL == "osmesa" and gl_context.GLContext is OSMesaContext
