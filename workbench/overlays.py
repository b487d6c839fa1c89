"""Contact overlays drawn on a Viser server beside the MuJoCo scene.

Node names (defaults)::

    /overlays/forces/{shaft,head}       ForceArrows: batched cylinders + cones
    /overlays/pads/<i>/heatmap          PadHeatmap: a textured quad on a pad face
    /overlays/cop                       CopMarker: a sphere at the centre of pressure
    /overlays/slip                      SlipIndicator: batched spheres, green -> red
    /overlays/wrench/{shaft,head}       WrenchArrow: arm-side force (and torque) at the wrist
    /overlays/chunks/{candidates,chosen,vetoed}   ChunkPolylines
    /overlays/images/<label>            ImagePanel in the scene (or a GUI image)

Scales: forces draw at ``FORCE_SCALE`` = 0.005 m/N (a 10 N force is a 5 cm arrow, the
tip at ``origin + 0.005 * F``), torques at ``TORQUE_SCALE`` = 0.1 m/(N m).  Every
``set`` call batches its messages inside ``server.atomic()``; geometry comes from
:mod:`workbench.overlay_geometry` so it can be tested without a browser.
"""
from __future__ import annotations

from typing import Sequence

import matplotlib
import numpy as np
import viser

from hapticwam.data.schema import CONTACT_STATE, MECH_CHANNELS, PAD_SIZE
from workbench.overlay_geometry import (
    DEFAULT_HEAD_LENGTH,
    ArrowGeometry,
    arrows_geometry,
    as_pose,
    colorize,
    cone_mesh,
    cylinder_mesh,
    mat_to_quat,
    pad_point_to_world,
    quat_z_to,
    sphere_mesh,
    to_uint8_colors,
)

FORCE_SCALE = 0.005   # m per N
TORQUE_SCALE = 0.1    # m per N m
MIN_ARROW = 1e-4      # m; arrows shorter than this are not drawn

_IDENTITY = (1.0, 0.0, 0.0, 0.0)


def colormap_lut(name: str = "inferno", n: int = 256) -> np.ndarray:
    """``(n, 3)`` uint8 lookup table of a matplotlib colormap."""
    rgba = matplotlib.colormaps[name](np.linspace(0.0, 1.0, n))
    return np.round(rgba[:, :3] * 255).astype(np.uint8)


def _unit_shaft() -> tuple[np.ndarray, np.ndarray]:
    v, f = cylinder_mesh(1.0, 0.5, segments=12)
    return v + np.array([0, 0, 0.5], np.float32), f  # z in [0, 1]


class ForceArrows:
    """Batched arrows, one per row of ``set``; the arrow for ``F`` ends at ``origin + scale * F``.

    The shaft is a unit cylinder and the head a unit cone, each one instanced mesh, so
    any number of arrows costs two scene nodes and one message each per update.
    """

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/forces", *,
                 scale: float = FORCE_SCALE, color: Sequence[int] = (255, 0, 255),
                 shaft_radius: float = 0.0015, head_radius: float = 0.004,
                 head_length: float = DEFAULT_HEAD_LENGTH, min_length: float = MIN_ARROW):
        self.server, self.name = server, name
        self.scale, self.color = float(scale), tuple(color)
        self.shaft_radius, self.head_radius, self.head_length = shaft_radius, head_radius, head_length
        self.min_length = min_length
        none4, none3 = np.zeros((0, 4)), np.zeros((0, 3))
        sv, sf = _unit_shaft()
        hv, hf = cone_mesh(1.0, 1.0, segments=16)
        self.shaft = server.scene.add_batched_meshes_simple(
            f"{name}/shaft", sv, sf, none4, none3, visible=False, lod="off", cast_shadow=False)
        self.head = server.scene.add_batched_meshes_simple(
            f"{name}/head", hv, hf, none4, none3, visible=False, lod="off", cast_shadow=False)
        self.geometry = ArrowGeometry(none3, none3, none3, np.zeros(0))  # of the drawn arrows
        self.colors = np.zeros((0, 3), np.uint8)

    @property
    def count(self) -> int:
        return len(self.geometry.length)

    def set(self, origins: np.ndarray, vectors: np.ndarray, colors: np.ndarray | None = None,
            scale: float | None = None) -> ArrowGeometry:
        """Draw ``(N, 3)`` vectors (N) at ``(N, 3)`` origins; returns the drawn arrows' geometry.

        ``colors`` is one colour or ``(N, 3)`` (uint8 0-255 or float 0-1); ``scale`` (m/N)
        overrides the default for this call.  Arrows shorter than ``min_length`` and rows
        with NaN are hidden.
        """
        scale = self.scale if scale is None else float(scale)
        g = arrows_geometry(origins, vectors, scale, self.head_length)
        n_in = len(g.length)
        c = to_uint8_colors(self.color if colors is None else colors, n_in)
        keep = g.length > self.min_length
        g = ArrowGeometry(*(a[keep] for a in g))
        self.geometry, self.colors = g, c[keep]
        with self.server.atomic():
            if not keep.any():
                self.shaft.visible = self.head.visible = False
                return g
            d = (g.head_tip - g.shaft_start) / g.length[:, None]
            q = quat_z_to(d)
            shaft_len = np.linalg.norm(g.shaft_end - g.shaft_start, axis=-1)
            head_len = g.length - shaft_len
            head_r = self.head_radius * np.minimum(1.0, head_len / self.head_length)
            sr = np.full(len(g.length), self.shaft_radius)
            for h, pos, sc in ((self.shaft, g.shaft_start, np.stack([sr, sr, shaft_len], -1)),
                               (self.head, g.shaft_end, np.stack([head_r, head_r, head_len], -1))):
                h.batched_positions = pos.astype(np.float32)
                h.batched_wxyzs = q.astype(np.float32)
                h.batched_scales = sc.astype(np.float32)
                h.batched_colors = self.colors
                h.visible = True
        return g

    def clear(self) -> None:
        self.set(np.zeros((0, 3)), np.zeros((0, 3)))

    def remove(self) -> None:
        self.shaft.remove()
        self.head.remove()


