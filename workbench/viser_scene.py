"""A MuJoCo model mirrored into a Viser scene: one node per body, one mesh per visual geom.

Layout of the scene tree (names like paths)::

    <root>/<body name>                 a frame node, posed from data.xpos / data.xquat
    <root>/<body name>/<geom name>     a mesh fixed in its body (geom_pos / geom_quat)

Unnamed bodies are called ``body<id>`` and unnamed geoms ``geom<id>``; a ``/`` inside
a MuJoCo name becomes ``_``.  Only geoms whose group is in ``groups`` (default 0, 1, 2,
MuJoCo's default visible groups) and whose alpha is non-zero are built, so tactile skins
kept in group 5 never reach the browser.  Per frame, :meth:`MujocoViserScene.update`
sends one pose per *moving* body (bodies welded to the world are posed once).
"""
from __future__ import annotations

from typing import Iterable

import mujoco
import numpy as np
import viser

from workbench.overlay_geometry import (
    box_mesh,
    capsule_mesh,
    cylinder_mesh,
    ellipsoid_mesh,
    plane_mesh,
    sphere_mesh,
)

_G = mujoco.mjtGeom
INFINITE_PLANE_HALF = 2.0  # m, drawn half size of a plane whose MuJoCo size is 0 (infinite)


def _clean(name: str) -> str:
    return name.replace("/", "_")


def body_node_name(model: mujoco.MjModel, body_id: int, root: str = "/world") -> str:
    name = model.body(body_id).name or f"body{body_id}"
    return f"{root.rstrip('/')}/{_clean(name)}"


def geom_node_name(model: mujoco.MjModel, geom_id: int, root: str = "/world") -> str:
    name = model.geom(geom_id).name or f"geom{geom_id}"
    return f"{body_node_name(model, int(model.geom_bodyid[geom_id]), root)}/{_clean(name)}"


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """RGBA in [0, 1]: the material's colour when the geom has one, else ``geom_rgba``."""
    matid = int(model.geom_matid[geom_id])
    if 0 <= matid < model.nmat:
        return np.asarray(model.mat_rgba[matid], dtype=np.float64)
    return np.asarray(model.geom_rgba[geom_id], dtype=np.float64)


