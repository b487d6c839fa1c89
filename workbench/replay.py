"""Replay of a recorded episode (dataset episode or evaluation trial ``.npz``) in the Viser view.

    replay = ReplaySession(server, "data_samples/dataset/episodes/waffles_nominal_01000.npz")
    replay.seek(4.2)                 # or drag the GUI time slider ("time (s)")
    replay.export_html("snap.html")  # standalone HTML snapshot of the current scene

The task's scene is built once (``build_scene`` with the episode's tactile grid); a frame at time
``t`` uses the latest sample of each stream at or before ``t``: the arm joints from ``robot/q``,
each finger slide at half the measured aperture ``robot/gripper``, the object's free joint from
``object/pos`` + ``object/quat`` (then ``mj_kinematics``), the measured contact overlays from
``tactile/state`` and the ``force_z`` channel of ``tactile/fields`` (node names as in
:mod:`workbench.live`), the arm-side wrench ``wrench/est`` at the TCP, and the RGB / gel images.
Replay shows measured data only; predicted contact belongs to live trials.
"""
from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path

import mujoco
import numpy as np
import viser

from hapticwam.configs import SimConfig
from hapticwam.data.episode import Episode, load_episode
from hapticwam.sim.scene import build_scene
from workbench.live import CAMERA, FIELD_VMAX_FLOOR, OBJECT_OPACITY, WRENCH_TORQUE_SCALE, see_through_object
from workbench.overlays import ImagePanel, TactileOverlay, WrenchArrow
from workbench.viser_scene import MujocoViserScene


def sample_index(times: np.ndarray, t: float) -> int:
    """Index of the latest sample at or before ``t`` (the first sample before the stream starts)."""
    return int(np.clip(np.searchsorted(times, t + 1e-9, side="right") - 1, 0, len(times) - 1))


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