class PadHeatmap:
    """A ``(H, W)`` field drawn as an image on a pad face (36 x 27 mm by default).

    The image lies in the pad frame's xy plane, lifted ``lift`` along the pad normal.
    Field rows run along pad y and columns along x, row 0 at the most negative y
    (``overlay_geometry.pad_cell_centers``); Viser's image quad puts image row 0 at
    local -y, so the field is sent unflipped.  A boolean field is drawn as a contact mask.
    """

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/pads/0", *,
                 pad_size: tuple[float, float] = PAD_SIZE, cmap: str = "inferno",
                 lift: float = 0.0005, mask_colors: tuple[Sequence[int], Sequence[int]] = ((40, 40, 40), (0, 220, 255)),
                 min_pixels: int = 192):
        self.server, self.name, self.pad_size = server, name, pad_size
        self.lut = colormap_lut(cmap)
        self.mask_colors = np.asarray(mask_colors, np.uint8)
        self.min_pixels = min_pixels
        self.frame = server.scene.add_frame(name, show_axes=False, visible=False)
        self.image = server.scene.add_image(
            f"{name}/heatmap", np.zeros((2, 2, 3), np.uint8), render_width=pad_size[0],
            render_height=pad_size[1], position=(0.0, 0.0, lift), cast_shadow=False, receive_shadow=False)
        self.rgb = np.zeros((2, 2, 3), np.uint8)  # last image sent, before upsampling
        self.pos, self.rot = np.zeros(3), np.eye(3)

    def set_pose(self, pose: np.ndarray, quat: np.ndarray | None = None) -> None:
        """Pad pose: a 4x4 matrix, or a position with a (w, x, y, z) quaternion or 3x3 matrix."""
        self.pos, self.rot = as_pose(pose, quat)
        with self.server.atomic():
            self.frame.position = self.pos
            self.frame.wxyz = mat_to_quat(self.rot)

    def set(self, field: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
        """Draw a ``(H, W)`` field; returns the ``(H, W, 3)`` uint8 image (before upsampling).

        Scalar fields map ``[vmin, vmax]`` (default ``0`` and the field's max) through the
        colormap; NaN cells take the lowest colour.
        """
        f = np.asarray(field)
        if f.ndim != 2:
            raise ValueError(f"pad field must have shape (H, W), got {f.shape}")
        if f.dtype == bool:
            rgb = self.mask_colors[f.astype(np.int64)]
        else:
            lo = 0.0 if vmin is None else float(vmin)
            if vmax is not None:
                hi = float(vmax)
            else:
                finite = f[np.isfinite(f)]
                hi = float(finite.max()) if finite.size else lo + 1.0
            rgb = colorize(f, self.lut, lo, hi if hi > lo else lo + 1.0)
        self.rgb = rgb
        up = max(1, -(-self.min_pixels // f.shape[1]))  # nearest-neighbour upsampling keeps taxels crisp
        with self.server.atomic():
            self.image.image = np.repeat(np.repeat(rgb, up, 0), up, 1)
            self.frame.visible = True
        return rgb

    def hide(self) -> None:
        self.frame.visible = False


class CopMarker:
    """A sphere at the centre of pressure (world coordinates); hidden while the CoP is NaN."""

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/cop", *,
                 radius: float = 0.0025, color: Sequence[int] = (255, 230, 0)):
        self.server = server
        self.handle = server.scene.add_icosphere(name, radius=radius, color=tuple(color),
                                                 subdivisions=2, visible=False, cast_shadow=False)
        self.position = np.full(3, np.nan)

    def set(self, cop_world: np.ndarray) -> bool:
        """Place the marker at ``(3,)`` world coordinates; returns whether it is shown."""
        p = np.asarray(cop_world, dtype=np.float64).reshape(3)
        self.position = p
        shown = bool(np.isfinite(p).all())
        with self.server.atomic():
            if shown:
                self.handle.position = p
            self.handle.visible = shown
        return shown

    def set_from_pad(self, pad_pos: np.ndarray, pad_rot: np.ndarray, cop_xy: np.ndarray) -> bool:
        """Place the marker at a pad-frame CoP ``(x, y)`` (m); ``pad_rot`` a 3x3 matrix or quaternion."""
        return self.set(pad_point_to_world(pad_pos, pad_rot, cop_xy))


class SlipIndicator:
    """One sphere per finger, coloured green (slip 0) to red (slip 1), growing with slip."""

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/slip", *,
                 radius: float = 0.003):
        self.server, self.radius = server, radius
        v, f = sphere_mesh(1.0, 16, 8)
        self.handle = server.scene.add_batched_meshes_simple(
            name, v, f, np.zeros((0, 4)), np.zeros((0, 3)), visible=False, lod="off", cast_shadow=False)
        self.colors = np.zeros((0, 3), np.uint8)

    @staticmethod
    def slip_color(slip: np.ndarray) -> np.ndarray:
        s = np.clip(np.asarray(slip, np.float64), 0.0, 1.0)[..., None]
        return np.round((1 - s) * np.array([0, 200, 0]) + s * np.array([255, 0, 0])).astype(np.uint8)

    def set(self, positions: np.ndarray, slip: np.ndarray) -> int:
        """``(N, 3)`` world positions and ``(N,)`` slip scores in [0, 1]; returns the number shown."""
        p = np.asarray(positions, np.float64).reshape(-1, 3)
        s = np.asarray(slip, np.float64).reshape(-1)
        keep = np.isfinite(p).all(-1) & np.isfinite(s)
        p, s = p[keep], s[keep]
        self.colors = self.slip_color(s)
        with self.server.atomic():
            if len(p) == 0:
                self.handle.visible = False
                return 0
            self.handle.batched_positions = p.astype(np.float32)
            self.handle.batched_wxyzs = np.tile(np.array(_IDENTITY, np.float32), (len(p), 1))
            self.handle.batched_scales = (self.radius * (1.0 + np.clip(s, 0, 1))).astype(np.float32)
            self.handle.batched_colors = self.colors
            self.handle.visible = True
        return len(p)


class WrenchArrow:
    """The arm-side wrench at the wrist: force at ``force_scale`` m/N, torque at ``torque_scale`` m/(N m)."""

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/wrench", *,
                 force_scale: float = FORCE_SCALE, torque_scale: float | None = TORQUE_SCALE,
                 force_color: Sequence[int] = (255, 140, 0), torque_color: Sequence[int] = (0, 170, 255)):
        self.force_scale, self.torque_scale = force_scale, torque_scale
        self.palette = np.array([force_color, torque_color], np.uint8)
        self.arrows = ForceArrows(server, name, scale=1.0, shaft_radius=0.002, head_radius=0.005)

    def set(self, wrist_pos: np.ndarray, wrench: np.ndarray) -> ArrowGeometry:
        """``wrist_pos (3,)`` world, ``wrench (6,)`` = force (N), torque (N m) in the world/base frame."""
        w = np.asarray(wrench, np.float64).reshape(6)
        o = np.asarray(wrist_pos, np.float64).reshape(1, 3)
        vecs = [w[:3] * self.force_scale]
        if self.torque_scale:
            vecs.append(w[3:] * self.torque_scale)
        n = len(vecs)
        return self.arrows.set(np.repeat(o, n, 0), np.asarray(vecs), self.palette[:n], scale=1.0)


