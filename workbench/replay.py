"""Replay of a recorded episode (dataset episode or evaluation trial ``.npz``) in the Viser view.

    replay = ReplaySession(server, "data_samples/dataset/episodes/waffles_nominal_01000.npz")
    replay.seek(4.2)                 # or drag the GUI time slider ("time (s)")
    replay.export_html("snap.html")  # standalone HTML snapshot of the current scene
    ReplaySession(server, "runs/eval/trials/student__intact__waffles__101.npz")   # + its replan records

The overlays and node names are a live trial's (:mod:`workbench.live`), drawn from the recorded streams.
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import mujoco
import numpy as np
import viser

from hapticwam.configs import SimConfig
from hapticwam.data.episode import Episode, load_episode
from hapticwam.sim.scene import build_scene
from hapticwam.fileio import write_text
from workbench.live import (
    CAMERA,
    FIELD_VMAX_FLOOR,
    OBJECT_OPACITY,
    WRENCH_TORQUE_SCALE,
    draw_record_chunks,
    see_through_object,
)
from workbench.overlays import ChunkPolylines, ImagePanel, TactileOverlay, WrenchArrow
from workbench.predicted import PredictedContact
from workbench.viser_scene import MujocoViserScene


def sample_index(times: np.ndarray, t: float) -> int:
    """Index of the latest sample at or before ``t`` (the first sample before the stream starts)."""
    return int(np.clip(np.searchsorted(times, t + 1e-9, side="right") - 1, 0, len(times) - 1))


def records_path(episode_path: str | Path) -> Path:
    """Where an evaluation trial keeps its replan records: ``<stem>.records.json`` beside ``<stem>.npz``."""
    p = Path(episode_path)
    return p.with_name(p.stem + ".records.json")


def load_records(records: str | Path | Mapping | Sequence[Any]) -> list:
    """Replan records, sorted by time, from a ``.records.json`` file (or its parsed dict), or a
    list of ``ReplanRecord`` s / their ``to_dict()`` dicts."""
    if isinstance(records, (str, Path)):
        records = json.loads(Path(records).read_text())
    if isinstance(records, Mapping):
        records = records.get("records", [])
    records = list(records)
    if any(isinstance(r, Mapping) for r in records):
        from hapticwam.policy.replan import ReplanRecord       # (imports torch: only when needed)
        # only HapticWAM replans carry candidates and a predicted package; the other policies'
        # records (Diffusion Policy, the ladder's rungs: time and latency) have nothing to draw
        records = [ReplanRecord.from_dict(r) if isinstance(r, Mapping) else r for r in records
                   if not isinstance(r, Mapping) or "package" in r]
    return sorted(records, key=lambda r: float(r.t))


class ReplaySession:
    """A recorded episode on ``server`` with a GUI time slider and a play toggle (module docstring).

    Attributes: ``episode`` (:class:`~hapticwam.data.episode.Episode`), ``scene_info`` (the task's
    :class:`~hapticwam.sim.scene.Scene`), ``data`` (the posed MjData), ``time`` (the shown time),
    ``records`` (replan records, by time), ``record`` (the one drawn, or None), ``slider``,
    ``play_toggle`` and the overlays ``measured``, ``wrench``, ``predicted``, ``chunks``.

    The task's scene is built once (``build_scene`` with the episode's tactile grid).  Predicted
    contact comes from replan records: an evaluation trial ``<stem>.npz`` has its policy's records in
    ``<stem>.records.json`` beside it (:mod:`hapticwam.eval.trials`), loaded when present
    (``records=None``, the default; ``True``: it must be there; a path: another file; a list of
    ``ReplanRecord`` s or their dicts; ``False``: none).
    """

    def __init__(self, server: viser.ViserServer, episode: str | Path | Episode, *, images: bool = True,
                 set_camera: bool = True, object_opacity: float | None = OBJECT_OPACITY,
                 records: str | Path | Mapping | Sequence[Any] | bool | None = None):
        self.server = server
        self.episode = episode if isinstance(episode, Episode) else load_episode(episode)
        ep, meta = self.episode, self.episode.meta
        self.task = meta["task"]
        cfg = SimConfig(tactile_grid=tuple(meta["tactile_grid"]), rgb_size=tuple(meta["rgb_size"]))
        self.scene_info = build_scene(self.task, cfg)
        self.model = self.scene_info.model
        self.data = mujoco.MjData(self.model)
        self.duration = float(ep.duration)
        if records is None or records is True:                # an evaluation trial's own records
            sibling = records_path(ep.path) if ep.path else None
            if records is True and (sibling is None or not sibling.is_file()):
                raise FileNotFoundError(f"ReplaySession: no replan records beside {ep.path or ep.name}")
            records = sibling if sibling is not None and sibling.is_file() else []
        self.records = [] if records is False else load_records(records)
        self._record_t = np.array([float(r.t) for r in self.records])
        self.record = self._drawn_record = None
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
        self.predicted = PredictedContact(server, "/overlays/predicted")
        self.chunks = ChunkPolylines(server, "/overlays/chunks")
        self.rgb_panel = self.gel_panel = None
        if images and "rgb" in self.streams:
            self.rgb_panel = ImagePanel(server, "scene camera", shape=tuple(meta["rgb_size"]))
        if images and "tactile" in self.streams:
            gw, gh = meta["tactile_grid"]
            self.gel_panel = ImagePanel(server, "gels (left | right)", shape=(gh, 2 * gw + 2))
        step = float(np.median(np.diff(self.streams["robot"]["t"]))) if len(self.streams["robot"]["t"]) > 1 else 0.01
        n_rec = f" · {len(self.records)} replan records" if self.records else ""
        self.status = server.gui.add_markdown(f"**{ep.name}** · {self.task} · {meta.get('kind', '')}{n_rec}")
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

    def record_at(self, t: float):
        """The latest replan record with ``record.t <= t`` (None before the first, or without records)."""
        if not len(self._record_t):
            return None
        i = int(np.searchsorted(self._record_t, t + 1e-9, side="right")) - 1
        return self.records[i] if i >= 0 else None

    def seek(self, t: float) -> float:
        """Show the recorded frame at ``t`` (s, clipped to the episode); returns the time shown.

        Each stream's latest sample at or before ``t``: the arm joints from ``robot/q``, each finger
        slide at half the measured aperture ``robot/gripper``, the object's free joint from
        ``object/pos`` + ``object/quat`` (then ``mj_kinematics``), the measured contact overlays from
        ``tactile/state`` and the ``force_z`` channel of ``tactile/fields``, the arm-side wrench
        ``wrench/est`` at the TCP, and the RGB / gel images.  The latest record with ``record.t <= t``
        is drawn as a live trial draws its last replan: the chosen candidate's predicted package on
        the pads' recorded poses and the candidate end-effector paths; before the first replan, and
        for a dataset episode, they are hidden."""
        t = float(np.clip(t, 0.0, self.duration))
        with self._lock:
            idx = self._pose(t)
            s, d, sc = self.streams, self.data, self.scene_info
            poses = [(d.site_xpos[i].copy(), d.site_xmat[i].reshape(3, 3).copy()) for i in sc.pad_sites]
            rec = self.record_at(t)
            with self.server.atomic():
                self.scene.update(d)
                if rec is not None and getattr(rec, "package", None):
                    self.predicted.set(rec.package, poses)
                else:
                    self.predicted.clear()
                if rec is not self._drawn_record:
                    draw_record_chunks(self.chunks, rec)
                    self._drawn_record = rec
                if "tactile" in s:
                    k = idx["tactile"]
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
            self.record = rec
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
        return write_text(path, html)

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
