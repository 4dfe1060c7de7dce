"""Structured-light discontinuity finder (Pomares et al., §IV "Structured light to detect
discontinuity zones in the image space").

The paper's pipeline, every parameter in `LightConfig`:

1. Gaussian 3×3 smoothing; binarisation at luminance 70 (paper: "about 70 for 660 nm").
2. 8-connected contours of the laser stripes (`cv2.findContours`, CHAIN_APPROX_NONE).
3. Douglas–Peucker poly-lines (`cv2.approxPolyDP`, tolerance ε) of ≥ 3 points.
4. Interest points: the end points of the broken poly-lines.
5. Clustering of the interest points by the orientation of their poly-line,
   θ = ½·atan2(2μ11, μ20 − μ02) (paper eq. 7), and by L2 distance (eq. 8, 9).
6. A line per cluster = the discontinuity line (paper: least squares, eq. 8 with r = 2).

What we added to the paper, and why (details and numbers: docs/light.md):

- **Interest points = abnormal turns of a stripe contour**, not only poly-line end points.
  In the cell (laser 0.10 m beside the camera, 0.20 m standoff, f = 400 px) the rings are
  only ≈ 5.4 px apart and a step of h mm shifts the rings on one side by ≈ h px along the
  baseline (image v): the cut arcs join the *neighbouring* ring, the stripes become spirals
  and have no end points. What every break has in common is that the stripe's contour turns
  sharply where it crosses the discontinuity: a U-turn where a stripe really ends (the
  paper's end point), two opposite corners where it jogs to the neighbouring ring (step).
  For each contour point i (closed contour, wrap-around indexing): tangent angle θ_i of
  p_{i+k} − p_{i−k}; turning Δ_i = θ_{i+k} − θ_{i−k}; baseline b_i = median of Δ at
  offsets −wk, …, 0, …, wk (an ellipse turns slowly and evenly, a corner is a narrow peak
  the median ignores); excess e_i = |Δ_i − b_i|. Interest points are local maxima of e
  (non-max suppression along the contour) above `corner_excess_deg`. A flat image gives
  excess ≤ 19° (pixel quantisation), a 2 mm step's jog ≥ 40°. Both boundaries of every
  stripe (outer and hole contours, RETR_CCOMP) are searched: they jog at the same place.
- Contours enclosing less than `min_ring_extent_px` (the innermost ring) are skipped: their
  curvature is too high for the turning test. Points within `border_px` of the image border
  are dropped (an arc clipped by the border is not a discontinuity).
- θ of an interest point = orientation of the contour piece around it (±`theta_halfwidth`
  samples), from the covariance of the contour points (area moments vanish for a 1-px
  contour). The paper's single-linkage clustering (L2 distance and θ) groups the points.
- Robust line per cluster: exhaustive RANSAC over point pairs (deterministic; seeded random
  pairs above `ransac_max_points`), inliers within `inlier_px`, then least squares on the
  inliers (refit twice). A line needs ≥ `min_cluster_points` inliers spread over
  ≥ `min_span_px`; a cluster may hold two lines (`max_lines_per_cluster`). The paper's
  plain least squares is pulled off by the odd corner of a ring elsewhere.
- Gap rule: where the step's face shadows the low side, the ends form two parallel rows
  (top edge and shadow boundary, 4–15 px apart). The shadow falls away from the laser, so
  with `laser_side` (image direction towards the laser; the cell: (0, 1)) the row on that
  side is returned: the top edge. Without it (default) both rows are fitted: the zone's
  centre, as the paper's least squares through all end points.
- Collinear lines (the two crossings of the rings with one discontinuity) are merged when
  the merged fit stays within `max_residual_px`.
- The polylines output: the outer contour of each stripe, Douglas–Peucker, split at its
  interest points (the paper's broken poly-lines); unbroken rings stay closed.

The surface stage (vfd_hal/fusion/triangulation.py, docs/light.md): with `laser_offset_m`/
`laser_axis` set and a camera matrix given (`detect(gray, K)` or `set_camera(K)`; the pixel
scales are then derived once from the geometry, `ring_geometry.RingGeometry`) every ring
crossing is triangulated and the frame is one plane (no line), a crease (two planes meeting
on a line: `kind="crease"`) or a step (two parallel planes: `kind="step"`). With
`surface_stage: first` it decides and the contour pipeline above (`kind="break"`) runs only
where it cannot read the rings (too few complete rays or points: `UNREAD_RINGS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from vfd_hal.calibration import paper_half_angles
from vfd_hal.fusion import ring_kernels as rk
from vfd_hal.fusion.ring_geometry import RingGeometry, ring_geometry
from vfd_hal.fusion.triangulation import (
    UNREAD_RINGS,
    CreaseFinder,
    CreaseParams,
    RingLaserCalibration,
)


class LightConfig(BaseModel):
    """Parameters of the structured-light detector (defaults: paper values where it gives them)."""

    model_config = ConfigDict(extra="forbid")

    blur_ksize: int = Field(3, ge=1, description="Gaussian kernel size (odd), paper: 3")
    blur_sigma: float = Field(0.0, ge=0.0, description="Gaussian sigma; 0: from the size")
    threshold: int | Literal["auto"] = Field(
        70, description="binarisation: pixel > threshold (0..254); \"auto\": midway between "
                        "the background (median) and the stripes' level (the brightest "
                        "third of the stripe pixels the geometry predicts; needs K and laser)")
    min_contour_px: int = Field(12, ge=3, description="drop contours with fewer pixels (noise)")
    dp_epsilon_px: float = Field(1.5, gt=0.0, description="Douglas–Peucker tolerance ε")
    min_polyline_points: int = Field(3, ge=2, description="paper: poly-lines of ≥ 3 points")
    min_ring_extent_px: float = Field(16.0, ge=0.0,
                                      description="skip contours smaller than this (bbox side)")
    tangent_step: int = Field(3, ge=1, description="k: tangent from p[i+k] − p[i−k] (samples)")
    baseline_halfwidth: int = Field(6, ge=2, description="w: turning baseline = median over ±w·k")
    corner_excess_deg: float = Field(28.0, gt=0.0, description="turning excess of a corner/end")
    nms_radius: int = Field(4, ge=1, description="non-max suppression along a contour (samples)")
    theta_halfwidth: int = Field(8, ge=2, description="contour piece for an interest point's θ")
    border_px: int = Field(4, ge=0, description="ignore interest points this close to the border")
    link_distance_px: float = Field(25.0, gt=0.0, description="L2 linkage distance")
    link_angle_deg: float = Field(90.0, gt=0.0, le=90.0,
                                  description="max θ difference to link (90: distance only)")
    inlier_px: float = Field(2.0, gt=0.0, description="RANSAC inlier distance")
    gap_min_px: float = Field(4.0, ge=0.0, description="a parallel row this far off is a gap")
    gap_max_px: float = Field(15.0, ge=0.0, description="... up to this far")
    laser_side: tuple[float, float] | None = Field(
        None, description="image direction towards the laser (cell: (0, 1)); at a gap, the row "
                          "on this side is the step's top edge; None: the gap's centre (paper)")
    ransac_max_points: int = Field(80, ge=2, description="exhaustive pairs up to this many")
    ransac_pairs: int = Field(600, ge=1, description="random pairs above ransac_max_points")
    ransac_seed: int = Field(0, description="seed of the random pairs")
    min_cluster_points: int = Field(4, ge=2, description="inliers needed for a line")
    min_span_px: float = Field(12.0, ge=0.0, description="minimum length of a line")
    max_residual_px: float = Field(5.0, gt=0.0, description="max RMS distance to the fitted line")
    merge_angle_deg: float = Field(8.0, ge=0.0, description="merge lines closer in angle")
    merge_distance_px: float = Field(8.0, ge=0.0, description="... and in offset")

    # crease stage (vfd_hal/fusion/triangulation.py): off unless the laser is calibrated
    laser_offset_m: tuple[float, float, float] | None = Field(
        None, description="laser origin in the camera frame (m); with laser_axis enables the "
                          "crease stage (triangulation)")
    laser_axis: tuple[float, float, float] | None = Field(
        None, description="beam axis in the camera frame (any length)")
    ring_half_angles_deg: tuple[float, ...] | None = Field(
        None, description="cone half-angle of each ring, innermost first; None: k·0.77°, k=1..7")
    crease_min_rings: int = Field(5, ge=1, description="closed rings needed to run the stage")
    crease_rays: int | None = Field(
        None, ge=8, description="radial rays cast from the ring centre; None: from the "
                                "geometry (one per 2.5 px along the outer ring, 90..720)")
    crease_plane_tol_px: float = Field(0.35, gt=0.0,
                                       description="plane inlier distance (px along the ray)")
    crease_min_angle_deg: float = Field(3.0, ge=0.0, description="min angle between the planes")
    crease_check_breaks: bool = Field(
        False, description="surface_stage \"fallback\" only: also run the surface stage on "
                           "frames with break lines; a line it finds replaces them")
    surface_stage: Literal["first", "fallback"] = Field(
        "first", description="with a laser calibration and K: \"first\": the triangulation "
                             "stage decides (flat: no line; a step or crease: its line) and "
                             "the contour pipeline runs only where it cannot (too few rings "
                             "seen); \"fallback\": the contour pipeline first, the stage on "
                             "frames without a break line")
    min_contrast: int = Field(20, ge=1, description="threshold \"auto\": stripes less than "
                                                     "this above the background: no rings")

    def with_laser_mount(self, T_cam_laser: np.ndarray) -> LightConfig:
        """This config with the laser calibration (for the crease stage) taken from a mount:
        T_cam_laser is the laser's frame in the camera frame, its z axis the beam axis."""
        T = np.asarray(T_cam_laser, dtype=np.float64)
        return self.model_copy(update={"laser_offset_m": tuple(map(float, T[:3, 3])),
                                       "laser_axis": tuple(map(float, T[:3, 2]))})

    @classmethod
    def for_geometry(cls, K, laser_offset_m, laser_axis, half_angles_deg=None,
                     image_size: tuple[int, int] | None = None, **overrides) -> LightConfig:
        """The config of a cell from its geometry alone: camera matrix K (px), the laser's
        apex and axis in the camera frame and its ring half-angles (deg)."""
        o = np.asarray(laser_offset_m, dtype=np.float64)
        side = o[:2] / max(float(np.hypot(*o[:2])), 1e-12)
        base = {"laser_offset_m": tuple(map(float, o)),
                "laser_axis": tuple(map(float, laser_axis)),
                "ring_half_angles_deg": None if half_angles_deg is None
                else tuple(map(float, half_angles_deg)),
                "laser_side": (float(side[0]), float(side[1])), "threshold": "auto"}
        base.update(overrides)
        return cls(**base)

    def model_post_init(self, __context) -> None:
        if self.threshold != "auto" and not 0 <= self.threshold <= 254:
            raise ValueError(f"threshold must be within 0..254 or \"auto\", got {self.threshold}")
        if self.blur_ksize % 2 == 0:
            raise ValueError(f"blur_ksize must be odd, got {self.blur_ksize}")
        if (self.laser_offset_m is None) != (self.laser_axis is None):
            raise ValueError("laser_offset_m and laser_axis must be given together")


