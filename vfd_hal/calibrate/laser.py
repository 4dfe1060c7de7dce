"""Ring-laser calibration: the cone apex, beam axis and ring half-angles in the camera frame
(the quantities `vfd_hal.fusion.triangulation` intersects camera rays with), from views of
the rings on a flat board at several poses.

Per view (one pose of the board):
1. The board plane in the camera frame, n·X = d: from a chessboard image taken at that pose
   (PnP with the calibrated intrinsics; laser off, normal exposure), or given.
2. The ring pixels: the ring image (laser on; exposure short enough that only the laser
   exceeds the binarisation level) is smoothed and binarised as the light path does
   (Gaussian 3×3, > threshold), and sampled along radial rays from the innermost ring's
   centre (`triangulation.ring_crossings`: sub-pixel stripe centres, ring j = the j-th
   crossing on a ray with all rings). The pixels are undistorted with the camera's
   calibration.
3. Each pixel's camera ray meets the plane: a 3-D point on its ring's cone.

Fit (all views together): every point X of ring k lies on the cone with apex A, unit axis a
and half-angle θ_k; its distance to the cone's surface is
    e = ρ·cos θ_k − ζ·sin θ_k,   ζ = (X − A)·a,  ρ = |(X − A) − ζ·a|.
Initial guess: the axis is the line through the rings' centroids of all views, each
ring's radius grows linearly along it (slope tan θ_k) from zero at the apex. Then
Levenberg–Marquardt (scipy least_squares, soft-L1 loss at 0.2 mm) over A, a and every θ_k.
The apex needs views at two or more distances: the rings' growth with distance is what
fixes it.

Residuals per ring: RMS of e in mm, and in pixels (e · f / Z, Z the point's depth) — the
calibration file's `laser.residual_px`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vfd_hal.calibration import CameraCalibration, LaserCalibration
from vfd_hal.errors import InputError

MIN_VIEWS = 2
MIN_DEPTH_SPREAD_M = 0.01


@dataclass
class RingView:
    """The ring crossings of one image (measured px, ring index 0 = innermost) and the
    plane n·X = d (camera frame, n unit, d > 0) the rings lie on."""

    name: str
    uv: np.ndarray
    ring: np.ndarray
    normal: np.ndarray
    distance_m: float


@dataclass
class LaserResult:
    calibration: LaserCalibration
    residual_mm: list[float]
    residual_px: list[float]
    points_per_ring: list[int]
    used: list[str]
    rejected: dict[str, str] = field(default_factory=dict)
    initial: LaserCalibration | None = None

    def report(self) -> dict:
        return {"views_used": len(self.used), "views_rejected": self.rejected,
                "residual_mm_per_ring": [round(v, 5) for v in self.residual_mm],
                "residual_px_per_ring": [round(v, 4) for v in self.residual_px],
                "points_per_ring": self.points_per_ring}


def plane_from_board(T_cam_board: np.ndarray) -> tuple[np.ndarray, float]:
    """The board's plane n·X = d in the camera frame (n towards the board, d > 0)."""
    T = np.asarray(T_cam_board, dtype=np.float64)
    n = T[:3, 2]
    d = float(n @ T[:3, 3])
    return (n, d) if d > 0 else (-n, -d)


