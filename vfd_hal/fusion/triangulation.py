"""Crease finder by structured-light triangulation of the ring laser (Pomares et al., §IV).

The paper detects discontinuities as breaks and kinks of the rings in the image. In the
cell (f = 400 px, laser 0.10 m beside the camera, standoff 0.20 m) a crease's kink is only
5–20°, as large as the pixel noise of a contour, and a step's jog is h px for h mm. The
laser's calibration is known, though, so every ring crossing can be triangulated into a
3-D point: a crease is then two planes meeting on a line, a step two parallel planes.
Steps:

1. Ring centre: centroid of the innermost stripe's hole (the binarised image's hole that
   is nearest to the centroid of all stripe pixels; that centroid itself where no hole
   holds it). `n_rays` radial rays from it sample the
   smoothed grey image (`cv2.remap`, bilinear, 0.5 px steps); each run above the threshold
   is a stripe crossing, located sub-pixel by its intensity-weighted centroid. On rays
   with exactly as many crossings as rings the j-th crossing is ring j (a crease shifts the
   rings gradually, so the order is kept; steps are the contour pipeline's job); on the
   other rays a crossing is kept only near a ring's radius interpolated from those rays.
2. Each crossing pixel's camera ray d = K⁻¹(u, v, 1) is intersected with its ring's cone
   (apex o = laser origin, unit axis a, half-angle θ): ((s·d − o)·a)² = cos²θ·|s·d − o|²,
   a quadratic in s. A ray through the cone meets its surface twice (in and out, tens of
   mm apart); the root nearer to the depth of the ring centre (its camera ray's closest
   point to the laser axis) is the surface.
   Residuals are in pixels along the ray: |n·X − c| / g, g = depth change per px of the
   crossing (a ring crossed perpendicular to the baseline slides along itself with depth:
   large g, little information; g > `max_sensitivity_m_px` is dropped, fits weight 1/g²).
3. Flat test: the weighted least-squares plane; if ≥ `flat_fraction` of the points lie
   within `plane_tol_px` it is flat (no line) — the common case costs one 3×3 eigen-decomposition.
   Else seeded RANSAC plane A, RANSAC plane B on A's outliers; then every point goes to the
   nearer plane with the best of its ring readings (its label, its rank from the ray's inner
   end, from its outer end: `CreaseFinder.all_labels`) and both planes are refitted (3 rounds).
   Accepted if each plane holds ≥ `min_side_fraction` and ≥ `min_side_points` of the points
   from ≥ `min_rings` rings, together ≥ `two_plane_fraction`. If that gives no line, plane
   B is sought parallel to A from every ring reading of A's outliers
   (`ring_kernels.parallel_offset`) and the assignment runs again with every reading.
4. A crease: the planes differ by ≥ `min_angle_deg` and their 3-D intersection, projected,
   separates the two point sets in the image (≥ 90 % of each on its own side). Else a step:
   near-parallel planes ≥ `min_step_m` apart, a first line fitted to the midpoints where a
   ray passes from one plane to the other (or the line between the two point sets), then
   moved onto the upper plane's ring ends (`step_edge.py`); clipped to the crossings within
   `clip_px`. The loops are numba kernels (`ring_kernels.py`).

Output: a `SurfaceFit` (kind "crease" or "step"); docs/light.md has the method and figures.

Reference for ray–cone intersection: the quadratic above is the standard implicit-cone
test (e.g. D. Eberly, "Intersection of a Line and a Cone", Geometric Tools, 2000).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from vfd_hal.fusion import ring_kernels as rk
from vfd_hal.fusion.step_edge import upper_ring_ends


@dataclass(frozen=True, slots=True)
class RingLaserCalibration:
    """The ring laser in the camera frame: origin (m), unit beam axis, cone half-angles."""

    offset_m: np.ndarray
    axis: np.ndarray
    half_angles_rad: np.ndarray

    @classmethod
    def create(cls, offset_m, axis, half_angles_deg) -> RingLaserCalibration:
        o = np.asarray(offset_m, dtype=np.float64).reshape(-1)
        a = np.asarray(axis, dtype=np.float64).reshape(-1)
        th = np.deg2rad(np.asarray(half_angles_deg, dtype=np.float64).reshape(-1))
        if o.shape != (3,) or a.shape != (3,) or not np.isfinite(np.r_[o, a]).all():
            raise ValueError(f"laser offset and axis must be finite 3-vectors, got {o}, {a}")
        n = np.linalg.norm(a)
        if n < 1e-9:
            raise ValueError("laser axis must not be zero")
        if th.size == 0 or (th <= 0).any() or (th >= np.pi / 2).any() or (np.diff(th) <= 0).any():
            raise ValueError(f"ring half-angles must increase within (0°, 90°), got "
                             f"{np.degrees(th)}")
        return cls(o, a / n, th)


# how a trace starts where the stage could not read the rings (the contour pipeline may)
UNREAD_RINGS = ("no complete ray", "too few points")
# RANSAC lines try the pairs of at most this many points (evenly strided beyond it), so a
# frame's cost stays bounded: up to 64 (every frame of the cell and of the guard set) it is
# all pairs; a step frame of another geometry can have 280 boundary midpoints
LINE_PAIR_POINTS = 64


@dataclass(frozen=True, slots=True)
class CreaseParams:
    """Parameters of the crease stage (LightConfig's `crease_*` fields)."""

    n_rays: int = 120
    ray_step_px: float = 0.5
    recover_tol: float = 0.25
    max_radius_px: float = 150.0
    threshold: float = 70.0
    plane_tol_px: float = 0.35
    max_sensitivity_m_px: float = 3e-3
    flat_fraction: float = 0.985
    two_plane_fraction: float = 0.75
    min_side_fraction: float = 0.015
    min_side_points: int = 12
    min_rings: int = 2
    min_angle_deg: float = 3.0
    ransac_iters: int = 120
    seed: int = 0
    clip_px: float = 4.0
    min_boundary_points: int = 4
    boundary_tol_px: float = 2.5
    min_step_m: float = 0.5e-3
    refine_step: bool = True          # step line on the upper rings' arc ends (step_edge.py)
    edge_search_px: float = 6.0       # arc ends this far from the first step line are used
    edge_tol_px: float = 1.0          # RANSAC inlier distance of the arc ends
    edge_max_wrong: int = 4           # the arc ends' line may leave this many more labelled
    edge_max_wrong_fraction: float = 0.01  # crossings (or this share of the smaller plane's)
                                      # on the wrong side than the first line, or it is not
                                      # the edge (`_refine_step`)
    cap_z: float = 8.0                # a "flat" frame's residual cap this significant …
    cap_offset_sigma: float = 1.5     # … and offset by this × the residual RMS on average …
    cap_max_fraction: float = 0.15    # … holding at most this share of the crossings is
                                      # tried as a crease's far side (0 disables the test)
    side_refit_fraction: float = 0.25  # a crease whose smaller side holds less than this
                                       # share of the points is refitted by sides
    split_max_wrong: float = 0.1      # planes no nearest-plane labelling separates: split by
                                      # side if at most this share lies on the wrong side
                                      # (0 disables; `_split_step`)


@dataclass(slots=True)
class Crossings:
    """Stripe crossings of the kept rays: pixels (M, 2), ring index (M,) 0-based, ray (M,),
    and each crossing's rank on its ray (0: innermost) and its ray's crossing count."""

    uv: np.ndarray
    ring: np.ndarray
    ray: np.ndarray
    centre: np.ndarray
    rank: np.ndarray | None = None
    count: np.ndarray | None = None


def ring_centre(binary: np.ndarray, contours: tuple | None = None,
                rect: tuple[int, int, int, int] | None = None) -> np.ndarray | None:
    """Centre (u, v) of the rings: centroid of the hole of the innermost stripe, i.e. the
    smallest hole (inner boundary; the area it encloses) that contains the centroid of all
    stripe pixels (every ring's hole contains it, the innermost is the smallest).
    `binary`: 0 and one other value (cv2.threshold's output). `contours`: the (contours,
    hierarchy) of `cv2.findContours(binary, cv2.RETR_CCOMP, …)` when the caller has them
    (any chain approximation: a polygon's moments do not change with its collinear
    vertices), else they are found here. `rect`: `cv2.boundingRect(binary)` if known."""
    # grey-level moments of a 0/v image are v × the binary ones (exact integer sums), so
    # the centroid is the same, and they are ~4× cheaper than binaryImage=True; over the
    # stripes' bounding box only, shifted back (still exact integer sums: same centroid)
    bx, by, bw, bh = rect if rect is not None else cv2.boundingRect(binary)
    m0 = cv2.moments(binary[by:by + bh, bx:bx + bw])
    if m0["m00"] <= 0:
        return None
    c0 = ((m0["m10"] + bx * m0["m00"]) / m0["m00"], (m0["m01"] + by * m0["m00"]) / m0["m00"])
    cs, hier = contours if contours is not None else \
        cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hier is None:
        return None
    best, best_a = None, np.inf
    # the holes (inner boundaries) only; a hole's area is its moments' m00 (both exact
    # sums over integer vertices), and the cheaper one decides before the moments are taken
    for i in np.flatnonzero(hier[0][:, 3] >= 0).tolist():
        c = cs[i]
        area = cv2.contourArea(c)
        if area < 6.0 or area >= best_a:      # noise specks inside a stripe
            continue
        if cv2.pointPolygonTest(c, c0, False) >= 0:
            m = cv2.moments(c)
            best, best_a = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]]), m["m00"]
    return best