@dataclass(slots=True)
class DiscontinuityLine:
    """A discontinuity line in pixels: the segment p1–p2 spanned by its inliers and the fitted
    line (a point on it and its unit direction)."""

    p1: np.ndarray
    p2: np.ndarray
    point: np.ndarray
    direction: np.ndarray
    residual_px: float
    n_points: int
    kind: str = "break"   # "break": broken/jogged rings (contours); "crease", "step": surfaces

    @property
    def angle_deg(self) -> float:
        """Orientation of the line in [0, 180) degrees (image x to the right, y down)."""
        return float(np.degrees(np.arctan2(self.direction[1], self.direction[0])) % 180.0)

    def distance_to(self, pts: np.ndarray) -> np.ndarray:
        """Perpendicular distance (px) of points (N, 2) to the infinite fitted line."""
        d = np.asarray(pts, dtype=np.float64).reshape(-1, 2) - self.point
        return np.abs(d[:, 0] * self.direction[1] - d[:, 1] * self.direction[0])

    def to_dict(self) -> dict:
        return {"p1": [float(v) for v in self.p1], "p2": [float(v) for v in self.p2],
                "point": [float(v) for v in self.point],
                "direction": [float(v) for v in self.direction],
                "angle_deg": self.angle_deg, "residual_px": float(self.residual_px),
                "n_points": int(self.n_points), "kind": self.kind}


