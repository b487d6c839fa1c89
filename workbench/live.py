"""A live trial in the Viser view: the rig stepped under a policy, redrawn with measured and predicted contact.

    session = LiveSession(server, "waffles", seed=101, policy="expert")   # server: workbench.view.start_server()
    session.step()          # one 10 Hz action step, then the view is redrawn; session.run(40): 40 steps
    session.reset(102)      # a new seed (optionally a new task)
    session.series.arrays() # {"t" (N,), "pinch" (N, 2), "event_probs" (N, 5)} for plots

Scene nodes are named like paths (``/world/<body>/<geom>``, ``/overlays/...``: :class:`LiveSession`);
the predicted contact is drawn by :mod:`workbench.predicted`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import viser

from hapticwam.configs import get_profile
from hapticwam.data.schema import COP_COLUMNS, N_EVENTS
from hapticwam.sim.env import HapticEnv, make_env
from hapticwam.sim.expert import ScriptedExpert
from workbench.overlay_geometry import frame_points
from workbench.overlays import FORCE_SCALE, ChunkPolylines, ImagePanel, TactileOverlay, WrenchArrow
from workbench.predicted import PredictedContact
from workbench.viser_scene import MujocoViserScene

FIELD_VMAX_FLOOR = 0.002             # N per taxel: lowest top of the heatmap colour scale
APERTURE = 6                         # action column of the gripper aperture
WRENCH_TORQUE_SCALE = 0.02          # m per N m: the arm's torques reach a few N m, overlays.TORQUE_SCALE would draw 0.4 m
OBJECT_OPACITY = 0.4                # the grasped object is drawn see-through: the force arrows point into it
CAMERA = dict(position=(0.78, -0.50, 0.46), look_at=(0.28, -0.02, 0.06))
FRAME_DIRECTION = (0.30, -0.26, 0.14)   # camera - look_at of a view framed on the overlays (front right, above)
FRAME_FOV = 0.6                         # rad, vertical field of view of a framed view (Viser's default: 1.31)
FRAME_MIN_DISTANCE = 0.15               # m, a framed camera stays this far from what it looks at


# --- viewer-free geometry ---------------------------------------------------------------------

def close_steps(actions: np.ndarray) -> np.ndarray:
    """``(K,)`` row of each candidate ``(K, 16, 7)`` where its aperture is smallest (where it closes)."""
    return np.argmin(np.asarray(actions)[:, :, APERTURE], axis=1)


def see_through_object(scene: MujocoViserScene, geom_id: int, opacity: float | None) -> None:
    """Draw the object's geom with ``opacity`` (None: as modelled): the pads press their force
    arrows, CoPs and heatmaps against (and into) the object, which would hide them."""
    if opacity is not None and geom_id in scene.geom_handles:
        scene.geom_handles[geom_id].opacity = float(opacity)


def draw_record_chunks(chunks: ChunkPolylines, rec) -> None:
    """Candidate paths of a ReplanRecord(-like) ``rec`` (polylines (K, 16, 3), chosen, vetoed,
    actions (K, 16, 7)) on ``chunks``; ``None`` hides them."""
    if rec is None:
        with chunks.server.atomic():
            for h in (chunks.candidates, chunks.chosen, chunks.vetoed):
                h.visible = False
        return
    steps = close_steps(rec.actions) if getattr(rec, "actions", None) is not None else None
    chunks.set(np.asarray(rec.polylines), int(rec.chosen), np.asarray(rec.vetoed, bool), steps)


def pad_poses(env: HapticEnv) -> list[tuple[np.ndarray, np.ndarray]]:
    """World ``(pos (3,), rot (3, 3))`` of each pad face site (pad frame, z into the object)."""
    d = env.data
    return [(d.site_xpos[s].copy(), d.site_xmat[s].reshape(3, 3).copy()) for s in env.scene.pad_sites]


def overlay_points(session) -> np.ndarray:
    """``(N, 3)`` world points of what a :class:`LiveSession` or a
    :class:`~workbench.replay.ReplaySession` draws around the gripper: the TCP, the pads, the
    measured force arrows, the predicted arrows (origins and tips) and the drawn record's
    candidate end-effector paths."""
    env = getattr(session, "env", None)
    data, sc = (env.data, env.scene) if env is not None else (session.data, session.scene_info)
    pts = [data.site_xpos[sc.tcp_site]] + [data.site_xpos[s] for s in sc.pad_sites]
    m = session.measured.forces.geometry
    pts += list(m.shaft_start) + list(m.head_tip)
    g = session.predicted.geometry
    if g is not None:
        pts += list(g.origins.reshape(-1, 3)) + list((g.origins + FORCE_SCALE * g.forces).reshape(-1, 3))
    rec = session._drawn_record
    if rec is not None:
        pts += list(np.asarray(rec.polylines, np.float64).reshape(-1, 3))
    return np.asarray(pts, np.float64).reshape(-1, 3)


def frame_overlays(session, window: tuple[int, int] = (960, 420), panel_px: int = 0,
                   direction: Sequence[float] = FRAME_DIRECTION, fov: float = FRAME_FOV,
                   min_distance: float = FRAME_MIN_DISTANCE) -> tuple[np.ndarray, np.ndarray]:
    """Set ``session.server.initial_camera`` (field of view ``fov``) to look along ``-direction`` at
    :func:`overlay_points`, as close as a ``window`` (w, h px; a ``panel_px`` wide GUI panel on the
    right) shows them all but ``min_distance`` away at least
    (:func:`~workbench.overlay_geometry.frame_points`); returns ``(position, look_at)``.  A narrow
    field of view keeps the camera out of the gripper when it frames a few centimetres."""
    cam = session.server.initial_camera
    pos, look = frame_points(overlay_points(session), direction, fov, window, panel_px=panel_px,
                             min_distance=min_distance)
    cam.fov = float(fov)
    cam.look_at, cam.position = tuple(look), tuple(pos)
    return pos, look


# --- the trial --------------------------------------------------------------------------------

@dataclass
class TrialSeries:
    """Per-step time series of a trial, for plots.

    ``t`` (s), ``pinch`` per finger (measured normal force fz, N), ``event_probs`` (5,) of the
    last replan's chosen candidate at +1 s (NaN while the policy has made no replan).
    """
    t: list[float] = field(default_factory=list)
    pinch: list[np.ndarray] = field(default_factory=list)
    event_probs: list[np.ndarray] = field(default_factory=list)

    def append(self, t: float, pinch: np.ndarray, event_probs: np.ndarray) -> None:
        self.t.append(float(t))
        self.pinch.append(np.asarray(pinch, np.float64).reshape(2))
        self.event_probs.append(np.asarray(event_probs, np.float64).reshape(N_EVENTS))

    def clear(self) -> None:
        self.t.clear()
        self.pinch.clear()
        self.event_probs.clear()

    def __len__(self) -> int:
        return len(self.t)

    def arrays(self) -> dict[str, np.ndarray]:
        """``{"t": (N,), "pinch": (N, 2), "event_probs": (N, 5)}``."""
        return {"t": np.asarray(self.t, np.float64),
                "pinch": np.asarray(self.pinch, np.float64).reshape(-1, 2),
                "event_probs": np.asarray(self.event_probs, np.float64).reshape(-1, N_EVENTS)}


def describe_policy(policy: Any) -> str:
    """A short name for the status line: "scripted expert", "HapticWAM student (<ckpt>)", ..."""
    if isinstance(policy, str):
        return "scripted expert" if policy == "expert" else policy
    kind = getattr(policy, "kind", None)
    if kind in ("teacher", "student"):
        ckpt = getattr(policy, "ckpt", None)
        return f"HapticWAM {kind}" + (f" ({ckpt})" if ckpt else "")
    if type(policy).__name__ in ("DiffusionPolicy", "DPPolicy"):
        return "Diffusion Policy"
    if kind is not None:
        ckpt = getattr(policy, "ckpt", None)
        return f"{kind}" + (f" ({ckpt})" if ckpt else "")
    return getattr(policy, "__name__", type(policy).__name__)


def resolve_policy(policy: Any) -> Any:
    """``"expert"``, a checkpoint directory (teacher / student / dp, read from its config.json), a
    ``HapticWAMPolicy``, a ``DiffusionPolicy``, any object with ``select_action(obs)`` or a callable
    ``obs -> action (7,)``."""
    if isinstance(policy, str) and policy == "expert":
        return policy
    if isinstance(policy, (str, Path)):
        from hapticwam.policy.base import load_any_policy        # any kind: teacher, student, dp, ladder rungs
        return load_any_policy(policy)
    if hasattr(policy, "select_action") or callable(policy):
        return policy
    raise ValueError(f"LiveSession: policy must be 'expert', a checkpoint directory, a policy with "
                     f"select_action(obs) or a callable, got {policy!r}")


def measured_contact_state(obs: dict) -> np.ndarray:
    """``obs["contact_state"]`` (2, 11) with NaN back in the CoP columns where ``cop_defined`` says
    there is none (the env writes 0 there so its observations stay inside their space)."""
    state = np.array(obs["contact_state"], np.float64)
    if "cop_defined" in obs:
        undefined = np.asarray(obs["cop_defined"]) == 0                  # (2,)
        state[np.ix_(undefined, list(COP_COLUMNS))] = np.nan
    return state


class LiveSession:
    """One live trial of ``task`` / ``seed`` under ``policy`` drawn on ``server`` (module docstring).

    Attributes: ``env`` (the rig), ``scene`` (its MujocoViserScene), ``obs`` (the last
    observation), ``done``, ``n_steps``, ``series`` (:class:`TrialSeries`), ``last_record`` (the
    policy's last ReplanRecord or None) and the overlays ``measured``, ``wrench``, ``predicted``,
    ``chunks``, ``rgb_panel``, ``gel_panel``.
    """

    def __init__(self, server: viser.ViserServer, task: str = "waffles", seed: int = 101,
                 policy: Any = "expert", profile: str = "ci", *, record: bool = False,
                 images: bool = True, set_camera: bool = True, object_opacity: float | None = OBJECT_OPACITY):
        self.server, self.profile, self.record, self.images = server, profile, record, images
        self.object_opacity = object_opacity
        self.sim_cfg = get_profile(profile).sim
        self.policy = resolve_policy(policy)
        self.series = TrialSeries()
        self.env: HapticEnv | None = None
        self.scene: MujocoViserScene | None = None
        self.task = None
        self.expert: ScriptedExpert | None = None
        self._drawn_record = None
        self._world = server.scene.add_frame("/world", show_axes=False)        # /world/<body>/<geom>
        self._overlay_root = server.scene.add_frame("/overlays", show_axes=False)
        # measured force arrows at each pad's CoP (forces/{shaft,head}, magenta), CoP markers cop<i>,
        # force_z heatmaps on the pad faces pad<i>, slip indicators beside the pads (green -> red)
        self.measured = TactileOverlay(server, "/overlays/measured")
        # arm-side wrench estimate at the TCP: force orange (FORCE_SCALE), torque blue (WRENCH_TORQUE_SCALE)
        self.wrench = WrenchArrow(server, "/overlays/wrench", torque_scale=WRENCH_TORQUE_SCALE)
        # predicted force at +j s (h<j>/{shaft,head}, j = 1, 2, 3), predicted CoPs (cop); hidden for a
        # policy without replan records (the scripted expert, a Diffusion Policy, a plain callable)
        self.predicted = PredictedContact(server, "/overlays/predicted")
        self.chunks = ChunkPolylines(server, "/overlays/chunks")     # the last replan's {candidates,chosen,vetoed}
        self.status = server.gui.add_markdown("")       # GUI: the status line, the scene camera image, both gels
        self.rgb_panel = self.gel_panel = None
        if images:
            h, w = self.sim_cfg.rgb_size
            gw, gh = self.sim_cfg.tactile_grid
            self.rgb_panel = ImagePanel(server, "scene camera", shape=(h, w))
            self.gel_panel = ImagePanel(server, "gels (left | right)", shape=(gh, 2 * gw + 2))
        if set_camera:
            server.initial_camera.position = CAMERA["position"]
            server.initial_camera.look_at = CAMERA["look_at"]
        self.reset(seed, task)

    # --- control ------------------------------------------------------------------------------
    @property
    def policy_name(self) -> str:
        return describe_policy(self.policy)

    def set_policy(self, policy: Any) -> None:
        """Swap the policy and restart the trial on the current seed."""
        self.policy = resolve_policy(policy)
        self.reset(self.seed)

    def configure_policy(self, **changes) -> dict:
        """Apply ``PolicyConfig`` changes (``n_candidates``, ``flow_steps``, ``zero_contact``,
        ``zero_acc``, ...) to a HapticWAM policy; returns its new config as a dict, or ``{}`` for a
        policy without a ``PolicyConfig`` (expert, DP, callables), whose settings stay as they are."""
        cfg = getattr(self.policy, "cfg", None)
        if cfg is None or not hasattr(cfg, "replace") or not hasattr(self.policy, "records"):
            return {}
        # the sampler settings asked for are the ones used, with or without an action readout
        sampling = {k: changes.pop(k) for k in ("n_candidates", "flow_steps") if k in changes}
        self.policy.cfg = cfg.with_sampling(**sampling).replace(**changes)
        return self.policy.cfg.to_dict()

    def reset(self, seed: int | None = None, task: str | None = None) -> dict:
        """Start a new trial (``seed`` default: the current one; a new ``task`` rebuilds the scene)."""
        task = task or self.task or "waffles"
        if task != self.task:
            if self.env is not None:
                self.env.close()
            if self.scene is not None:
                self.scene.remove()
            self.env = make_env(task, self.sim_cfg, record=self.record)
            self.task = task
            self.scene = None
        self.seed = int(self.seed if seed is None else seed)
        self.env.privileged_obs = bool(getattr(self.policy, "needs_privileged", False))   # ladder rung 1
        self.obs, self.info = self.env.reset(seed=self.seed)
        if self.scene is None:
            self.scene = MujocoViserScene(self.server, self.env.model, root="/world", data=self.env.data)
            see_through_object(self.scene, self.env.scene.object_geom, self.object_opacity)
        self.expert = None
        if isinstance(self.policy, str):                 # "expert"
            self.expert = ScriptedExpert(self.env, "nominal", seed=self.seed)
        elif hasattr(self.policy, "reset"):
            try:
                self.policy.reset(seed=self.seed)
            except TypeError:
                self.policy.reset()
        self.done, self.n_steps = False, 0
        self.series.clear()
        self._drawn_record = None
        self.draw()
        self._log()
        return self.obs

    def act(self, obs: Mapping) -> np.ndarray:
        """The policy's next action row ``(7,)``."""
        if self.expert is not None:
            return self.expert.act()
        if hasattr(self.policy, "select_action"):
            return np.asarray(self.policy.select_action(obs), np.float32)
        return np.asarray(self.policy(obs), np.float32)

    def step(self) -> dict:
        """One 10 Hz step of the rig under the policy, then redraw; a finished trial stays put."""
        if self.done:
            return self.obs
        action = self.act(self.obs)
        self.obs, _, term, trunc, self.info = self.env.step(action)
        self.n_steps += 1
        self.done = bool(term or trunc or (self.expert is not None and self.expert.done))
        self.draw()
        self._log()
        return self.obs

    def run(self, n: int, realtime: bool = False, callback: Callable[["LiveSession"], Any] | None = None,
            should_stop: Callable[[], bool] | None = None) -> int:
        """Up to ``n`` steps (fewer when the trial ends or ``should_stop()``); ``realtime`` paces them
        at 10 Hz; ``callback(session)`` runs after each.  Returns the number of steps taken."""
        import time
        dt = 1.0 / 10.0
        taken = 0
        next_t = time.monotonic()
        for _ in range(int(n)):
            if self.done or (should_stop is not None and should_stop()):
                break
            self.step()
            taken += 1
            if callback is not None:
                callback(self)
            if realtime:
                next_t += dt
                time.sleep(max(0.0, next_t - time.monotonic()))
        return taken

    @property
    def time(self) -> float:
        return float(self.env.time)

    @property
    def last_record(self):
        recs = getattr(self.policy, "records", None)
        return recs[-1] if recs else None

    # --- drawing ------------------------------------------------------------------------------
    def draw(self) -> None:
        """Redraw the scene and every overlay from ``env.data`` and the last observation."""
        env, obs = self.env, self.obs
        poses = pad_poses(env)
        fields = np.asarray(obs["fields"], np.float64)
        fz = fields[:, self.measured.channel]
        vmax = max(float(np.nanmax(fz)) if np.isfinite(fz).any() else 0.0, FIELD_VMAX_FLOOR)
        tcp = env.data.site_xpos[env.scene.tcp_site].copy()
        rec = self.last_record
        with self.server.atomic():
            self.scene.update(env.data)
            self.measured.set(poses, measured_contact_state(obs), fields, vmax=vmax)
            self.wrench.set(tcp, np.asarray(obs["wrench_hist"])[-1])
            if rec is not None and getattr(rec, "package", None):
                self.predicted.set(rec.package, poses)
            else:
                self.predicted.clear()
            if rec is not self._drawn_record:
                self.draw_chunks(rec)
            if self.rgb_panel is not None:
                self.rgb_panel.set(obs["rgb"])
                self.gel_panel.set(list(obs["gel"]))
            self.status.content = (f"**{self.task}** seed {self.seed} · {self.policy_name} · "
                                   f"t = {self.time:.1f} s" + (" · done" if self.done else ""))

    def draw_chunks(self, rec) -> None:
        """Candidate paths of a ReplanRecord(-like) ``rec`` (:func:`draw_record_chunks`)."""
        self._drawn_record = rec
        draw_record_chunks(self.chunks, rec)

    def _log(self) -> None:
        st = np.asarray(self.obs["contact_state"], np.float64)
        rec = self.last_record
        probs = np.full(N_EVENTS, np.nan)
        if rec is not None:
            probs = np.asarray(rec.event_probs, np.float64)[int(rec.chosen), 0]
        self.series.append(self.time, st[:2, 2], probs)

    def close(self) -> None:
        """Remove every node and GUI element of the session and close the rig."""
        with self.server.atomic():
            if self.scene is not None:
                self.scene.remove()
            self._world.remove()
            self._overlay_root.remove()
            self.status.remove()
            for p in (self.rgb_panel, self.gel_panel):
                if p is not None:
                    p.handle.remove()
        if self.env is not None:
            self.env.close()


__all__ = ["LiveSession", "TrialSeries", "close_steps", "draw_record_chunks", "frame_overlays", "overlay_points",
           "pad_poses", "resolve_policy"]
