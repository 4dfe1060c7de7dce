"""Analytic renderer of the eye-in-hand camera view: the same images as `SceneRenderer`
(sim/render.py, the per-pixel reference) at a fraction of the cost.

The surface (vfd_hal/surface.py) is two or three planes — the base plane, the raised or
tilted side, the step face — and every boundary on them is a line parallel to the
discontinuity: the parts' own edges, and the shadows of the edges as seen from the camera
(occlusion) and from the laser (cast shadow). So on each plane the region the camera sees,
and the region the laser also lights, is a union of strips across the line, found by
projecting the edges from the viewpoint onto the plane and testing one point per interval
with the reference ray cast (`Surface.ray_t_soa`). A strip maps to the image as the region
between two image lines (the plane–image homography maps lines to lines), so:

* rings: each ring's two boundary cones (half-angle ± half the line width) are intersected
  with each plane in closed form (polylines of 64–256 azimuths, projected), the band
  between them clipped to the plane's lit-and-visible strips in the image;
* marks: each mark's outline on each plane (lifted vertically onto it, as the reference
  paints by the hit point's x, y), clipped to the plane's visible strips;
* shading: per plane the reference's matte term |n·ray|/|ray| is linear in the pixel's
  normalised coordinates times a precomputed 1/|ray| map, evaluated over the plane's region.

Polygons are edge lists rasterised by the even-odd rule at pixel centres (the reference
samples pixel centres too; OpenCV's fillPoly dilates by half a pixel, so it is not used),
all of a frame's outlines in one pass (numba kernels and one numpy sort),
clipped by a half-plane with the crossing points paired along the clip line. Noise is a
window of a seeded pool of Gaussian samples at an offset drawn from the caller's generator
(deterministic; drawing a frame of normals costs ~1 ms per 320×240 frame here).
Differences to the reference are confined to pixels whose centre lies within the
polyline's chord error (< 0.05 px) of a boundary or at float32 rounding of it:
tests/test_sim_analytic_render.py compares the two on randomised poses and surfaces.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from vfd_hal.jit import jit
from vfd_hal.surface import Surface
from vfd_hal.types import CameraIntrinsics
from vfd_sim.render import Mark, RingLaser, _as_pose

# azimuths per ring boundary, by the outer ring's radius r in the image: the equal-area
# polygon deviates from the curve by at most 0.0008·r at 64 azimuths, 0.0002·r at 128 and
# 0.00005·r at 256, so ≤ 0.05 px up to the radius given
SAMPLES = (64, 128, 256)
SAMPLES_RADIUS_PX = (60.0, 240.0)
MARK_SAMPLES = 32      # vertices of a disc mark's outline (equal-area: ≤ 0.07 px off at r = 20 px)
_INF = float("inf")
_NEAR_M = 1e-4         # points closer to the camera plane than this are not drawn
_FAR_T = 1e3           # laser rays hitting a plane farther than this (m) are dropped
NOISE_POOL_FRAMES = 8   # frames of Gaussian samples the noise windows are cut from


def _equal_area(n: int) -> float:
    """Radius factor of a regular n-gon with the area of its circle."""
    return float(np.sqrt(2 * np.pi / (n * np.sin(2 * np.pi / n))))


@dataclass(frozen=True)
class _Part:
    """One planar part of the surface: n·X = c; across-line coordinate w = g·X − g0 (the
    signed distance to the line on the base/raised/tilted side, the height on the face);
    the part exists for w in [lo, hi]. `line` = (x0, y0, dx, dy): a point of the
    discontinuity and its direction (plain floats: this runs per frame)."""

    label: int
    n: np.ndarray
    c: float
    g: np.ndarray
    g0: float
    lo: float
    hi: float
    line: tuple[float, float, float, float]

    def point(self, w: float, along: float) -> tuple[float, float, float]:
        """The point of this part at across-coordinate w and `along` the line."""
        x0, y0, dx, dy = self.line
        x, y = x0 + along * dx, y0 + along * dy
        if self.label == 2:  # face: w is the height
            return x, y, w
        x, y = x - w * dy, y + w * dx          # the line's normal is (−dy, dx)
        n0, n1, n2 = self.n.tolist()
        return x, y, (self.c - n0 * x - n1 * y) / n2


def _parts(surf: Surface) -> tuple[list[_Part], list[np.ndarray]]:
    """The surface's planar parts (labels as `Surface.ray_t_soa`) and its edge lines (a
    point of each; all run along the discontinuity's direction)."""
    normals = surf.part_normals()
    n2 = surf.line_normal
    d2 = surf.direction
    line = (float(surf.point[0]), float(surf.point[1]), float(d2[0]), float(d2[1]))
    g = np.array([n2[0], n2[1], 0.0])
    p0 = np.array([surf.point[0], surf.point[1], 0.0])
    g0 = float(g @ p0)
    if surf.kind == "flat":
        return [_Part(0, normals[0], 0.0, g, g0, -_INF, _INF, line)], []
    base = _Part(0, normals[0], 0.0, g, g0, -_INF, 0.0, line)
    if surf.kind == "step":
        h = float(surf.height_m)
        raised = _Part(1, normals[1], h, g, g0, 0.0, _INF, line)
        face = _Part(2, np.array([n2[0], n2[1], 0.0]), g0, np.array([0.0, 0.0, 1.0]), 0.0,
                     min(0.0, h), max(0.0, h), line)
        return [base, raised, face], [p0, p0 + np.array([0.0, 0.0, h])]
    n1 = normals[1]
    return [base, _Part(1, n1, float(n1 @ p0), g, g0, 0.0, _INF, line)], [p0]