@dataclass(slots=True)
class Polyline:
    """One open (or, without interest points, closed) poly-line and its orientation θ (rad)."""

    points: np.ndarray
    closed: bool
    theta: float


@dataclass(slots=True)
class LightResult:
    """Everything the detector found; `clusters` index into `interest_points`."""

    lines: list[DiscontinuityLine] = field(default_factory=list)
    polylines: list[Polyline] = field(default_factory=list)
    interest_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    interest_theta: np.ndarray = field(default_factory=lambda: np.zeros(0))
    clusters: list[np.ndarray] = field(default_factory=list)


def polyline_theta(pts: np.ndarray, closed: bool = False) -> float:
    """Orientation θ = ½·atan2(2μ11, μ20 − μ02) of a poly-line as a curve (length-weighted
    second moments of its segments; exact for straight segments, non-zero for thin lines)."""
    p = np.asarray(pts, dtype=np.float64)
    a = p if closed else p[:-1]
    b = np.roll(p, -1, axis=0) if closed else p[1:]
    seg = np.hypot(*(b - a).T)
    total = seg.sum()
    if total <= 0.0:
        return 0.0
    m = ((a + b) / 2 * seg[:, None]).sum(0) / total
    a, b = a - m, b - m
    # ∫0..1 of (a + t(b − a))(…)ᵀ dt = (aaᵀ + bbᵀ)/3 + (abᵀ + baᵀ)/6
    mu20 = (seg * (a[:, 0]**2 + b[:, 0]**2 + a[:, 0] * b[:, 0]) / 3).sum()
    mu02 = (seg * (a[:, 1]**2 + b[:, 1]**2 + a[:, 1] * b[:, 1]) / 3).sum()
    mu11 = (seg * (2 * a[:, 0] * a[:, 1] + 2 * b[:, 0] * b[:, 1]
                   + a[:, 0] * b[:, 1] + b[:, 0] * a[:, 1]) / 6).sum()
    return 0.5 * float(np.arctan2(2.0 * mu11, mu20 - mu02))


