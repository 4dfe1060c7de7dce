"""Image-point geometry for visual servoing: pixel ↔ normalised coordinates and the
point-feature interaction matrix.

For a normalised image point (x, y) = (X/Z, Y/Z) of a static 3-D point seen by a camera moving
with twist v = (vx, vy, vz, wx, wy, wz) (expressed in the camera frame), ṡ = L·v with

    L = [[-1/Z,    0, x/Z,     x·y, -(1 + x²),  y],
         [   0, -1/Z, y/Z, 1 + y²,      -x·y, -x]]

(F. Chaumette, S. Hutchinson, "Visual servo control, Part I: basic approaches", IEEE Robotics &
Automation Magazine 13(4), 2006, eq. (11)). Camera convention: x right, y down, z along the
optical axis (OpenCV), so a point in front of the camera has Z > 0.
"""

from __future__ import annotations

import numpy as np


def as_points(s, name: str) -> np.ndarray:
    """`s` as a finite float N×2 array; ValueError naming `name` otherwise."""
    a = np.asarray(s, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
        raise ValueError(f"{name}: expected an N×2 array of image points, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def check_intrinsics(K) -> np.ndarray:
    """Return K as a float 3×3 array after checking it is a pinhole matrix (fx, fy > 0)."""
    k = np.asarray(K, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"K: expected a 3×3 camera matrix, got shape {k.shape}")
    # the last row 0 0 1 as np.allclose's defaults test it (|a − b| ≤ 1e-8 + 1e-5·|b|),
    # element by element: allclose costs ~25 µs here, and this runs on every frame
    r0, r1, r2 = (float(v) for v in k[2])
    if not (k[0, 0] > 0 and k[1, 1] > 0) or not (
            abs(r0) <= 1e-8 and abs(r1) <= 1e-8 and abs(r2 - 1.0) <= 1e-8 + 1e-5):
        raise ValueError("K: not a pinhole camera matrix (fx, fy > 0, last row 0 0 1): "
                         f"{k.tolist()}")
    return k


def pixels_to_normalised(s_px, K) -> np.ndarray:
    """N×2 pixel points → N×2 normalised points (x, y) = K⁻¹·(u, v, 1), no distortion."""
    k = check_intrinsics(K)
    s = as_points(s_px, "s_px")
    fx, fy, cx, cy, skew = k[0, 0], k[1, 1], k[0, 2], k[1, 2], k[0, 1]
    y = (s[:, 1] - cy) / fy
    x = (s[:, 0] - cx - skew * y) / fx
    return np.column_stack([x, y])


def normalised_to_pixels(m, K) -> np.ndarray:
    """N×2 normalised points → N×2 pixel points."""
    k = check_intrinsics(K)
    a = as_points(m, "m")
    u = k[0, 0] * a[:, 0] + k[0, 1] * a[:, 1] + k[0, 2]
    v = k[1, 1] * a[:, 1] + k[1, 2]
    return np.column_stack([u, v])


def velocities_to_normalised(ds_px, K) -> np.ndarray:
    """N×2 pixel velocities (px/s) → normalised-coordinate velocities (1/s)."""
    k = check_intrinsics(K)
    d = as_points(ds_px, "ds_px")
    dy = d[:, 1] / k[1, 1]
    dx = (d[:, 0] - k[0, 1] * dy) / k[0, 0]
    return np.column_stack([dx, dy])


def point_interaction_matrix(s_norm, Z) -> np.ndarray:
    """Stacked 2N×6 interaction matrix of N normalised points at depths Z (scalar or N, metres).

    Rows 2i, 2i+1 belong to point i, matching `s.reshape(-1)` of an N×2 feature array.
    """
    s = as_points(s_norm, "s_norm")
    z = np.asarray(Z, dtype=np.float64)
    if z.ndim == 0:
        z = np.full(s.shape[0], float(z))
    if z.shape != (s.shape[0],):
        raise ValueError(f"Z: expected a scalar or {s.shape[0]} depths, got shape {z.shape}")
    if not np.all(np.isfinite(z)) or np.any(z <= 0):
        raise ValueError(f"Z: depths must be finite and > 0 (points in front of the camera), "
                         f"got {z}")
    x, y = s[:, 0], s[:, 1]
    iz = 1.0 / z
    L = np.zeros((2 * s.shape[0], 6))
    L[0::2, 0] = -iz
    L[0::2, 2] = x * iz
    L[0::2, 3] = x * y
    L[0::2, 4] = -(1.0 + x * x)
    L[0::2, 5] = y
    L[1::2, 1] = -iz
    L[1::2, 2] = y * iz
    L[1::2, 3] = 1.0 + y * y
    L[1::2, 4] = -x * y
    L[1::2, 5] = -x
    return L
