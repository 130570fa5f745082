"""Render a greedy episode offscreen with MuJoCo's renderer, to MP4 (or GIF).

The episode runs in JAX (:func:`greedy_episode`, collection's rollout keeping
the physics state of every step); the frames are drawn afterwards on the
host, by copying each step's ``qpos``/``qvel`` into a C ``MjData``, running
``mj_forward`` and rendering (:func:`render_frames`).

OpenGL backend: ``MUJOCO_GL`` picks it and must be set before ``mujoco`` is
first imported.

- ``MUJOCO_GL=egl``: headless GPU servers (NVIDIA EGL); also Mesa's software
  EGL on a CPU-only machine when ``libegl1`` is installed;
- ``MUJOCO_GL=osmesa``: CPU-only machines without EGL (needs ``libosmesa6``);
- ``MUJOCO_GL=glfw``: a desktop with a display (MuJoCo's default).

``python -m mbvd_jax.evaluate --video`` sets ``egl`` when ``MUJOCO_GL`` is
unset and there is no ``DISPLAY``.

Encoding: MP4 (H.264) through ``imageio`` with the ``imageio-ffmpeg`` encoder
(the ``video`` extra); without an encoder the frames are written as a GIF next
to the requested name.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbvd_jax.cli import UsageError
from mbvd_jax.core.collect import collect_runs

# Frames per second of a video when the env does not say its control step.
DEFAULT_FPS = 20.0


class RenderError(UsageError):
    """Offscreen rendering is not available here; reported in one line."""


@struct.dataclass
class PhysicsTrace:
    """The physics states of one episode.

    Attributes:
      qpos: [T+1, nq] positions before the first step and after each step.
      qvel: [T+1, nv] velocities, likewise.
      reward: [T] shared reward (0 after the episode ended).
      length: [] int32 steps taken; entries after ``length`` repeat the last state.
    """

    qpos: jnp.ndarray
    qvel: jnp.ndarray
    reward: jnp.ndarray
    length: jnp.ndarray


def greedy_episode(env, agent, agent_params, norm, key) -> PhysicsTrace:
    """One greedy (epsilon 0) episode of one run, keeping every step's physics state.

    Collection's own rollout (:func:`mbvd_jax.core.collect.collect_runs`) at epsilon 0
    with one env, tracing each step's ``qpos``/``qvel``: the policy a video
    shows is the one evaluation measures.

    Args:
      env: an env whose states carry ``data.qpos`` and ``data.qvel``.
      agent, agent_params: the ``AgentRNN`` and one run's parameters.
      norm: that run's state statistics (None: raw inputs).
    """
    one = partial(jax.tree.map, lambda x: x[None])
    ep, stats, (qpos, qvel) = collect_runs(
        env,
        agent,
        one(agent_params),
        one(norm),
        jnp.zeros((1,)),
        key[None],
        num_envs=1,
        trace=lambda s: (s.data.qpos, s.data.qvel),
    )
    return PhysicsTrace(
        qpos=qpos[0, 0], qvel=qvel[0, 0], reward=ep.reward[0, 0], length=stats.length[0, 0]
    )


def render_frames(
    mj_model, qpos: np.ndarray, qvel: np.ndarray, height: int = 480, width: int = 640
) -> np.ndarray:
    """Frames ``uint8 [F, height, width, 3]`` of the states ``qpos [F, nq]``, ``qvel [F, nv]``.

    The camera follows the first body below the world (the robot's root), at a
    distance that frames the robot in its first state.
    """
    import mujoco

    # The offscreen buffer bounds the image; the model sets its size.
    height = min(height, int(mj_model.vis.global_.offheight))
    width = min(width, int(mj_model.vis.global_.offwidth))
    try:
        renderer = mujoco.Renderer(mj_model, height, width)
    except Exception as err:  # the GL backends fail with many types
        text = str(err).strip().splitlines()
        reason = text[0] if text else type(err).__name__
        raise RenderError(
            f"cannot render offscreen ({reason[:120]}); set MUJOCO_GL=egl "
            "(GPU servers), osmesa (CPU only) or glfw (with a display)"
        ) from None
    data = mujoco.MjData(mj_model)
    camera = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(mj_model, camera)
    if mj_model.nbody > 1:
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        camera.trackbodyid = 1
        camera.elevation = -20.0
        camera.distance = _robot_view_distance(mj_model, data, qpos[0])
    frames = []
    try:
        for qp, qv in zip(np.asarray(qpos), np.asarray(qvel), strict=True):
            data.qpos[:] = qp
            data.qvel[:] = qv
            mujoco.mj_forward(mj_model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        # Closed here: left to the garbage collector, some GL backends fail at exit.
        renderer.close()
    return np.stack(frames)


def _robot_view_distance(mj_model, data, qpos) -> float:
    """Camera distance that frames the bodies (MuJoCo's default frames the floor too)."""
    import mujoco

    data.qpos[:] = qpos
    mujoco.mj_forward(mj_model, data)
    body = mj_model.geom_bodyid > 0  # geoms of the world body are floors and walls
    if not body.any():
        return 1.5 * float(mj_model.stat.extent)
    centre = data.subtree_com[1]
    reach = np.linalg.norm(data.geom_xpos[body] - centre, axis=1) + mj_model.geom_rbound[body]
    return float(3.0 * max(reach.max(), 0.05))


def has_mp4_encoder() -> bool:
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # not installed, or no ffmpeg binary found
        return False
    return True


VIDEO_SUFFIXES = (".mp4", ".gif")


def check_video_path(path: str | Path) -> None:
    """Raise ValueError unless ``path`` can name a video `write_video` writes."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(
            f"{path}: a video file must end in {' or '.join(VIDEO_SUFFIXES)}, got "
            f"{path.suffix or 'no suffix'}"
        )
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not a video file")


def write_video(frames: np.ndarray, path: str | Path, fps: float = DEFAULT_FPS) -> Path:
    """Write ``uint8 [F, H, W, 3]`` frames; returns the file written.

    ``.gif`` names are written as GIF; anything else as MP4 when an encoder is
    present, else as a GIF with the suffix changed (and a note on stderr).
    """
    import imageio.v2 as imageio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0 or frames.dtype != np.uint8:
        raise ValueError(f"expected uint8 frames [F, H, W, 3], got {frames.dtype} {frames.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() != ".gif" and not has_mp4_encoder():
        gif = path.with_suffix(".gif")
        print(f"note: no MP4 encoder (pip install imageio-ffmpeg); writing {gif}", file=sys.stderr)
        path = gif
    if path.suffix.lower() == ".gif":
        # Pillow counts frame durations in milliseconds.
        imageio.mimwrite(path, list(frames), format="GIF", duration=1000.0 / fps, loop=0)
        return path
    # H.264 in yuv420p needs even sizes; pad by repeating the edge rather than rescale.
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    imageio.mimwrite(
        path, list(frames), format="FFMPEG", fps=fps, codec="libx264", macro_block_size=2
    )
    return path
