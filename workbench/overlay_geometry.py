"""Viewer-free geometry behind the 3D view: rotations, arrows, camera framing, pad frames, unit meshes.

Everything here is plain numpy (plus ``mujoco`` for :func:`contact_forces`), so the
numbers the Viser overlays draw can be tested without a browser or a server.

Conventions
-----------
* Quaternions are ``(w, x, y, z)`` as in MuJoCo and Viser.
* A pose is ``(pos (3,), rot (3, 3))``; :func:`as_pose` also accepts a 4x4 homogeneous
  matrix or ``pos`` + a quaternion.
* Arrows: an arrow for vector ``v`` drawn with ``scale`` (m/N for forces) starts at the
  origin ``o`` and its tip lies exactly at ``o + scale * v``; its length is
  ``scale * |v|``.  The head is a cone of length ``min(head_length, head_fraction *
  length)``, the shaft a cylinder covering the rest.
* Pad frame (``hapticwam.data.schema``): x along the 36 mm length, y along the 27 mm
  width, z the pad normal into the object; grid fields ``[H, W]`` have rows along y and
  columns along x.  Cell ``(h, w)`` of an ``H x W`` grid has its centre at
  ``x = ((w + 0.5) / W - 0.5) * 0.036``, ``y = ((h + 0.5) / H - 0.5) * 0.027`` (row 0 at
  the most negative y).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from hapticwam.data.schema import PAD_SIZE

Array = np.ndarray

# --- rotations -----------------------------------------------------------------------


def quat_to_mat(wxyz: Array) -> Array:
    """``(..., 4)`` unit quaternions (w, x, y, z) -> ``(..., 3, 3)`` rotation matrices."""
    q = np.asarray(wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return r.reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(rot: Array) -> Array:
    """``(3, 3)`` rotation matrix -> ``(4,)`` unit quaternion (w, x, y, z), w >= 0."""
    m = np.asarray(rot, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_z_to(directions: Array) -> Array:
    """``(N, 3)`` unit directions -> ``(N, 4)`` quaternions rotating +z onto each one."""
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    # q = normalize(1 + z.d, z x d) with z x d = (-d_y, d_x, 0); antiparallel: pi about x.
    q = np.stack([1.0 + d[:, 2], -d[:, 1], d[:, 0], np.zeros(len(d))], axis=-1)
    anti = q[:, 0] < 1e-9
    q[anti] = (0.0, 1.0, 0.0, 0.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def as_pose(pose: Array, quat: Array | None = None) -> tuple[Array, Array]:
    """Normalise a pose to ``(pos (3,), rot (3, 3))``.

    ``pose`` is either a ``(4, 4)`` homogeneous matrix (``quat`` omitted) or a position
    ``(3,)`` with ``quat`` a ``(4,)`` quaternion (w, x, y, z) or a ``(3, 3)`` matrix.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if quat is None:
        if pose.shape != (4, 4):
            raise ValueError(f"pose must be a 4x4 matrix when no rotation is given, got {pose.shape}")
        return pose[:3, 3].copy(), pose[:3, :3].copy()
    if pose.shape != (3,):
        raise ValueError(f"pad/body position must have shape (3,), got {pose.shape}")
    rot = np.asarray(quat, dtype=np.float64)
    if rot.shape == (4,):
        rot = quat_to_mat(rot)
    elif rot.shape != (3, 3):
        raise ValueError(f"rotation must be a (4,) quaternion or a (3, 3) matrix, got {rot.shape}")
    return pose, rot


# --- arrows --------------------------------------------------------------------------

DEFAULT_HEAD_LENGTH = 0.012  # m, cone length of a long arrow
HEAD_FRACTION = 0.4          # a short arrow's cone takes at most this share of its length


class ArrowGeometry(NamedTuple):
    shaft_start: Array  # (N, 3) = origins
    shaft_end: Array    # (N, 3) base of the cone
    head_tip: Array     # (N, 3) = origins + scale * vectors
    length: Array       # (N,)   = scale * |vectors|  (m)


