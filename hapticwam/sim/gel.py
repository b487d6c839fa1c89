"""Gel image renderer for the DM-Tac W2L-like fingertip (photometric shading + markers).

The real sensor films its elastomer from below through coloured side lights: a dent tilts
the gel surface, which changes how much of each light it reflects into the camera, and a
printed dot grid moves with the gel.  :class:`GelRenderer` reproduces both from the
mechanical fields the simulator already has:

* the gel surface height is ``-depth`` (mm), softened by a Gaussian (the gel does not follow
  a sharp indenter edge exactly); normals come from its gradients;
* three coloured lights (red, green, blue) at 120 degrees azimuth and a low elevation shade
  the surface Lambert-style; a flat gel renders as the uniform base colour;
* a marker grid (``marker_pitch_mm``) is drawn as soft dark dots whose positions are
  displaced by the in-plane deformation field (mm).

Everything is numpy + OpenCV on the taxel grid itself (one pixel per taxel); only the window
around the contact is shaded, the rest is a precomputed image of the undeformed gel.

Shapes: ``depth_mm`` is ``[H, W]``, ``deform_mm`` is ``[2, H, W]`` (x, y components in the
pad frame), the image is ``[H, W, 3]`` uint8 RGB with row ``h`` at pad ``y_h`` and column
``w`` at pad ``x_w`` (the schema's grid convention).
"""
from __future__ import annotations

import cv2
import numpy as np

from hapticwam.data import schema

# base gel colour (RGB, 0..255); light c (azimuth _LIGHT_AZIMUTHS[c] from pad +x) tints channel c
_BASE_RGB = np.array([118.0, 122.0, 128.0], dtype=np.float32)
_LIGHT_AZIMUTHS = np.array([0.0, 2.0 * np.pi / 3.0, 4.0 * np.pi / 3.0])
_LIGHT_GAIN = 190.0        # colour levels per unit change of n . L
_LIGHT_ELEVATION = np.deg2rad(25.0)
_MARKER_DARKNESS = 0.75    # fraction of brightness removed at a marker centre


