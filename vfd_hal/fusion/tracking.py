"""Prediction of the discontinuity line between visual-servoing iterations (paper §V).

At iteration k the current features ᵏs and the next desired features ᵏ⁺¹s (from s_d(t)) are
related by a plane homography G_k (Hartley & Zisserman §4.1; fitted here on the four points in
normalised coordinates for conditioning). Decomposing G_k (cv2.decomposeHomographyMat, the
Malis & Vargas 2007 analytic method) gives up to four (R, t, n); the physically valid one is
chosen by

0. (added) a cheirality check on G itself: H·m_a must have the same sign for every feature and
   det H > 0, otherwise no rigid motion explains the correspondences (e.g. swapped features)
   and a ValueError is raised rather than a meaningless motion returned;
1. the visible-reference-points constraint (cv2.filterHomographyDecompByVisibleRefpoints):
   every feature must lie in front of both cameras, n·m > 0 in normalised coordinates;
2. consistency: of the survivors, the one whose plane normal is closest to the previous
   iteration's (on the first iteration: closest to `normal_hint`, by default the optical axis,
   i.e. a surface facing the camera); ties go to the rotation closest to the previous one.
   A pure rotation keeps the previous normal.

Small motions (added): OpenCV's decomposition calls H a pure rotation when
‖HᵀH − I‖∞ < 1e-3 (modules/calib3d/src/homography_decomp.cpp) and returns R = H, which is not
a rotation, with t = n = 0. Between two frames at 100 fps, t/d is typically ~1e-3, i.e. in that
band; using OpenCV's answer there made the line drift by tens of pixels within 200 frames. Such
H are decomposed with the SVD method (`decompose_homography_svd`, Ma et al. 2004 §5.3.3, the
same family as the paper's reference [19]) instead, which stays exact down to a true pure rotation.

Conventions (what the paper leaves implicit). `homography_between(s_a, s_b, K)` maps view a to
view b: s_b ~ G·s_a. Its decomposition `Motion(R, t, n)` means X_b = R·X_a + t for a 3-D point
in the two camera frames, with n the unit plane normal in frame a (n·X_a = d_a > 0 on the plane)
and t expressed in units of d_a (a homography fixes translation only up to the plane distance).
The tracker decomposes the homography from the *next* view to the *current* one, so (R_k, t_k)
is the camera motion — the pose of the next camera in the current camera's frame — and the
paper's eq. (10) applies literally:

    x₁ = R_k⁻¹·(x₀ − t_k)

where x₀ is the 3-D point of the line on the plane in the current camera frame: its homogeneous
normalised coordinates m = K⁻¹·(u, v, 1) scaled onto the plane, x₀ = m·d_cur/(n_cur·m), with
n_cur = R_k·n and d_cur = 1 + n_cur·t_k (in units of d_next, consistent with t_k). x₁ is then
projected to pixels. For points on the plane this is exactly the direct mapping through the
homography (points by G, lines by G⁻ᵀ), which `map_points`/`map_line_coefficients` provide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from vfd_hal.control.interaction import (
    as_points,
    check_intrinsics,
    normalised_to_pixels,
    pixels_to_normalised,
)
from vfd_hal.jit import jit

Line = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True, slots=True)
class Motion:
    """X_b = R·X_a + t (t in units of the plane distance d_a); n: unit plane normal in frame a."""

    R: np.ndarray
    t: np.ndarray
    n: np.ndarray


def _check_quad(s_norm: np.ndarray, name: str) -> None:
    # Any three collinear features make the 4-point homography undetermined.
    scale = max(float(np.ptp(s_norm, axis=0).max()), 1e-12)
    for i, j, k in combinations(range(s_norm.shape[0]), 3):
        a, b, c = s_norm[i], s_norm[j], s_norm[k]
        area = 0.5 * abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        if area < 1e-6 * scale * scale:
            raise ValueError(f"{name}: features {i}, {j}, {k} are collinear; no homography")


def homography_between(s_a, s_b, K) -> np.ndarray:
    """Pixel homography G (3×3, G[2,2] = 1) with s_b ~ G·s_a, from N ≥ 4 point pairs (px).

    Fitted in normalised coordinates (K⁻¹) and returned in pixels: G = K·H·K⁻¹.
    """
    k = check_intrinsics(K)
    a = pixels_to_normalised(as_points(s_a, "s_a"), k)
    b = pixels_to_normalised(as_points(s_b, "s_b"), k)
    if a.shape != b.shape or a.shape[0] < 4:
        raise ValueError(f"s_a and s_b: expected equal N×2 shapes with N ≥ 4, got "
                         f"{a.shape} and {b.shape}")
    _check_quad(a, "s_a")
    _check_quad(b, "s_b")
    H, _ = cv2.findHomography(a, b, 0)
    if H is None:
        raise ValueError("homography_between: OpenCV found no homography for these points")
    G = k @ H @ np.linalg.inv(k)
    return G / G[2, 2]


def decompose(G, K, s_a_normalised, previous: Motion | None = None, *,
              s_b_normalised=None, normal_hint=(0.0, 0.0, 1.0)) -> Motion:
    """The physically valid decomposition of the pixel homography G (view a → view b).

    s_a_normalised: the N×2 reference points of view a in normalised coordinates (K⁻¹·px);
    s_b_normalised: the same points in view b (default: s_a mapped by G). `previous` is the
    motion chosen at the last iteration (consistency); without it, `normal_hint` (frame a).
    Raises ValueError if no solution keeps all points in front of both cameras.
    """
    k = check_intrinsics(K)
    G = np.asarray(G, dtype=np.float64)
    if G.shape != (3, 3) or not np.all(np.isfinite(G)):
        raise ValueError(f"G: expected a finite 3×3 homography, got shape {G.shape}")
    a = as_points(s_a_normalised, "s_a_normalised")
    H = np.linalg.inv(k) @ G @ k
    w = (np.c_[a, np.ones(len(a))] @ H.T)[:, 2]
    # A camera motion gives H = R + t·nᵀ: H·m_a = (Z_b/Z_a)·m_b with a positive factor for
    # every point, and det H = d_b/d_a > 0. Mixed signs or det < 0 (a mirror image, e.g. two
    # features swapped) cannot come from a rigid motion.
    if not (np.all(w > 0) or np.all(w < 0)) or np.linalg.det(H * np.sign(w[0])) <= 0:
        raise ValueError("decompose: no physical camera motion maps these reference points "
                         "(features mismatched or in the wrong order?)")
    if s_b_normalised is None:
        hb = np.c_[a, np.ones(len(a))] @ H.T
        b = hb[:, :2] / hb[:, 2:]
    else:
        b = as_points(s_b_normalised, "s_b_normalised")
    ref_n = np.asarray(previous.n if previous is not None else normal_hint, dtype=np.float64)
    ref_n = ref_n / np.linalg.norm(ref_n)
    _, rotations, translations, normals = cv2.decomposeHomographyMat(G, k)
    if len(rotations) == 1:
        # OpenCV calls H a pure rotation when ‖HᵀH − I‖∞ < 1e-3 and then returns R = H (not
        # orthonormal), t = n = 0. At 100 fps the per-frame motion is mostly that small, so
        # decompose such H with the SVD method instead (exact down to a true pure rotation).
        rotations, translations, normals = decompose_homography_svd(H * np.sign(w[0]))
        if len(rotations) == 1:  # a true pure rotation: the plane is unobservable
            return Motion(rotations[0], np.zeros(3), ref_n)
    visible = cv2.filterHomographyDecompByVisibleRefpoints(
        rotations, normals, a.reshape(-1, 1, 2).astype(np.float32),
        b.reshape(-1, 1, 2).astype(np.float32))
    if visible is None or len(visible) == 0:
        raise ValueError("decompose: no homography decomposition keeps all reference points in "
                         "front of the camera (features mismatched or in the wrong order?)")
    candidates = [int(i) for i in np.asarray(visible).ravel()]

    def score(i: int) -> tuple[float, float]:
        n = normals[i].ravel()
        # Higher n·ref first; the rotation distance breaks (near-)ties, e.g. pure rotation.
        r_dist = 0.0 if previous is None else float(np.linalg.norm(rotations[i] - previous.R))
        return (-round(float(n @ ref_n), 9), r_dist)

    best = min(candidates, key=score)
    n = normals[best].ravel().astype(np.float64)
    t = translations[best].ravel().astype(np.float64)
    return Motion(np.asarray(rotations[best], dtype=np.float64), t, n / np.linalg.norm(n))


def decompose_homography_svd(H: np.ndarray) -> tuple[list[np.ndarray], ...]:
    """The four (R, t, n) of a Euclidean homography H ∝ R + t·nᵀ (sign already fixed so that
    H·m_a is in front), by the SVD method of Ma, Soatto, Košecká, Sastry, "An Invitation to
    3-D Vision", Springer 2004, §5.3.3 (Faugeras & Lustman 1988; Zhang & Hanson 1995, the
    paper's [19]). One solution (R, 0, 0) if H is a rotation to machine precision."""
    H = H / np.linalg.svd(H, compute_uv=False)[1]
    evals, V = np.linalg.eigh(H.T @ H)               # ascending: σ3² ≤ σ2² = 1 ≤ σ1²
    s3, s1 = evals[0], evals[2]
    if s1 - s3 < 1e-12:
        U, _, Vt = np.linalg.svd(H)
        return [U @ Vt], [np.zeros((3, 1))], [np.zeros((3, 1))]
    if np.linalg.det(V) < 0:
        V = -V
    v1, v2, v3 = V[:, 2], V[:, 1], V[:, 0]
    a, c = np.sqrt(max(1.0 - s3, 0.0)), np.sqrt(max(s1 - 1.0, 0.0))
    den = np.sqrt(s1 - s3)
    rotations, translations, normals = [], [], []
    for u in ((a * v1 + c * v3) / den, (a * v1 - c * v3) / den):
        U = np.column_stack([v2, u, np.cross(v2, u)])
        Hv2, Hu = H @ v2, H @ u
        W = np.column_stack([Hv2, Hu, np.cross(Hv2, Hu)])
        R = W @ U.T
        n = np.cross(v2, u)
        t = (H - R) @ n
        for sign in (1.0, -1.0):
            rotations.append(R)
            translations.append((sign * t).reshape(3, 1))
            normals.append((sign * n).reshape(3, 1))
    return rotations, translations, normals


