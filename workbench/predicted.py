"""The predicted contact overlay of a live or replayed trial: the chosen candidate's contact package
(from the policy's last :class:`~hapticwam.policy.replan.ReplanRecord`) drawn as force arrows and
CoP spheres at +1, +2, +3 s, coloured by the predicted event and paler with the horizon.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import viser

from hapticwam.data.schema import N_EVENTS
from workbench.overlay_geometry import pad_point_to_world, sphere_mesh, to_uint8_colors
from workbench.overlays import FORCE_SCALE, ForceArrows

EVENT_COLORS = np.array([      # uint8 RGB per event class, in hapticwam.data.schema.EVENTS order
    (140, 140, 150),           # none
    (255, 190, 0),             # onset
    (0, 190, 90),              # hold
    (230, 30, 30),             # slip
    (30, 120, 255),            # release
], np.uint8)
HORIZON_FADE = (0.0, 0.4, 0.65)      # share of white mixed into the event colour at +1, +2, +3 s
HORIZON_OPACITY = (1.0, 0.6, 0.35)   # opacity of the predicted arrows at +1, +2, +3 s
HORIZON_SHAFT = (0.0015, 0.0011, 0.0008)   # m, shaft radius per horizon
assert len(EVENT_COLORS) == N_EVENTS


@dataclass
class PredictedContactGeometry:
    """What :class:`PredictedContact` draws for one package (J horizons x F fingers)."""
    cop_world: np.ndarray     # (J, F, 3) predicted CoP in world, NaN where the package has none
    origins: np.ndarray       # (J, F, 3) arrow origins: the CoP, else the pad centre
    forces: np.ndarray        # (J, F, 3) predicted resultant force in world (N)
    events: np.ndarray        # (J,) predicted event index per horizon
    colors: np.ndarray        # (J, 3) uint8: event colour faded with the horizon
    opacity: np.ndarray       # (J,) per-horizon opacity


def faded_color(event: int, horizon: int) -> np.ndarray:
    """``(3,)`` uint8: the event's colour mixed with white by ``HORIZON_FADE[horizon]``."""
    w = HORIZON_FADE[min(horizon, len(HORIZON_FADE) - 1)]
    c = (1.0 - w) * EVENT_COLORS[int(event)].astype(np.float64) + w * 255.0
    return np.round(c).astype(np.uint8)


def package_events(package: Mapping[str, np.ndarray]) -> np.ndarray:
    """``(J,)`` predicted event per horizon: ``c_event``, else the argmax of ``c_event_scores``."""
    if "c_event" in package:
        return np.asarray(package["c_event"], np.int64).reshape(-1)
    return np.asarray(package["c_event_scores"]).argmax(-1).reshape(-1)


def predicted_contact_geometry(package: Mapping[str, np.ndarray],
                               pad_poses: Sequence[tuple[np.ndarray, np.ndarray]]) -> PredictedContactGeometry:
    """Package (``c_cop (J, F, 2)`` m and ``c_wrench (J, F, 6)`` N / N m, pad frame; ``c_event (J,)``)
    and the current ``(pos (3,), rot (3, 3))`` of each pad -> world geometry.

    For horizon j and finger f the arrow starts at the predicted CoP ``c_cop[j, f]`` (the pad centre
    when NaN) carried to world by the finger's *current* pad pose and draws ``c_wrench[j, f, :3]``
    rotated to world, at the measured arrows' scale (``FORCE_SCALE`` m/N); its colour is the
    predicted event of step j (``EVENT_COLORS``) mixed with white by ``HORIZON_FADE[j]``, its opacity
    ``HORIZON_OPACITY[j]``."""
    cop = np.asarray(package["c_cop"], np.float64)                  # (J, F, 2)
    wrench = np.asarray(package["c_wrench"], np.float64)            # (J, F, 6)
    J, F = cop.shape[:2]
    if wrench.shape[:2] != (J, F) or len(pad_poses) < F:
        raise ValueError(f"package c_cop {cop.shape} / c_wrench {wrench.shape} and {len(pad_poses)} pad poses "
                         "do not agree")
    cop_world, origins, forces = (np.zeros((J, F, 3)) for _ in range(3))
    for f in range(F):
        pos, rot = (np.asarray(a, np.float64) for a in pad_poses[f])
        rot = rot.reshape(3, 3)
        for j in range(J):
            cop_world[j, f] = pad_point_to_world(pos, rot, cop[j, f])
            origins[j, f] = cop_world[j, f] if np.isfinite(cop[j, f]).all() else pos
            forces[j, f] = rot @ np.nan_to_num(wrench[j, f, :3])
    events = package_events(package)[:J]
    colors = np.stack([faded_color(e, j) for j, e in enumerate(events)])
    opacity = np.array([HORIZON_OPACITY[min(j, len(HORIZON_OPACITY) - 1)] for j in range(J)])
    return PredictedContactGeometry(cop_world, origins, forces, events, colors, opacity)


class PredictedContact:
    """The predicted fingertip forces and CoPs of one contact package, faded with the horizon."""

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/predicted", n_horizons: int = 3,
                 cop_radius: float = 0.002):
        self.server = server
        self.arrows: list[ForceArrows] = []
        for j in range(n_horizons):
            a = ForceArrows(server, f"{name}/h{j + 1}", scale=FORCE_SCALE,
                            shaft_radius=HORIZON_SHAFT[j], head_radius=0.0032 - 0.0006 * j)
            if HORIZON_OPACITY[j] < 1:
                a.shaft.opacity = a.head.opacity = HORIZON_OPACITY[j]
            self.arrows.append(a)
        v, f = sphere_mesh(1.0, 12, 6)
        self.cops = server.scene.add_batched_meshes_simple(
            f"{name}/cop", v, f, np.zeros((0, 4)), np.zeros((0, 3)), visible=False, lod="off", cast_shadow=False)
        self.cop_radius = cop_radius
        self.geometry: PredictedContactGeometry | None = None

    def set(self, package: Mapping[str, np.ndarray], poses: Sequence[tuple[np.ndarray, np.ndarray]]
            ) -> PredictedContactGeometry:
        g = predicted_contact_geometry(package, poses)
        self.geometry = g
        with self.server.atomic():
            for j, arrows in enumerate(self.arrows):
                if j < len(g.events):
                    arrows.set(g.origins[j], g.forces[j], colors=g.colors[j])
                else:
                    arrows.clear()
            ok = np.isfinite(g.cop_world).all(-1)                   # (J, F)
            pts = g.cop_world[ok]
            if len(pts) == 0:
                self.cops.visible = False
            else:
                jj = np.nonzero(ok)[0]
                self.cops.batched_positions = pts.astype(np.float32)
                self.cops.batched_wxyzs = np.tile(np.array([1.0, 0, 0, 0], np.float32), (len(pts), 1))
                self.cops.batched_scales = np.full(len(pts), self.cop_radius, np.float32)
                self.cops.batched_colors = to_uint8_colors(g.colors[jj], len(pts))
                self.cops.batched_opacities = g.opacity[jj].astype(np.float32)
                self.cops.visible = True
        return g

    def clear(self) -> None:
        self.geometry = None
        with self.server.atomic():
            for a in self.arrows:
                a.clear()
            self.cops.visible = False