class GelRenderer:
    """Renders ``[H, W, 3]`` uint8 gel images on one taxel grid.

    ``grid`` is ``(W, H)`` taxels over a ``pad_size`` (m) face.  ``height_blur_mm`` is the
    Gaussian sigma applied to the height map before shading; ``marker_pitch_mm`` and
    ``marker_radius_mm`` set the printed dot grid.
    """

    def __init__(self, grid: tuple[int, int] = (48, 36),
                 pad_size: tuple[float, float] = schema.PAD_SIZE,
                 height_blur_mm: float = 0.5, marker_pitch_mm: float = 3.0,
                 marker_radius_mm: float = 0.45):
        gw, gh = int(grid[0]), int(grid[1])
        if gw < 4 or gh < 3:
            raise ValueError(f"GelRenderer grid must be (W, H) with W >= 4, H >= 3, got {grid}")
        self.grid = (gw, gh)
        self.pitch_mm = (pad_size[0] * 1e3 / gw, pad_size[1] * 1e3 / gh)   # (x, y) mm per pixel
        self.blur_px = height_blur_mm / min(self.pitch_mm)
        xs = (np.arange(gw) + 0.5) * self.pitch_mm[0] - pad_size[0] * 1e3 / 2   # [W] mm
        ys = (np.arange(gh) + 0.5) * self.pitch_mm[1] - pad_size[1] * 1e3 / 2   # [H] mm
        self._x, self._y = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))  # [H, W]
        self.marker_pitch = float(marker_pitch_mm)
        self._inv_2r2 = np.float32(1.0 / (2.0 * marker_radius_mm ** 2))
        ce, se = np.cos(_LIGHT_ELEVATION), np.sin(_LIGHT_ELEVATION)
        # light directions (3 lights x xyz), pointing from the gel towards the light
        self._lights = np.stack([ce * np.cos(_LIGHT_AZIMUTHS), ce * np.sin(_LIGHT_AZIMUTHS),
                                 np.full(3, se)], axis=1).astype(np.float32)
        self._flat = self._lights[:, 2].copy()                                # n . L of a flat gel
        self._margin = int(np.ceil(4 * self.blur_px)) + 2
        flat = np.zeros((gh, gw), dtype=np.float32)
        self._rest = np.clip(self._shade(flat, self._x, self._y), 0, 255).astype(np.uint8)  # [H, W, 3]

    def _marker_layer(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Soft dot grid at positions (x, y) mm: 1 at a marker centre, 0 between markers."""
        p = self.marker_pitch
        dx = x - p * np.rint(x / p)                                           # [h, w] in [-p/2, p/2]
        dy = y - p * np.rint(y / p)
        return np.exp(-(dx * dx + dy * dy) * self._inv_2r2)

    def _shade(self, height: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Shaded RGB float image of a height map (mm) with markers at displaced (x, y) mm."""
        gx = cv2.Sobel(height, cv2.CV_32F, 1, 0, ksize=1, borderType=cv2.BORDER_REPLICATE)
        gy = cv2.Sobel(height, cv2.CV_32F, 0, 1, ksize=1, borderType=cv2.BORDER_REPLICATE)
        gx *= 0.5 / self.pitch_mm[0]                                          # slopes (mm / mm)
        gy *= 0.5 / self.pitch_mm[1]
        inv = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)                          # |n| normalisation
        shade = 1.0 - _MARKER_DARKNESS * self._marker_layer(x, y)
        img = np.empty(height.shape + (3,), dtype=np.float32)
        for c in range(3):                                                    # n = (-gx, -gy, 1) inv
            lx, ly, lz = self._lights[c]
            ndotl = (lz - lx * gx - ly * gy) * inv
            img[..., c] = (_BASE_RGB[c] + _LIGHT_GAIN * (ndotl - self._flat[c])) * shade
        return img

    def render(self, depth_mm: np.ndarray, deform_mm: np.ndarray | None = None) -> np.ndarray:
        """``depth_mm`` [H, W], ``deform_mm`` [2, H, W] or None -> RGB image [H, W, 3] uint8.

        Only the window around non-zero depth/deformation is shaded (plus the reach of the
        height blur); the rest is the precomputed undeformed gel.
        """
        gw, gh = self.grid
        if depth_mm.shape != (gh, gw):
            raise ValueError(f"GelRenderer.render: depth_mm must be [H, W] = {(gh, gw)}, got {depth_mm.shape}")
        if deform_mm is not None and deform_mm.shape != (2, gh, gw):
            raise ValueError(f"GelRenderer.render: deform_mm must be [2, H, W] = {(2, gh, gw)}, "
                             f"got {deform_mm.shape}")
        active = depth_mm != 0
        if deform_mm is not None:
            active = active | (deform_mm[0] != 0) | (deform_mm[1] != 0)
        rows = np.flatnonzero(active.any(axis=1))
        img = self._rest.copy()
        if rows.size == 0:
            return img
        cols = np.flatnonzero(active.any(axis=0))
        m = self._margin
        win = (slice(max(rows[0] - m, 0), min(rows[-1] + m + 1, gh)),
               slice(max(cols[0] - m, 0), min(cols[-1] + m + 1, gw)))
        height = -np.asarray(depth_mm[win], dtype=np.float32)                 # dents < 0
        if self.blur_px > 0.3:
            # blur over the whole window; pixels beyond the window are flat (height 0)
            height = cv2.GaussianBlur(height, (0, 0), self.blur_px, borderType=cv2.BORDER_CONSTANT)
        x, y = self._x[win], self._y[win]
        if deform_mm is not None:
            # a marker printed at x0 is seen at x0 + u(x0); sample with x0 ~ x - u(x)
            x = x - deform_mm[(0,) + win]
            y = y - deform_mm[(1,) + win]
        img[win] = np.clip(self._shade(height, x, y), 0.0, 255.0).astype(np.uint8)
        return img


def render_gel(depth_mm: np.ndarray, deform_mm: np.ndarray | None = None,
               pad_size: tuple[float, float] = schema.PAD_SIZE) -> np.ndarray:
    """One-off rendering (builds a :class:`GelRenderer` for the field's grid)."""
    gh, gw = depth_mm.shape
    return GelRenderer((gw, gh), pad_size).render(depth_mm, deform_mm)