class ReplaySession:
    """A recorded episode on ``server`` with a GUI time slider and a play toggle (module docstring).

    Attributes: ``episode`` (:class:`~hapticwam.data.episode.Episode`), ``scene_info`` (the task's
    :class:`~hapticwam.sim.scene.Scene`), ``data`` (the posed MjData), ``time`` (the shown time),
    ``slider``, ``playing``.
    """

    def __init__(self, server: viser.ViserServer, episode: str | Path | Episode, *, images: bool = True,
                 set_camera: bool = True, object_opacity: float | None = OBJECT_OPACITY):
        self.server = server
        self.episode = episode if isinstance(episode, Episode) else load_episode(episode)
        ep, meta = self.episode, self.episode.meta
        self.task = meta["task"]
        cfg = SimConfig(tactile_grid=tuple(meta["tactile_grid"]), rgb_size=tuple(meta["rgb_size"]))
        self.scene_info = build_scene(self.task, cfg)
        self.model = self.scene_info.model
        self.data = mujoco.MjData(self.model)
        self.duration = float(ep.duration)
        self.streams = {name: ep.stream(name) for name in ("robot", "object", "tactile", "wrench", "rgb")
                        if ep.has(name)}
        if "robot" not in self.streams:
            raise ValueError(f"ReplaySession: {ep.path or ep.name} has no robot stream")
        self._lock = threading.RLock()
        self._world = server.scene.add_frame("/world", show_axes=False)
        self._overlay_root = server.scene.add_frame("/overlays", show_axes=False)
        self._pose(0.0)
        self.scene = MujocoViserScene(server, self.model, root="/world", data=self.data)
        see_through_object(self.scene, self.scene_info.object_geom, object_opacity)
        self.measured = TactileOverlay(server, "/overlays/measured")
        self.wrench = WrenchArrow(server, "/overlays/wrench", torque_scale=WRENCH_TORQUE_SCALE)
        self.rgb_panel = self.gel_panel = None
        if images and "rgb" in self.streams:
            self.rgb_panel = ImagePanel(server, "scene camera", shape=tuple(meta["rgb_size"]))
        if images and "tactile" in self.streams:
            gw, gh = meta["tactile_grid"]
            self.gel_panel = ImagePanel(server, "gels (left | right)", shape=(gh, 2 * gw + 2))
        step = float(np.median(np.diff(self.streams["robot"]["t"]))) if len(self.streams["robot"]["t"]) > 1 else 0.01
        self.status = server.gui.add_markdown(f"**{ep.name}** · {self.task} · {meta.get('kind', '')}")
        self.slider = server.gui.add_slider("time (s)", min=0.0, max=round(self.duration, 3),
                                            step=round(step, 6), initial_value=0.0)
        self.play_toggle = server.gui.add_checkbox("play", initial_value=False)
        self.slider.on_update(lambda _: self.seek(float(self.slider.value)))
        self.play_toggle.on_update(lambda _: self._on_play(bool(self.play_toggle.value)))
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        if set_camera:
            server.initial_camera.position = CAMERA["position"]
            server.initial_camera.look_at = CAMERA["look_at"]
        self.time = -1.0
        self.seek(0.0)

    # --- posing -------------------------------------------------------------------------------
    def _pose(self, t: float) -> dict[str, int]:
        """Set ``data`` to the recorded state at ``t``; returns the sample index used per stream."""
        s, d, sc = self.streams, self.data, self.scene_info
        idx = {name: sample_index(st["t"], t) for name, st in s.items()}
        r = idx["robot"]
        d.qpos[sc.arm_qpos] = s["robot"]["q"][r]
        d.qpos[sc.finger_qpos] = float(s["robot"]["gripper"][r, 0]) / 2.0
        if "object" in s:
            o = idx["object"]
            d.qpos[sc.object_qpos:sc.object_qpos + 3] = s["object"]["pos"][o]
            q = np.asarray(s["object"]["quat"][o], np.float64)
            d.qpos[sc.object_qpos + 3:sc.object_qpos + 7] = q / np.linalg.norm(q)
        mujoco.mj_kinematics(self.model, d)
        return idx

    def seek(self, t: float) -> float:
        """Show the recorded frame at ``t`` (s, clipped to the episode); returns the time shown."""
        t = float(np.clip(t, 0.0, self.duration))
        with self._lock:
            idx = self._pose(t)
            s, d, sc = self.streams, self.data, self.scene_info
            with self.server.atomic():
                self.scene.update(d)
                if "tactile" in s:
                    k = idx["tactile"]
                    poses = [(d.site_xpos[i].copy(), d.site_xmat[i].reshape(3, 3).copy()) for i in sc.pad_sites]
                    fields = np.asarray(s["tactile"]["fields"][k], np.float64)
                    fz = fields[:, self.measured.channel]
                    vmax = max(float(np.nanmax(fz)) if np.isfinite(fz).any() else 0.0, FIELD_VMAX_FLOOR)
                    self.measured.set(poses, s["tactile"]["state"][k], fields, vmax=vmax)
                    if self.gel_panel is not None:
                        self.gel_panel.set(list(s["tactile"]["gel"][k]))
                if "wrench" in s:
                    self.wrench.set(d.site_xpos[sc.tcp_site].copy(), s["wrench"]["est"][idx["wrench"]])
                if self.rgb_panel is not None:
                    self.rgb_panel.set(s["rgb"]["frames"][idx["rgb"]])
            self.time = t
            self.index = idx
        return t

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The shown object pose: world position ``(3,)`` and quaternion ``(4,)`` (w, x, y, z)."""
        b = self.scene_info.object_body
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    # --- playing ------------------------------------------------------------------------------
    def play(self, seconds: float | None = None, speed: float = 1.0, fps: float = 30.0,
             loop: bool = True) -> None:
        """Advance the slider in real time (``speed`` x) for ``seconds`` (None: until the end, or
        forever with ``loop``); blocking."""
        t0 = time.monotonic()
        last = t0
        while seconds is None or time.monotonic() - t0 < seconds:
            if self._stop.is_set():
                break
            time.sleep(1.0 / fps)
            now = time.monotonic()
            t = self.time + speed * (now - last)
            last = now
            if t > self.duration:
                if not loop:
                    self.slider.value = round(self.duration, 6)
                    break
                t = 0.0
            self.slider.value = t                     # on_update -> seek

    def _on_play(self, on: bool) -> None:
        if on and (self._thread is None or not self._thread.is_alive()):
            self._stop.clear()

            def loop():
                while self.play_toggle.value and not self._stop.is_set():
                    self.play(seconds=0.5)

            self._thread = threading.Thread(target=loop, name="hapticwam-replay", daemon=True)
            self._thread.start()

    def export_html(self, path: str | Path, dark_mode: bool = False) -> Path:
        """Write a standalone HTML snapshot of the current scene (``server.scene.as_html``) atomically."""
        with self._lock:
            html = self.server.scene.as_html(dark_mode=dark_mode)
        return write_text_atomic(path, html)

    def close(self) -> None:
        """Stop playing and remove every node and GUI element of the replay."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self.server.atomic():
            self.scene.remove()
            self._world.remove()
            self._overlay_root.remove()
            for h in (self.slider, self.play_toggle, self.status):
                h.remove()
            for p in (self.rgb_panel, self.gel_panel):
                if p is not None:
                    p.handle.remove()
