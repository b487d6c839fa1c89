"""Pose smoothing of a sampled chunk (beyond the paper): a Whittaker smoother on the cumulative targets.

A sampled chunk's pose rows carry row-to-row jitter that the demonstrations do not have (the
scripted expert moves in minimum-jerk segments and holds still while it closes): about 1.7 mm per
row and candidate for the shipped teacher, so the TCP wanders at 10-20 mm/s while the pads close.
The smoother fits the chunk's cumulative pose targets ``c_k = sum_{j<=k} d_j`` (position and summed
rotation vector, relative to the commanded pose at the replan) by ``y`` minimising

    sum_k (y_k - c_k)^2 + lam * sum (third differences of [0, y_0, ..., y_15])^2,

with the anchor ``y_-1 = 0`` held: the chunk still starts from the commanded pose, and any motion
of constant acceleration through the anchor passes unchanged.  ``y = S c`` with one fixed
``(16, 16)`` matrix ``S = (I + lam D^T D)^-1``; the executed deltas are ``diff([0, y])``.  The
aperture column is left as sampled.
"""
from __future__ import annotations

import functools

import numpy as np

POSE = slice(0, 6)                 # position (3) and rotation-vector (3) deltas of an action row


@functools.lru_cache(maxsize=16)
def whittaker_matrix(n: int, lam: float, order: int = 3) -> np.ndarray:
    """``S (n, n)`` with ``y = S @ c`` the anchored Whittaker smooth of ``c`` (module docstring)."""
    if n < 1:
        raise ValueError(f"whittaker_matrix: n must be >= 1, got {n}")
    if not (np.isfinite(lam) and lam >= 0.0):
        raise ValueError(f"whittaker_matrix: lam must be a finite number >= 0, got {lam!r}")
    if order < 1:
        raise ValueError(f"whittaker_matrix: order must be >= 1, got {order}")
    m = n + 1                                            # the anchor y_-1 = 0, then y_0 .. y_{n-1}
    D = np.eye(m)
    for _ in range(order):
        D = np.diff(D, axis=0)                           # (m - order, m) difference operator
    D1 = D[:, 1:]                                        # the anchor's column drops out (it is 0)
    S = np.linalg.inv(np.eye(n) + lam * D1.T @ D1)
    S.setflags(write=False)
    return S


def smooth_pose_rows(chunk: np.ndarray, lam: float) -> np.ndarray:
    """``chunk (16, 7)`` action rows -> the same rows with their pose deltas smoothed (``lam`` 0:
    unchanged).  Works on any leading batch shape ``(..., n, 7)``."""
    chunk = np.asarray(chunk)
    if lam == 0.0:
        return chunk.copy()
    S = whittaker_matrix(chunk.shape[-2], float(lam)).astype(chunk.dtype)
    out = chunk.copy()
    c = np.cumsum(chunk[..., POSE], axis=-2)                                # cumulative targets
    y = np.einsum("ij,...jk->...ik", S, c)
    out[..., POSE] = np.diff(y, axis=-2, prepend=np.zeros_like(y[..., :1, :]))
    return out