class ChunkPolylines:
    """Candidate end-effector paths of one replan: ``(K, T, 3)``; the chosen one highlighted.

    Candidates draw as thin grey polylines, the chosen chunk as a thicker green one, and
    every vetoed gripper closing as a red sphere at the step where the chunk would close.  A
    candidate within 1 mm of the chosen path at every step is not drawn (it would hide it: with
    an action readout the candidates' chunks often coincide).
    """

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/chunks", *,
                 thickness: float = 0.0015, candidate_color: Sequence[int] = (150, 150, 170),
                 chosen_color: Sequence[int] = (0, 200, 80), veto_color: Sequence[int] = (230, 20, 20),
                 veto_radius: float = 0.005):
        self.server = server
        empty = np.zeros((1, 2, 3), np.float32)
        self.candidates = server.scene.add_line_segments(f"{name}/candidates", empty, tuple(candidate_color),
                                                         thickness=thickness, visible=False)
        self.chosen = server.scene.add_line_segments(f"{name}/chosen", empty, tuple(chosen_color),
                                                     thickness=2.5 * thickness, visible=False)
        v, f = sphere_mesh(1.0, 12, 6)
        self.vetoed = server.scene.add_batched_meshes_simple(
            f"{name}/vetoed", v, f, np.zeros((0, 4)), np.zeros((0, 3)), batched_colors=tuple(veto_color),
            visible=False, lod="off", cast_shadow=False)
        self.veto_radius = veto_radius
        self.veto_points = np.zeros((0, 3))
        self.same_m = 1e-3

    @staticmethod
    def segments(path: np.ndarray) -> np.ndarray:
        """``(T, 3)`` polyline -> ``(T - 1, 2, 3)`` segments."""
        p = np.asarray(path, np.float32)
        return np.stack([p[:-1], p[1:]], axis=1)

    def set(self, chunks: np.ndarray, chosen: int | None = None, vetoed: np.ndarray | None = None,
            close_step: np.ndarray | None = None) -> None:
        """``chunks (K, T, 3)`` world ee positions; ``chosen`` index; ``vetoed (K,)`` bool marks
        candidates whose closing was vetoed, drawn at ``close_step[k]`` (default the last step)."""
        c = np.asarray(chunks, np.float64)
        if c.ndim != 3 or c.shape[-1] != 3:
            raise ValueError(f"chunks must have shape (K, T, 3), got {c.shape}")
        k, t = c.shape[:2]
        # a candidate within ``same_m`` of the chosen path everywhere would only be drawn over it
        others = [self.segments(c[i]) for i in range(k) if i != chosen and t > 1
                  and not (chosen is not None and 0 <= chosen < k and np.abs(c[i] - c[chosen]).max() <= self.same_m)]
        vet = np.zeros(k, bool) if vetoed is None else np.asarray(vetoed, bool).reshape(k)
        steps = np.full(k, t - 1) if close_step is None else np.clip(np.asarray(close_step, int).reshape(k), 0, t - 1)
        self.veto_points = c[np.flatnonzero(vet), steps[vet]]
        with self.server.atomic():
            self.candidates.visible = bool(others)
            if others:
                self.candidates.points = np.concatenate(others)
            show_chosen = chosen is not None and 0 <= chosen < k and t > 1
            self.chosen.visible = show_chosen
            if show_chosen:
                self.chosen.points = self.segments(c[chosen])
            self.vetoed.visible = len(self.veto_points) > 0
            if len(self.veto_points):
                n = len(self.veto_points)
                self.vetoed.batched_positions = self.veto_points.astype(np.float32)
                self.vetoed.batched_wxyzs = np.tile(np.array(_IDENTITY, np.float32), (n, 1))
                self.vetoed.batched_scales = np.full(n, self.veto_radius, np.float32)


