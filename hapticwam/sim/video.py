"""An episode as an animated GIF (the "success moment" of ``notebooks/00_rig_tour.ipynb``).

:func:`episode_gif` runs the scripted expert on one start of the rig without the policy's
cameras (``SimConfig.render=False``: physics and tactile only) and renders only the frames the
GIF keeps, at its own frame rate, from an overview camera that frames the arm, the object and
the place target (or from the policy's static ``"scene"`` camera).  Rendering costs a few ms a
frame, so a 14 s episode at 5 fps and 240 x 320 px takes about as long as its physics.
:func:`trial_gif` renders a *recorded* trial (an evaluation trial's ``.npz``, e.g. the shipped student's
in ``data_samples/trials/``, the success moment of ``notebooks/06_closed_loop_evaluation.ipynb``) from the
same camera without running any policy: the recorded arm, gripper and object poses are set and drawn.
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


# --- a recorded trial, replayed kinematically --------------------------------------------------
MAX_TRIAL_FPS = 25.0                      # a recording has 125 Hz poses; GIF delays are whole 10 ms
TRIAL_FIELDS = {"robot/t": 1, "robot/q": 2, "robot/gripper": None, "object/t": 1, "object/pos": 2, "object/quat": 2}
TRIAL_WIDTHS = {"robot/q": 6, "robot/gripper": 1, "object/pos": 3, "object/quat": 4}


class TrialGif(NamedTuple):
    path: Path            # the GIF written
    n_frames: int         # frames in it: one at t = 0, then one every 1 / fps s of the recording
    duration: float       # seconds of recording replayed (the last robot sample's time)
    outcome: dict         # the trial's recorded outcome (its meta's ``outcome``: ``success``, ``placed``, ...)
    task: str
    seed: int


def _trial_streams(src: str, arrays: dict, meta: dict) -> dict[str, np.ndarray]:
    """The streams a replay reads, checked; a one-line ``ValueError`` naming the file and field."""
    out = {}
    for key, ndim in TRIAL_FIELDS.items():
        if key not in arrays:
            raise ValueError(f"trial_gif: {src}: {key}: missing (a replay needs {', '.join(TRIAL_FIELDS)})")
        a = np.asarray(arrays[key], dtype=np.float64)
        if key == "robot/gripper" and a.ndim == 1:
            a = a[:, None]
        want = TRIAL_WIDTHS.get(key)
        if a.ndim != (ndim or 2) or len(a) == 0 or (want is not None and a.shape[1] != want):
            shape = "(T,)" if ndim == 1 else f"(T, {want})"
            raise ValueError(f"trial_gif: {src}: {key}: expected a non-empty {shape} array, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"trial_gif: {src}: {key}: holds NaN or inf")
        out[key] = a
    for s in ("robot", "object"):
        n, t = len(out[f"{s}/t"]), out[f"{s}/t"]
        for key in (k for k in out if k.startswith(f"{s}/") and k != f"{s}/t"):
            if len(out[key]) != n:
                raise ValueError(f"trial_gif: {src}: {key}: {len(out[key])} samples against {n} in {s}/t")
        if np.any(np.diff(t) <= 0):
            raise ValueError(f"trial_gif: {src}: {s}/t: timestamps are not strictly increasing")
    return out


def _nearest(t: np.ndarray, at: float) -> int:
    """Index of the sample of the sorted times ``t`` nearest to ``at``."""
    i = int(np.searchsorted(t, at))
    if i <= 0:
        return 0
    if i >= len(t):
        return len(t) - 1
    return i if t[i] - at < at - t[i - 1] else i - 1


def trial_gif(trial: str | Path, path: str | Path, fps: float = 5.0, size: tuple[int, int] = (240, 320),
              camera: str = "overview", cfg: SimConfig | None = None) -> TrialGif:
    """Render a recorded trial (an episode ``.npz``: an evaluation trial, a demonstration) to an animated GIF.

    No policy and no physics run: the task's rig is reset to the trial's seed (its object, place target
    and hidden physics as recorded), then for each frame time ``k / fps`` up to the last robot sample
    the arm joints (``robot/q``), the two finger slides (half of the aperture ``robot/gripper`` each, as
    :class:`~hapticwam.sim.env.HapticEnv` holds them) and the object's free joint (``object/pos``,
    ``object/quat``) are set from the nearest recorded sample, ``mj_forward`` places the bodies, and the
    frame is rendered with :func:`episode_gif`'s camera.  A damaged object is tinted from its recorded
    ``damage_time`` on, as the live rig does.  ``fps`` in (0, 25]; ``size``, ``camera``, ``cfg`` as for
    :func:`episode_gif`.  Raises ``ValueError`` naming the file and the field (missing file or stream,
    unknown task, bad seed) or the bad argument.
    """
    if not 0.0 < float(fps) <= MAX_TRIAL_FPS:
        raise ValueError(f"trial_gif: fps must lie in (0, {MAX_TRIAL_FPS:g}], got {fps}")
    if len(size) != 2 or any(int(s) != s or not 16 <= s <= 480 for s in size):
        raise ValueError(f"trial_gif: size must be (H, W) integers in [16, 480], got {size!r}")
    if camera not in ("overview", CAMERA_NAME):
        raise ValueError(f"trial_gif: camera must be 'overview' or {CAMERA_NAME!r}, got {camera!r}")
    from hapticwam.data.episode import EpisodeError, load_episode
    src = str(trial)
    try:
        ep = load_episode(src, validate=False)
    except EpisodeError as e:
        raise ValueError("trial_gif: " + " ".join(str(e).split())) from None
    meta = ep.meta
    task, seed = meta.get("task"), meta.get("seed")
    if task not in schema.TASKS:
        raise ValueError(f"trial_gif: {src}: meta.task: expected one of {schema.TASKS}, got {task!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"trial_gif: {src}: meta.seed: expected a non-negative integer, got {seed!r}")
    st = _trial_streams(src, ep.arrays, meta)
    outcome = dict(meta.get("outcome") or {})
    damage_t = outcome.get("damage_time") if outcome.get("damaged") else None

    env = make_env(task, dataclasses.replace(cfg or SimConfig(), render=False))
    h, w = int(size[0]), int(size[1])
    renderer = mujoco.Renderer(env.model, h, w)
    cam = _camera(camera)
    m, d, s = env.model, env.data, env.scene
    frames: list[np.ndarray] = []
    t_rob, t_obj = st["robot/t"], st["object/t"]
    t_end = float(t_rob[-1])
    try:
        env.reset(seed=seed)
        rgba0 = m.geom_rgba[s.object_geom].copy()
        d.qvel[:] = 0.0
        for k in range(int(np.floor(t_end * float(fps) + 1e-6)) + 1):
            at = k / float(fps)
            i, j = _nearest(t_rob, at), _nearest(t_obj, at)
            d.qpos[s.arm_qpos] = st["robot/q"][i]
            d.qpos[s.finger_qpos] = st["robot/gripper"][i, 0] / 2.0
            d.qpos[s.object_qpos:s.object_qpos + 3] = st["object/pos"][j]
            q = st["object/quat"][j]
            d.qpos[s.object_qpos + 3:s.object_qpos + 7] = q / max(float(np.linalg.norm(q)), 1e-12)
            m.geom_rgba[s.object_geom] = rgba0
            if damage_t is not None and at >= float(damage_t) - 1e-9:
                m.geom_rgba[s.object_geom, :3] = rgba0[:3] * np.array([0.55, 0.45, 0.45])   # TaskMonitor's tint
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera=cam)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
        env.close()
    data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=round(1000.0 / float(fps)), loop=0)
    path = atomic_write(path, lambda f: f.write(data))
    return TrialGif(path, len(frames), t_end, outcome, task, int(seed))