def ring_crossings_of(gray: np.ndarray, n_rings: int, *, threshold: int = 70,
                      n_rays: int = 360, blur_ksize: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel ring crossings (M, 2) and their ring index (M,) of a ring image."""
    import cv2

    from vfd_hal.fusion.triangulation import CreaseParams, ring_crossings

    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise InputError(f"expected a mono8 ring image, got {gray.dtype} {gray.shape}")
    smooth = cv2.GaussianBlur(gray, (blur_ksize, blur_ksize), 0) if blur_ksize > 1 else gray
    _, binary = cv2.threshold(smooth, threshold, 255, cv2.THRESH_BINARY)
    params = CreaseParams(n_rays=n_rays, threshold=float(threshold),
                          max_radius_px=float(np.hypot(*gray.shape)))
    cr = ring_crossings(smooth, binary, n_rings, params)
    if cr is None:
        raise InputError(f"no set of {n_rings} concentric rings found (fewer than three radial "
                         f"rays cross {n_rings} stripes above grey level {threshold})")
    return cr.uv, cr.ring


def backproject(camera: CameraCalibration, uv: np.ndarray, normal: np.ndarray,
                distance_m: float) -> np.ndarray:
    """3-D points (camera frame) where the rays of measured pixels meet the plane."""
    ideal = camera.undistort_points(uv)
    d = np.column_stack([(ideal[:, 0] - camera.cx) / camera.fx,
                         (ideal[:, 1] - camera.cy) / camera.fy, np.ones(len(ideal))])
    s = distance_m / (d @ normal)
    return d * s[:, None]


def cone_distance(X: np.ndarray, ring: np.ndarray, apex: np.ndarray, axis: np.ndarray,
                  theta: np.ndarray) -> np.ndarray:
    """Signed distance (m) of each point to its ring's cone surface (> 0 outside)."""
    v = X - apex
    zeta = v @ axis
    rho = np.linalg.norm(v - np.outer(zeta, axis), axis=1)
    th = theta[ring]
    return rho * np.cos(th) - zeta * np.sin(th)


def _initial(points: list[tuple[np.ndarray, np.ndarray]], n_rings: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apex, axis and half-angles from the rings' centroids and radii (module docstring)."""
    cents, per = [], []
    for X, ring in points:
        for k in range(n_rings):
            sel = ring == k
            if np.count_nonzero(sel) >= 6:
                c = X[sel].mean(axis=0)
                cents.append(c)
                per.append((k, c, X[sel]))
    C = np.array(cents)
    p0 = C.mean(axis=0)
    _, _, Vt = np.linalg.svd(C - p0)
    a = Vt[0] if Vt[0][2] >= 0 else -Vt[0]     # the beam leaves the camera side: +z
    s_list, r_list, k_list = [], [], []
    for k, c, Xk in per:
        v = Xk - p0
        rho = np.linalg.norm(v - np.outer(v @ a, a), axis=1)
        s_list.append(float((c - p0) @ a))
        r_list.append(float(rho.mean()))
        k_list.append(k)
    s, r, kk = np.array(s_list), np.array(r_list), np.array(k_list)
    apex_s, theta = [], np.zeros(n_rings)
    for k in range(n_rings):
        m = kk == k
        if np.count_nonzero(m) >= 2 and np.ptp(s[m]) > 1e-4:
            slope, icpt = np.polyfit(s[m], r[m], 1)
            if slope > 0:
                apex_s.append(-icpt / slope)
                theta[k] = np.arctan(slope)
    if not apex_s:
        raise InputError("the rings do not grow with distance across the views: give views at "
                         "two or more distances")
    s0 = float(np.median(apex_s))
    apex = p0 + s0 * a
    for k in range(n_rings):            # rings seen at one distance only: from the apex
        m = kk == k
        if theta[k] <= 0 and m.any():
            theta[k] = float(np.arctan(np.mean(r[m] / np.maximum(s[m] - s0, 1e-6))))
    return apex, a, theta


def fit_laser(points: list[tuple[np.ndarray, np.ndarray]], n_rings: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Apex, unit axis, half-angles (rad) and the initial apex and axis, from 3-D ring
    points [(X (M, 3), ring (M,)) per view]."""
    from scipy.optimize import least_squares

    apex0, a0, th0 = _initial(points, n_rings)
    X = np.concatenate([p[0] for p in points])
    ring = np.concatenate([p[1] for p in points])
    e1 = np.cross(a0, [1.0, 0.0, 0.0] if abs(a0[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a0, e1)

    def unpack(x):
        a = a0 + x[3] * e1 + x[4] * e2
        return x[:3], a / np.linalg.norm(a), x[5:]

    def residuals(x):
        apex, a, th = unpack(x)
        return cone_distance(X, ring, apex, a, th)

    sol = least_squares(residuals, np.r_[apex0, 0.0, 0.0, th0], loss="soft_l1", f_scale=2e-4,
                        x_scale="jac", method="trf")
    apex, a, th = unpack(sol.x)
    return apex, a, th, apex0, a0


def calibrate_laser(views: Sequence[RingView], camera: CameraCalibration, n_rings: int
                    ) -> LaserResult:
    """The laser section from ring views on known planes (see the module docstring)."""
    if len(views) < MIN_VIEWS:
        raise InputError(f"laser calibration needs at least {MIN_VIEWS} views of the rings on "
                         f"a flat board, at different distances; got {len(views)}")
    depths = [v.distance_m for v in views]
    if max(depths) - min(depths) < MIN_DEPTH_SPREAD_M:
        raise InputError(f"the board planes lie within {1e3 * (max(depths) - min(depths)):.1f} "
                         f"mm of each other; the apex needs distances at least "
                         f"{MIN_DEPTH_SPREAD_M * 1e3:.0f} mm apart")
    points = [(backproject(camera, v.uv, v.normal, v.distance_m), np.asarray(v.ring))
              for v in views]
    apex, axis, theta, apex0, a0 = fit_laser(points, n_rings)
    if not np.all(np.diff(theta) > 0) or theta[0] <= 0:
        raise InputError(f"the fitted ring half-angles do not increase from the innermost "
                         f"ring ({np.degrees(theta).round(3).tolist()} deg): are the rings "
                         f"indexed right (all {n_rings} in view on every board)?")
    res_mm, res_px, counts = [], [], []
    for k in range(n_rings):
        e_mm, e_px = [], []
        for X, ring in points:
            sel = ring == k
            if np.any(sel):
                e = cone_distance(X[sel], ring[sel], apex, axis, theta)
                e_mm.append(e * 1e3)
                e_px.append(e * camera.fx / X[sel, 2])
        em = np.concatenate(e_mm) if e_mm else np.zeros(0)
        ep = np.concatenate(e_px) if e_px else np.zeros(0)
        counts.append(int(em.size))
        res_mm.append(float(np.sqrt(np.mean(em ** 2))) if em.size else float("nan"))
        res_px.append(float(np.sqrt(np.mean(ep ** 2))) if ep.size else float("nan"))
    cal = LaserCalibration(apex_m=tuple(map(float, apex)), axis=tuple(map(float, axis)),
                           half_angles_deg=tuple(float(np.degrees(t)) for t in theta),
                           residual_px=tuple(res_px))
    init = LaserCalibration(apex_m=tuple(map(float, apex0)), axis=tuple(map(float, a0)),
                            half_angles_deg=cal.half_angles_deg)
    return LaserResult(cal, res_mm, res_px, counts, [v.name for v in views], initial=init)
