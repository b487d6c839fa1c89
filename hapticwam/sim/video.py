"""An episode as an animated GIF (the "success moment" of ``notebooks/00_rig_tour.ipynb``).

:func:`episode_gif` runs the scripted expert on one start of the rig without the policy's
cameras (``SimConfig.render=False``: physics and tactile only) and renders only the frames the
GIF keeps, at its own frame rate, from an overview camera that frames the arm, the object and
the place target (or from the policy's static ``"scene"`` camera).  Rendering costs a few ms a
frame, so a 14 s episode at 5 fps and 240 x 320 px takes about as long as its physics.
Needs an OpenGL context for MuJoCo's offscreen renderer (``MUJOCO_GL=egl`` on a headless machine).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import imageio.v3 as iio
import mujoco
import numpy as np

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.fileio import atomic_write
from hapticwam.sim.env import HapticEnv, make_env
from hapticwam.sim.expert import run_expert_episode
from hapticwam.sim.scene import CAMERA_NAME

# the overview camera: looks across the table at the arm, the object and the place target
OVERVIEW = {"lookat": (0.28, 0.04, 0.2), "azimuth": 150.0, "elevation": -26.0, "distance": 1.2}
MAX_FPS = schema.RATES["action"]          # frames are taken after 10 Hz steps: 10 fps at most


class EpisodeGif(NamedTuple):
    path: Path            # the GIF written
    n_frames: int         # frames in it: one at t = 0, then one every 1 / fps s of simulated time
    n_steps: int          # 10 Hz steps the episode ran
    outcome: dict         # HapticEnv.outcome() of the episode (``success``, ``placed``, ...)


def _camera(camera: str) -> str | mujoco.MjvCamera:
    if camera == CAMERA_NAME:
        return CAMERA_NAME
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = OVERVIEW["lookat"]
    cam.azimuth, cam.elevation, cam.distance = OVERVIEW["azimuth"], OVERVIEW["elevation"], OVERVIEW["distance"]
    return cam


def episode_gif(task: str, seed: int, path: str | Path, fps: float = 5.0, size: tuple[int, int] = (240, 320),
                cfg: SimConfig | None = None, camera: str = "overview", max_steps: int | None = None) -> EpisodeGif:
    """Render the scripted expert's episode on ``task`` from start ``seed`` to an animated GIF.

    ``fps``: frames per second of simulated time, in (0, 10] (the GIF plays in real time);
    ``size``: ``(H, W)`` pixels; ``cfg``: the rig (default ``SimConfig()``; its ``render`` is
    switched off, the GIF's renderer is separate); ``camera``: ``"overview"`` (arm, object and place
    target) or ``"scene"`` (the policy's static camera); ``max_steps``: cap on the expert's 10 Hz
    steps (a short clip; the episode's own cap otherwise).  Raises ``ValueError`` naming a bad argument.
    """
    if task not in schema.TASKS:
        raise ValueError(f"episode_gif: task must be one of {schema.TASKS}, got {task!r}")
    if not 0.0 < float(fps) <= MAX_FPS:
        raise ValueError(f"episode_gif: fps must lie in (0, {MAX_FPS}] (one frame per 10 Hz step at most), got {fps}")
    if len(size) != 2 or any(int(s) != s or not 16 <= s <= 480 for s in size):
        raise ValueError(f"episode_gif: size must be (H, W) integers in [16, 480], got {size!r}")
    if camera not in ("overview", CAMERA_NAME):
        raise ValueError(f"episode_gif: camera must be 'overview' or {CAMERA_NAME!r}, got {camera!r}")
    if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
        raise ValueError(f"episode_gif: max_steps must be a positive integer or None, got {max_steps!r}")

    env = make_env(task, dataclasses.replace(cfg or SimConfig(), render=False))
    h, w = int(size[0]), int(size[1])
    renderer = mujoco.Renderer(env.model, h, w)
    cam = _camera(camera)
    frames: list[np.ndarray] = []                     # (H, W, 3) uint8 each
    next_t = [0.0]

    def grab(e: HapticEnv) -> None:
        if e.time >= next_t[0] - 1e-6:
            renderer.update_scene(e.data, camera=cam)
            frames.append(renderer.render().copy())
            next_t[0] += 1.0 / float(fps)

    try:
        outcome, n_steps, _ = run_expert_episode(env, int(seed), max_steps=max_steps, on_step=grab)
    finally:
        renderer.close()
        env.close()
    data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=round(1000.0 / float(fps)), loop=0)
    path = atomic_write(path, lambda f: f.write(data))
    return EpisodeGif(path, len(frames), int(n_steps), outcome.to_dict())