def geom_mesh(model: mujoco.MjModel, geom_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a geom in its own frame: ``(vertices (V, 3) float32, faces (F, 3) uint32)``.

    Raises ``ValueError`` for geom types with no surface to draw (heightfields, SDFs).
    """
    gtype = int(model.geom_type[geom_id])
    size = model.geom_size[geom_id]
    if gtype == _G.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else INFINITE_PLANE_HALF
        hy = size[1] if size[1] > 0 else INFINITE_PLANE_HALF
        return plane_mesh(hx, hy)
    if gtype == _G.mjGEOM_BOX:
        return box_mesh(size)
    if gtype == _G.mjGEOM_SPHERE:
        return sphere_mesh(size[0])
    if gtype == _G.mjGEOM_CAPSULE:
        return capsule_mesh(size[0], size[1])
    if gtype == _G.mjGEOM_CYLINDER:
        return cylinder_mesh(size[0], size[1])
    if gtype == _G.mjGEOM_ELLIPSOID:
        return ellipsoid_mesh(size)
    if gtype == _G.mjGEOM_MESH:
        mid = int(model.geom_dataid[geom_id])
        v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        f0, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        verts = np.asarray(model.mesh_vert[v0:v0 + nv], dtype=np.float32)
        faces = np.asarray(model.mesh_face[f0:f0 + nf], dtype=np.uint32)
        return verts, faces
    raise ValueError(f"geom {geom_id} ({model.geom(geom_id).name!r}) has type "
                     f"{_G(gtype).name}, which the Viser scene does not draw")


DRAWN_TYPES = {int(t) for t in (_G.mjGEOM_PLANE, _G.mjGEOM_BOX, _G.mjGEOM_SPHERE, _G.mjGEOM_CAPSULE,
                                _G.mjGEOM_CYLINDER, _G.mjGEOM_ELLIPSOID, _G.mjGEOM_MESH)}


class MujocoViserScene:
    """Mirror of ``model`` under ``root`` on ``server``; call :meth:`update` with fresh data.

    Attributes:
        geom_handles: geom id -> viser mesh handle, for every drawn geom.
        body_handles: body id -> viser frame handle, for every body that owns a drawn geom.
        moving_bodies: ids of the bodies whose pose :meth:`update` sends.
    """

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, root: str = "/world",
                 groups: Iterable[int] = (0, 1, 2), data: mujoco.MjData | None = None):
        self.server = server
        self.model = model
        self.root = root.rstrip("/") or "/world"
        self.groups = tuple(int(g) for g in groups)
        if data is None:
            data = mujoco.MjData(model)
            mujoco.mj_kinematics(model, data)
        self.geom_handles: dict[int, viser.MeshHandle] = {}
        self.body_handles: dict[int, viser.FrameHandle] = {}
        with server.atomic():
            for g in range(model.ngeom):
                if not self.is_drawn(g):
                    continue
                b = int(model.geom_bodyid[g])
                if b not in self.body_handles:
                    self.body_handles[b] = server.scene.add_frame(
                        body_node_name(model, b, self.root), show_axes=False,
                        position=data.xpos[b].copy(), wxyz=data.xquat[b].copy())
                verts, faces = geom_mesh(model, g)
                is_plane = int(model.geom_type[g]) == _G.mjGEOM_PLANE
                rgba = geom_rgba(model, g)
                self.geom_handles[g] = server.scene.add_mesh_simple(
                    geom_node_name(model, g, self.root), verts, faces,
                    color=tuple(int(round(c * 255)) for c in np.clip(rgba[:3], 0, 1)),
                    opacity=float(rgba[3]) if rgba[3] < 1 else None,
                    flat_shading=int(model.geom_type[g]) in (_G.mjGEOM_MESH, _G.mjGEOM_BOX),
                    side="double" if is_plane else "front",
                    cast_shadow=not is_plane,  # a plane shadowing itself shows acne stripes
                    position=model.geom_pos[g].copy(), wxyz=model.geom_quat[g].copy())
        welded = model.body_weldid
        self.moving_bodies = np.array(sorted(b for b in self.body_handles
                                             if welded[b] != 0 or model.body_mocapid[b] >= 0), dtype=np.int64)

    def is_drawn(self, geom_id: int) -> bool:
        """Whether a geom is visual: in a shown group, non-zero alpha and a drawable type."""
        m = self.model
        return (int(m.geom_group[geom_id]) in self.groups and geom_rgba(m, geom_id)[3] > 0
                and int(m.geom_type[geom_id]) in DRAWN_TYPES)

    def node_name(self, geom_id: int) -> str:
        return geom_node_name(self.model, geom_id, self.root)

    def set_body_poses(self, xpos: np.ndarray, xquat: np.ndarray) -> None:
        """Pose the moving bodies from ``(nbody, 3)`` positions and ``(nbody, 4)`` quaternions."""
        xpos = np.asarray(xpos, dtype=np.float64)
        xquat = np.asarray(xquat, dtype=np.float64)
        with self.server.atomic():
            for b in self.moving_bodies:
                h = self.body_handles[int(b)]
                h.position = xpos[b]
                h.wxyz = xquat[b]

    def update(self, data: mujoco.MjData) -> None:
        """Send the current body poses (``data.xpos`` / ``data.xquat``, after mj_kinematics)."""
        self.set_body_poses(data.xpos, data.xquat)

    def set_visible(self, visible: bool) -> None:
        with self.server.atomic():
            for h in self.body_handles.values():
                h.visible = visible

    def remove(self) -> None:
        """Delete every node this scene added."""
        with self.server.atomic():
            for h in self.geom_handles.values():
                h.remove()
            for h in self.body_handles.values():
                h.remove()
        self.geom_handles.clear()
        self.body_handles.clear()
        self.moving_bodies = np.zeros(0, dtype=np.int64)