@lru_cache(maxsize=8)
def _ray_tables(n_rays: int, step: float, max_radius: float) -> tuple[np.ndarray, ...]:
    """Angles of the rays, their cos and sin, cos·r and sin·r for the longest ray (sliced
    per frame: the same values as computing them for the frame's length)."""
    phi = np.arange(n_rays) * (2 * np.pi / n_rays)
    r = np.arange(0.0, max_radius, step)
    tabs = (phi, np.cos(phi), np.sin(phi), np.outer(np.cos(phi), r), np.outer(np.sin(phi), r))
    for t in tabs:
        t.flags.writeable = False              # shared between calls
    return tabs


def gradient_centre(smooth: np.ndarray, binary: np.ndarray, start: np.ndarray,
                    rect: tuple[int, int, int, int], rounds: int = 3) -> np.ndarray | None:
    """Centre (u, v) of concentric rings from their edges: the point nearest (least squares)
    to the lines through the stripe edge pixels along their grey-level gradient (a ring's
    edge normal points at its centre), with the pixels more than max(2 px, 2.5 × the median)
    off the current centre dropped between `rounds` solves (a step's or crease's edges, the
    ellipses' deviation from circles, patch borders). Unlike the stripes' centroid it does
    not move where a patch darkens or the image border cuts part of the pattern. `start`:
    the first guess (the first round weighs every edge pixel); None if the edges do not
    fix a point (no edges, or all parallel)."""
    bx, by, bw, bh = rect
    h, w = smooth.shape
    x0, y0, x1, y1 = max(bx - 2, 0), max(by - 2, 0), min(bx + bw + 2, w), min(by + bh + 2, h)
    s = smooth[y0:y1, x0:x1]
    gx = cv2.Sobel(s, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(s, cv2.CV_32F, 0, 1, ksize=3)
    m2 = gx * gx + gy * gy
    near = cv2.dilate(binary[y0:y1, x0:x1], np.ones((3, 3), np.uint8)) > 0
    if not near.any():
        return None
    # the stripes' flanks, not the noise on their tops or in the background
    sel = near & (m2 > 0.1 * float(np.percentile(m2[near], 99)))
    vy, vx = np.nonzero(sel)
    if len(vx) < 10:
        return None
    px, py = (vx + x0).astype(np.float64), (vy + y0).astype(np.float64)
    a, b = gx[sel].astype(np.float64), gy[sel].astype(np.float64)
    r = b * px - a * py                       # each edge line: b·u − a·v = r (weight |∇|²)
    norm = np.sqrt(a * a + b * b)
    keep = np.ones(len(px), dtype=bool)
    c = np.asarray(start, dtype=np.float64)
    for _ in range(rounds):
        aa, bb, rr = a[keep], b[keep], r[keep]
        A = np.array([[bb @ bb, -(aa @ bb)], [-(aa @ bb), aa @ aa]])
        if np.linalg.cond(A) > 1e8:
            return None
        c = np.linalg.solve(A, np.array([bb @ rr, -(aa @ rr)]))
        d = np.abs(b * c[0] - a * c[1] - r) / norm
        keep = d <= max(2.0, 2.5 * float(np.median(d)))
    return c


def ring_crossings(smooth: np.ndarray, binary: np.ndarray, n_rings: int,
                   p: CreaseParams, contours: tuple | None = None) -> Crossings | None:
    """Sub-pixel stripe crossings along radial rays. Rays crossing exactly `n_rings`
    stripes index them in order; on the other rays (rings merged where a steep crease
    compresses them, or a stripe split by noise) a crossing gets ring k only if it lies
    within `recover_tol` of the local ring spacing of ring k's radius interpolated (in
    angle) from the complete rays. `contours`: see `ring_centre`."""
    rect = cv2.boundingRect(binary)
    centre = ring_centre(binary, contours, rect)
    if centre is not None:
        return _crossings_from(smooth, rect, centre, n_rings, p)
    # no hole holds the stripes' centroid. Either a line through the middle splits the
    # innermost ring and joins its halves to the next rings (the centroid itself is then
    # inside the innermost ring for any line that leaves rays on both sides complete), or
    # no ring is closed and the centroid has moved off the middle (a dark patch over one
    # side, the image border cutting the pattern): the rings' edge centre
    # (`gradient_centre`) is then right. The one whose rays read all rings more often wins
    # (the centroid on a tie).
    bx, by, bw, bh = rect
    m0 = cv2.moments(binary[by:by + bh, bx:bx + bw])
    if m0["m00"] <= 0:
        return None
    centre = np.array([bx + m0["m10"] / m0["m00"], by + m0["m01"] / m0["m00"]])
    best = _crossings_from(smooth, rect, centre, n_rings, p)
    edge = gradient_centre(smooth, binary, centre, rect)
    if edge is not None and np.hypot(*(edge - centre)) > 1.0:
        other = _crossings_from(smooth, rect, edge, n_rings, p)
        if other is not None and (best is None or _complete_rays(other, n_rings) >
                                  _complete_rays(best, n_rings)):
            best = other
    return best


def _complete_rays(cr: Crossings, n_rings: int) -> int:
    """How many rays of `cr` read every ring (exactly `n_rings` crossings)."""
    return int(np.count_nonzero(cr.count == n_rings)) // n_rings


def _crossings_from(smooth: np.ndarray, rect: tuple[int, int, int, int], centre: np.ndarray,
                    n_rings: int, p: CreaseParams) -> Crossings | None:
    """`ring_crossings` from a given centre (`rect`: the stripes' bounding box)."""
    h, w = smooth.shape
    phi, cos_phi, sin_phi, cos_r, sin_r = _ray_tables(p.n_rays, p.ray_step_px,
                                                      p.max_radius_px)
    # rays only as long as the stripes reach (bounding box of the binary image)
    bx, by, bw, bh = rect
    reach = float(np.hypot(np.array([bx, bx + bw, bx, bx + bw]) - centre[0],
                           np.array([by, by, by + bh, by + bh]) - centre[1]).max()) + 2.0
    n_r = min(int(np.ceil(min(reach, p.max_radius_px) / p.ray_step_px)), cos_r.shape[1])
    mx, my = rk.ray_maps(float(centre[0]), float(centre[1]), cos_r, sin_r, n_r)
    prof = cv2.remap(smooth, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)
    # runs above threshold on each ray (the first sample is in the hole, the last ends
    # every run), at their intensity-weighted centroids; a run whose end touches the image
    # border may be cut: its ray is unusable. Then the ring of each run (docstring).
    ok, uv, ring, ri, rank, cnt = rk.ray_crossings(
        prof, float(p.threshold), float(p.ray_step_px), mx, my, w, h, phi, cos_phi, sin_phi,
        centre, n_rings, float(p.recover_tol))
    if not ok:
        return None
    return Crossings(uv=uv, ring=ring, ray=ri, centre=centre, rank=rank, count=cnt)


def axis_depth_hint(K: np.ndarray, uv: np.ndarray, laser: RingLaserCalibration,
                    Kinv: np.ndarray | None = None) -> float:
    """Depth parameter s (X = s·K⁻¹(u, v, 1)) of the camera ray's closest point to the laser
    axis: the surface point at the ring centre."""
    d = np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0]) if Kinv is None else \
        Kinv @ np.array([uv[0], uv[1], 1.0])
    d0, d1, d2 = map(float, d)
    a0, a1, a2 = map(float, laser.axis)
    o0, o1, o2 = map(float, laser.offset_m)
    # minimise |s·d − (o + t·a)|²: the 2×2 normal equations, by Cramer's rule
    a11, a12 = d0 * d0 + d1 * d1 + d2 * d2, -(d0 * a0 + d1 * a1 + d2 * a2)
    a22 = a0 * a0 + a1 * a1 + a2 * a2
    b1, b2 = d0 * o0 + d1 * o1 + d2 * o2, -(a0 * o0 + a1 * o1 + a2 * o2)
    return (b1 * a22 - a12 * b2) / (a11 * a22 - a12 * a12)