def to_rgb_image(image: np.ndarray | Sequence[np.ndarray], lut: np.ndarray, gap: int = 2) -> np.ndarray:
    """An image for display as ``(H, W, 3)`` uint8.

    Accepts uint8 RGB, float RGB in [0, 1], a scalar ``(H, W)`` field (colourised over its
    own range), or a sequence of those (e.g. the two fingers' gels), tiled left to right
    with ``gap`` white pixels between them.
    """
    if isinstance(image, (list, tuple)) or (isinstance(image, np.ndarray) and image.ndim == 4):
        tiles = [to_rgb_image(im, lut) for im in image]
        h = max(t.shape[0] for t in tiles)
        pad = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0)), constant_values=255) for t in tiles]
        sep = np.full((h, gap, 3), 255, np.uint8)
        out = [pad[0]]
        for t in pad[1:]:
            out += [sep, t]
        return np.concatenate(out, axis=1)
    a = np.asarray(image)
    if a.ndim == 2:
        finite = a[np.isfinite(a)] if a.dtype.kind == "f" else a
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        return colorize(a, lut, lo, hi if hi > lo else lo + 1.0)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"image must be (H, W), (H, W, 3) or a sequence of them, got {a.shape}")
    if a.dtype.kind == "f":
        return np.round(np.clip(a, 0, 1) * 255).astype(np.uint8)
    return a.astype(np.uint8)