def propagate_points(points_px, motion: Motion, K) -> np.ndarray:
    """Move image points on the plane with the paper's eq. (10), x₁ = R⁻¹(x₀ − t).

    `motion` is (R_k, t_k, n) with X_current = R_k·X_next + t_k, n in the next frame (the
    decomposition of the next → current homography). Returns N×2 pixels in the next view.
    """
    k = check_intrinsics(K)
    m = np.c_[pixels_to_normalised(as_points(points_px, "points_px"), k), np.ones(len(points_px))]
    n_cur = motion.R @ motion.n
    d_cur = 1.0 + float(n_cur @ motion.t)
    nm = m @ n_cur
    # x₀ = m·d_cur/(n_cur·m) and x₁ = R⁻¹(x₀ − t). Both sides are multiplied by n_cur·m, which
    # projection ignores: this stays finite where a noisy normal puts a line point at the
    # plane's horizon (n·m → 0), and equals the homography mapping.
    x1 = (m * d_cur - np.outer(nm, motion.t)) @ motion.R     # rows: R⁻¹(·) with R⁻¹ = Rᵀ
    if np.any(np.abs(x1[:, 2]) < 1e-12 * np.linalg.norm(x1, axis=1)):
        raise ValueError("propagate_points: a point maps to infinity in the next view")
    return normalised_to_pixels(x1[:, :2] / x1[:, 2:], k)