def triangulate(K: np.ndarray, uv: np.ndarray, ring: np.ndarray, laser: RingLaserCalibration,
                s_hint: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (N, 3) in the camera frame of pixels `uv` on rings `ring` (0-based), and a
    validity mask (a real root in front of camera and laser)."""
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    hint = np.broadcast_to(np.asarray(s_hint, dtype=np.float64), (len(uv),)).copy()
    c2 = np.cos(laser.half_angles_rad[np.asarray(ring)]) ** 2
    return rk.cone_points(np.linalg.inv(K), uv, c2, laser.offset_m, laser.axis, hint)


def fit_plane(X: np.ndarray, g: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Least-squares plane n·x = c through points (N ≥ 3, 3), n unit; with `g` (per-point
    depth sensitivity, m/px) the residuals are weighted by 1/g² (pixel units)."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    return _fit_plane_w(X, np.ones(len(X)) if g is None else 1.0 / (g * g))


def _fit_plane_w(X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """`fit_plane` with the weights 1/g² given (the callers fit many subsets)."""
    n, c = rk.fit_plane_w(X, w)
    return n, float(c)


def _fit_plane_masked(X: np.ndarray, w: np.ndarray, mask: np.ndarray
                      ) -> tuple[np.ndarray, float]:
    """`_fit_plane_w` of the points where mask is true (without copying them out first)."""
    n, c = rk.fit_plane_masked(X, w, mask)
    return n, float(c)


_RNG = threading.local()


def _seeded_rng(seed: int) -> np.random.Generator:
    """A generator in the state of `np.random.default_rng(seed)`: one per thread and seed,
    rewound each call (seeding a fresh one costs more than the rest of a flat frame's fit)."""
    cache = getattr(_RNG, "by_seed", None)
    if cache is None:
        cache = _RNG.by_seed = {}
    got = cache.get(seed)
    if got is None:
        gen = np.random.default_rng(seed)
        got = cache[seed] = (gen, gen.bit_generator.state)
    got[0].bit_generator.state = got[1]
    return got[0]


def ransac_plane(X: np.ndarray, g: np.ndarray, tol_px: float, iters: int,
                 rng: np.random.Generator, max_score_points: int = 200,
                 w: np.ndarray | None = None) -> np.ndarray:
    """Inlier mask of the plane through three of the points with the most points within
    `tol_px`·g of it (seeded triplets), refined by weighted least squares. `w`: 1/g² if
    the caller has it."""
    n = len(X)
    if n < 3:
        return np.zeros(n, dtype=bool)
    if w is None:
        w = 1.0 / (g * g)
    idx = rng.integers(0, n, size=(iters, 3))
    # the hypotheses are scored on an evenly strided subsample, the refits use all points
    return rk.ransac_plane(X, g, w, float(tol_px), idx, max(1, n // max_score_points))


@dataclass(slots=True)
class SurfaceFit:
    """Two surfaces and the line between them. `kind`: "crease" (two planes meeting on the
    line: their intersection) or "step" (two near-parallel planes at different depths: the
    line separating their points). Planes n·x = c in the camera frame; `labels` per point
    (0: A, 1: B, −1: neither); the 3-D line (point, unit direction; for a step the line on
    the upper plane) and its image segment p1–p2."""

    kind: str
    planes: tuple[tuple[np.ndarray, float], tuple[np.ndarray, float]]
    labels: np.ndarray
    line_point: np.ndarray
    line_dir: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    residual_px: float
    angle_deg: float
    step_m: float = 0.0
    rings: np.ndarray | None = None     # the ring reading chosen for each point
    upper: int = -1                     # step: the label of the upper plane (0, 1)
    between: bool = False               # step: the first line is the one between the planes'
                                        # points (no boundary midpoints): less certain
    dir_var: float = math.inf           # step: variance (rad²) of the first line's direction
                                        # from its boundary midpoints (inf: none)
    both: np.ndarray | None = None      # step: the points that fit both planes (labelled by
                                        # the nearer, or by side): no evidence of the edge


def _fit_line_tls(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total least-squares line through points (M, 2): their mean and the principal
    direction of their 2×2 scatter (closed form)."""
    return rk.line_tls(np.ascontiguousarray(P, dtype=np.float64))


def _ransac_line(P: np.ndarray, tol: float) -> np.ndarray:
    """Inlier mask of the line through two of the points with the most points within tol
    (all pairs of up to `LINE_PAIR_POINTS` of them), refined by least squares."""
    return rk.ransac_line(np.ascontiguousarray(P, dtype=np.float64), float(tol),
                          LINE_PAIR_POINTS)


def fit_surface(X: np.ndarray, g: np.ndarray, ring: np.ndarray, ray: np.ndarray,
                uv: np.ndarray, K: np.ndarray, p: CreaseParams,
                all_labels=None, trace: list[str] | None = None,
                every_reading=None) -> SurfaceFit | None:
    """Flat (None), or two surfaces — a crease or a step — and the line between them.
    `X`, `g`: the points as labelled by rank (N, 3), their depth sensitivity (N,) (m/px);
    residuals are compared in pixels (|n·x − c| / g). `all_labels()`: a callable giving
    every point triangulated with each of its plausible ring readings, (N, R', 3) and
    (N, R') (inf where invalid) and the ring of each reading (N, R'), asked for only when
    the frame is not flat. `every_reading()`: the same with every ring as a reading, asked
    for when the two planes found first give no line: the second plane is then sought
    parallel to the first (a step whose far side shows rings read by neither end of its
    rays: `ring_kernels.parallel_offset`). `trace` receives why it stopped."""
    def stop(why: str) -> None:
        if trace is not None:
            trace.append(why)

    n = len(X)
    if n < 20:
        return stop("too few points")
    w = 1.0 / (g * g)                               # fit weights (pixel units)
    nn, cc = rk.fit_plane_w(X, w)
    if np.count_nonzero(rk.within(X, nn, cc, p.plane_tol_px * g)) / n >= p.flat_fraction:
        fit, note = _cap_crease(X, g, w, nn, cc, ray, ring, uv, K, p)
        if fit is not None:
            return stop(note) or fit
        stop("flat (least squares)")                 # one plane explains it
        return stop(note) if note else None
    rng = _seeded_rng(p.seed)
    inl_a = ransac_plane(X, g, p.plane_tol_px, p.ransac_iters, rng, w=w)
    na = np.count_nonzero(inl_a)
    if na / n >= p.flat_fraction:
        return stop("flat (RANSAC)")
    fit = None
    rest = np.flatnonzero(~inl_a)
    if len(rest) < 3 or na < 3:
        stop("no outliers")
    else:
        inl_b = np.zeros(n, dtype=bool)
        inl_b[rest[ransac_plane(X[rest], g[rest], p.plane_tol_px, p.ransac_iters, rng,
                                w=w[rest])]] = True
        if np.count_nonzero(inl_b) < 3:
            stop("plane too small")
        else:
            pa, pb = _fit_plane_masked(X, w, inl_a), _fit_plane_masked(X, w, inl_b)
            Xa, ga, La = all_labels() if all_labels is not None else \
                (X[:, None], g[:, None], ring[:, None])
            fit = _two_plane_fit(pa, pb, Xa, ga, La, ray, uv, K, p, stop, trace)
    if fit is None and every_reading is not None and na >= 3:
        pa = _fit_plane_masked(X, w, inl_a)
        Xe, ge, Le = every_reading()
        delta, support = rk.parallel_offset(Xe, ge, pa[0], pa[1], float(p.plane_tol_px),
                                            float(p.min_step_m))
        if support < p.min_side_points:
            stop("no parallel plane")
        else:
            stop(f"parallel plane {delta * 1e3:.2f} mm ({support} points)")
            fit = _two_plane_fit(pa, (pa[0], pa[1] + float(delta)), Xe, ge, Le, ray, uv, K,
                                 p, stop, trace)
    return fit


_CAP_DIRECTIONS, _CAP_BINS = 24, 64


def _cap_crease(X, g, w, nn, cc, ray, ring, uv, K, p: CreaseParams
                ) -> tuple[SurfaceFit | None, str]:
    """A crease whose far side is a small cap of the crossings offset from the one-plane fit
    by less than the plane tolerance (a shallow crease near the pattern's edge, seen from
    far): the flat test holds, but the cap's residuals share one sign. The cap beyond some
    image line with the most significant mean residual (`ring_kernels.residual_cap`: z ≥
    `cap_z`, its mean ≥ `cap_offset_sigma` × the residual RMS and ≤ 2 × the plane tolerance
    (a step's far side sits whole pixels off), 12 points or 1.5 % up to `cap_max_fraction`
    of the crossings) gives plane B, the rest plane A; if
    they differ by ≥ `min_angle_deg` and their intersection separates the two sets, the
    crease is that line refitted by sides (`_side_refine`) if each side holds ≥ 2 rings.
    None otherwise: the frame stays flat. Also returns what was tried, for the trace (""
    if no cap was significant). On flats of the family the best cap scores z ≤ 6 (means
    ≤ 0.13 px; speckle and patches correlate the residuals); the far sides of the creases
    that were called flat 9–28."""
    n = len(X)
    kmax = int(p.cap_max_fraction * n)
    kmin = max(p.min_side_points, int(np.ceil(p.min_side_fraction * n)))
    if p.cap_z <= 0 or kmax < kmin:
        return None, ""
    z, mean, sig, t, side, cut = rk.residual_cap(X, g, nn, float(cc), np.ascontiguousarray(uv),
                                                float(p.plane_tol_px), _CAP_DIRECTIONS,
                                                _CAP_BINS, kmin, kmax)
    if z < p.cap_z or not p.cap_offset_sigma * sig <= abs(mean) <= 2.0 * p.plane_tol_px:
        return None, ""
    th = np.pi * t / _CAP_DIRECTIONS
    cap = side * ((uv - uv.mean(axis=0)) @ np.array([np.cos(th), np.sin(th)]) - cut) > 0
    note = f"residual cap z {z:.1f}, mean {mean:.2f} px ({np.count_nonzero(cap)} points)"
    if np.count_nonzero(~cap) < p.min_side_points:
        return None, note
    pa, pb = _fit_plane_masked(X, w, ~cap), _fit_plane_masked(X, w, cap)
    ang = float(np.degrees(np.arccos(min(1.0, abs(float(pa[0] @ pb[0]))))))
    if ang < p.min_angle_deg:
        return None, note + f": planes {ang:.1f}° apart"
    sub: list[str] = []
    fit = _crease_line(pa, pb, X, cap.astype(np.int64), ray, ring, uv, K, p, ang, sub)
    if fit is not None:
        fit = _side_refine(fit, X, g, ray, ring, uv, K, p, sub)
        if min(len(np.unique(ring[fit.labels == k])) for k in (0, 1)) < p.min_rings:
            fit = None
            sub.append("rings per plane")
    if sub:
        note += ": " + ", ".join(sub)
    return fit, note


def _two_plane_fit(pa, pb, Xa, ga, La, ray, uv, K, p: CreaseParams, stop, trace
                   ) -> SurfaceFit | None:
    """From the planes pa, pb: each point to the nearer with its best reading (three
    rounds, both refitted), the side checks, then the crease or step line."""
    n = len(uv)
    ok, a, b, ka, kb, both, na_, ca_, nb_, cb_ = rk.two_planes(
        np.ascontiguousarray(Xa), np.ascontiguousarray(ga), pa[0], float(pa[1]), pb[0],
        float(pb[1]), float(p.plane_tol_px), 3)
    if not ok:
        return stop("plane lost")
    pa, pb = (na_, float(ca_)), (nb_, float(cb_))
    # the labels, the ring read and the point in space of each crossing, with the readings
    # chosen, and the planes' shares
    labels, lab_ring, P3, n_a, n_b, rings_a, rings_b = rk.plane_labels(
        a, b, ka, kb, np.ascontiguousarray(La), np.ascontiguousarray(Xa))
    frac = np.array([n_a, n_b]) / n
    if frac.min() < p.min_side_fraction or frac.sum() < p.two_plane_fraction or \
            min(n_a, n_b) < p.min_side_points:
        return stop(f"side fraction {frac.round(2)}")
    if min(rings_a, rings_b) < p.min_rings:
        return stop("rings per plane")
    ang = float(np.degrees(np.arccos(min(1.0, abs(float(pa[0] @ pb[0]))))))
    fit = None
    if ang >= p.min_angle_deg:
        fit = _crease_line(pa, pb, P3, labels, ray, lab_ring, uv, K, p, ang, trace)
        idx = np.arange(n)
        g_sel = np.where(a, ga[idx, ka], ga[idx, kb])      # g of each point's chosen reading
        if fit is not None and min(n_a, n_b) < p.side_refit_fraction * n:
            fit = _side_refine(fit, P3, g_sel, ray, lab_ring, uv, K, p, trace)
        elif fit is None:
            # the intersection does not separate the points as the assignment labelled
            # them (near-side points taken by a small far side): refitted by its sides, it
            # may (`_side_refine`: accepted only if it then separates them)
            first = _crease_projection(pa, pb, P3, labels, K)
            if first is not None:
                got = _side_refine(first, P3, g_sel, ray, lab_ring, uv, K, p, trace)
                fit = None if got is first else got
    if fit is None:
        fit = _step_line(pa, pb, P3, labels, ray, lab_ring, uv, K, p, ang, trace, both)
    if fit is None and p.split_max_wrong > 0 and ang < p.min_angle_deg:
        fit = _split_step(pa, pb, Xa, ga, La, ray, uv, K, p, ang, trace)
    return fit


def _split_step(pa, pb, Xa, ga, La, ray, uv, K, p: CreaseParams, ang, trace
                ) -> SurfaceFit | None:
    """Two parallel planes whose nearest-plane labels no line separates: ring aliasing. Across a
    step of about a ring spacing's shift, many crossings fit both planes with some ring
    reading, and the nearer plane is then noise. Labelled instead by the side of the image
    line that leaves the fewest points on a side whose plane they do not fit
    (`ring_kernels.split_line`; points fitting both do not count), each with its side's
    reading, the step line follows from those labels (`_step_line`). Taken only if at most
    `split_max_wrong` of the points that fit a plane lie on the wrong side."""
    def stop(why: str) -> None:
        if trace is not None:
            trace.append(why)

    Xc, gc = np.ascontiguousarray(Xa), np.ascontiguousarray(ga)
    ka, da = rk.best_label(Xc, gc, pa[0], float(pa[1]))
    kb, db = rk.best_label(Xc, gc, pb[0], float(pb[1]))
    fa, fb = da <= p.plane_tol_px, db <= p.plane_tol_px
    cost, pt, nrm = rk.split_line(np.ascontiguousarray(uv), fa, fb, 120, p.min_side_points)
    fitting = int(np.count_nonzero(fa | fb))
    if cost < 0:
        return stop("split: no side of its own plane")
    stop(f"split: {cost} of {fitting} on the wrong side")
    if cost > p.split_max_wrong * fitting:
        return None
    on_b = (uv - pt) @ nrm > 0
    labels = np.where(on_b, np.where(fb, 1, -1), np.where(fa, 0, -1))
    k = np.where(on_b, kb, ka)
    idx = np.arange(len(uv))
    return _step_line(pa, pb, Xc[idx, k], labels, ray, La[idx, k], uv, K, p, ang, trace,
                      fa & fb)


def _crease_projection(pa, pb, P3, labels, K) -> SurfaceFit | None:
    """The planes' intersection as a crease fit whose image segment is just two points of
    the projected line (for `_side_refine` to start from when it does not separate the
    points); None if it is not in front of the camera."""
    na, nb = np.asarray(pa[0], dtype=np.float64), np.asarray(pb[0], dtype=np.float64)
    u = np.cross(na, nb)
    u /= np.linalg.norm(u)
    m = P3[labels >= 0].mean(axis=0)
    x0 = np.linalg.solve(np.array([na, nb, u]), np.array([pa[1], pb[1], u @ m]))
    xa, xb = x0 - 0.01 * u, x0 + 0.01 * u
    if min(x0[2], xa[2], xb[2]) <= 0:
        return None
    qa, qb = (K @ xa)[:2] / xa[2], (K @ xb)[:2] / xb[2]
    ang = float(np.degrees(np.arccos(min(1.0, abs(float(na @ nb))))))
    return SurfaceFit("crease", (pa, pb), labels, x0, u, qa, qb, 0.0, ang)


def _side_refine(fit: SurfaceFit, P3, g, ray, ring, uv, K, p: CreaseParams, trace,
                 rounds: int = 3) -> SurfaceFit:
    """The crease line moved to where the planes fitted to each *side* of it meet (`rounds`
    times; points `P3` with their chosen readings, depth sensitivity `g`). The two-plane
    assignment gives each point to the nearer plane, and near the line both fit: there the
    far side's plane, often a strip of a few hundred points or fewer, takes points of the
    near side, which pull it towards the near plane and tilt it about the strip's long
    axis (2–5 px at the line's far end where the rays were dropped for their depth
    sensitivity). Sides of the line are what a crease's two faces are. A line that moves
    by more than 2 × `clip_px` is not taken (the first one stays)."""
    d0 = fit.p2 - fit.p1
    ln = float(np.hypot(*d0))
    if ln <= 0.0:
        return fit
    d0 = d0 / ln
    done, na, ca, nb, cb, labels = rk.side_planes(
        np.ascontiguousarray(uv), np.ascontiguousarray(P3), 1.0 / (g * g),
        np.ascontiguousarray(fit.labels), np.asarray(fit.p1, dtype=np.float64), d0,
        np.asarray(K, dtype=np.float64), rounds, p.min_side_points,
        float(np.cos(np.deg2rad(p.min_angle_deg))))
    if done == 0:
        return fit
    pa, pb = (na, float(ca)), (nb, float(cb))
    ang = float(np.degrees(np.arccos(min(1.0, abs(float(na @ nb))))))
    best = _crease_line(pa, pb, P3, labels, ray, ring, uv, K, p, ang, None)
    if best is None:
        return fit
    n0 = np.array([-d0[1], d0[0]])
    shift = max(abs(float((best.p1 - fit.p1) @ n0)), abs(float((best.p2 - fit.p1) @ n0)))
    if trace is not None:
        trace.append(f"crease: side refit moved {shift:.1f} px")
    return fit if shift > 2 * p.clip_px else best


def _separated(side: np.ndarray, labels: np.ndarray, p: CreaseParams) -> bool:
    """Does the image line (signed distances `side`) separate the two planes' points?
    (Points within clip_px of the line fit both planes: they do not count.)"""
    return bool(rk.separated(side, labels, float(p.clip_px)))


def _boundary(labels: np.ndarray, ray: np.ndarray, ring: np.ndarray, uv: np.ndarray):
    """Midpoints of consecutive crossings on one ray that change plane."""
    return rk.boundary(labels, ray, uv)[0]


def _segment(q0: np.ndarray, dir_px: np.ndarray, uv: np.ndarray, side: np.ndarray,
             p: CreaseParams) -> tuple[np.ndarray, np.ndarray]:
    return rk.segment(np.asarray(q0, dtype=np.float64), np.asarray(dir_px, dtype=np.float64),
                      np.ascontiguousarray(uv), np.ascontiguousarray(side), float(p.clip_px))


def _crease_line(pa, pb, P3, labels, ray, ring, uv, K, p, ang, trace) -> SurfaceFit | None:
    """The planes' intersection, projected, if it separates their points in the image
    (`ring_kernels.crease_line`)."""
    status, x0, u, p1, p2, resid = rk.crease_line(
        pa[0], float(pa[1]), pb[0], float(pb[1]), P3, labels, ray,
        np.ascontiguousarray(uv), np.asarray(K, dtype=np.float64), float(p.clip_px))
    if status == 2 and trace is not None:
        trace.append("crease: not separated")
    if status:
        return None
    return SurfaceFit("crease", (pa, pb), labels, x0, u, p1, p2, float(resid), ang)


def _step_line(pa, pb, P3, labels, ray, ring, uv, K, p, ang, trace, both
               ) -> SurfaceFit | None:
    """Two near-parallel planes: the image line between their points, from the midpoints
    where a ray passes from one plane to the other (RANSAC, then least squares)."""
    def stop(why: str) -> None:
        if trace is not None:
            trace.append(why)

    bpts = _boundary(labels, ray, ring, uv)
    m = d = None
    between = False
    why = "step: too few boundary points"
    if len(bpts) >= p.min_boundary_points:
        inl = _ransac_line(bpts, p.boundary_tol_px)
        why = "step: no boundary line"
        if inl.sum() >= p.min_boundary_points:
            m, d = _fit_line_tls(bpts[inl])
            if d[0] < 0 or (d[0] == 0 and d[1] < 0):
                d = -d
            nrm_px = np.array([-d[1], d[0]])
            side = rk.signed_distances(uv, m, nrm_px)
            if not _separated(side, labels, p):
                m, why = None, "step: not separated"
    if m is None:
        # the line between the two planes' points instead (few rays pass from one plane to
        # the next with both crossings read: a line near the pattern's edge, a ring lost
        # in the face's shadow); the arc ends (CreaseFinder._refine_step) then place it
        stop(why)
        ok, m, d = rk.separating_line(uv, labels, 12)
        between = True
        if not ok:
            return stop("step: no separating line")
        if d[0] < 0 or (d[0] == 0 and d[1] < 0):
            d = -d
        nrm_px = np.array([-d[1], d[0]])
        inl = np.abs(rk.signed_distances(bpts, m, nrm_px)) <= 2 * p.boundary_tol_px
        side = rk.signed_distances(uv, m, nrm_px)
        if not _separated(side, labels, p):
            return stop("step: not separated (separating line)")
    # step height: the planes' depth difference at the line's middle (camera ray there)
    r0, r1, r2 = _pixel_ray(K, m[0], m[1])
    na, nb = pa[0], pb[0]
    za = pa[1] / (na[0] * r0 + na[1] * r1 + na[2] * r2)
    zb = pb[1] / (nb[0] * r0 + nb[1] * r1 + nb[2] * r2)
    if abs(za - zb) * math.sqrt(r0 * r0 + r1 * r1 + r2 * r2) < p.min_step_m:
        return stop("step: too low")
    up = pa if za < zb else pb
    x0, u3 = _line_on_plane(K, up, m, d)
    p1, p2 = _segment(m, d, uv, side, p)
    resid = float(rk.rms_distance(bpts[inl], m, nrm_px)) if inl.any() else 0.0
    return SurfaceFit("step", (pa, pb), labels, x0, u3, p1, p2, resid, ang,
                      step_m=float(zb - za), rings=ring, upper=0 if za < zb else 1,
                      between=between,
                      dir_var=math.inf if between else _midpoint_direction_variance(
                          bpts[inl], m, d, p.edge_search_px), both=both)


def _direction_variance(q: np.ndarray, m: np.ndarray, d: np.ndarray) -> float:
    """Variance (rad²) of the direction of the least-squares line (m, d) through the points
    q (k, 2): σ² / Σ tᵢ², σ² the residual variance (k − 2 degrees of freedom), tᵢ the
    points' positions along the line from their centroid; inf with fewer than 3 points."""
    return float(rk.line_scatter(np.ascontiguousarray(q, dtype=np.float64), m, d)[0])


def _midpoint_direction_variance(q: np.ndarray, m: np.ndarray, d: np.ndarray,
                                 spacing_px: float) -> float:
    """Variance (rad²) of a step line's direction from its boundary midpoints q: their
    scatter (`_direction_variance`) and their bias. A midpoint lies up to half a ring
    spacing off the edge, by an amount that need not average out along the line: taken as
    a tilt of up to ±(spacing/2) over the midpoints' span L, uniform, (spacing/2)²/(3 L²)."""
    var, span = rk.line_scatter(np.ascontiguousarray(q, dtype=np.float64), m, d)
    if span <= 0.0:
        return math.inf
    return float(var) + (0.5 * spacing_px) ** 2 / (3.0 * span * span)


def _fused_direction(d0: np.ndarray, v0: float, d1: np.ndarray, v1: float) -> np.ndarray:
    """The inverse-variance weighted mean of two line directions (angles), as d1's sign."""
    if d0 @ d1 < 0:
        d0 = -d0
    a0, a1 = math.atan2(d0[1], d0[0]), math.atan2(d1[1], d1[0])
    da = (a0 - a1 + math.pi) % (2 * math.pi) - math.pi
    w0 = 1.0 / max(v0, 1e-12)
    w1 = 0.0 if not math.isfinite(v1) else 1.0 / max(v1, 1e-12)
    a = a1 + da * w0 / (w0 + w1)
    return np.array([math.cos(a), math.sin(a)])


def _background(img: np.ndarray) -> float:
    """The median grey level of a mono8 image, from every 8th pixel of every 8th row (a
    level for the ring-end test, not a measurement)."""
    return float(rk.grey_median(img, 8))


def _pixel_ray(K: np.ndarray, u: float, v: float) -> tuple[float, float, float]:
    """K⁻¹(u, v, 1): by back-substitution for a camera matrix (upper triangular, K₂₂ = 1),
    else a solve. Plain floats (the callers do a few products with them)."""
    if K[1, 0] == 0.0 and K[2, 0] == 0.0 and K[2, 1] == 0.0 and K[2, 2] == 1.0:
        y = (float(v) - float(K[1, 2])) / float(K[1, 1])
        return (float(u) - float(K[0, 1]) * y - float(K[0, 2])) / float(K[0, 0]), y, 1.0
    r = np.linalg.solve(K, np.array([u, v, 1.0]))
    return float(r[0]), float(r[1]), float(r[2])


def _line_on_plane(K: np.ndarray, plane: tuple[np.ndarray, float], m: np.ndarray,
                   d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 3-D line on `plane` that projects to the image line through m along d: a point
    (at m) and the unit direction."""
    n, c = plane
    n0, n1, n2 = float(n[0]), float(n[1]), float(n[2])
    a0, a1, a2 = _pixel_ray(K, m[0], m[1])
    b0, b1, b2 = _pixel_ray(K, m[0] + d[0], m[1] + d[1])
    sa = c / (n0 * a0 + n1 * a1 + n2 * a2)
    sb = c / (n0 * b0 + n1 * b1 + n2 * b2)
    x0 = np.array([a0 * sa, a1 * sa, a2 * sa])
    e0, e1, e2 = b0 * sb - x0[0], b1 * sb - x0[1], b2 * sb - x0[2]
    ln = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    return x0, np.array([e0 / ln, e1 / ln, e2 / ln])


class CreaseFinder:
    """The surface stage: crossings → triangulation → one plane (flat) or two (a crease or
    a step) and the line between them (module docstring)."""

    def __init__(self, laser: RingLaserCalibration, params: CreaseParams | None = None) -> None:
        self.laser = laser
        self.params = params or CreaseParams()
        self._cos2 = np.cos(laser.half_angles_rad) ** 2
        self._K_inv: tuple[np.ndarray, np.ndarray] | None = None
        rk.warm_up()

    def _Kinv(self, K: np.ndarray) -> np.ndarray:
        """K⁻¹, kept while K does not change."""
        if self._K_inv is None or not np.array_equal(self._K_inv[0], K):
            self._K_inv = (K.copy(), np.linalg.inv(K))
        return self._K_inv[1]

    def _triangulate(self, K, cr: Crossings, ring: np.ndarray, s0: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (N, 3), depth sensitivity g (N,) and validity of crossings `cr` read as
        rings `ring`: g from the crossing moved ±0.5 px along its ray."""
        c2 = self._cos2[ring]
        return rk.triangulate_g(self._Kinv(K), np.ascontiguousarray(cr.uv), cr.centre, c2,
                                self.laser.offset_m, self.laser.axis, float(s0),
                                float(self.params.max_sensitivity_m_px))

    def points(self, smooth: np.ndarray, binary: np.ndarray, K: np.ndarray,
               contours: tuple | None = None
               ) -> tuple[np.ndarray, np.ndarray, Crossings] | None:
        """Triangulated crossings (N, 3) (camera frame), their depth sensitivity g (N,)
        (m per px of error along the ray) and the crossings they come from. Points with
        g > `max_sensitivity_m_px` are dropped: where a radial ray runs perpendicular to
        the baseline the ring slides along itself with depth and the crossing says little.
        `contours`: the binary image's RETR_CCOMP contours if the caller has them."""
        got = self._points(smooth, binary, K, contours)
        return None if got is None else got[:3]

    def _points(self, smooth, binary, K, contours):
        cr = ring_crossings(smooth, binary, len(self.laser.half_angles_rad), self.params,
                            contours)
        if cr is None:
            return None
        s0 = axis_depth_hint(K, cr.centre, self.laser, self._Kinv(K))
        X, g, ok = self._triangulate(K, cr, cr.ring, s0)
        X, g, uv, ring, ray, rank, count = rk.compact(ok, X, g, cr.uv, cr.ring, cr.ray, cr.rank,
                                                      cr.count)
        return X, g, Crossings(uv, ring, ray, cr.centre, rank, count), s0

    def all_labels(self, K: np.ndarray, cr: Crossings, s0: float,
                   X0: np.ndarray | None = None, g0: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each crossing triangulated with each of its plausible ring readings: its label,
        its rank counted from the ray's inner end and counted from the outer end (a ray
        that crosses a step once starts on one surface's innermost ring and ends on the
        other's outermost; between them a ring may be doubled, hidden by the face's shadow
        or missing). (N, 3, 3) points, (N, 3) g (inf where a reading is invalid) and
        the readings (N, 3). X0, g0: the crossings already triangulated with their labels
        (valid ones), if the caller has them."""
        if X0 is None or g0 is None:
            X0, g0, ok = self._triangulate(K, cr, cr.ring, s0)
            g0 = np.where(ok, g0, np.inf)
        return rk.all_readings(self._Kinv(K), np.ascontiguousarray(cr.uv), cr.centre,
                               self._cos2, cr.ring, cr.rank, cr.count, X0, g0,
                               self.laser.offset_m, self.laser.axis, float(s0),
                               float(self.params.max_sensitivity_m_px))

    def every_reading(self, K: np.ndarray, cr: Crossings, s0: float, X0: np.ndarray,
                      g0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each crossing triangulated as every ring (X0, g0: with its label, valid):
        (N, R, 3), (N, R) (inf: invalid) and the readings (N, R)."""
        return rk.every_reading(self._Kinv(K), np.ascontiguousarray(cr.uv), cr.centre,
                                self._cos2, cr.ring, X0, g0, self.laser.offset_m,
                                self.laser.axis, float(s0),
                                float(self.params.max_sensitivity_m_px))

    def find(self, smooth: np.ndarray, binary: np.ndarray, K: np.ndarray,
             trace: list[str] | None = None, contours: tuple | None = None
             ) -> SurfaceFit | None:
        """The crease or step in the image, or None (`trace` receives why). `contours`: the
        (contours, hierarchy) of `cv2.findContours(binary, cv2.RETR_CCOMP, …)` if the caller
        has them (saves finding them again)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera matrix K must be 3×3, got shape {K.shape}")
        got = self._points(smooth, binary, K, contours)
        if got is None:
            if trace is not None:
                trace.append("no complete ray")
            return None
        X, g, cr, s0 = got
        fit = fit_surface(X, g, cr.ring, cr.ray, cr.uv, K, self.params,
                          lambda: self.all_labels(K, cr, s0, X, g), trace,
                          lambda: self.every_reading(K, cr, s0, X, g))
        if fit is not None and fit.kind == "step" and self.params.refine_step:
            self._refine_step(fit, smooth, cr, K, trace)
        return fit

    def _edge_line(self, fit: SurfaceFit, ends: np.ndarray, cr: Crossings, K: np.ndarray,
                   m0: np.ndarray, d0: np.ndarray, side: float) -> str:
        """Put the step line on the ends' best line if it is the edge; what happened, for
        the trace."""
        p = self.params
        inl = _ransac_line(ends, p.edge_tol_px)
        # ≥ 4 ends on one line, or 3 spread over ≥ 3 ring spacings (chance does not put
        # three stripe ends that far apart within a pixel of one line)
        q = ends[inl]
        k = len(q)
        spread = float(rk.line_scatter(q, m0, d0)[1])
        if not (k >= 4 or (k == 3 and spread >= 3.0 * p.edge_search_px)):
            return ""
        m, d = _fit_line_tls(q)
        if d[0] < 0 or (d[0] == 0 and d[1] < 0):
            d = -d
        # the first line's direction is poor where few rays pass from one plane to the
        # other: more ends may turn it further
        turn = 15.0 if k < 6 else 30.0
        if abs(float(d[0] * d0[0] + d[1] * d0[1])) < math.cos(math.radians(turn)):
            return ", their line is off the first one"
        if math.isfinite(fit.dir_var):
            # a few ends on part of a long line fix its offset (m, their mean) better than
            # its angle: the two directions weighted by their variances
            d = _fused_direction(d0, fit.dir_var, d, _direction_variance(q, m, d))
        nrm = np.array([-d[1], d[0]])
        extra = self._extra_wrong(fit, cr.uv, m0, d0, side, m, nrm)
        if extra > 0:
            return f", {k} on a line leaving {extra} more crossings on the wrong side"
        fit.p1, fit.p2 = _segment(m, d, cr.uv, rk.signed_distances(cr.uv, m, nrm), p)
        fit.residual_px = float(rk.rms_distance(q, m, nrm))
        fit.line_point, fit.line_dir = _line_on_plane(K, fit.planes[fit.upper], m, d)
        return f", {k} on the edge line"

    def _extra_wrong(self, fit: SurfaceFit, uv: np.ndarray, m0: np.ndarray, d0: np.ndarray,
                     side: float, m: np.ndarray, nrm: np.ndarray) -> int:
        """How many more labelled crossings the line (m, nrm) leaves on the wrong side than
        the first line (m0, d0; the upper plane's points on the side of sign `side`), beyond
        what `edge_max_wrong` / `edge_max_wrong_fraction` allow (> 0: it is not the edge).
        The upper surface is lit up to its edge and hides or shadows the lower one beyond
        it, so at the edge every upper crossing lies on one side and every lower one on the
        other; ring ends partly on the lower side's arcs (where they join the upper ones)
        draw a line through one plane's points, 3–13 px off the edge."""
        p = self.params
        n0 = np.array([-d0[1], d0[0]]) * math.copysign(1.0, side)
        n1 = nrm if float(nrm @ n0) >= 0 else -nrm
        both = fit.both if fit.both is not None else np.zeros(len(uv), np.bool_)
        w0, n_up, n_lo = rk.wrong_side(uv, fit.labels, both, fit.upper, m0, n0, 0.5)
        w1 = rk.wrong_side(uv, fit.labels, both, fit.upper, m, n1, 0.5)[0]
        allowed = max(p.edge_max_wrong, p.edge_max_wrong_fraction * min(n_up, n_lo))
        return int(w1 - w0 - allowed) if w1 - w0 > allowed else 0

    def _refine_step(self, fit: SurfaceFit, smooth: np.ndarray, cr: Crossings, K: np.ndarray,
                     trace: list[str] | None) -> None:
        """Move a step line onto the upper plane's ring ends (vfd_hal/fusion/step_edge.py):
        a line through ≥ 4 of them (or 3 spread over ≥ 3 ring spacings; RANSAC within
        `edge_tol_px`, least squares) within 15° of the first line (30° with ≥ 6) that
        leaves no more labelled crossings on the wrong side than it (`_extra_wrong`)
        replaces it; else the first line stays."""
        p = self.params
        d0 = fit.p2 - fit.p1
        d0 = d0 / math.hypot(d0[0], d0[1])
        m0 = (fit.p1 + fit.p2) / 2
        side = rk.median_distance(cr.uv, fit.labels, fit.upper, m0, np.array([-d0[1], d0[0]]))
        # the line between the planes' points may lie anywhere in the gap between them:
        # search twice as far from it
        search = p.edge_search_px * (2.0 if fit.between else 1.0)
        ends = upper_ring_ends(smooth, K, self.laser.offset_m, self.laser.axis,
                               self.laser.half_angles_rad, fit.planes[fit.upper], m0, d0,
                               float(np.sign(side)), search + 2.0, search,
                               p.threshold, _background(smooth))
        why = f"step: {len(ends)} arc ends"
        if len(ends) >= 3:
            why += self._edge_line(fit, ends, cr, K, m0, d0, side)
        if trace is not None:
            trace.append(why)