def _set_thetas(lines: list[Polyline]) -> None:
    """θ of many open poly-lines at once (same formula as `polyline_theta`, one bincount
    pass instead of a dozen small numpy calls per poly-line)."""
    a = np.concatenate([pl.points[:-1] for pl in lines])
    b = np.concatenate([pl.points[1:] for pl in lines])
    ids = np.repeat(np.arange(len(lines)), [len(pl.points) - 1 for pl in lines])
    seg = np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])
    n = len(lines)
    tot = np.maximum(np.bincount(ids, seg, n), 1e-12)
    mid = (a + b) / 2
    mx = np.bincount(ids, mid[:, 0] * seg, n) / tot
    my = np.bincount(ids, mid[:, 1] * seg, n) / tot
    ax, ay = a[:, 0] - mx[ids], a[:, 1] - my[ids]
    bx, by = b[:, 0] - mx[ids], b[:, 1] - my[ids]
    mu20 = np.bincount(ids, seg * (ax * ax + bx * bx + ax * bx) / 3, n)
    mu02 = np.bincount(ids, seg * (ay * ay + by * by + ay * by) / 3, n)
    mu11 = np.bincount(ids, seg * (2 * ax * ay + 2 * bx * by + ax * by + bx * ay) / 6, n)
    th = 0.5 * np.arctan2(2.0 * mu11, mu20 - mu02)
    for pl, t in zip(lines, th, strict=True):
        pl.theta = float(t)