def _spans(part: _Part, edges: Sequence[tuple[float, float, float]],
           O: tuple[float, float, float]) -> list[tuple[float, float]]:
    """Intervals of w on `part` between the projections of the edges from O onto its plane
    (visibility from O is constant on each: it changes only where a sight line grazes an
    edge)."""
    n0, n1, n2 = part.n.tolist()
    g0_, g1_, g2_ = part.g.tolist()
    ox, oy, oz = O
    den0 = part.c - (n0 * ox + n1 * oy + n2 * oz)
    cuts = {part.lo, part.hi}
    for ex, ey, ez in edges:
        vx, vy, vz = ex - ox, ey - oy, ez - oz
        den = n0 * vx + n1 * vy + n2 * vz
        if abs(den) > 1e-15:
            t = den0 / den
            if t > 0.0:
                cuts.add(g0_ * (ox + t * vx) + g1_ * (oy + t * vy) + g2_ * (oz + t * vz)
                         - part.g0)
    ws = sorted(w for w in cuts if part.lo <= w <= part.hi)
    return [(a, b) for a, b in zip(ws[:-1], ws[1:], strict=True) if b > a]


def _test_point(part: _Part, span: tuple[float, float], O: tuple[float, float, float]
                ) -> tuple[float, float, float]:
    """A point of `part` inside `span`, near the foot of O on the line."""
    a, b = span
    if a == -_INF and b == _INF:
        w = 0.0
    elif a == -_INF:
        w = b - max(1.0, abs(b))
    elif b == _INF:
        w = a + max(1.0, abs(a))
    else:
        w = 0.5 * (a + b)
    x0, y0, dx, dy = part.line
    return part.point(w, (O[0] - x0) * dx + (O[1] - y0) * dy)