def map_points(points_px, G) -> np.ndarray:
    """Map N×2 pixel points through a pixel homography G (the direct mapping)."""
    p = as_points(points_px, "points_px")
    h = np.c_[p, np.ones(len(p))] @ np.asarray(G, dtype=np.float64).T
    if np.any(np.abs(h[:, 2]) < 1e-12):
        raise ValueError("map_points: a point maps to infinity")
    return h[:, :2] / h[:, 2:]


def line_coefficients(p1, p2) -> np.ndarray:
    """Homogeneous line l = p1 × p2 (a·u + b·v + c = 0), scaled so that (a, b) is a unit vector."""
    l = np.cross(np.r_[np.asarray(p1, float), 1.0], np.r_[np.asarray(p2, float), 1.0])
    norm = np.hypot(l[0], l[1])
    if norm < 1e-12:
        raise ValueError(f"line: end points coincide ({p1}, {p2})")
    return l / norm


def map_line_coefficients(l, G) -> np.ndarray:
    """Map a homogeneous line through the point homography G: l' = G⁻ᵀ·l (normalised as above)."""
    lp = np.linalg.solve(np.asarray(G, dtype=np.float64).T, np.asarray(l, dtype=np.float64))
    return lp / np.hypot(lp[0], lp[1])


class LineTracker:
    """Keeps the discontinuity line (two pixel points) up to date as the camera moves (§V)."""

    def __init__(self, K, normal_hint=(0.0, 0.0, 1.0)) -> None:
        self.K = check_intrinsics(K)
        self.normal_hint = np.asarray(normal_hint, dtype=np.float64)
        self._line: np.ndarray | None = None
        self._motion: Motion | None = None
        self.last_homography: np.ndarray | None = None

    def set_line(self, p1, p2) -> None:
        """Start tracking the line through pixel points p1, p2 (e.g. from the laser finder)."""
        pts = as_points(np.array([p1, p2], dtype=np.float64), "line")
        if pts.shape != (2, 2) or np.linalg.norm(pts[1] - pts[0]) < 1e-9:
            raise ValueError(f"set_line: need two distinct pixel points, got {pts.tolist()}")
        self._line = pts

    def clear(self) -> None:
        """Forget the line (and the motion history)."""
        self._line, self._motion = None, None

    @property
    def line(self) -> Line | None:
        """The tracked line as two pixel points, or None."""
        return None if self._line is None else (self._line[0].copy(), self._line[1].copy())

    @property
    def motion(self) -> Motion | None:
        """The last chosen decomposition (R_k, t_k, n), X_current = R_k·X_next + t_k."""
        return self._motion

    def step(self, s_current, s_next) -> Line:
        """Predict the line in the next image from current and next desired features (px)."""
        if self._line is None:
            raise ValueError("LineTracker.step: no line set (call set_line first)")
        G = homography_between(s_next, s_current, self.K)       # next → current
        m_next = pixels_to_normalised(s_next, self.K)
        m_cur = pixels_to_normalised(s_current, self.K)
        self._motion = decompose(G, self.K, m_next, self._motion, s_b_normalised=m_cur,
                                 normal_hint=self.normal_hint)
        self._line = propagate_points(self._line, self._motion, self.K)
        self.last_homography = G
        return self.line