@lru_cache(maxsize=128)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(n, 1), cached (read-only): the RANSAC pairs of n points."""
    i, j = np.triu_indices(n, 1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(slots=True)
class _Contours:
    """All searched contours concatenated, with wrap-around indexing per contour."""

    pts: np.ndarray          # (N, 2) float
    cid: np.ndarray          # (N,) contour index of each point
    start: np.ndarray        # (N,) first index of the point's contour
    length: np.ndarray       # (N,) length of the point's contour
    local: np.ndarray        # (N,) index within its contour

    def at(self, offset: int | np.ndarray) -> np.ndarray:
        """Global indices of the points `offset` samples further along their contours."""
        return self.start + (self.local + offset) % self.length

    def window_sum(self, x: np.ndarray, half: int) -> np.ndarray:
        """Sum of x over ±half samples along each (closed) contour, from one cumsum."""
        csum = np.concatenate(([0.0], np.cumsum(x)))
        tot = csum[self.start + self.length] - csum[self.start]

        def prefix(lo: np.ndarray) -> np.ndarray:      # Σ x over local [0, lo), any integer lo
            q, r = np.divmod(lo, self.length)
            return q * tot + csum[self.start + r] - csum[self.start]

        return prefix(self.local + half + 1) - prefix(self.local - half)

    @classmethod
    def build(cls, contours: list[np.ndarray]) -> _Contours:
        n = np.array([len(c) for c in contours], dtype=np.intp)
        first = np.cumsum(n) - n
        cid = np.repeat(np.arange(len(contours)), n)
        return cls(pts=np.concatenate(contours).astype(np.float64), cid=cid,
                   start=first[cid], length=n[cid], local=np.arange(n.sum()) - first[cid])


class StructuredLightDetector:
    """Finds discontinuity lines in images of the laser's concentric rings."""

    def __init__(self, config: LightConfig | None = None) -> None:
        self.config = config or LightConfig()
        rk.warm_up()                  # compiled kernels: no frame pays the JIT
        self.K: np.ndarray | None = None
        self.crease_finder: CreaseFinder | None = None
        self.geometry: RingGeometry | None = None
        self._laser: RingLaserCalibration | None = None
        c = self.config
        if c.laser_offset_m is not None and c.laser_axis is not None:
            angles = c.ring_half_angles_deg or paper_half_angles()
            self._laser = RingLaserCalibration.create(c.laser_offset_m, c.laser_axis, angles)
            self.crease_finder = CreaseFinder(self._laser, self._stage_params(None))
        self.last_threshold: int | None = None     # the last frame's binarisation level

    def _stage_params(self, geo: RingGeometry | None) -> CreaseParams:
        """The surface stage's parameters: the config's, and where it gives none, derived
        from the ring geometry (ray count, ray length, the usable depth sensitivity)."""
        c = self.config
        base = CreaseParams(threshold=70.0 if c.threshold == "auto" else float(c.threshold),
                            plane_tol_px=c.crease_plane_tol_px,
                            min_angle_deg=c.crease_min_angle_deg, seed=c.ransac_seed)
        if geo is None:
            return replace(base, n_rays=c.crease_rays or base.n_rays)
        r_out = geo.outer_radius_px
        n_rays = c.crease_rays or int(np.clip(2 * np.pi * r_out / 2.5, 90, 720))
        # rays reach the outer ring however the surface tilts or steps (2×), and a ring
        # crossing whose depth sensitivity is below a third of the best is dropped (its ray
        # runs within ~20° of perpendicular to the baseline)
        return replace(base, n_rays=n_rays, max_radius_px=2.0 * r_out + 10.0,
                       max_sensitivity_m_px=3.0 * geo.depth_per_px_m,
                       min_step_m=0.5e-3, boundary_tol_px=max(2.5, 0.5 * geo.spacing_px),
                       clip_px=max(4.0, 0.75 * geo.spacing_px),
                       edge_search_px=max(4.0, geo.spacing_px))

    def set_camera(self, K: np.ndarray | None) -> None:
        """Camera matrix (3×3, px) for the surface stage; None disables it. With a laser
        calibration this derives the stage's pixel scales from the geometry (once, here)."""
        if K is not None:
            K = np.asarray(K, dtype=np.float64)
            if K.shape != (3, 3) or not np.isfinite(K).all():
                raise ValueError(f"camera matrix K must be a finite 3×3, got shape {K.shape}")
            if self.K is not None and np.array_equal(K, self.K):
                return
        self.K = K
        if K is not None and self._laser is not None:
            self.geometry = ring_geometry(K, self._laser.offset_m, self._laser.axis,
                                          self._laser.half_angles_rad)
            self.crease_finder.params = self._stage_params(self.geometry)
        else:
            self.geometry = None

    def threshold_for(self, smooth: np.ndarray) -> int | None:
        """The binarisation level of this frame: the configured one, or with "auto" midway
        between the background (median) and the stripes' level; None: no stripes (less
        than `min_contrast` above the background)."""
        c = self.config
        if c.threshold != "auto":
            return int(c.threshold)
        hist = cv2.calcHist([smooth], [0], None, [256], [0, 256]).ravel()
        cum = np.cumsum(hist)
        bg = int(np.searchsorted(cum, 0.5 * cum[-1]))
        expect = self.geometry.stripe_pixels() if self.geometry is not None else 0.01 * cum[-1]
        top = np.cumsum(hist[::-1])
        peak = 255 - int(np.searchsorted(top, max(expect / 3.0, 8.0)))
        if peak - bg < c.min_contrast:
            return None
        return int(min(254, bg + max(c.min_contrast // 2, (peak - bg) // 2)))

    # --- step 1: smoothing and binarisation -------------------------------------------------
    def binarize(self, gray: np.ndarray) -> np.ndarray:
        return self._smooth_binary(gray)[1]

    def _smooth_binary(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The smoothed image and its binarisation."""
        c = self.config
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected a mono8 image (H×W uint8), got {gray.dtype} {gray.shape}")
        g = cv2.GaussianBlur(gray, (c.blur_ksize, c.blur_ksize), c.blur_sigma) \
            if c.blur_ksize > 1 else gray
        thr = self.threshold_for(g)
        self.last_threshold = thr
        if thr is None:                      # no stripes in the frame
            return g, np.zeros_like(g)
        _, b = cv2.threshold(g, thr, 255, cv2.THRESH_BINARY)
        return g, b

    # --- step 2: contours ----------------------------------------------------------------------
    def contours(self, binary: np.ndarray) -> list[np.ndarray]:
        """Outer boundaries of the stripes (8-connected)."""
        return [c for c, outer in self._all_contours(binary) if outer]

    def _all_contours(self, binary: np.ndarray, raw: tuple | None = None
                      ) -> list[tuple[np.ndarray, bool]]:
        """(contour (n, 2) int, is an outer boundary) for both boundaries of every stripe.
        `raw`: the (contours, hierarchy) of findContours if already found."""
        cs, hier = raw if raw is not None else \
            cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        if hier is None:
            return []
        h = hier[0]
        n = self.config.min_contour_px
        return [(c.reshape(-1, 2), bool(h[i, 3] < 0)) for i, c in enumerate(cs) if len(c) >= n]

    # --- step 4: interest points ----------------------------------------------------------
    def corners(self, cont: _Contours, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Indices (into `cont.pts`) of the abnormal turns, and their turning excess (deg)."""
        c = self.config
        h, w = shape
        return rk.contour_corners(cont.pts, cont.start, cont.length, cont.local,
                                  c.tangent_step, c.baseline_halfwidth, c.nms_radius,
                                  float(c.corner_excess_deg), h, w, c.border_px)

    def point_theta(self, cont: _Contours, idx: np.ndarray) -> np.ndarray:
        """θ of the contour piece (±theta_halfwidth samples) around each point, from the
        covariance of its points."""
        m = self.config.theta_halfwidth
        sub = _Contours(cont.pts, cont.cid[idx], cont.start[idx], cont.length[idx],
                        cont.local[idx])
        q = cont.pts[sub.at(np.arange(-m, m + 1)[:, None])]        # (2m+1, M, 2)
        q = q - q.mean(axis=0)
        mu20 = (q[..., 0] ** 2).mean(0)
        mu02 = (q[..., 1] ** 2).mean(0)
        mu11 = (q[..., 0] * q[..., 1]).mean(0)
        return 0.5 * np.arctan2(2.0 * mu11, mu20 - mu02)

    def polylines(self, gray: np.ndarray) -> tuple[list[Polyline], np.ndarray, np.ndarray]:
        """Steps 1–4: poly-lines, interest points (N, 2) and the θ of each (N,)."""
        binary = self.binarize(gray)
        return self._polylines(binary, gray.shape)

    def _polylines(self, binary: np.ndarray, shape: tuple[int, int], raw: tuple | None = None
                   ) -> tuple[list[Polyline], np.ndarray, np.ndarray]:
        c = self.config
        allc = self._all_contours(binary, raw)
        big = [i for i, (cc, _) in enumerate(allc)
               if len(cc) > 2 * c.tangent_step * (c.baseline_halfwidth + 1)
               and max(cv2.boundingRect(cc)[2:]) - 1 >= c.min_ring_extent_px]   # bbox side
        idx = np.zeros(0, dtype=np.intp)
        if big:
            cont = _Contours.build([allc[i][0] for i in big])
            idx, _ = self.corners(cont, shape)
        if idx.size:
            P = cont.pts[idx]
            T = self.point_theta(cont, idx)
            owner = np.asarray(big)[cont.cid[idx]]
            split_at = {i: np.sort(cont.local[idx][owner == i]) for i in np.unique(owner)}
        else:
            P, T, split_at = np.zeros((0, 2)), np.zeros(0), {}
        return self._broken_polylines(allc, split_at), P, T

    def _broken_polylines(self, allc, split_at: dict[int, np.ndarray]) -> list[Polyline]:
        """Paper step 3: DP poly-lines of the stripes' outer contours, split at their interest
        points (contour indices); a contour without one stays a closed poly-line."""
        c = self.config
        out: list[Polyline] = []
        opened: list[Polyline] = []
        for i, (cc, outer) in enumerate(allc):
            if not outer:
                continue
            cuts = split_at.get(i)
            if cuts is None or cuts.size == 0:
                poly = cv2.approxPolyDP(cc.reshape(-1, 1, 2), c.dp_epsilon_px, True).reshape(-1, 2)
                if len(poly) >= c.min_polyline_points:
                    mo = cv2.moments(poly)       # filled outline: area moments are fine here
                    th = 0.5 * float(np.arctan2(2 * mo["mu11"], mo["mu20"] - mo["mu02"]))
                    out.append(Polyline(poly.astype(np.float64), True, th))
                continue
            n = len(cc)
            for a, z in zip(cuts, np.roll(cuts, -1), strict=True):
                span = (int(z) - int(a)) % n or n
                piece = cc[(a + np.arange(span + 1)) % n]
                poly = cv2.approxPolyDP(piece.reshape(-1, 1, 2), c.dp_epsilon_px, False)
                poly = poly.reshape(-1, 2).astype(np.float64)
                if len(poly) >= c.min_polyline_points:
                    opened.append(Polyline(poly, False, 0.0))
        if opened:
            _set_thetas(opened)
        return out + opened

    # --- step 5: clustering ---------------------------------------------------------------
    def cluster(self, P: np.ndarray, theta: np.ndarray) -> list[np.ndarray]:
        """Single-linkage clusters of interest points by L2 distance and θ difference."""
        c = self.config
        n = len(P)
        if n == 0:
            return []
        d = np.hypot(P[:, None, 0] - P[None, :, 0], P[:, None, 1] - P[None, :, 1])
        dth = np.abs((theta[:, None] - theta[None, :] + np.pi / 2) % np.pi - np.pi / 2)
        adj = (d <= c.link_distance_px) & (dth <= np.deg2rad(c.link_angle_deg))
        # connected components of the link graph (BFS on neighbour lists in plain Python:
        # clusters hold ≤ 100s of points, numpy calls per point would cost more)
        nbrs = [np.flatnonzero(row).tolist() for row in adj] if n > 64 else \
            [[j for j, a in enumerate(row) if a] for row in adj.tolist()]
        labels = [-1] * n
        k = 0
        for s in range(n):
            if labels[s] >= 0:
                continue
            stack = [s]
            labels[s] = k
            while stack:
                for j in nbrs[stack.pop()]:
                    if labels[j] < 0:
                        labels[j] = k
                        stack.append(j)
            k += 1
        lab = np.asarray(labels)
        order = np.argsort(lab, kind="stable")
        return np.split(order, np.cumsum(np.bincount(lab, minlength=k))[:-1])

    # --- step 6: lines ----------------------------------------------------------------------
    @staticmethod
    def fit_line(P: np.ndarray) -> DiscontinuityLine:
        """Total least-squares line through points (N, 2) and the segment they span."""
        m = P.mean(axis=0)
        Q = P - m
        # the principal direction of the 2×2 scatter, in closed form (an SVD per line costs
        # more than the rest of the fit)
        sxx, syy = float(Q[:, 0] @ Q[:, 0]), float(Q[:, 1] @ Q[:, 1])
        th = 0.5 * np.arctan2(2.0 * float(Q[:, 0] @ Q[:, 1]), sxx - syy)
        d = np.array([np.cos(th), np.sin(th)])
        if d[0] < 0 or (d[0] == 0 and d[1] < 0):
            d = -d
        s = Q @ d
        r = Q @ np.array([-d[1], d[0]])
        return DiscontinuityLine(p1=m + s.min() * d, p2=m + s.max() * d, point=m, direction=d,
                                 residual_px=float(np.sqrt(np.mean(r * r))), n_points=len(P))

    def ransac_inliers(self, P: np.ndarray) -> np.ndarray:
        """Indices of the largest set of points within `inlier_px` of a line through two of
        them (all pairs, or seeded random pairs for many points), refined by least squares."""
        c = self.config
        n = len(P)
        if n <= c.ransac_max_points:
            i, j = _pairs(n)
        else:
            rng = np.random.default_rng(c.ransac_seed)
            i = rng.integers(0, n, c.ransac_pairs)
            j = (i + rng.integers(1, n, c.ransac_pairs)) % n
        # the most inliers; ties broken by the smaller summed distance (deterministic);
        # a compiled loop over the pairs (numpy would build a pairs × points matrix)
        q = rk.best_pair_line(np.ascontiguousarray(P, dtype=np.float64),
                              np.ascontiguousarray(i), np.ascontiguousarray(j), c.inlier_px)
        if q < 0:
            return np.zeros(0, dtype=np.intp)
        d = P[j[q]] - P[i[q]]
        ln = np.hypot(d[0], d[1])
        nx, ny = -d[1] / ln, d[0] / ln
        best = np.flatnonzero(np.abs((P[:, 0] - P[i[q], 0]) * nx + (P[:, 1] - P[i[q], 1]) * ny)
                              <= c.inlier_px)
        for _ in range(2):
            if len(best) < 2:
                break
            ln_fit = self.fit_line(P[best])
            best = np.flatnonzero(ln_fit.distance_to(P) <= c.inlier_px)
        return best

    def _row(self, P: np.ndarray, idx: np.ndarray) -> np.ndarray | None:
        """The best-supported row (RANSAC inliers) among P[idx], or None if too small."""
        if len(idx) < self.config.min_cluster_points:
            return None
        inl = self.ransac_inliers(P[idx])
        return idx[inl] if len(inl) >= self.config.min_cluster_points else None

    def cluster_line_points(self, P: np.ndarray, g: np.ndarray) -> np.ndarray | None:
        """Indices of the points that make the cluster's line. Where a step's face shadows
        the low side, the ends form two parallel rows (top edge, shadow boundary): with
        `laser_side` the row towards the laser (the top edge) is taken, else both (the gap's
        centre, as the paper's least squares through all end points)."""
        c = self.config
        a = self._row(P, np.asarray(g))
        if a is None:
            return None
        g = np.asarray(g)
        if (g[1:] > g[:-1]).all():            # sorted, unique (as `cluster` makes them)
            rest = np.ones(len(P), dtype=bool)
            rest[a] = False
            b = self._row(P, g[rest[g]])      # = np.setdiff1d(g, a), a ⊂ g, cheaper
        else:
            b = self._row(P, np.setdiff1d(g, a))
        if b is None:
            return a
        la, lb = self.fit_line(P[a]), self.fit_line(P[b])
        ang = np.degrees(np.arccos(min(1.0, abs(float(la.direction @ lb.direction)))))
        off = float(la.distance_to(lb.point)[0])
        if ang > c.merge_angle_deg or off > c.gap_max_px:
            return a
        if off < c.gap_min_px or c.laser_side is None:
            return np.concatenate([a, b])
        side = np.asarray(c.laser_side, dtype=np.float64)
        return b if float((lb.point - la.point) @ side) > 0 else a

    def lines_from_clusters(self, P: np.ndarray, clusters: list[np.ndarray],
                            theta: np.ndarray | None = None) -> list[DiscontinuityLine]:
        """A robust line per cluster, then collinear lines merged. `theta` is unused (kept for
        the API: the clusters already carry the θ criterion)."""
        c = self.config
        groups = [g for g in (self.cluster_line_points(P, g) for g in clusters) if g is not None]
        groups = self._merge_collinear(P, groups)
        out = []
        for g in groups:
            ln = self.fit_line(P[g])
            if ln.residual_px <= c.max_residual_px and np.hypot(*(ln.p2 - ln.p1)) >= c.min_span_px:
                out.append(ln)
        out.sort(key=lambda ln: -ln.n_points)
        return out

    def _merge_collinear(self, P: np.ndarray, groups: list[np.ndarray]) -> list[np.ndarray]:
        c = self.config
        merged = True
        while merged and len(groups) > 1:
            merged = False
            fits = [self.fit_line(P[g]) for g in groups]
            for i in range(len(groups)):
                for j in range(i + 1, len(groups)):
                    a, b = fits[i], fits[j]
                    ang = np.degrees(np.arccos(min(1.0, abs(float(a.direction @ b.direction)))))
                    off = max(a.distance_to(b.point)[0], b.distance_to(a.point)[0])
                    if ang <= c.merge_angle_deg and off <= c.merge_distance_px and \
                            self.fit_line(P[np.concatenate([groups[i], groups[j]])]
                                          ).residual_px <= c.max_residual_px:
                        groups[i] = np.concatenate([groups[i], groups[j]])
                        del groups[j]
                        merged = True
                        break
                if merged:
                    break
        return groups

    def detect(self, gray: np.ndarray, K: np.ndarray | None = None) -> LightResult:
        """Run the whole pipeline on a mono8 image. With a laser calibration in the config
        and a camera matrix (`K` here or `set_camera`) the surface stage (triangulation)
        runs: first (`surface_stage: first`: it decides flat / step / crease, the contour
        pipeline only where it cannot), or on frames without a break line (`fallback`)."""
        if K is not None:
            self.set_camera(K)
        c = self.config
        smooth, binary = self._smooth_binary(gray)
        # one contour search serves the interest points and the surface stage's ring centre
        raw = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        staged = self.crease_finder is not None and self.K is not None
        if staged and c.surface_stage == "first":
            trace: list[str] = []
            ln = self._surface(smooth, binary, raw, trace)
            if ln is not None:
                return LightResult(lines=[ln])
            if trace and not trace[0].startswith(UNREAD_RINGS):
                # the stage read the rings and found one plane, or no line between two: the
                # contour pipeline's breaks would come from the stripes' texture (speckle,
                # noise), not from the surface (docs/light.md, "No contour fallback")
                return LightResult()
        res = self._contour_lines(binary, gray.shape, raw)
        if staged and c.surface_stage == "fallback" and (not res.lines or c.crease_check_breaks) \
                and (res.lines or sum(pl.closed for pl in res.polylines) >= c.crease_min_rings):
            ln = self._surface(smooth, binary, raw)
            if ln is not None:
                res.lines = [ln]
        return res

    def _contour_lines(self, binary: np.ndarray, shape, raw) -> LightResult:
        """The paper's pipeline (steps 2–6) on a binarised frame."""
        polylines, P, T = self._polylines(binary, shape, raw)
        if len(P) < self.config.min_cluster_points:      # nothing can make a line
            return LightResult(polylines=polylines, interest_points=P, interest_theta=T,
                               clusters=[np.arange(len(P))] if len(P) else [])
        clusters = self.cluster(P, T)
        lines = self.lines_from_clusters(P, clusters, T)
        return LightResult(lines=lines, polylines=polylines, interest_points=P,
                           interest_theta=T, clusters=clusters)

    def crease_line(self, gray: np.ndarray, trace: list[str] | None = None
                    ) -> DiscontinuityLine | None:
        """The surface stage alone (triangulation): a line of kind "crease" or "step"."""
        if self.crease_finder is None or self.K is None:
            raise ValueError("the surface stage needs laser_offset_m/laser_axis and a camera K")
        smooth, binary = self._smooth_binary(gray)
        return self._surface(smooth, binary, None, trace)

    def _surface(self, smooth: np.ndarray, binary: np.ndarray, raw: tuple | None = None,
                 trace: list[str] | None = None) -> DiscontinuityLine | None:
        thr = self.last_threshold
        if thr is None:
            if trace is not None:
                trace.append("no complete ray (no stripes)")
            return None
        f = self.crease_finder
        if f.params.threshold != thr:
            f.params = replace(f.params, threshold=float(thr))
        fit = f.find(smooth, binary, self.K, trace=trace, contours=raw)
        if fit is None:
            return None
        d = fit.p2 - fit.p1
        d = d / np.linalg.norm(d)
        if d[0] < 0 or (d[0] == 0 and d[1] < 0):
            d = -d
        return DiscontinuityLine(p1=fit.p1, p2=fit.p2, point=(fit.p1 + fit.p2) / 2, direction=d,
                                 residual_px=fit.residual_px,
                                 n_points=int((fit.labels >= 0).sum()), kind=fit.kind)


def overlay(gray: np.ndarray, result: LightResult) -> np.ndarray:
    """A BGR picture for humans: poly-lines (green), interest points (red), discontinuity
    lines (yellow) with their end points."""
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR) if gray.ndim == 2 else gray.copy()
    for pl in result.polylines:
        cv2.polylines(img, [np.rint(pl.points).astype(np.int32).reshape(-1, 1, 2)], pl.closed,
                      (0, 180, 0), 1, cv2.LINE_AA)
    for p in result.interest_points:
        cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 2, (0, 0, 255), -1, cv2.LINE_AA)
    for ln in result.lines:
        a = tuple(int(round(v)) for v in ln.p1)
        b = tuple(int(round(v)) for v in ln.p2)
        cv2.line(img, a, b, (0, 255, 255), 2, cv2.LINE_AA)
        cv2.circle(img, a, 4, (255, 128, 0), 1, cv2.LINE_AA)
        cv2.circle(img, b, 4, (255, 128, 0), 1, cv2.LINE_AA)
    return img