def _merge(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for a, b in spans:
        if out and out[-1][1] == a:
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


def visible_intervals(surf: Surface, parts: Sequence[_Part], edges: Sequence[np.ndarray],
                      viewpoints: Sequence[np.ndarray]) -> list[list[list[tuple[float, float]]]]:
    """For each viewpoint and each part, the intervals of w whose points are the first
    surface hit seen from the viewpoint (one reference ray cast per candidate interval)."""
    cand, O_rows, V_rows = [], [], []
    edge_pts = [tuple(e.tolist()) for e in edges]
    for vi, Ov in enumerate(viewpoints):
        O = tuple(Ov.tolist())
        for pi, part in enumerate(parts):
            for span in _spans(part, edge_pts, O):
                cand.append((vi, pi, span))
                O_rows.append(O)
                X = _test_point(part, span, O)
                V_rows.append((X[0] - O[0], X[1] - O[1], X[2] - O[2]))
    out = [[[] for _ in parts] for _ in viewpoints]
    if not cand:
        return out
    Os, Vs = np.array(O_rows), np.array(V_rows)
    t, lab = surf.ray_t_soa(Os[:, 0], Os[:, 1], Os[:, 2], Vs[:, 0], Vs[:, 1], Vs[:, 2])
    for (vi, pi, span), ti, li in zip(cand, t.tolist(), lab.tolist(), strict=True):
        if ti >= 1.0 - 1e-9 and li == parts[pi].label:
            out[vi][pi].append(span)
    return [[_merge(s) for s in per_view] for per_view in out]


def _intersect(A: list[tuple[float, float]], B: list[tuple[float, float]]
               ) -> list[tuple[float, float]]:
    out = []
    for a0, a1 in A:
        for b0, b1 in B:
            lo, hi = max(a0, b0), min(a1, b1)
            if hi > lo:
                out.append((lo, hi))
    return out


def clip_edges(A: np.ndarray, B: np.ndarray, line: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Clip closed polygons given as edges A[i]→B[i] (E, 2) to the half-plane
    line·(x, y, 1) ≥ 0, for even-odd filling: the parts of edges inside are kept and the
    crossing points, sorted along the line, are joined in pairs (a closed outline crosses
    the line an even number of times; the pairs are the outline's inside along it). With
    two crossings the closing edge keeps the outline's orientation (exit → entry)."""
    la, lb, lc = line.tolist()
    fa = A[:, 0] * la + A[:, 1] * lb + lc
    ia = fa >= 0.0
    if ia.all():          # every edge start inside: so is every end (closed outlines)
        return A, B
    if not ia.any():
        return A[:0], B[:0]
    fb = B[:, 0] * la + B[:, 1] * lb + lc
    ib = fb >= 0.0
    cross = ia != ib
    keep = ia | ib
    s = (fa[cross] / (fa[cross] - fb[cross]))[:, None]
    X = A[cross] + s * (B[cross] - A[cross])
    A2, B2 = A.copy(), B.copy()
    out_a = cross & ~ia
    out_b = cross & ~ib
    A2[out_a] = X[out_a[cross]]
    B2[out_b] = X[out_b[cross]]
    if X.shape[0] == 2:
        exit_first = bool(ia[cross][0])           # the first crossing leaves the half-plane
        Xa, Xb = (X[:1], X[1:]) if exit_first else (X[1:], X[:1])
    else:
        X = X[np.argsort(X @ np.array([-line[1], line[0]]), kind="stable")]
        Xa, Xb = X[0::2], X[1::2]
    return np.concatenate([A2[keep], Xa]), np.concatenate([B2[keep], Xb])


def clip_all(A: np.ndarray, B: np.ndarray, lines: Sequence[np.ndarray]
             ) -> tuple[np.ndarray, np.ndarray]:
    for ln in lines:
        A, B = clip_edges(A, B, ln)
        if A.shape[0] == 0:
            break
    return A, B


def edges_area(A: np.ndarray, B: np.ndarray) -> float:
    """Signed area of consistently oriented closed outlines (shoelace)."""
    return 0.5 * float(np.sum(A[:, 0] * B[:, 1] - B[:, 0] * A[:, 1]))


def _clip_convex(poly, lines: Sequence[np.ndarray]) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (K, 2) to lines·(x, y, 1) ≥ 0 (plain
    Python: the image rectangle and two or three lines)."""
    pts = [tuple(p) for p in np.asarray(poly, dtype=np.float64).tolist()]
    for ln in lines:
        a, b, c = (float(v) for v in ln)
        out = []
        n = len(pts)
        for i in range(n):
            p, q = pts[i], pts[(i + 1) % n]
            fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
            if fp >= 0.0:
                out.append(p)
            if (fp >= 0.0) != (fq >= 0.0):
                s = fp / (fp - fq)
                out.append((p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1])))
        pts = out
        if len(pts) < 3:
            return np.zeros((0, 2))
    return np.array(pts)


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(x[:-1] @ y[1:] - y[:-1] @ x[1:] + x[-1] * y[0] - y[-1] * x[0]))


def fill_many(sets: Sequence[tuple[np.ndarray, np.ndarray]], shape: tuple[int, int]
              ) -> list[np.ndarray]:
    """`fill_even_odd` of several edge sets in one pass (one sort for all of them): a list
    of flat index arrays, one per set."""
    h, w = shape
    sizes = [a.shape[0] for a, _ in sets]
    if not sets or sum(sizes) == 0:
        return [np.zeros(0, dtype=np.intp) for _ in sets]
    A = np.concatenate([a for a, _ in sets]).astype(np.float64, copy=False)
    B = np.concatenate([b for _, b in sets]).astype(np.float64, copy=False)
    sid = np.repeat(np.arange(len(sets)), sizes)
    # numpy's sort: numba's own is ~10× slower on these few thousand keys
    idx, counts = _fill_spans(np.sort(_crossing_keys(A, B, sid, h, w)), len(sets), h, w)
    ends = np.cumsum(counts)
    return [idx[e - c:e] for e, c in zip(ends.tolist(), counts.tolist(), strict=True)]


@jit
def _crossing_keys(A, B, sid, h, w):
    """Every edge A→B's crossing of each pixel row (centre) it spans, as one sort key:
    (set·h + row)·(w + 3) + x + 1, x clipped to [−1, w + 1] (`sid`: each edge's set).
    The loop form of the numpy passes it replaced, same formulas in the same order."""
    E = A.shape[0]
    r_lo = np.empty(E, np.intp)
    cnt = np.empty(E, np.intp)
    total = 0
    for i in range(E):
        ya, yb = A[i, 1], B[i, 1]
        lo = np.intp(min(max(math.ceil(min(ya, yb)), 0.0), float(h)))
        hi = np.intp(min(max(math.ceil(max(ya, yb)), 0.0), float(h)))
        r_lo[i] = lo
        cnt[i] = hi - lo
        total += hi - lo
    W = w + 3.0
    key = np.empty(total, np.float64)
    k = 0
    for i in range(E):
        if cnt[i] == 0:
            continue   # horizontal, or outside the image's rows: no crossing (and no 0/0)
        xa, ya = A[i, 0], A[i, 1]
        slope = (B[i, 0] - xa) / (B[i, 1] - ya)
        base = sid[i] * h
        for j in range(cnt[i]):
            row = r_lo[i] + j
            x = xa + (row - ya) * slope
            key[k] = (base + row) * W + (min(max(x, -1.0), w + 1.0) + 1.0)
            k += 1
    return key


@jit
def _fill_spans(key, nsets, h, w):
    """The sorted crossing keys paired left to right along each row: each pair fills the
    pixels from ceil(x₀) to ceil(x₁) − 1 (even-odd at pixel centres). Flat indices set
    after set, row-major, and each set's count (the same pixels as the numpy passes it
    replaced, tests/test_sim_analytic_render.py)."""
    W = w + 3.0
    fw = float(w)
    counts = np.zeros(nsets, np.intp)
    npair = key.size // 2
    first = np.empty(npair, np.intp)
    n = np.empty(npair, np.intp)
    tot = 0
    for p in range(npair):
        k0, k1 = key[2 * p], key[2 * p + 1]
        # floor(k / W) is k // W here (2× cheaper compiled): k / W lies at least
        # 1 / (w + 3) below the next integer, far beyond the quotient's rounding
        q, q1 = math.floor(k0 / W), math.floor(k1 / W)
        s = int(min(max(math.ceil(k0 - q * W - 1.0), 0.0), fw))
        m = max(int(min(max(math.ceil(k1 - q1 * W - 1.0), 0.0), fw)) - s, 0)
        row_set = int(q)
        set_i = row_set // h
        first[p] = (row_set - set_i * h) * w + s
        n[p] = m
        counts[set_i] += m
        tot += m
    idx = np.empty(tot, np.intp)
    k = 0
    for p in range(npair):
        for j in range(n[p]):
            idx[k] = first[p] + j
            k += 1
    return idx, counts


def fill_even_odd(A: np.ndarray, B: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Rasterise edges A→B (pixel coordinates, pixel centres at integers) by the even-odd
    rule: the flat indices (row-major) of the pixels whose centre has an odd number of edge
    crossings to its left, found by spans per row, so that the cost follows the outline and
    the area, not the bounding box."""
    return fill_many([(A, B)], shape)[0]


def _loop_edges(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges of closed polylines P (..., N, 2) → (E, 2), (E, 2)."""
    return (P.reshape(-1, 2),
            np.concatenate([P[..., 1:, :], P[..., :1, :]], axis=-2).reshape(-1, 2))


class AnalyticRenderer:
    """Drop-in replacement of `SceneRenderer` (same constructor and `render`), analytic.
    `noise_seed` seeds the pool the per-frame noise is cut from (see `_noise_frame`)."""

    def __init__(self, intrinsics: CameraIntrinsics, surface: Surface,
                 marks: Sequence[Mark] = (), laser: RingLaser | None = None, *,
                 background: int = 45, noise_sigma: float = 0.0, noise_seed: int = 0) -> None:
        if not 0 <= background < 256:
            raise ValueError("background must be within 0..255")
        self.intrinsics, self.surface = intrinsics, surface
        self.noise_seed = noise_seed
        self.marks, self.laser = tuple(marks), laser or RingLaser()
        self.background, self.noise_sigma = background, float(noise_sigma)
        w, h = intrinsics.width, intrinsics.height
        self._shape = (h, w)
        self.K = intrinsics.matrix()
        self.K_inv = np.linalg.inv(self.K)
        self._f = np.array([intrinsics.fx, intrinsics.fy])
        self._c = np.array([intrinsics.cx, intrinsics.cy])
        u = (np.arange(w, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(
            intrinsics.fx)
        v = (np.arange(h, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(
            intrinsics.fy)
        self._xn = np.ascontiguousarray(np.broadcast_to(u, (h, w)))
        self._yn = np.ascontiguousarray(np.broadcast_to(v[:, None], (h, w)))
        self._inv_len = (1.0 / np.sqrt(self._xn**2 + self._yn**2 + 1.0)).astype(np.float32)
        self._img = np.empty((h, w), np.float32)
        self._tmp = np.empty((h, w), np.float32)
        self._flat = np.full((h, w), 0.55 * background, np.float32)
        # built here, not at the first frame: a wall-clock run must not stall mid-run
        # (the raster kernel compiled, or loaded from numba's cache, on a triangle)
        fill_even_odd(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
                      np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), (2, 2))
        self._pool = None
        if self.noise_sigma > 0.0:
            g = np.random.default_rng(noise_seed)
            self._pool = (g.standard_normal((NOISE_POOL_FRAMES + 1) * h * w, dtype=np.float32)
                          * np.float32(self.noise_sigma) + np.float32(0.55 * background))
        # image rectangle (pixel footprints) for the regions, counter-clockwise
        self._rect = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5],
                               [-0.5, h - 0.5]])
        self._parts, self._edges = _parts(surface)
        # ring boundary directions in the camera frame: (2·rings, SAMPLES, 3), lo then hi
        la = self.laser
        a = np.asarray(la.axis, dtype=np.float64)
        a /= np.linalg.norm(a)
        e1 = np.cross(a, [0.0, 1.0, 0.0] if abs(a[1]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        half = np.deg2rad(np.asarray(la.half_angles_deg, dtype=np.float64))
        dth = np.deg2rad(la.thickness_deg) / 2
        lo, hi = np.maximum(half - dth, 0.0), half + dth
        self._cones = {}   # azimuth count → (x, y, z) components, each (2R, N)
        for n in SAMPLES:
            phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
            ring = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2      # (N, 3)
            # vertices slightly outside the cone, so that the polygon's chords cross the
            # curve and enclose its area (no systematic shrinking of the outlines)
            ang = np.arctan(np.tan(np.concatenate([lo, hi])) * _equal_area(n))
            dirs = (np.cos(ang)[:, None, None] * a
                    + np.sin(ang)[:, None, None] * ring[None])   # (2R, N, 3)
            self._cones[n] = tuple(np.ascontiguousarray(dirs[..., i]) for i in range(3))
        self._n_rings = len(half)
        # bands that overlap (line width ≥ ring spacing) would cancel under even-odd: fill
        # such rings one at a time
        self._bands_overlap = bool(np.any(lo[1:] <= hi[:-1]))
        self._offset = np.asarray(la.offset_m, dtype=np.float64)
        self._axis = a
        self._bands = list(zip(lo.tolist(), hi.tolist(), strict=True))
        self._mark_groups = self._group_marks()
        self._R = np.eye(3)
        self.last_lit: np.ndarray | None = None   # lit pixels of the last frame (flat indices)

    def _group_marks(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """Marks in paint order, grouped into runs of one grey and one outline size whose
        bounding boxes do not overlap (one fill per run; overlapping marks paint over
        earlier ones, as in the reference). Per run: grey, outlines (M, K, 2) and their
        vertices' signed distances to the line (M, K)."""
        base = self._parts[0]
        groups: list[tuple[float, list, list]] = []
        for m in self.marks:
            o = self._outline(m)
            box = (*o.min(axis=0), *o.max(axis=0))
            last = groups[-1] if groups else None
            if last is not None and last[0] == float(m.grey) and \
                    last[1][0].shape == o.shape and not any(
                        box[0] <= b[2] and b[0] <= box[2] and box[1] <= b[3] and b[1] <= box[3]
                        for b in last[2]):
                last[1].append(o)
                last[2].append(box)
            else:
                groups.append((float(m.grey), [o], [box]))
        out = []
        for grey, outlines, _ in groups:
            o = np.array(outlines)
            out.append((grey, o, o @ base.g[:2] - base.g0))
        return out

    @staticmethod
    def _outline(m: Mark) -> np.ndarray:
        r = m.size_m / 2
        if m.shape == "disc":
            r *= _equal_area(MARK_SAMPLES)
            a = np.linspace(0.0, 2 * np.pi, MARK_SAMPLES, endpoint=False)
            return np.column_stack([m.center[0] + r * np.cos(a), m.center[1] + r * np.sin(a)])
        c = np.array(m.center[:2])
        return c + r * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])

    # -- geometry of one frame ----------------------------------------------------------------
    def _strip_lines(self, part: _Part, R: np.ndarray, C: np.ndarray,
                     spans: list[tuple[float, float]]) -> list[list[np.ndarray]]:
        """Per span [a, b] of w: the image lines ℓ (ℓ·(u, v, 1) ≥ 0) bounding the pixels
        whose ray hits `part` in front of the camera with w in [a, b] (none when the camera
        lies in the plane)."""
        k = part.c - float(part.n @ C)
        if abs(k) < 1e-12 or not spans:
            return []
        Ki = self.K_inv.T
        n_l, g_l = Ki @ (R.T @ part.n), Ki @ (R.T @ part.g)   # the lines are linear in h
        w_c = float(part.g @ C) - part.g0
        front = n_l if k > 0 else -n_l
        out = []
        for a, b in spans:
            lines = [front]
            if a > -_INF:
                lines.append(g_l - (a - w_c) / k * n_l)
            if b < _INF:
                lines.append((b - w_c) / k * n_l - g_l)
            out.append(lines)
        return out

    def _frame_geometry(self, R: np.ndarray, C: np.ndarray, L: np.ndarray):
        """Per visible part: its visible strips' image lines and the lit-and-visible ones."""
        parts = self._parts
        vis_all, lit_all = visible_intervals(self.surface, parts, self._edges, (C, L))
        out = []
        for part, vis, las in zip(parts, vis_all, lit_all, strict=True):
            if not vis:
                continue
            vis_l = self._strip_lines(part, R, C, vis)
            lit_l = self._strip_lines(part, R, C, _intersect(vis, las))
            if vis_l:
                out.append((part, vis_l, lit_l))
        return out

    def _project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) → pixels (..., 2) and their depth."""
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p[..., :2] / z[..., None] * self._f + self._c
        return uv, z

    def _loops_in(self, uv: np.ndarray, lines: Sequence[np.ndarray]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Edges of the closed loops uv (M, K, 2) inside all `lines`, for even-odd filling:
        loops wholly inside are taken as they are, loops across a line are clipped together
        (clipping each loop of an annulus on its own is exact under the even-odd rule), loops
        wholly outside one line dropped."""
        inside = np.ones(uv.shape[0], dtype=bool)
        keep = np.ones(uv.shape[0], dtype=bool)
        cut = []
        for ln in lines:
            a, b, c = ln.tolist()
            f = uv[..., 0] * a + uv[..., 1] * b + c
            lo, hi = f.min(axis=1), f.max(axis=1)
            keep &= hi >= 0.0
            crossing = lo < 0.0
            if (crossing & keep).any():
                cut.append(ln)
            inside &= ~crossing
        A, B = _loop_edges(uv[keep & inside])
        rest = keep & ~inside
        if rest.any():
            a, b = clip_all(*_loop_edges(uv[rest]), cut)
            A, B = np.concatenate([A, a]), np.concatenate([B, b])
        return A, B

    def _cone_hits(self, part: _Part, R: np.ndarray, C: np.ndarray):
        """The ring boundaries on the (infinite) plane of `part`: pixels (2R, N, 2) and
        which are valid (in front of the laser and the camera). N, the azimuths per
        boundary, grows with the outer ring's size in the image (≤ 0.05 px off the curve)."""
        for i, n in enumerate(SAMPLES):
            uv, ok = self._cone_hits_n(part, R, C, n)
            out = uv[-1][ok[-1]]
            if i + 1 == len(SAMPLES) or out.shape[0] == 0:
                return uv, ok
            if 0.5 * float((out.max(axis=0) - out.min(axis=0)).max()) <= SAMPLES_RADIUS_PX[i]:
                return uv, ok

    def _cone_hits_n(self, part: _Part, R: np.ndarray, C: np.ndarray, n: int):
        n0, n1, n2 = (R.T @ part.n).tolist()
        k = part.c - float(part.n @ C)             # plane in the camera frame: n_c·p = k
        ox, oy, oz = self._offset.tolist()
        Dx, Dy, Dz = self._cones[n]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (k - (n0 * ox + n1 * oy + n2 * oz)) / (n0 * Dx + n1 * Dy + n2 * Dz)
            z = oz + t * Dz
            uv = np.empty(Dx.shape + (2,))
            uv[..., 0] = (ox + t * Dx) / z
            uv[..., 1] = (oy + t * Dy) / z
        uv *= self._f
        uv += self._c
        return uv, (t > 0.0) & (t < _FAR_T) & (z > _NEAR_M)

    def _ring_edges(self, part: _Part, R: np.ndarray, C: np.ndarray,
                    strips: list[list[np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Edges (pixels) of every ring's band on the plane of `part`, clipped to the image
        `strips` (lists of lines); one edge list, or one per ring when the bands overlap."""
        uv, ok = self._cone_hits(part, R, C)
        if not self._bands_overlap and ok.all():     # the usual case: closed rings
            A, B = [], []
            for lines in strips:
                a, b = self._loops_in(uv, lines)
                A.append(a)
                B.append(b)
            A, B = (A[0], B[0]) if len(A) == 1 else (np.concatenate(A), np.concatenate(B))
            return [(A, B)] if A.shape[0] else []
        nr = self._n_rings
        both = ok[:nr] & ok[nr:]
        full = both.all(axis=1)
        groups = ([np.array([i]) for i in range(nr)] if self._bands_overlap
                  else [np.arange(nr)])
        out = []
        for grp in groups:
            whole = grp[full[grp]]
            loops = uv[np.concatenate([whole, whole + nr])]
            partial = [self._band_runs(both[i], uv[i], uv[i + nr])
                       for i in grp[~full[grp] & both[grp].any(axis=1)]]
            A, B = [], []
            for lines in strips:
                a, b = self._loops_in(loops, lines)
                A.append(a)
                B.append(b)
                for pa, pb in partial:
                    a, b = clip_all(pa, pb, lines)
                    A.append(a)
                    B.append(b)
            A, B = np.concatenate(A), np.concatenate(B)
            if A.shape[0]:
                out.append((A, B))
        return out

    @staticmethod
    def _band_runs(ok: np.ndarray, inner: np.ndarray, outer: np.ndarray):
        """Closed outlines of the band between two open polylines over the runs of `ok`."""
        n = ok.size
        start = int(np.flatnonzero(~ok)[0])          # rotate so that no run wraps around
        idx = (np.arange(n) + start) % n
        okr = ok[idx]
        A, B = [np.zeros((0, 2))], [np.zeros((0, 2))]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], okr.astype(np.int8), [0]])))
        for s, e in zip(edges[0::2], edges[1::2], strict=True):
            sel = idx[s:e]
            if sel.size < 2:
                continue
            a, b = _loop_edges(np.concatenate([outer[sel], inner[sel][::-1]]))
            A.append(a)
            B.append(b)
        return np.concatenate(A), np.concatenate(B)

    def _face_lit(self, part: _Part, R: np.ndarray, C: np.ndarray, idx: np.ndarray
                  ) -> np.ndarray:
        """The lit pixels among `idx`, pixels of a lit strip of the step face, tested one by
        one: the face is a thin strip in the image, and its rings are open curves (the cone
        meets a plane along its axis)."""
        if idx.size == 0:
            return idx
        n_c = R.T @ part.n
        k = part.c - float(part.n @ C)
        xn = self._xn.reshape(-1)[idx].astype(np.float64)
        yn = self._yn.reshape(-1)[idx].astype(np.float64)
        tau = k / (n_c[0] * xn + n_c[1] * yn + n_c[2])
        v = np.stack([tau * xn, tau * yn, tau], axis=1) - self._offset
        cosang = (v @ self._axis) / np.linalg.norm(v, axis=1)
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        inside = np.zeros(idx.size, dtype=bool)
        for lo, hi in self._bands:
            inside |= (ang >= lo) & (ang <= hi)
        return idx[inside]

    def _face_mark_quads(self, outlines: np.ndarray, s: np.ndarray, part: _Part,
                         R: np.ndarray, C: np.ndarray) -> np.ndarray | None:
        """Quads (M, 4, 2) (pixels) of the marks on the step face: each outline's chord along
        the line × the face's height (the reference paints by the hit point's x, y)."""
        surf = self.surface
        p0, d = np.asarray(surf.point), surf.direction
        # all outlines at once (np.roll per outline was 5 % of a frame)
        s2 = np.concatenate((s[:, 1:], s[:, :1]), axis=1)
        cr = (s >= 0) != (s2 >= 0)
        rows = cr.any(axis=1)
        if not rows.any():
            return None
        cr, so, s2 = cr[rows], s[rows], s2[rows]
        lam = (outlines[rows] - p0) @ d
        lam2 = np.concatenate((lam[:, 1:], lam[:, :1]), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            lc = lam + so / (so - s2) * (lam2 - lam)
        l0 = np.where(cr, lc, _INF).min(axis=1)[:, None]
        l1 = np.where(cr, lc, -_INF).max(axis=1)[:, None]
        base = np.array([p0[0], p0[1], 0.0])
        d3 = np.array([d[0], d[1], 0.0])
        z0, z1 = np.array([0, 0, part.lo]), np.array([0, 0, part.hi])
        quads = np.stack([base + l0 * d3 + z0, base + l1 * d3 + z0, base + l1 * d3 + z1,
                          base + l0 * d3 + z1], axis=1)
        uv, z = self._project((quads - C) @ R)
        return uv[(z > _NEAR_M).all(axis=1)]

    # -- rendering ------------------------------------------------------------------------------
    def render(self, T_world_cam, laser_on: bool = True,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """One frame (uint8, H×W). `rng` adds Gaussian noise of `noise_sigma` grey levels."""
        R, C = _as_pose(T_world_cam)
        self._R = R
        L = R @ self._offset + C
        geo = self._frame_geometry(R, C, L)
        img, shape = self._img, self._shape
        h, w = shape
        k0 = 0.55 * self.background            # shading offset, added with the noise
        # every outline of the frame, filled in one pass: regions to shade, the marks, the
        # rings, the step face's lit strips (whose pixels are then tested one by one)
        sets: list[tuple[np.ndarray, np.ndarray]] = []
        regions = []
        for part, vis_l, _ in geo:
            for lines in vis_l:
                poly = _clip_convex(self._rect, lines)
                if len(poly) >= 3:
                    regions.append((part, poly, _area(poly)))
        big = max(regions, key=lambda r: r[2])[0] if regions else None
        misses = sum(r[2] for r in regions) < h * w - 0.5      # some rays miss the surface
        shade = []
        for part, poly, area in regions:
            if misses or (part is not big and abs(float(part.n @ big.n)) < 1.0 - 1e-12):
                shade.append((part, area, len(sets)))
                sets.append(_loop_edges(poly))
        marks = []
        for grey, outlines, s_line in self._mark_groups:
            e = self._mark_edges(outlines, s_line, geo, R, C)
            if e is not None:
                marks.append((grey, len(sets)))
                sets.append(e)
        rings, faces = [], []
        if laser_on:
            for part, _, lit_l in geo:
                if not lit_l:
                    continue
                if part.label == 2:
                    for lines in lit_l:
                        poly = _clip_convex(self._rect, lines)
                        if len(poly) >= 3:
                            faces.append((part, len(sets)))
                            sets.append(_loop_edges(poly))
                    continue
                # lines[0], the camera's front, holds for points on the plane in front
                for e in self._ring_edges(part, R, C, [ln[1:] for ln in lit_l]):
                    rings.append(len(sets))
                    sets.append(e)
        idx = fill_many(sets, shape)
        # shading, marks, laser: painted in this order, as in the reference
        if big is None:
            img.fill(-k0)
        else:
            self._shade(big)
        if misses:
            seen = np.zeros(h * w, dtype=bool)
            for _, _, i in shade:
                seen[idx[i]] = True
            np.copyto(img, np.float32(-k0), where=~seen.reshape(shape))
        for part, area, i in shade:
            if part is big or abs(float(part.n @ big.n)) > 1.0 - 1e-12:
                continue   # same plane orientation: same shading
            if area > 0.2 * h * w:     # large: a mask beats gathering pixels
                mask = np.zeros(h * w, dtype=bool)
                mask[idx[i]] = True
                self._shade(part, mask=mask.reshape(shape))
            elif idx[i].size:
                self._shade(part, idx[i])
        flat = img.reshape(-1)
        for grey, i in marks:
            flat[idx[i]] = np.float32(grey - k0)
        self.last_lit = None
        if laser_on:
            lit = [idx[i] for i in rings] + [self._face_lit(part, R, C, idx[i])
                                             for part, i in faces]
            lit = (np.concatenate(lit) if len(lit) > 1 else lit[0] if lit
                   else np.zeros(0, dtype=np.intp))
            lit = self._filter_lit(lit, R, C)
            if lit.size:
                flat[lit] = np.float32(self.laser.intensity - k0)
            self.last_lit = lit
        if rng is not None and self.noise_sigma > 0.0:
            return cv2.add(img, self._noise_frame(rng), dtype=cv2.CV_8U)
        return cv2.add(img, self._flat, dtype=cv2.CV_8U)

    def _noise_frame(self, rng: np.random.Generator) -> np.ndarray:
        """This frame's noise (plus the shading offset): a window of a pool of seeded
        Gaussian samples at an offset drawn from `rng`. Drawing 76 800 normals costs ~1 ms
        here, a window nothing; each frame's pixels are still independent N(0, σ²) samples,
        and pixel i of two frames are distinct samples of the pool unless the offsets
        coincide (chance 1 in `NOISE_POOL_FRAMES`·H·W)."""
        n = self._shape[0] * self._shape[1]
        off = int(rng.integers(0, NOISE_POOL_FRAMES * n + 1))
        return self._pool[off:off + n].reshape(self._shape)

    def _mark_edges(self, outlines: np.ndarray, s_line: np.ndarray, geo, R: np.ndarray,
                    C: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Edges of marks of one grey that do not overlap: outlines (M, K, 2) in world x, y,
        lifted onto each visible plane and clipped to its visible strips."""
        A, B = [], []
        s_lo, s_hi = float(s_line.min()), float(s_line.max())
        for part, vis_l, _ in geo:
            if part.label == 2:
                if not s_lo < 0.0 < s_hi:
                    continue
                uv = self._face_mark_quads(outlines, s_line, part, R, C)
            elif s_hi < part.lo or s_lo > part.hi:
                continue
            else:
                # camera coordinates of the lifted outline: R^T (x, y, z(x, y)) − R^T C,
                # z linear in x, y on the plane, so one affine map of the (x, y) outline
                n0, n1, n2 = part.n.tolist()
                M = np.array([[1.0, 0.0, -n0 / n2], [0.0, 1.0, -n1 / n2]]) @ R
                off = (np.array([0.0, 0.0, part.c / n2]) - C) @ R
                p = outlines.reshape(-1, 2) @ M + off
                uv, zc = self._project(p.reshape(outlines.shape[:-1] + (3,)))
                uv = uv[(zc > _NEAR_M).all(axis=1)]
            if uv is None or uv.shape[0] == 0:
                continue
            for lines in vis_l:
                a, b = self._loops_in(uv, lines[1:])  # lines[0], the camera's front, holds
                A.append(a)
                B.append(b)
        if not A:
            return None
        return np.concatenate(A), np.concatenate(B)

    def _shade(self, part: _Part, idx: np.ndarray | None = None,
               mask: np.ndarray | None = None) -> None:
        """The reference's matte shading, bg·(0.55 + 0.45·|n·ray|/|ray|) less the 0.55·bg
        that the noise adds, at the flat pixel indices `idx`, under `mask`, or over the
        whole frame."""
        n_c = self._R.T @ part.n
        s = 0.45 * self.background
        if idx is None:
            tmp = self._img if mask is None else self._tmp
            cv2.addWeighted(self._xn, s * n_c[0], self._yn, s * n_c[1], s * n_c[2], dst=tmp)
            np.abs(tmp, out=tmp)
            cv2.multiply(tmp, self._inv_len, dst=tmp)
            if mask is not None:
                np.copyto(self._img, tmp, where=mask)
            return
        xn, yn, il = (a.reshape(-1)[idx] for a in (self._xn, self._yn, self._inv_len))
        v = np.abs(np.float32(s * n_c[0]) * xn + np.float32(s * n_c[1]) * yn
                   + np.float32(s * n_c[2])) * il
        self._img.reshape(-1)[idx] = v

    def _filter_lit(self, lit: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        """Hook for occluders the surface model does not know (the PyBullet tool): takes
        and returns flat indices of lit pixels."""
        return lit

    def hit_points(self, idx: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        """World points (N, 3) the camera sees at the flat pixel indices `idx` (the
        reference ray cast, for the few pixels a caller needs)."""
        rows, cols = np.divmod(idx, self._shape[1])
        xy1 = np.column_stack([cols, rows, np.ones(len(idx))]) @ self.K_inv.T
        d = xy1 @ R.T
        t, _ = self.surface.ray_t_soa(C[0], C[1], C[2], d[:, 0], d[:, 1], d[:, 2])
        return C + t[:, None] * d