class ImagePanel:
    """An RGB / gel / field image shown in the GUI panel (``where="gui"``) or in the 3D scene."""

    def __init__(self, server: viser.ViserServer, label: str, *, where: str = "gui",
                 shape: tuple[int, int] = (64, 64), render_width: float = 0.2,
                 position: Sequence[float] = (0.0, 0.0, 0.5), wxyz: Sequence[float] = _IDENTITY,
                 cmap: str = "viridis"):
        if where not in ("gui", "scene"):
            raise ValueError(f"where must be 'gui' or 'scene', got {where!r}")
        self.where, self.render_width = where, render_width
        self.lut = colormap_lut(cmap)
        blank = np.zeros((*shape, 3), np.uint8)
        self.last = blank
        self.server = server
        if where == "gui":
            self.handle = server.gui.add_image(blank, label=label)
        else:
            name = "/overlays/images/" + label.replace("/", "_").replace(" ", "_")
            self.handle = server.scene.add_image(name, blank, render_width=render_width,
                                                 render_height=render_width * shape[0] / shape[1],
                                                 position=tuple(position), wxyz=tuple(wxyz))

    def set(self, image: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """Show an image (see :func:`to_rgb_image` for accepted forms); returns the RGB sent."""
        rgb = to_rgb_image(image, self.lut)
        with self.server.atomic():
            if self.where == "scene" and rgb.shape[:2] != self.last.shape[:2]:
                self.handle.render_height = self.render_width * rgb.shape[0] / rgb.shape[1]
            self.handle.image = rgb
        self.last = rgb
        return rgb


_STATE = {name: i for i, name in enumerate(CONTACT_STATE)}


class TactileOverlay:
    """Both fingertips from one ``tactile/state`` row: force arrow at the CoP, CoP, slip, heatmap.

    ``state`` is ``(N_FINGERS, 11)`` in ``hapticwam.data.schema.CONTACT_STATE`` order;
    the resultant force (columns fx, fy, fz, pad frame) is rotated to world and drawn
    from the CoP (the pad centre while the CoP is NaN); ``fields`` ``(N_FINGERS, 8, H, W)``
    optionally paints channel ``field_channel`` on each pad.
    """

    def __init__(self, server: viser.ViserServer, name: str = "/overlays/tactile", *,
                 n_fingers: int = 2, force_scale: float = FORCE_SCALE,
                 force_color: Sequence[int] = (255, 0, 255), field_channel: str = "force_z"):
        self.server = server
        self.channel = MECH_CHANNELS.index(field_channel)
        self.forces = ForceArrows(server, f"{name}/forces", scale=force_scale, color=force_color)
        self.cops = [CopMarker(server, f"{name}/cop{i}") for i in range(n_fingers)]
        self.slip = SlipIndicator(server, f"{name}/slip")
        self.heatmaps = [PadHeatmap(server, f"{name}/pad{i}") for i in range(n_fingers)]

    def set(self, pad_poses: Sequence[tuple[np.ndarray, np.ndarray]], state: np.ndarray,
            fields: np.ndarray | None = None, vmax: float | None = None) -> None:
        """``pad_poses``: per finger ``(pos (3,), rot (3, 3) or quat (4,))``; ``state (F, 11)``."""
        st = np.asarray(state, np.float64)
        origins, vectors, slip_at = [], [], []
        with self.server.atomic():
            for i, (pos, rot) in enumerate(pad_poses):
                p, r = as_pose(pos, rot)
                cop = st[i, [_STATE["cop_x"], _STATE["cop_y"]]]
                self.cops[i].set(pad_point_to_world(p, r, cop))
                at = pad_point_to_world(p, r, cop if np.isfinite(cop).all() else (0.0, 0.0))
                origins.append(at)
                vectors.append(r @ st[i, [_STATE["fx"], _STATE["fy"], _STATE["fz"]]])
                slip_at.append(p + r @ np.array([PAD_SIZE[0] / 2 + 0.006, 0.0, 0.0]))
                if fields is not None:
                    self.heatmaps[i].set_pose(p, r)
                    self.heatmaps[i].set(np.asarray(fields[i, self.channel], np.float64), vmin=0.0, vmax=vmax)
            self.forces.set(np.asarray(origins), np.asarray(vectors))
            self.slip.set(np.asarray(slip_at), st[: len(pad_poses), _STATE["slip"]])
