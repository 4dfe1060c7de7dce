"""Compiled kernels of the surface stage (vfd_hal/fusion/triangulation.py), through numba.

Each kernel is the loop form of the numpy code it replaced, operation for operation (the
same formulas in the same order; only sums may round their last bit differently), so that
the detector's outputs stay those of the guard set (tests/data/light_guard.json). What a
frame costs is not the arithmetic but the number of array passes: per crossing, one pass
here instead of ~20 numpy temporaries there.

Compilation: `cache=True` (the machine code is kept beside this file, or in numba's user
cache directory when this folder is read-only; with neither, compiled per process) and
`warm_up()` compiles every kernel on a tiny input, which `StructuredLightDetector` calls
when it is built, so that no frame pays the JIT. No kernel touches the network or threads.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit


def _jit(fn):
    """njit with an on-disk cache where one can be kept (numba raises at decoration when
    no cache locator fits the file, e.g. a read-only zip): compiled per process then."""
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:
        return njit(cache=False, nogil=True)(fn)


@_jit
def scan_rays(prof, thr, step, mx, my, w, h):
    """Runs above `thr` along each ray of `prof` (n_rays, n_r) uint8 (the first and last
    samples count as below). Per run: its ray, its intensity-weighted centroid along the ray
    (px from the ray's start: Σ(I − thr)·j·step / Σ(I − thr)) and whether the sample just
    past its end lies within one pixel of the image border (`mx`, `my`: the sample
    positions; a run there may be cut)."""
    n_rays, n_r = prof.shape
    cap = n_rays * ((n_r + 1) // 2)
    ri = np.empty(cap, np.int64)
    rad = np.empty(cap, np.float64)
    cut = np.empty(cap, np.bool_)
    m = 0
    for r in range(n_rays):
        j = 1
        while j < n_r - 1:
            if prof[r, j] > thr:
                W = 0.0
                WJ = 0.0
                while j < n_r - 1 and prof[r, j] > thr:
                    wt = float(prof[r, j]) - thr
                    W += wt
                    WJ += wt * j
                    j += 1
                ri[m] = r
                rad[m] = (WJ * step) / max(W, 1e-9)
                ex, ey = mx[r, j], my[r, j]
                cut[m] = not (ex >= 1 and ey >= 1 and ex <= w - 2 and ey <= h - 2)
                m += 1
            j += 1
    return ri[:m], rad[:m], cut[:m]


@_jit
def _cone_point(Kinv, u, v, c2, o, a, oa, oo, s_hint, out):
    """The camera ray through pixel (u, v) (d = K⁻¹(u, v, 1)) meets the cone of cos²α = c2
    (apex o, unit axis a): ((s·d − o)·a)² = c2·|s·d − o|²; the root nearer `s_hint`.
    Writes X = s·d into out; returns whether it is a real point in front of camera and laser."""
    d0 = u * Kinv[0, 0] + v * Kinv[0, 1] + Kinv[0, 2]
    d1 = u * Kinv[1, 0] + v * Kinv[1, 1] + Kinv[1, 2]
    d2 = u * Kinv[2, 0] + v * Kinv[2, 1] + Kinv[2, 2]
    da = d0 * a[0] + d1 * a[1] + d2 * a[2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    do = d0 * o[0] + d1 * o[1] + d2 * o[2]
    qa = da * da - c2 * dd
    qb = -2.0 * (da * oa - c2 * do)
    qc = oa * oa - c2 * oo
    disc = qb * qb - 4.0 * qa * qc
    valid = disc >= 0 and abs(qa) > 1e-15
    sq = math.sqrt(max(disc, 0.0))
    qs = qa if abs(qa) > 1e-15 else 1.0
    s1 = (-qb - sq) / (2 * qs)
    s2 = (-qb + sq) / (2 * qs)
    s = s1 if abs(s1 - s_hint) <= abs(s2 - s_hint) else s2
    out[0], out[1], out[2] = s * d0, s * d1, s * d2
    ahead = (out[0] - o[0]) * a[0] + (out[1] - o[1]) * a[1] + (out[2] - o[2]) * a[2]
    return valid and s > 0 and ahead > 0


@_jit
def cone_points(Kinv, uv, c2, o, a, s_hint):
    """Each pixel uv (N, 2) on the cone of cos²α = c2[i], the root nearer s_hint[i]: the
    points X (N, 3) and their validity (`_cone_point`)."""
    n = uv.shape[0]
    X = np.empty((n, 3))
    ok = np.empty(n, np.bool_)
    oa = o[0] * a[0] + o[1] * a[1] + o[2] * a[2]
    oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
    for i in range(n):
        ok[i] = _cone_point(Kinv, uv[i, 0], uv[i, 1], c2[i], o, a, oa, oo, s_hint[i], X[i])
    return X, ok


@_jit
def triangulate_g(Kinv, uv, centre, c2, o, a, s_hint, max_g):
    """Each crossing uv (N, 2) on the cone of cos²α = c2[i]: its point X (N, 3), its depth
    sensitivity g (N,) (|X(uv + ½r̂) − X(uv − ½r̂)|, r̂ the unit ray from `centre`: metres
    per pixel along the ray) and its validity (all three points real, g ≤ max_g)."""
    n = uv.shape[0]
    X = np.empty((n, 3))
    g = np.empty(n)
    ok = np.empty(n, np.bool_)
    oa = o[0] * a[0] + o[1] * a[1] + o[2] * a[2]
    oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
    xp = np.empty(3)
    xm = np.empty(3)
    for i in range(n):
        u, v = uv[i, 0], uv[i, 1]
        r0, r1 = u - centre[0], v - centre[1]
        ln = max(math.sqrt(r0 * r0 + r1 * r1), 1e-9)
        r0, r1 = r0 / ln, r1 / ln
        v0 = _cone_point(Kinv, u, v, c2[i], o, a, oa, oo, s_hint, X[i])
        v1 = _cone_point(Kinv, u + 0.5 * r0, v + 0.5 * r1, c2[i], o, a, oa, oo, s_hint, xp)
        v2 = _cone_point(Kinv, u - 0.5 * r0, v - 0.5 * r1, c2[i], o, a, oa, oo, s_hint, xm)
        e0, e1, e2 = xp[0] - xm[0], xp[1] - xm[1], xp[2] - xm[2]
        g[i] = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        ok[i] = v0 and v1 and v2 and g[i] <= max_g
    return X, g, ok


@_jit
def fit_plane_w(X, w):
    """Weighted least-squares plane n·x = c (n unit: the covariance's smallest eigenvector)
    of points X (N, 3) with weights w (N,)."""
    n = X.shape[0]
    ws = 0.0
    for i in range(n):
        ws += w[i]
    m = np.zeros(3)
    for i in range(n):
        wi = w[i] / ws
        for k in range(3):
            m[k] += wi * X[i, k]
    C = np.zeros((3, 3))
    for i in range(n):
        wi = w[i] / ws
        d0, d1, d2 = X[i, 0] - m[0], X[i, 1] - m[1], X[i, 2] - m[2]
        C[0, 0] += d0 * wi * d0
        C[0, 1] += d0 * wi * d1
        C[0, 2] += d0 * wi * d2
        C[1, 1] += d1 * wi * d1
        C[1, 2] += d1 * wi * d2
        C[2, 2] += d2 * wi * d2
    C[1, 0], C[2, 0], C[2, 1] = C[0, 1], C[0, 2], C[1, 2]
    _, vec = np.linalg.eigh(C)
    nn = np.ascontiguousarray(vec[:, 0])
    return nn, nn[0] * m[0] + nn[1] * m[1] + nn[2] * m[2]


@_jit
def fit_plane_masked(X, w, mask):
    """`fit_plane_w` of the points where mask is true."""
    k = 0
    for i in range(mask.shape[0]):
        if mask[i]:
            k += 1
    Xs = np.empty((k, 3))
    ws = np.empty(k)
    k = 0
    for i in range(mask.shape[0]):
        if mask[i]:
            Xs[k] = X[i]
            ws[k] = w[i]
            k += 1
    return fit_plane_w(Xs, ws)


@_jit
def within(X, nn, c, tol):
    """|X·n − c| ≤ tol (per point: tol (N,))."""
    n = X.shape[0]
    out = np.empty(n, np.bool_)
    for i in range(n):
        out[i] = abs(X[i, 0] * nn[0] + X[i, 1] * nn[1] + X[i, 2] * nn[2] - c) <= tol[i]
    return out


@_jit
def ransac_plane(X, g, w, tol_px, idx, stride):
    """Inlier mask of the best plane through the point triplets `idx` (H, 3): most points
    of the strided subsample X[::stride] within tol_px·g, then all points within it and
    two weighted least-squares refits (vfd_hal/fusion/triangulation.ransac_plane)."""
    n = X.shape[0]
    H = idx.shape[0]
    nr = np.empty((H, 3))
    off = np.empty(H)
    k = 0
    for t in range(H):
        a, b, c = X[idx[t, 0]], X[idx[t, 1]], X[idx[t, 2]]
        u0, u1, u2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        v0, v1, v2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
        c0, c1, c2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
        ln = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        if ln > 1e-12:
            nr[k, 0], nr[k, 1], nr[k, 2] = c0 / ln, c1 / ln, c2 / ln
            off[k] = nr[k, 0] * a[0] + nr[k, 1] * a[1] + nr[k, 2] * a[2]
            k += 1
    best = np.zeros(n, np.bool_)
    if k == 0:
        return best
    tol = tol_px * g
    top, h = -1, 0
    for t in range(k):
        cnt = 0
        for i in range(0, n, stride):
            dd = abs(X[i, 0] * nr[t, 0] + X[i, 1] * nr[t, 1] + X[i, 2] * nr[t, 2] - off[t])
            if dd <= tol[i]:
                cnt += 1
        if cnt > top:
            top, h = cnt, t
    best = within(X, nr[h], off[h], tol)
    for _ in range(2):
        if best.sum() < 3:
            break
        nn, cc = fit_plane_masked(X, w, best)
        best = within(X, nn, cc, tol)
    return best


@_jit
def best_label(Xa, ga, nn, c):
    """Per point, the reading (of Xa (N, R, 3), ga (N, R), ga = inf: invalid) nearest to the
    plane n·x = c in pixels along the ray (|n·X − c| / g), and that distance."""
    n, R = ga.shape
    k = np.zeros(n, np.int64)
    dist = np.empty(n)
    for i in range(n):
        best = np.inf
        kk = 0
        for j in range(R):
            if math.isfinite(ga[i, j]):
                r = abs(Xa[i, j, 0] * nn[0] + Xa[i, j, 1] * nn[1] + Xa[i, j, 2] * nn[2] - c) \
                    / ga[i, j]
                if r < best:
                    best, kk = r, j
        k[i], dist[i] = kk, best
    return k, dist


@_jit
def _fit_readings(Xa, ga, sel, k):
    n = 0
    for i in range(sel.shape[0]):
        if sel[i]:
            n += 1
    Xs = np.empty((n, 3))
    ws = np.empty(n)
    n = 0
    for i in range(sel.shape[0]):
        if sel[i]:
            Xs[n] = Xa[i, k[i]]
            gg = ga[i, k[i]]
            ws[n] = 1 / gg ** 2
            n += 1
    return fit_plane_w(Xs, ws)


@_jit
def two_planes(Xa, ga, na, ca, nb, cb, tol, rounds):
    """`rounds` times: every point to the nearer of planes A and B with its best reading
    (`best_label`), unless neither is within tol; both planes refitted on their points.
    Returns (ok, a, b, ka, kb, na, ca, nb, cb): ok false when a plane kept < 3 points; the
    assignment is the last round's, the planes refitted after it."""
    n = Xa.shape[0]
    a = np.zeros(n, np.bool_)
    b = np.zeros(n, np.bool_)
    ka = np.zeros(n, np.int64)
    kb = np.zeros(n, np.int64)
    for _ in range(rounds):
        ka, da = best_label(Xa, ga, na, ca)
        kb, db = best_label(Xa, ga, nb, cb)
        cnt_a, cnt_b = 0, 0
        for i in range(n):
            none = min(da[i], db[i]) > tol
            a[i] = da[i] <= db[i] and not none
            b[i] = not a[i] and not none
            cnt_a += a[i]
            cnt_b += b[i]
        if cnt_a < 3 or cnt_b < 3:
            return False, a, b, ka, kb, na, ca, nb, cb
        na, ca = _fit_readings(Xa, ga, a, ka)
        nb, cb = _fit_readings(Xa, ga, b, kb)
    return True, a, b, ka, kb, na, ca, nb, cb


_WARM = threading.Lock()
_warmed = False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel once per process, on tiny inputs."""
    global _warmed
    with _WARM:
        if _warmed:
            return
        prof = np.zeros((2, 6), np.uint8)
        prof[:, 2:4] = 200
        m = np.ones((2, 6), np.float32) * 3
        scan_rays(prof, 70.0, 0.5, m, m, 10, 10)
        K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
        Kinv = np.linalg.inv(K)
        uv = np.array([[160.0, 130.0], [170.0, 120.0], [150.0, 110.0], [165.0, 125.0]])
        o, a = np.array([0.0, 0.1, 0.0]), np.array([0.0, -0.4472136, 0.89442719])
        c2 = np.full(4, np.cos(0.02) ** 2)
        triangulate_g(Kinv, uv, np.array([160.0, 120.0]), c2, o, a, 0.2, 1.0)
        cone_points(Kinv, uv, c2, o, a, np.full(4, 0.2))
        X = np.array([[0.0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1.1]])
        w = np.ones(4)
        nn, c = fit_plane_w(X, w)
        idx = np.array([[0, 1, 2], [1, 2, 3]])
        ransac_plane(X, w, w, 0.35, idx, 1)
        Xa = np.stack([X, X], axis=1)
        ga = np.ones((4, 2))
        best_label(Xa, ga, nn, c)
        two_planes(Xa, ga, nn, c, nn, c + 0.01, 0.35, 1)
        _warmed = True