def arrows_geometry(origins: Array, vectors: Array, scale: float,
                    head_length: float = DEFAULT_HEAD_LENGTH) -> ArrowGeometry:
    """Batched arrow layout; rows with a non-finite input get NaN geometry and length 0."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
    if o.shape != v.shape:
        raise ValueError(f"origins {o.shape} and vectors {v.shape} must have the same shape")
    tip = o + scale * v
    length = np.linalg.norm(tip - o, axis=-1)
    bad = ~(np.isfinite(o).all(-1) & np.isfinite(v).all(-1))
    length[bad] = 0.0
    head = np.minimum(head_length, HEAD_FRACTION * length)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = (tip - o) / length[:, None]
        shaft_end = tip - head[:, None] * direction
    shaft_end[length == 0] = o[length == 0]
    return ArrowGeometry(o, shaft_end, tip, length)


def arrow_geometry(origin: Array, vector: Array, scale: float,
                   head_length: float = DEFAULT_HEAD_LENGTH) -> tuple[Array, Array, Array, float]:
    """One arrow: ``(shaft_start (3,), shaft_end (3,), head_tip (3,), length)``.

    ``head_tip == origin + scale * vector`` and ``length == scale * |vector|``.
    """
    g = arrows_geometry(origin, vector, scale, head_length)
    return g.shaft_start[0], g.shaft_end[0], g.head_tip[0], float(g.length[0])


# --- camera framing ------------------------------------------------------------------


def project(points: np.ndarray, position: Sequence[float], look_at: Sequence[float], fov: float,
            window: tuple[int, int]) -> np.ndarray:
    """``(N, 2)`` pixel coordinates (x right, y down) of world ``points`` seen by a camera at
    ``position`` looking at ``look_at`` with +z up and vertical field of view ``fov`` (rad);
    NaN for points behind the camera."""
    p = np.asarray(points, np.float64).reshape(-1, 3) - np.asarray(position, np.float64)
    f = np.asarray(look_at, np.float64) - np.asarray(position, np.float64)
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    depth = p @ f
    depth = np.where(depth > 1e-6, depth, np.nan)
    w, h = window
    tan = np.tan(fov / 2)
    x = (p @ r) / depth / (tan * w / h)
    y = (p @ u) / depth / tan
    return np.stack([(x + 1) * w / 2, (1 - y) * h / 2], axis=-1)


def frame_points(points: np.ndarray, direction: Sequence[float], fov: float, window: tuple[int, int],
                 panel_px: int = 0, border_px: int = 40, min_distance: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(position, look_at)`` of a camera looking along ``-direction`` (+z up, vertical field of
    view ``fov``) as close as it can be (but ``min_distance`` from the look-at point at least) with
    every one of ``points (N, 3)`` at least ``border_px`` inside the part of the ``window``
    (w, h px) left of a ``panel_px`` wide panel, centred there."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(-1)]
    d = np.asarray(direction, np.float64)
    d /= np.linalg.norm(d)
    right = np.cross(-d, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, -d)
    w, h = window
    x_lo, x_hi, y_lo, y_hi = border_px, w - panel_px - border_px, border_px, h - border_px
    centre = (p.min(0) + p.max(0)) / 2

    def camera(dist: float) -> tuple[np.ndarray, np.ndarray, bool]:
        look = centre.copy()
        for _ in range(8):                       # centre the points' pixel box in the free part
            xy = project(p, look + dist * d, look, fov, window)
            if not np.isfinite(xy).all():
                return look + dist * d, look, False
            ex = ((xy[:, 0].min() + xy[:, 0].max()) - (x_lo + x_hi)) / 2      # px right of centre
            ey = ((xy[:, 1].min() + xy[:, 1].max()) - (y_lo + y_hi)) / 2      # px below centre
            m_per_px = 2 * dist * np.tan(fov / 2) / h
            look = look + m_per_px * (ex * right - ey * up)
        xy = project(p, look + dist * d, look, fov, window)
        fits = (np.isfinite(xy).all() and xy[:, 0].min() >= x_lo and xy[:, 0].max() <= x_hi
                and xy[:, 1].min() >= y_lo and xy[:, 1].max() <= y_hi)
        return look + dist * d, look, bool(fits)

    lo, hi = 0.01, 0.1
    while not camera(hi)[2] and hi < 100:
        lo, hi = hi, 2 * hi
    for _ in range(30):                          # the closest distance at which everything fits
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if camera(mid)[2] else (mid, hi)
    pos, look, _ = camera(max(hi, min_distance))
    return pos, look


# --- pad frame -----------------------------------------------------------------------


def pad_point_to_world(pad_pos: Array, pad_rot: Array, cop_xy: Array) -> Array:
    """A point ``(x, y)`` on the pad face (pad frame, m) -> world ``(3,)``.

    ``pad_rot`` is a ``(3, 3)`` matrix or a ``(4,)`` quaternion.  A NaN CoP (no contact)
    gives a NaN point.
    """
    pos, rot = as_pose(pad_pos, pad_rot)
    xy = np.asarray(cop_xy, dtype=np.float64).reshape(2)
    return pos + rot @ np.array([xy[0], xy[1], 0.0])


def pad_cell_centers(grid_hw: tuple[int, int], pad_size: tuple[float, float] = PAD_SIZE) -> Array:
    """``(H, W, 2)`` pad-frame ``(x, y)`` centres of the cells of an ``H x W`` grid."""
    h, w = grid_hw
    length, width = pad_size
    x = ((np.arange(w) + 0.5) / w - 0.5) * length
    y = ((np.arange(h) + 0.5) / h - 0.5) * width
    return np.stack(np.meshgrid(x, y, indexing="xy"), axis=-1)


# --- colour --------------------------------------------------------------------------


def to_uint8_colors(colors: Array, n: int) -> Array:
    """Colours as floats in [0, 1] or integers in [0, 255], one ``(3,)`` or ``(n, 3)`` -> ``(n, 3)`` uint8."""
    c = np.asarray(colors)
    if c.dtype.kind == "f":
        c = np.round(np.clip(c, 0.0, 1.0) * 255.0)
    c = np.clip(c, 0, 255).astype(np.uint8)
    if c.shape == (3,):
        c = np.tile(c, (n, 1))
    if c.shape != (n, 3):
        raise ValueError(f"colors must have shape (3,) or ({n}, 3), got {c.shape}")
    return c


def colorize(field: Array, lut: Array, vmin: float, vmax: float) -> Array:
    """``(H, W)`` scalar field -> ``(H, W, 3)`` uint8 through a ``(K, 3)`` uint8 lookup table.

    Values are clipped to ``[vmin, vmax]``; NaN cells get the lowest colour.
    """
    f = np.asarray(field, dtype=np.float64)
    span = max(float(vmax) - float(vmin), 1e-12)
    t = np.nan_to_num((f - vmin) / span, nan=0.0)
    idx = np.clip(np.round(t * (len(lut) - 1)), 0, len(lut) - 1).astype(np.int64)
    return np.asarray(lut, dtype=np.uint8)[idx]


# --- unit meshes (vertices (V, 3) float32, faces (F, 3) uint32, outward CCW winding) ------


def _revolve(z: Array, r: Array, segments: int) -> tuple[Array, Array]:
    """Surface of revolution about z of the profile ``(z_k, r_k)``, ordered bottom to top.

    The first and last profile points must lie on the axis (r = 0): they become poles.
    Repeating a profile point gives a crease (separate vertices, so no smoothed normal).
    """
    z, r = np.asarray(z, float), np.asarray(r, float)
    if r[0] != 0 or r[-1] != 0:
        raise ValueError("profile must start and end on the axis")
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    rings = [np.stack([rk * np.cos(phi), rk * np.sin(phi), np.full(segments, zk)], -1)
             for zk, rk in zip(z[1:-1], r[1:-1])]
    verts = np.concatenate([[[0.0, 0.0, z[0]]], *rings, [[0.0, 0.0, z[-1]]]])
    top = len(verts) - 1
    j = np.arange(segments)
    jn = (j + 1) % segments
    faces = [np.stack([np.zeros(segments, int), 1 + jn, 1 + j], -1)]  # bottom fan
    for i in range(len(rings) - 1):
        a, b = 1 + i * segments, 1 + (i + 1) * segments
        faces.append(np.stack([a + j, a + jn, b + jn], -1))
        faces.append(np.stack([a + j, b + jn, b + j], -1))
    last = 1 + (len(rings) - 1) * segments
    faces.append(np.stack([last + j, last + jn, np.full(segments, top)], -1))  # top fan
    return verts.astype(np.float32), np.concatenate(faces).astype(np.uint32)


def box_mesh(half_sizes: Array) -> tuple[Array, Array]:
    """Box with the given half sizes, 4 vertices per face (flat shading)."""
    hx, hy, hz = np.asarray(half_sizes, float)
    verts, faces = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            u[(axis + 1) % 3] = 1.0
            v = np.cross(n, u)
            c = len(verts)
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                verts.append(n + a * u + b * v)
            faces += [(c, c + 1, c + 2), (c, c + 2, c + 3)]
    verts = np.asarray(verts) * np.array([hx, hy, hz])
    return verts.astype(np.float32), np.asarray(faces, dtype=np.uint32)


def sphere_mesh(radius: float = 1.0, segments: int = 24, rings: int = 12) -> tuple[Array, Array]:
    theta = np.linspace(np.pi, 0.0, rings + 1)
    r = radius * np.sin(theta)
    r[0] = r[-1] = 0.0
    return _revolve(radius * np.cos(theta), r, segments)


def ellipsoid_mesh(radii: Array, segments: int = 24, rings: int = 12) -> tuple[Array, Array]:
    v, f = sphere_mesh(1.0, segments, rings)
    return (v * np.asarray(radii, np.float32)).astype(np.float32), f


def capsule_mesh(radius: float, half_length: float, segments: int = 24, rings: int = 12) -> tuple[Array, Array]:
    """Capsule along z: a cylinder of half length ``half_length`` with hemispherical caps."""
    half = rings // 2
    theta = np.linspace(np.pi, np.pi / 2, half + 1)
    zb, rb = radius * np.cos(theta) - half_length, radius * np.sin(theta)
    rb[0] = 0.0
    z = np.concatenate([zb, -zb[::-1]])
    r = np.concatenate([rb, rb[::-1]])
    return _revolve(z, r, segments)


def cylinder_mesh(radius: float, half_length: float, segments: int = 24) -> tuple[Array, Array]:
    """Closed cylinder along z, centred, with creased rims."""
    h = half_length
    return _revolve([-h, -h, -h, h, h, h], [0, radius, radius, radius, radius, 0], segments)


def cone_mesh(radius: float = 1.0, height: float = 1.0, segments: int = 16) -> tuple[Array, Array]:
    """Cone with its base disc at z = 0 and its tip at z = ``height``."""
    return _revolve([0.0, 0.0, 0.0, height], [0.0, radius, radius, 0.0], segments)


def plane_mesh(half_x: float, half_y: float) -> tuple[Array, Array]:
    """Rectangle in the xy plane, normal +z."""
    v = np.array([[-half_x, -half_y, 0], [half_x, -half_y, 0], [half_x, half_y, 0], [-half_x, half_y, 0]])
    return v.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)


def mesh_volume(verts: Array, faces: Array) -> float:
    """Signed volume of a closed triangle mesh (positive when faces wind outward)."""
    v = np.asarray(verts, np.float64)[np.asarray(faces, np.int64)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


# --- MuJoCo contacts -------------------------------------------------------------------


def contact_forces(model, data, geoms: set[int] | None = None) -> tuple[Array, Array]:
    """World contact points ``(n, 3)`` and forces ``(n, 3)`` (N) of the active contacts.

    Each force is the one geom1 exerts on geom2 (MuJoCo's contact normal points from
    geom1 to geom2), from ``mj_contactForce`` rotated out of the contact frame.  With
    ``geoms`` given, only contacts touching one of those geom ids are returned.
    """
    import mujoco

    points, forces = [], []
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if geoms is not None and c.geom1 not in geoms and c.geom2 not in geoms:
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        frame = np.asarray(c.frame).reshape(3, 3)  # rows: normal, tangent1, tangent2
        points.append(np.array(c.pos))
        forces.append(frame.T @ f6[:3])
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.asarray(points), np.asarray(forces)