# -- lines in the work plane -------------------------------------------------------------------
class LineMapConfig(BaseModel):
    """How detected lines are pooled in the work plane (`LineMap`). Units in the names."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="pool the laser's lines in the work plane; off: "
                          "keep the newest detection and move it by the homography (§V)")
    along_tol_m: float = Field(0.002, gt=0, description="two detections are the same line "
                               "if they cross the path this close ...")
    angle_tol_deg: float = Field(6.0, gt=0, description="... and this close in direction")
    same_discontinuity_m: float = Field(
        0.015, ge=0, description="after a fused detection, lines crossing the path within "
        "this of its line are the same discontinuity (a step's edge and the edge of its "
        "cast shadow on the lower side pool as two lines, about the step's height apart)")
    min_support: int = Field(8, ge=1, description="frames a line must be seen in before it "
                             "counts")
    min_crossing_deg: float = Field(
        20.0, ge=0, le=90, description="lines closer than this to the path's direction do not "
        "cross it: not a discontinuity the tool can meet")
    behind_m: float = Field(0.01, ge=0, description="a line this far behind the tool is done")
    keep: int = Field(300, ge=10, description="detections kept (the oldest go first)")
    confirm_within_s: float = Field(
        1.0, ge=0, description="a fused alarm that came before the tool crossed the line is "
        "placed at the crossing if it happens within this time, else at the GLR's jump time")


@dataclass(frozen=True, slots=True)
class PlaneLine:
    """A line in the work plane: where it crosses the path (`s_m` from the path's start,
    `point` in world x, y), its unit direction, and how many detections support it."""

    s_m: float
    angle_deg: float      # from the path's direction, in (−90, 90]
    point: np.ndarray
    direction: np.ndarray
    support: int


@jit
def _votes(s: np.ndarray, a: np.ndarray, f: np.ndarray, along_tol: float,
           angle_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """For each detection, the frames that saw a line near it: within `along_tol` along the
    path and `angle_tol` in direction (several lines of one frame vote once); and which
    detections are near the first one with the most votes (np.argmax's pick). Detections
    are kept in frame order (`f` non-decreasing), so a frame is one run of j. Compiled: the
    n × n comparison was a millisecond per new frame in numpy at n = 300."""
    n = s.size
    votes = np.zeros(n, np.int64)
    for i in range(n):
        last = -1
        for j in range(n):
            if f[j] != last and _near(s, a, i, j, along_tol, angle_tol):
                votes[i] += 1
                last = f[j]
    members = np.zeros(n, np.bool_)
    if n:
        best = int(np.argmax(votes))
        for j in range(n):
            members[j] = _near(s, a, best, j, along_tol, angle_tol)
    return votes, members


@jit
def _near(s: np.ndarray, a: np.ndarray, i: int, j: int, along_tol: float,
          angle_tol: float) -> bool:
    """Detections i and j are the same line: this close along the path and in direction
    (angles compared modulo 180°: a line has no sign)."""
    return (abs(s[i] - s[j]) <= along_tol
            and abs((a[i] - a[j] + 90.0) % 180.0 - 90.0) <= angle_tol)


def warm_up() -> None:
    """Compile (or load from the cache) the consensus kernel on a tiny input."""
    _votes(np.zeros(2), np.zeros(2), np.zeros(2, np.int64), 1.0, 1.0)


class LineMap:
    """The laser's discontinuity lines, pooled where they lie: on the work surface.

    The four marks are known in the world (the task) and seen in every image, so the plane
    homography H (image → world x, y; Hartley & Zisserman §4.1, four points) maps each
    detected image line onto the surface, where a real discontinuity stays put while the
    camera moves and a spurious line (a ring's noise, a fit across the wrong arcs) lands
    somewhere else each frame. A line counts once `min_support` detections agree on where it
    crosses the planned path and at what angle; the best supported line ahead of the tool is
    then projected back into the current image for the fusion gate (the paper's §V moves
    the line by the homography between consecutive views; this keeps every view's evidence).
    Parallax: H is exact on the marks' plane; a step's edge `h` above it lands off by about
    h·b/Z (b the camera's offset from the point, Z the depth), 0.3 mm for 2 mm at 0.2 m.
    """

    def __init__(self, marks_xy, path_start_xy, path_end_xy,
                 config: LineMapConfig | None = None) -> None:
        self.config = config or LineMapConfig()
        self.marks_xy = np.asarray(marks_xy, dtype=np.float64).reshape(4, 2)
        self.start = np.asarray(path_start_xy, dtype=np.float64)[:2]
        d = np.asarray(path_end_xy, dtype=np.float64)[:2] - self.start
        self.length_m = float(np.hypot(*d))
        if self.length_m < 1e-9:
            raise ValueError("LineMap: the path has no length")
        self.dir = d / self.length_m
        self.normal = np.array([-self.dir[1], self.dir[0]])
        self._s: list[float] = []
        self._a: list[float] = []
        self._frame: list[int] = []
        self.frames = 0  # `new_frame` calls: detections of one frame vote once
        self._best: PlaneLine | None = None
        self._dirty = False
        warm_up()  # the consensus kernel compiled (or loaded) now, not on a frame

    def homography(self, s_px) -> np.ndarray | None:
        """H: image px → world x, y (m) from the four marks (None if degenerate)."""
        s = np.asarray(s_px, dtype=np.float64).reshape(4, 2)
        H, _ = cv2.findHomography(s, self.marks_xy, 0)
        return H if H is not None and np.all(np.isfinite(H)) else None

    def to_plane(self, H: np.ndarray, p1_px, p2_px) -> tuple[float, float] | None:
        """(s_m, angle_deg) of an image line on the plane, or None if it does not cross the
        path at a usable angle."""
        pts = map_points(np.array([p1_px, p2_px], dtype=np.float64), H)
        d = pts[1] - pts[0]
        n = float(np.hypot(*d))
        if n < 1e-9:
            return None
        d = d / n
        along, across = float(d @ self.dir), float(d @ self.normal)
        angle = math.degrees(math.atan2(across, along))
        angle = (angle + 90.0) % 180.0 - 90.0           # (−90, 90]: a line has no sign
        if abs(angle) < self.config.min_crossing_deg:
            return None
        # where the line crosses the path: pts[0] + u·d on start + s·dir
        A = np.column_stack([self.dir, -d])
        s, _ = np.linalg.solve(A, pts[0] - self.start)
        return float(s), angle

    def new_frame(self) -> None:
        """The lines added from now on come from another image."""
        self.frames += 1

    def add(self, H: np.ndarray, p1_px, p2_px) -> bool:
        got = self.to_plane(H, p1_px, p2_px)
        if got is None:
            return False
        self._s.append(got[0])
        self._a.append(got[1])
        self._frame.append(self.frames)
        if len(self._s) > self.config.keep:
            del self._s[0], self._a[0], self._frame[0]
        self._dirty = True
        return True

    @property
    def detections(self) -> int:
        return len(self._s)

    def best(self, tool_s_m: float = -math.inf) -> PlaneLine | None:
        """The best supported line not yet `behind_m` behind the tool (None: none counts)."""
        c = self.config
        if self._dirty:
            self._best = self._consensus(tool_s_m)
            self._dirty = False
        b = self._best
        if b is not None and b.s_m < tool_s_m - c.behind_m:
            self._best = b = self._consensus(tool_s_m)
        return b

    def _consensus(self, tool_s_m: float) -> PlaneLine | None:
        c = self.config
        s, a, f = np.asarray(self._s), np.asarray(self._a), np.asarray(self._frame)
        keep = s >= tool_s_m - c.behind_m
        s, a, f = s[keep], a[keep], f[keep]
        if len(s) < c.min_support:
            return None
        votes, members = _votes(s, a, f, c.along_tol_m, c.angle_tol_deg)
        i = int(np.argmax(votes))
        if votes[i] < c.min_support:
            return None
        s0 = float(np.median(s[members]))
        a0 = float(a[i] + np.median((a[members] - a[i] + 90.0) % 180.0 - 90.0))
        r = math.radians(a0)
        direction = math.cos(r) * self.dir + math.sin(r) * self.normal
        return PlaneLine(s0, a0, self.start + s0 * self.dir, direction, int(votes[i]))

    @staticmethod
    def image_line(line: PlaneLine, H: np.ndarray, half_length_m: float = 0.02) -> Line:
        """The plane line in the image through the inverse homography (two pixel points)."""
        pts = np.array([line.point - half_length_m * line.direction,
                        line.point + half_length_m * line.direction])
        uv = map_points(pts, np.linalg.inv(H))
        return uv[0], uv[1]

    def signed_distance(self, line: PlaneLine, xy) -> np.ndarray:
        """Signed distance (m) of world points to the plane line (positive: ahead along the
        path)."""
        n = np.array([-line.direction[1], line.direction[0]])
        if n @ self.dir < 0:
            n = -n
        return (np.asarray(xy, dtype=np.float64)[..., :2] - line.point) @ n
