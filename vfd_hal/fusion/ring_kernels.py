"""Compiled kernels of the surface stage (vfd_hal/fusion/triangulation.py), through numba.

Each kernel is the loop form of the numpy code it replaced, operation for operation (the
same formulas in the same order; only sums may round their last bit differently), so that
the detector's outputs stay those of the guard set (tests/data/light_guard.json). What a
frame costs is not the arithmetic but the number of array passes: per crossing, one pass
here instead of ~20 numpy temporaries there. Inside a loop, index elements (`X[i, 0]`), never
rows (`X[i]`): a row is an array object with a reference count per iteration (the
triangulation ran 2× slower through them), and keep hot loops over contiguous columns
without branches where they can be, so that they vectorise (docs/light.md, "Speed").

Compilation: `cache=True` (the machine code is kept beside this file, or in numba's user
cache directory when this folder is read-only; with neither, compiled per process) and
`warm_up()` compiles every kernel on a tiny input, which `StructuredLightDetector` calls
when it is built, so that no frame pays the JIT. No kernel touches the network or threads.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from vfd_hal.jit import jit


@jit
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


@jit
def ray_maps(cx, cy, cos_r, sin_r, n_r):
    """The sample positions of the rays from (cx, cy) as cv2.remap's float32 maps: the first
    n_r columns of the tables cos·r, sin·r (n_rays, ≥ n_r) offset by the centre, each sum
    rounded once to float32 (as numpy's (c + t).astype(float32))."""
    n = cos_r.shape[0]
    mx = np.empty((n, n_r), np.float32)
    my = np.empty((n, n_r), np.float32)
    for i in range(n):
        for j in range(n_r):
            mx[i, j] = np.float32(cx + cos_r[i, j])
            my[i, j] = np.float32(cy + sin_r[i, j])
    return mx, my


@jit
def ray_crossings(prof, thr, step, mx, my, w, h, phi, cos_phi, sin_phi, centre, n_rings,
                  recover_tol):
    """Stripe crossings of the rays (vfd_hal/fusion/triangulation.ring_crossings): the runs
    of `scan_rays`; a ray with a run cut by the border is dropped; on rays with exactly
    `n_rings` runs the j-th is ring j; on the others a run gets ring k if it lies within
    recover_tol × the local ring spacing of ring k's radius interpolated (periodically, in
    angle) from the complete rays; a ring read twice on one ray is dropped.
    Returns (ok: ≥ 3 complete rays, uv (M, 2), ring, ray, rank on its ray, runs on its ray)."""
    n_rays = prof.shape[0]
    ri, rad, cut = scan_rays(prof, thr, step, mx, my, w, h)
    n = ri.shape[0]
    count = np.zeros(n_rays, np.int64)
    bad = np.zeros(n_rays, np.bool_)
    for i in range(n):
        count[ri[i]] += 1
        if cut[i]:
            bad[ri[i]] = True
    good = np.empty(n_rays, np.bool_)
    n_good = 0
    for r in range(n_rays):
        good[r] = count[r] == n_rings and not bad[r]
        n_good += good[r]
    first = np.empty(n_rays, np.int64)
    acc = 0
    for r in range(n_rays):
        first[r] = acc
        acc += count[r]
    rank = np.empty(n, np.int64)
    ring = np.full(n, -1, np.int64)
    for i in range(n):
        rank[i] = i - first[ri[i]]
        if good[ri[i]]:
            ring[i] = rank[i]
    if n_good < 3:
        return False, np.zeros((0, 2)), ring[:0], ri[:0], rank[:0], rank[:0]
    if n_rings >= 2:
        # the complete rays' radii, padded by one ray each side (periodic)
        gi = np.flatnonzero(good)
        G = gi.shape[0]
        xp = np.empty(G + 2)
        fp = np.empty((G + 2, n_rings))
        period = 2 * np.pi
        for q in range(G):
            xp[q + 1] = phi[gi[q]] % period
            for k in range(n_rings):
                fp[q + 1, k] = rad[first[gi[q]] + k]
        xp[0], xp[G + 1] = xp[G] - period, xp[1] + period
        fp[0], fp[G + 1] = fp[G], fp[1]
        Rk = np.empty(n_rings)
        any_other = False
        for i in range(n):
            if good[ri[i]] or bad[ri[i]]:
                continue
            any_other = True
            x = phi[ri[i]] % period
            j = np.searchsorted(xp, x, side="right") - 1
            j = min(max(j, 0), G)
            for k in range(n_rings):
                slope = (fp[j + 1, k] - fp[j, k]) / (xp[j + 1] - xp[j])
                Rk[k] = slope * (x - xp[j]) + fp[j, k]
            kb, db = 0, abs(rad[i] - Rk[0])
            for k in range(1, n_rings):
                dk = abs(rad[i] - Rk[k])
                if dk < db:
                    kb, db = k, dk
            spacing = min(Rk[max(kb - 1, 0) + 1] - Rk[max(kb - 1, 0)],
                          Rk[min(kb, n_rings - 2) + 1] - Rk[min(kb, n_rings - 2)])
            if db <= recover_tol * max(spacing, 1e-6):
                ring[i] = kb
        if any_other:
            # one crossing per ring and ray
            seen = np.zeros(n_rays * n_rings, np.int64)
            for i in range(n):
                if ring[i] >= 0:
                    seen[ri[i] * n_rings + ring[i]] += 1
            for i in range(n):
                if ring[i] >= 0 and seen[ri[i] * n_rings + ring[i]] > 1:
                    ring[i] = -1
    m = 0
    for i in range(n):
        m += ring[i] >= 0
    uv = np.empty((m, 2))
    o_ring = np.empty(m, np.int64)
    o_ray = np.empty(m, np.int64)
    o_rank = np.empty(m, np.int64)
    o_cnt = np.empty(m, np.int64)
    m = 0
    for i in range(n):
        if ring[i] >= 0:
            r = ri[i]
            uv[m, 0] = centre[0] + rad[i] * cos_phi[r]
            uv[m, 1] = centre[1] + rad[i] * sin_phi[r]
            o_ring[m], o_ray[m], o_rank[m], o_cnt[m] = ring[i], r, rank[i], count[r]
            m += 1
    return True, uv, o_ring, o_ray, o_rank, o_cnt


@jit(inline="always")
def _centroid(P):
    """The mean of the points P (M ≥ 1, 2), summed in order."""
    n = P.shape[0]
    c0, c1 = 0.0, 0.0
    for i in range(n):
        c0 += P[i, 0]
        c1 += P[i, 1]
    return c0 / n, c1 / n


@jit(inline="always")
def _masked_tls(P, mask):
    """Total least squares over the points of P (M, 2) where mask is true: their count k,
    mean (m0, m1) and the angle th of the principal direction of their 2×2 scatter (half
    the angle of (sxx − syy, 2 sxy)); (0, 0, 0, 0) for no point."""
    k = 0
    m0, m1 = 0.0, 0.0
    for i in range(P.shape[0]):
        if mask[i]:
            k += 1
            m0 += P[i, 0]
            m1 += P[i, 1]
    if k == 0:
        return 0, 0.0, 0.0, 0.0
    m0, m1 = m0 / k, m1 / k
    sxx, sxy, syy = 0.0, 0.0, 0.0
    for i in range(P.shape[0]):
        if mask[i]:
            q0, q1 = P[i, 0] - m0, P[i, 1] - m1
            sxx += q0 * q0
            sxy += q0 * q1
            syy += q1 * q1
    return k, m0, m1, 0.5 * math.atan2(2.0 * sxy, sxx - syy)


@jit
def boundary(labels, ray, uv):
    """Midpoints of consecutive crossings on one ray (ordered by their distance from the
    crossings' mean) whose planes differ (both labelled): (M, 2), and the index pairs."""
    n = uv.shape[0]
    mu0, mu1 = _centroid(uv)
    key = np.empty(n)
    for i in range(n):
        key[i] = math.hypot(uv[i, 0] - mu0, uv[i, 1] - mu1)
    # np.lexsort((key, ray)): by ray, then by key, stable. The crossings come grouped by
    # ray in ray order: then a stable insertion sort of each group gives the same order
    grouped = True
    for i in range(1, n):
        if ray[i] < ray[i - 1]:
            grouped = False
            break
    if grouped:
        order = np.arange(n)
        s = 0
        while s < n:
            e = s + 1
            while e < n and ray[e] == ray[s]:
                e += 1
            for i in range(s + 1, e):
                t = order[i]
                j = i - 1
                while j >= s and key[order[j]] > key[t]:
                    order[j + 1] = order[j]
                    j -= 1
                order[j + 1] = t
            s = e
    else:
        o1 = np.argsort(key, kind="mergesort")
        order = o1[np.argsort(ray[o1], kind="mergesort")]
    lo = np.empty(n, np.int64)
    hi = np.empty(n, np.int64)
    m = 0
    for q in range(n - 1):
        a, b = order[q], order[q + 1]
        if ray[a] == ray[b] and labels[a] >= 0 and labels[b] >= 0 and labels[a] != labels[b]:
            lo[m], hi[m] = a, b
            m += 1
    mid = np.empty((m, 2))
    for q in range(m):
        mid[q, 0] = (uv[lo[q], 0] + uv[hi[q], 0]) / 2
        mid[q, 1] = (uv[lo[q], 1] + uv[hi[q], 1]) / 2
    return mid, lo[:m], hi[:m]


@jit
def separated(side, labels, clip):
    """Does the image line (signed distances `side`) separate the two planes' points: the
    medians of both sides' (beyond `clip`) of opposite signs, ≥ 90 % of each on its side."""
    na, nb = 0, 0
    for i in range(side.shape[0]):
        if abs(side[i]) > clip:
            if labels[i] == 0:
                na += 1
            elif labels[i] == 1:
                nb += 1
    if na < 3 or nb < 3:
        return False
    sa = np.empty(na)
    sb = np.empty(nb)
    na, nb = 0, 0
    for i in range(side.shape[0]):
        if abs(side[i]) > clip:
            if labels[i] == 0:
                sa[na] = side[i]
                na += 1
            elif labels[i] == 1:
                sb[nb] = side[i]
                nb += 1
    ma = np.median(sa)
    if ma * np.median(sb) >= 0:
        return False
    sgn = np.sign(ma)
    ka, kb = 0, 0
    for v in sa:
        ka += np.sign(v) == sgn
    for v in sb:
        kb += np.sign(v) == -sgn
    return ka / na >= 0.9 and kb / nb >= 0.9


@jit(inline="always")
def _cone_xyz(Kinv, u, v, c2, o, a, oa, oo, s_hint):
    """The camera ray through pixel (u, v) (d = K⁻¹(u, v, 1)) meets the cone of cos²α = c2
    (apex o, unit axis a): ((s·d − o)·a)² = c2·|s·d − o|²; the root nearer `s_hint`.
    Returns (valid: a real point in front of camera and laser, X = s·d)."""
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
    x, y, z = s * d0, s * d1, s * d2
    ahead = (x - o[0]) * a[0] + (y - o[1]) * a[1] + (z - o[2]) * a[2]
    return valid and s > 0 and ahead > 0, x, y, z


@jit
def cone_points(Kinv, uv, c2, o, a, s_hint):
    """Each pixel uv (N, 2) on the cone of cos²α = c2[i], the root nearer s_hint[i]: the
    points X (N, 3) and their validity (`_cone_xyz`)."""
    n = uv.shape[0]
    X = np.empty((n, 3))
    ok = np.empty(n, np.bool_)
    oa = o[0] * a[0] + o[1] * a[1] + o[2] * a[2]
    oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
    for i in range(n):
        ok[i], X[i, 0], X[i, 1], X[i, 2] = _cone_xyz(Kinv, uv[i, 0], uv[i, 1], c2[i], o, a,
                                                    oa, oo, s_hint[i])
    return X, ok


@jit(inline="always")
def _point_g(Kinv, u, v, cx, cy, c2, o, a, oa, oo, s_hint, max_g):
    """`_cone_xyz` of pixel (u, v) and its depth sensitivity g: the distance between the
    points of (u, v) ± ½r̂ (r̂: the unit ray from the ring centre (cx, cy)), in metres per
    pixel along the ray. Returns (g, valid: all three real and g ≤ max_g, x, y, z): values,
    not a row written in place (a row view per point costs a reference count each)."""
    r0, r1 = u - cx, v - cy
    ln = max(math.sqrt(r0 * r0 + r1 * r1), 1e-9)
    r0, r1 = r0 / ln, r1 / ln
    v0, x, y, z = _cone_xyz(Kinv, u, v, c2, o, a, oa, oo, s_hint)
    v1, p0, p1, p2 = _cone_xyz(Kinv, u + 0.5 * r0, v + 0.5 * r1, c2, o, a, oa, oo, s_hint)
    v2, m0, m1, m2 = _cone_xyz(Kinv, u - 0.5 * r0, v - 0.5 * r1, c2, o, a, oa, oo, s_hint)
    e0, e1, e2 = p0 - m0, p1 - m1, p2 - m2
    g = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    return g, v0 and v1 and v2 and g <= max_g, x, y, z


@jit
def triangulate_g(Kinv, uv, centre, c2, o, a, s_hint, max_g):
    """Each crossing uv (N, 2) on the cone of cos²α = c2[i]: its point X (N, 3), its depth
    sensitivity g (N,) (`_point_g`) and its validity. The points go to contiguous columns
    first (the loop then vectorises: 2× faster), then into X."""
    n = uv.shape[0]
    X = np.empty((n, 3))
    g = np.empty(n)
    ok = np.empty(n, np.bool_)
    xs, ys, zs = np.empty(n), np.empty(n), np.empty(n)
    oa = o[0] * a[0] + o[1] * a[1] + o[2] * a[2]
    oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
    cx, cy = centre[0], centre[1]
    for i in range(n):
        g[i], ok[i], xs[i], ys[i], zs[i] = _point_g(Kinv, uv[i, 0], uv[i, 1], cx, cy, c2[i],
                                                     o, a, oa, oo, s_hint, max_g)
    for i in range(n):
        X[i, 0], X[i, 1], X[i, 2] = xs[i], ys[i], zs[i]
    return X, g, ok


@jit
def compact(ok, X, g, uv, ring, ray, rank, count):
    """The valid crossings only (ok (N,) true): X, g, uv, ring, ray, rank, count in one
    pass (the same rows as numpy's boolean indexing of each)."""
    k = 0
    for i in range(ok.shape[0]):
        k += ok[i]
    Xo, go, uvo = np.empty((k, 3)), np.empty(k), np.empty((k, 2))
    ringo, rayo = np.empty(k, ring.dtype), np.empty(k, ray.dtype)
    ranko, counto = np.empty(k, rank.dtype), np.empty(k, count.dtype)
    k = 0
    for i in range(ok.shape[0]):
        if ok[i]:
            Xo[k, 0], Xo[k, 1], Xo[k, 2] = X[i, 0], X[i, 1], X[i, 2]
            go[k] = g[i]
            uvo[k, 0], uvo[k, 1] = uv[i, 0], uv[i, 1]
            ringo[k], rayo[k], ranko[k], counto[k] = ring[i], ray[i], rank[i], count[i]
            k += 1
    return Xo, go, uvo, ringo, rayo, ranko, counto


@jit
def all_readings(Kinv, uv, centre, c2tab, ring, rank, count, X0, g0, o, a, s_hint, max_g):
    """Each crossing triangulated with each of its three ring readings — its label `ring`
    (points X0, g0 already), its rank from the ray's inner end, and from its outer end
    (rank + R − count) — each computed once: Xa (N, 3, 3), ga (N, 3) (inf: the reading is
    not a ring or its point is invalid) and the readings (N, 3), clipped to 0..R−1."""
    n = uv.shape[0]
    R = c2tab.shape[0]
    Xa = np.empty((n, 3, 3))
    ga = np.empty((n, 3))
    La = np.empty((n, 3), np.int64)
    oa = o[0] * a[0] + o[1] * a[1] + o[2] * a[2]
    oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
    for i in range(n):
        for j in range(3):
            c = ring[i] if j == 0 else (rank[i] if j == 1 else rank[i] + R - count[i])
            lab = min(max(c, 0), R - 1)
            La[i, j] = lab
            if lab == ring[i]:
                Xa[i, j, 0], Xa[i, j, 1], Xa[i, j, 2] = X0[i, 0], X0[i, 1], X0[i, 2]
                gg, ok = g0[i], True
            else:
                gg, ok, Xa[i, j, 0], Xa[i, j, 1], Xa[i, j, 2] = _point_g(
                    Kinv, uv[i, 0], uv[i, 1], centre[0], centre[1], c2tab[lab], o, a, oa, oo,
                    s_hint, max_g)
            ga[i, j] = gg if ok and 0 <= c < R else np.inf
    return Xa, ga, La


@jit
def every_reading(Kinv, uv, centre, c2tab, ring, X0, g0, o, a, s_hint, max_g):
    """Each crossing triangulated as each ring 0..R−1 (its label's point X0, g0 reused):
    Xa (N, R, 3), ga (N, R) (inf: invalid) and the readings (N, R)."""
    n = uv.shape[0]
    R = c2tab.shape[0]
    Xa = np.empty((n, R, 3))
    ga = np.empty((n, R))
    La = np.empty((n, R), np.int64)
    oa = o[0] * a[0] + o[1] * a[1] + o[2] * a[2]
    oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
    for i in range(n):
        for k in range(R):
            La[i, k] = k
            if k == ring[i]:
                Xa[i, k, 0], Xa[i, k, 1], Xa[i, k, 2] = X0[i, 0], X0[i, 1], X0[i, 2]
                ga[i, k] = g0[i]
                continue
            gg, ok, Xa[i, k, 0], Xa[i, k, 1], Xa[i, k, 2] = _point_g(
                Kinv, uv[i, 0], uv[i, 1], centre[0], centre[1], c2tab[k], o, a, oa, oo,
                s_hint, max_g)
            ga[i, k] = gg if ok else np.inf
    return Xa, ga, La


@jit
def parallel_offset(Xa, ga, nn, c, tol, min_off):
    """The offset δ of the plane n·x = c + δ parallel to A that the most crossings fit with
    some reading, |δ| ≥ min_off (a step): each reading of each crossing that fits no reading
    of A votes for its offset (bins of tol × the median g, a crossing once per bin); the
    best three adjacent bins, refined to the median of their votes. Returns (δ, support)."""
    n, R = ga.shape
    gs = np.empty(n * R)
    m = 0
    for i in range(n):
        for k in range(R):
            if math.isfinite(ga[i, k]):
                gs[m] = ga[i, k]
                m += 1
    if m == 0:
        return 0.0, 0
    w = tol * np.median(gs[:m])
    off = np.empty(n * R)
    who = np.empty(n * R, np.int64)
    m = 0
    for i in range(n):
        fits_a = False
        for k in range(R):
            if math.isfinite(ga[i, k]):
                d = Xa[i, k, 0] * nn[0] + Xa[i, k, 1] * nn[1] + Xa[i, k, 2] * nn[2] - c
                if abs(d) <= tol * ga[i, k]:
                    fits_a = True
        if fits_a:
            continue
        for k in range(R):
            if math.isfinite(ga[i, k]):
                d = Xa[i, k, 0] * nn[0] + Xa[i, k, 1] * nn[1] + Xa[i, k, 2] * nn[2] - c
                if abs(d) >= min_off:
                    off[m] = d
                    who[m] = i
                    m += 1
    if m == 0:
        return 0.0, 0
    lo = off[:m].min()
    nb = int((off[:m].max() - lo) / w) + 3
    if nb > 200000:
        return 0.0, 0
    cnt = np.zeros(nb, np.int64)
    last = np.full(nb, -1, np.int64)
    for q in range(m):
        b = int((off[q] - lo) / w)
        if last[b] != who[q]:
            cnt[b] += 1
            last[b] = who[q]
    best, bb = -1, 0
    for b in range(nb):
        s3 = cnt[b] + (cnt[b - 1] if b > 0 else 0) + (cnt[b + 1] if b + 1 < nb else 0)
        if s3 > best:
            best, bb = s3, b
    sel = np.empty(m)
    k = 0
    for q in range(m):
        b = int((off[q] - lo) / w)
        if abs(b - bb) <= 1:
            sel[k] = off[q]
            k += 1
    return np.median(sel[:k]), best


@jit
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


@jit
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
            Xs[k, 0], Xs[k, 1], Xs[k, 2] = X[i, 0], X[i, 1], X[i, 2]
            ws[k] = w[i]
            k += 1
    return fit_plane_w(Xs, ws)


@jit
def within(X, nn, c, tol):
    """|X·n − c| ≤ tol (per point: tol (N,))."""
    n = X.shape[0]
    out = np.empty(n, np.bool_)
    for i in range(n):
        out[i] = abs(X[i, 0] * nn[0] + X[i, 1] * nn[1] + X[i, 2] * nn[2] - c) <= tol[i]
    return out


@jit
def residual_cap(X, g, nn, c, uv, tol, n_dir, n_bins, kmin, kmax):
    """The part of the image beyond some line whose residuals to the plane n·x = c (px
    along the ray: (X·n − c)/g) are most significantly offset to one sign: for `n_dir`
    directions over 180°, the crossings' projections (about their centroid) binned in
    `n_bins` over ± their largest distance from it, every cap of kmin..kmax crossings from
    either end, scored z = |Σ r| / (σ √k) with σ the RMS residual of the crossings within
    `tol`. Returns (z, mean residual of the cap, σ, direction index, side (−1: the cap lies
    below the cut, +1: above), cut (along the direction, from the centroid)) of the best
    cap; z = 0 if none."""
    n = X.shape[0]
    r = np.empty(n)
    s2 = 0.0
    m = 0
    cu, cv = 0.0, 0.0
    for i in range(n):
        r[i] = (X[i, 0] * nn[0] + X[i, 1] * nn[1] + X[i, 2] * nn[2] - c) / g[i]
        if abs(r[i]) <= tol:
            s2 += r[i] * r[i]
            m += 1
        cu += uv[i, 0]
        cv += uv[i, 1]
    sig = math.sqrt(s2 / max(m, 1))
    best_z, best_mean, best_t, best_side, best_cut = 0.0, 0.0, -1, 0, 0.0
    if sig <= 0.0 or n == 0:
        return best_z, best_mean, sig, best_t, best_side, best_cut
    cu /= n
    cv /= n
    du = np.empty(n)
    dv = np.empty(n)
    rad = 0.0
    for i in range(n):
        du[i] = uv[i, 0] - cu
        dv[i] = uv[i, 1] - cv
        rad = max(rad, du[i] * du[i] + dv[i] * dv[i])
    rad = math.sqrt(rad) * (1.0 + 1e-9) + 1e-9
    width = 2.0 * rad / n_bins
    cnt = np.zeros(n_bins, np.int64)
    sm = np.zeros(n_bins)
    for t in range(n_dir):
        th = math.pi * t / n_dir
        ct, st = math.cos(th), math.sin(th)
        cnt[:] = 0
        sm[:] = 0.0
        for i in range(n):
            j = min(int((du[i] * ct + dv[i] * st + rad) / width), n_bins - 1)
            cnt[j] += 1
            sm[j] += r[i]
        for side in (-1, 1):
            k = 0
            tot = 0.0
            for jj in range(n_bins - 1):
                j = jj if side < 0 else n_bins - 1 - jj
                k += cnt[j]
                tot += sm[j]
                if k > kmax:
                    break
                if k >= kmin:
                    z = abs(tot) / (sig * math.sqrt(k))
                    if z > best_z:
                        best_z, best_mean, best_t, best_side = z, tot / k, t, side
                        best_cut = (jj + 1) * width - rad if side < 0 else \
                            (n_bins - 1 - jj) * width - rad
    return best_z, best_mean, sig, best_t, best_side, best_cut


@jit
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
        ia, ib, ic = idx[t, 0], idx[t, 1], idx[t, 2]
        a0, a1, a2 = X[ia, 0], X[ia, 1], X[ia, 2]
        u0, u1, u2 = X[ib, 0] - a0, X[ib, 1] - a1, X[ib, 2] - a2
        v0, v1, v2 = X[ic, 0] - a0, X[ic, 1] - a1, X[ic, 2] - a2
        c0, c1, c2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
        ln = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        if ln > 1e-12:
            nr[k, 0], nr[k, 1], nr[k, 2] = c0 / ln, c1 / ln, c2 / ln
            off[k] = nr[k, 0] * a0 + nr[k, 1] * a1 + nr[k, 2] * a2
            k += 1
    best = np.zeros(n, np.bool_)
    if k == 0:
        return best
    tol = tol_px * g
    # the subsample as contiguous columns and a branch-free count: the compiler vectorises
    # the scoring loop (the same products and sums per point, so the same counts)
    m = (n + stride - 1) // stride
    xs, ys, zs, ts = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    for j in range(m):
        i = j * stride
        xs[j], ys[j], zs[j], ts[j] = X[i, 0], X[i, 1], X[i, 2], tol[i]
    top, h = -1, 0
    for t in range(k):
        n0, n1, n2, o = nr[t, 0], nr[t, 1], nr[t, 2], off[t]
        cnt = 0
        for j in range(m):
            cnt += abs(xs[j] * n0 + ys[j] * n1 + zs[j] * n2 - o) <= ts[j]
        if cnt > top:
            top, h = cnt, t
    best = within(X, nr[h], off[h], tol)
    for _ in range(2):
        if best.sum() < 3:
            break
        nn, cc = fit_plane_masked(X, w, best)
        best = within(X, nn, cc, tol)
    return best


@jit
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


@jit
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
            j = k[i]
            Xs[n, 0], Xs[n, 1], Xs[n, 2] = Xa[i, j, 0], Xa[i, j, 1], Xa[i, j, 2]
            gg = ga[i, j]
            ws[n] = 1 / gg ** 2
            n += 1
    return fit_plane_w(Xs, ws)


@jit
def two_planes(Xa, ga, na, ca, nb, cb, tol, rounds):
    """`rounds` times: every point to the nearer of planes A and B with its best reading
    (`best_label`), unless neither is within tol; both planes refitted on their points.
    Returns (ok, a, b, ka, kb, both, na, ca, nb, cb): ok false when a plane kept < 3
    points; the assignment is the last round's (`both`: the points within tol of both
    planes, given to the nearer), the planes refitted after it."""
    n = Xa.shape[0]
    a = np.zeros(n, np.bool_)
    b = np.zeros(n, np.bool_)
    both = np.zeros(n, np.bool_)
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
            both[i] = max(da[i], db[i]) <= tol
            cnt_a += a[i]
            cnt_b += b[i]
        if cnt_a < 3 or cnt_b < 3:
            return False, a, b, ka, kb, both, na, ca, nb, cb
        na, ca = _fit_readings(Xa, ga, a, ka)
        nb, cb = _fit_readings(Xa, ga, b, kb)
    return True, a, b, ka, kb, both, na, ca, nb, cb


@jit
def _bilinear(img, x, y):
    """Bilinear grey level of img at (x, y); −1 outside."""
    h, w = img.shape
    if not (0.0 <= x <= w - 1.0 and 0.0 <= y <= h - 1.0):
        return -1.0
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    fx, fy = x - x0, y - y0
    a = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    b = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return a * (1 - fy) + b * fy


@jit(inline="always")
def _md(j, n):
    """j mod n (n > 0, Python's sign convention) without a 64-bit division where j is
    within one period of [0, n) (the common case here: a division costs ~40 cycles)."""
    if 0 <= j < n:
        return j
    if n <= j < 2 * n:
        return j - n
    if -n <= j < 0:
        return j + n
    return j % n


@jit(inline="always")
def _fd(j, n):
    """j // n (floor, n > 0), as `_md`."""
    if 0 <= j < n:
        return 0
    if n <= j < 2 * n:
        return 1
    if -n <= j < 0:
        return -1
    return j // n


R2D = 180.0 / np.pi   # np.degrees(x) is x · (180/π)
STEP = 0.4      # px along a ring's curve (ring_ends)
HOLD = 2        # samples a stripe's end stays dark


@jit
def ring_ends(smooth, K, o, a, e1, e2, half_angles, pn, pc, line_point, line_dir, band,
              search, threshold, background, upper_sign):
    """Where the rings of the plane pn·x = pc end near an image line (vfd_hal/fusion/
    step_edge.py). Each ring's curve on the plane (cone ∩ plane, projected with K) is
    walked in STEP px steps where it runs within `band` px of the line (point, unit
    direction), from the plane's side (`upper_sign`: the sign of its points' signed
    distance to the line) to the other; at each step the brightest of five samples across
    the curve (±1 px). The stripe must be lit (> threshold) where the walk starts; its end
    is where it first falls below half way between its level there and the darkest sample
    beyond (staying below for HOLD steps), that dip at least 0.3 × the stripe's height above
    `background` (the lower side's stripe may fill much of the gap). The walk stops `search`
    px beyond the line; ends farther than that from the line are dropped. Returns (M, 2)."""
    nx, ny = -line_dir[1], line_dir[0]
    out = np.empty((4 * half_angles.shape[0] + 1, 2))
    m = 0
    prof = np.empty(4 * int(max(band, search) / STEP + 8) + 16)
    idx = np.empty(prof.shape[0], np.int64)
    no = pn[0] * o[0] + pn[1] * o[1] + pn[2] * o[2]
    for k in range(half_angles.shape[0]):
        ca, sa = math.cos(half_angles[k]), math.sin(half_angles[k])
        # the ring's image perimeter, roughly, for the step in ψ (STEP px)
        pts = np.empty((0, 2))
        nps = 64
        for it in range(2):
            pts = np.empty((nps, 2))
            ok = np.ones(nps, np.bool_)
            # cos, sin of ψ = 2π·i/nps by rotation (no trigonometry per sample)
            cr_, sr_ = math.cos(2 * np.pi / nps), math.sin(2 * np.pi / nps)
            cp, sp = 1.0, 0.0
            for i in range(nps):
                if i:
                    cp, sp = cp * cr_ - sp * sr_, sp * cr_ + cp * sr_
                dx = ca * a[0] + sa * (cp * e1[0] + sp * e2[0])
                dy = ca * a[1] + sa * (cp * e1[1] + sp * e2[1])
                dz = ca * a[2] + sa * (cp * e1[2] + sp * e2[2])
                den = pn[0] * dx + pn[1] * dy + pn[2] * dz
                t = (pc - no) / den if den != 0 else -1.0
                X0, X1, X2 = o[0] + t * dx, o[1] + t * dy, o[2] + t * dz
                if t <= 0 or X2 <= 1e-6:
                    ok[i] = False
                    pts[i, 0] = pts[i, 1] = 0.0
                    continue
                pts[i, 0] = (K[0, 0] * X0 + K[0, 1] * X1 + K[0, 2] * X2) / X2
                pts[i, 1] = (K[1, 1] * X1 + K[1, 2] * X2) / X2
            if not ok.all():
                break
            if it == 0:
                per = 0.0
                for i in range(nps):
                    j = _md(i + 1, nps)
                    per += math.hypot(pts[j, 0] - pts[i, 0], pts[j, 1] - pts[i, 1])
                nps = min(max(int(per / STEP) + 1, 64), 20000)
        if not ok.all():
            continue
        sd = np.empty(nps)
        for i in range(nps):
            sd[i] = (pts[i, 0] - line_point[0]) * nx + (pts[i, 1] - line_point[1]) * ny
        # the walks start on the plane's side, where the curve enters the band or, on a
        # stretch of that side that never leaves it, at the stretch's farthest point
        sg = sd * upper_sign
        run = np.full(nps, -1, np.int64)
        top = np.zeros(nps + 1)
        i0 = 0
        while i0 < nps and sg[i0] > 0:
            i0 += 1
        if i0 == nps:
            continue                     # the whole ring on the plane's side
        nrun = 0
        for q in range(1, nps + 1):
            i = _md(i0 + q, nps)
            if sg[i] > 0:
                if run[_md(i - 1, nps)] < 0:
                    nrun += 1
                run[i] = nrun - 1
                top[nrun - 1] = max(top[nrun - 1], sg[i])
        for i in range(nps):
            if run[i] < 0:
                continue
            cap = min(band, top[run[i]])
            for step in (1, -1):
                if not (sg[i] >= cap and sg[_md(i + step, nps)] < cap):
                    continue
                # walk until the curve leaves the band on the other side
                L = 0
                q = i
                good = True
                while L < prof.shape[0]:
                    qq = _md(q, nps)
                    qn, qp = _md(qq + 1, nps), _md(qq - 1, nps)
                    tx, ty = pts[qn, 0] - pts[qp, 0], pts[qn, 1] - pts[qp, 1]
                    tl = max(math.hypot(tx, ty), 1e-9)
                    cx, cy = -ty / tl, tx / tl
                    best = -1.0
                    for oo in range(-2, 3):
                        v = _bilinear(smooth, pts[qq, 0] + 0.5 * oo * cx,
                                      pts[qq, 1] + 0.5 * oo * cy)
                        if v < 0:
                            good = False
                        best = max(best, v)
                    prof[L] = best
                    idx[L] = qq
                    L += 1
                    if sd[qq] * upper_sign < -search:
                        break
                    q += step
                if not good or L < 8:
                    continue
                peak = prof[0]
                for z in range(min(4, L)):
                    peak = max(peak, prof[z])
                floor = peak
                for z in range(L):
                    floor = min(floor, prof[z])
                if prof[0] <= threshold or peak - floor < 0.3 * (peak - background):
                    continue
                level = 0.5 * (peak + floor)
                e = -1
                for z in range(1, L):
                    if prof[z] < level:
                        hold = True
                        for zz in range(z, min(z + HOLD, L)):
                            if prof[zz] >= level:
                                hold = False
                                break
                        if hold:
                            e = z
                        break
                if e < 1:
                    continue
                f = (prof[e - 1] - level) / max(prof[e - 1] - prof[e], 1e-9)
                pa_, pb_ = idx[e - 1], idx[e]
                x = pts[pa_, 0] + f * (pts[pb_, 0] - pts[pa_, 0])
                y = pts[pa_, 1] + f * (pts[pb_, 1] - pts[pa_, 1])
                if abs((x - line_point[0]) * nx + (y - line_point[1]) * ny) <= search \
                        and m < out.shape[0]:
                    out[m, 0], out[m, 1] = x, y
                    m += 1
    return out[:m].copy()


@jit
def split_line(uv, fa, fb, n_dirs, min_side):
    """The image line that best splits the crossings into one side on plane A and one on
    plane B, with no labels given: over `n_dirs` normal directions in [0, π) and every split
    between consecutive projections, the fewest points on the wrong side (on A's side but not
    fitting A (`fa` false), or on B's side but not fitting B); points fitting both planes
    count for neither, so ring aliasing (a reading of the other plane that fits too) does not
    pull the line. Each side must hold ≥ `min_side` points that fit its plane only. Ties:
    the widest gap between the two sides' projections. Returns (cost, point (2,), unit
    normal (2,)): points with (uv − point)·normal > 0 are on B's side; cost −1: no split."""
    n = uv.shape[0]
    tot_na = tot_nb = xa_tot = xb_tot = 0
    for i in range(n):
        tot_na += not fa[i]
        tot_nb += not fb[i]
        xa_tot += fa[i] and not fb[i]
        xb_tot += fb[i] and not fa[i]
    best_cost, best_gap = -1, -1.0
    best_pt = np.zeros(2)
    best_nrm = np.zeros(2)
    proj = np.empty(n)
    order = np.arange(n)
    for t in range(n_dirs):
        th = math.pi * t / n_dirs
        c, s = math.cos(th), math.sin(th)
        for i in range(n):
            proj[i] = uv[i, 0] * c + uv[i, 1] * s
        if t == 0:
            order = np.argsort(proj)
        else:
            # the previous direction's order is nearly sorted for this one (a small turn
            # swaps only points whose projections were close): an insertion sort is
            # near-linear where a fresh sort is n log n
            for k in range(1, n):
                o = order[k]
                v = proj[o]
                j = k - 1
                while j >= 0 and proj[order[j]] > v:
                    order[j + 1] = order[j]
                    j -= 1
                order[j + 1] = o
        na_lo = nb_lo = xa_lo = xb_lo = 0
        for k in range(1, n):
            i = order[k - 1]
            na_lo += not fa[i]
            nb_lo += not fb[i]
            xa_lo += fa[i] and not fb[i]
            xb_lo += fb[i] and not fa[i]
            gap = proj[order[k]] - proj[i]
            mid = 0.5 * (proj[order[k]] + proj[i])
            for flip in range(2):
                if flip == 0:       # A below the split, B above
                    cost = na_lo + (tot_nb - nb_lo)
                    ok = xa_lo >= min_side and xb_tot - xb_lo >= min_side
                else:
                    cost = nb_lo + (tot_na - na_lo)
                    ok = xb_lo >= min_side and xa_tot - xa_lo >= min_side
                if not ok:
                    continue
                if best_cost < 0 or cost < best_cost or (cost == best_cost and gap > best_gap):
                    best_cost, best_gap = cost, gap
                    sg = 1.0 if flip == 0 else -1.0
                    best_nrm[0], best_nrm[1] = sg * c, sg * s
                    best_pt[0], best_pt[1] = mid * c, mid * s
    return best_cost, best_pt, best_nrm


@jit
def ransac_line(P, tol, m):
    """Inlier mask of the line through two of the points P (M, 2) with the most points
    within tol (ties: the smaller summed distance, capped at tol), refined twice by total
    least squares (vfd_hal/fusion/triangulation._ransac_line). The pairs are all pairs of
    at most `m` of the points (every point where M ≤ m, else m evenly strided in P's
    order), scored on all M: O(m² M), where all pairs of the 150–280 boundary midpoints a
    step frame can have cost O(M³), 5–8 ms."""
    n = P.shape[0]
    best = np.ones(n, np.bool_)
    top = -np.inf
    found = False
    k = min(n, m)
    idx = np.empty(k, np.int64)
    for a in range(k):
        idx[a] = a if k == n else (a * (n - 1)) // (k - 1)
    for a in range(k):
        i = idx[a]
        for b in range(a + 1, k):
            j = idx[b]
            dx, dy = P[j, 0] - P[i, 0], P[j, 1] - P[i, 1]
            ln = math.hypot(dx, dy)
            if ln <= 1e-9:
                continue
            nx, ny = -dy / ln, dx / ln
            cnt = 0
            sd = 0.0
            for q in range(n):
                d = abs((P[q, 0] - P[i, 0]) * nx + (P[q, 1] - P[i, 1]) * ny)
                if d <= tol:
                    cnt += 1
                sd += min(d, tol)
            score = cnt - sd / (tol * n)
            if score > top:
                top, bi, bj, found = score, i, j, True
    if not found:
        return best
    dx, dy = P[bj, 0] - P[bi, 0], P[bj, 1] - P[bi, 1]
    ln = math.hypot(dx, dy)
    nx, ny = -dy / ln, dx / ln
    for q in range(n):
        best[q] = abs((P[q, 0] - P[bi, 0]) * nx + (P[q, 1] - P[bi, 1]) * ny) <= tol
    for _ in range(2):
        k, mx, my, th = _masked_tls(P, best)      # th: the line's direction
        if k < 2:
            break
        nx, ny = -math.sin(th), math.cos(th)
        for q in range(n):
            best[q] = abs((P[q, 0] - mx) * nx + (P[q, 1] - my) * ny) <= tol
    return best


@jit
def best_pair_line(P, i, j, tol):
    """Index of the pair (i[q], j[q]) whose line through P[i], P[j] has the most points of
    P within tol, ties broken by the smaller summed inlier distance (the contour pipeline's
    RANSAC, vfd_hal/fusion/light.StructuredLightDetector.ransac_inliers); pairs closer than
    2 px fix no direction and are skipped. −1 if none."""
    n = P.shape[0]
    best, bq = -np.inf, -1
    for q in range(i.shape[0]):
        a, b = i[q], j[q]
        dx, dy = P[b, 0] - P[a, 0], P[b, 1] - P[a, 1]
        ln = math.hypot(dx, dy)
        if ln < 2.0:
            continue
        nx, ny = -dy / ln, dx / ln
        cnt = 0
        sd = 0.0
        for k in range(n):
            d = abs((P[k, 0] - P[a, 0]) * nx + (P[k, 1] - P[a, 1]) * ny)
            if d <= tol:
                cnt += 1
                sd += d
        score = cnt - sd / (tol * (n + 1))
        if score > best:
            best, bq = score, q
    return bq


@jit
def plane_labels(a, b, ka, kb, La, Xa):
    """The two-plane assignment as arrays: labels (0: A, 1: B, −1: neither), the ring read
    for each point, its point with that reading (N, 3), the counts of A and B and the number
    of distinct rings on each."""
    n = a.shape[0]
    R = 0
    for i in range(n):
        for j in range(La.shape[1]):
            R = max(R, La[i, j] + 1)
    labels = np.full(n, -1, np.int64)
    ring = np.empty(n, np.int64)
    P3 = np.empty((n, 3))
    seen = np.zeros((2, max(R, 1)), np.bool_)
    na = nb = 0
    for i in range(n):
        k = ka[i] if a[i] else kb[i]
        ring[i] = La[i, k]
        P3[i, 0], P3[i, 1], P3[i, 2] = Xa[i, k, 0], Xa[i, k, 1], Xa[i, k, 2]
        if a[i]:
            labels[i] = 0
            na += 1
            seen[0, ring[i]] = True
        elif b[i]:
            labels[i] = 1
            nb += 1
            seen[1, ring[i]] = True
    return labels, ring, P3, na, nb, seen[0].sum(), seen[1].sum()


@jit
def line_tls(P):
    """Total least-squares line through the points P (M ≥ 1, 2): their mean and the unit
    principal direction of their 2×2 scatter (closed form: half the angle of
    (sxx − syy, 2 sxy))."""
    _, m0, m1, th = _masked_tls(P, np.ones(P.shape[0], np.bool_))
    return np.array([m0, m1]), np.array([math.cos(th), math.sin(th)])


@jit
def line_scatter(q, m, d):
    """Of the points q (k, 2) about the line (m, unit d): the variance (rad²) of the
    least-squares direction, σ² / Σ tᵢ² (σ² the residual variance, k − 2 degrees of freedom;
    tᵢ the positions along the line from the points' centroid; inf with k < 3), and the
    points' span along the line (max − min of (q − m)·d)."""
    k = q.shape[0]
    if k == 0:
        return np.inf, 0.0
    nx, ny = -d[1], d[0]
    c0, c1 = _centroid(q)
    rr, tt = 0.0, 0.0
    lo, hi = np.inf, -np.inf
    for i in range(k):
        r = (q[i, 0] - m[0]) * nx + (q[i, 1] - m[1]) * ny
        t = (q[i, 0] - c0) * d[0] + (q[i, 1] - c1) * d[1]
        a = (q[i, 0] - m[0]) * d[0] + (q[i, 1] - m[1]) * d[1]
        rr += r * r
        tt += t * t
        lo, hi = min(lo, a), max(hi, a)
    var = np.inf if k < 3 else (rr / (k - 2)) / max(tt, 1e-12)
    return var, hi - lo


@jit
def signed_distances(P, m, nrm):
    """(P − m)·nrm per point of P (M, 2): signed distances to the line through m with unit
    normal nrm."""
    out = np.empty(P.shape[0])
    for i in range(P.shape[0]):
        out[i] = (P[i, 0] - m[0]) * nrm[0] + (P[i, 1] - m[1]) * nrm[1]
    return out


@jit
def wrong_side(P, labels, both, upper, m, nrm, margin):
    """(wrong, n_upper, n_lower): the points of P (M, 2) labelled `upper` more than `margin`
    behind the line through m with unit normal nrm (nrm points to the upper side), plus
    those of the other plane (label 0 or 1, not `upper`) more than `margin` in front of
    it, of those that fit only their own plane (`both` false); and the two planes' point
    counts."""
    w = nu = nl = 0
    for i in range(P.shape[0]):
        if labels[i] < 0 or both[i]:
            continue
        r = (P[i, 0] - m[0]) * nrm[0] + (P[i, 1] - m[1]) * nrm[1]
        if labels[i] == upper:
            nu += 1
            w += r < -margin
        else:
            nl += 1
            w += r > margin
    return w, nu, nl


@jit
def rms_distance(P, m, nrm):
    """The root mean square of the signed distances of P (M ≥ 1, 2) to the line through m
    with unit normal nrm."""
    s = 0.0
    for i in range(P.shape[0]):
        r = (P[i, 0] - m[0]) * nrm[0] + (P[i, 1] - m[1]) * nrm[1]
        s += r * r
    return math.sqrt(s / P.shape[0])


@jit
def median_distance(P, labels, label, m, nrm):
    """The median signed distance of the points of P (M, 2) labelled `label` to the line
    through m with unit normal nrm (nan if none is)."""
    k = 0
    for i in range(P.shape[0]):
        k += labels[i] == label
    r = np.empty(k)
    k = 0
    for i in range(P.shape[0]):
        if labels[i] == label:
            r[k] = (P[i, 0] - m[0]) * nrm[0] + (P[i, 1] - m[1]) * nrm[1]
            k += 1
    return np.median(r) if k else np.nan


@jit
def grey_median(img, step):
    """The median grey level of a mono8 image from every `step`-th pixel of every
    `step`-th row: the first level whose cumulative count reaches half of them."""
    hist = np.zeros(256, np.int64)
    h, w = img.shape
    for y in range(0, h, step):
        for x in range(0, w, step):
            hist[img[y, x]] += 1
    total = 0
    for v in range(256):
        total += hist[v]
    half = 0.5 * total
    cum = 0
    for v in range(256):
        cum += hist[v]
        if cum >= half:
            return v
    return 255


@jit
def segment(q0, d, uv, side, clip):
    """The extent along the line (point q0, unit direction d) of the crossings within clip
    of it (all crossings if fewer than two are): its two end points."""
    n = uv.shape[0]
    near = 0
    for i in range(n):
        near += abs(side[i]) <= clip
    q0d = q0[0] * d[0] + q0[1] * d[1]
    lo, hi = np.inf, -np.inf
    for i in range(n):
        if near >= 2 and abs(side[i]) > clip:
            continue
        t = uv[i, 0] * d[0] + uv[i, 1] * d[1] - q0d
        lo, hi = min(lo, t), max(hi, t)
    return (np.array([q0[0] + lo * d[0], q0[1] + lo * d[1]]),
            np.array([q0[0] + hi * d[0], q0[1] + hi * d[1]]))


@jit
def crease_line(na, ca, nb, cb, P3, labels, ray, uv, K, clip):
    """The planes' intersection (a point x0 nearest the labelled points' mean along it, the
    unit direction u = na × nb), projected with K: (status, x0, u, p1, p2, residual px of
    the boundary midpoints); status 1: the line is not in front of the camera, 2: it does
    not separate the planes' points (`separated`)."""
    u = np.array([na[1] * nb[2] - na[2] * nb[1], na[2] * nb[0] - na[0] * nb[2],
                  na[0] * nb[1] - na[1] * nb[0]])
    u /= math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    m = np.zeros(3)
    k = 0
    for i in range(labels.shape[0]):
        if labels[i] >= 0:
            m += P3[i]
            k += 1
    m /= max(k, 1)
    A = np.empty((3, 3))
    A[0], A[1], A[2] = na, nb, u
    x0 = np.linalg.solve(A, np.array([ca, cb, u[0] * m[0] + u[1] * m[1] + u[2] * m[2]]))
    z = np.zeros(2)
    xa, xb = x0 - 0.01 * u, x0 + 0.01 * u
    if x0[2] <= 0 or xa[2] <= 0 or xb[2] <= 0:
        return 1, x0, u, z, z, 0.0
    qa = np.array([(K[0, 0] * xa[0] + K[0, 1] * xa[1] + K[0, 2] * xa[2]) / xa[2],
                   (K[1, 1] * xa[1] + K[1, 2] * xa[2]) / xa[2]])
    qb = np.array([(K[0, 0] * xb[0] + K[0, 1] * xb[1] + K[0, 2] * xb[2]) / xb[2],
                   (K[1, 1] * xb[1] + K[1, 2] * xb[2]) / xb[2]])
    d = qb - qa
    d /= math.hypot(d[0], d[1])
    nx, ny = -d[1], d[0]
    side = (uv[:, 0] - qa[0]) * nx + (uv[:, 1] - qa[1]) * ny
    if not separated(side, labels, clip):
        return 2, x0, u, z, z, 0.0
    mid, _, _ = boundary(labels, ray, uv)
    resid = np.nan
    if mid.shape[0]:
        acc = 0.0
        for q in range(mid.shape[0]):
            r = (mid[q, 0] - qa[0]) * nx + (mid[q, 1] - qa[1]) * ny
            acc += r * r
        resid = math.sqrt(acc / mid.shape[0])
    p1, p2 = segment(qa, d, uv, side, clip)
    return 0, x0, u, p1, p2, resid


@jit
def _plane_of_moments(W, S, Q, ref):
    """The weighted least-squares plane n·x = c of points given by their moments about
    `ref`: Σw, Σw·x, Σw·x·xᵀ (upper triangle)."""
    m = S / W
    C = np.empty((3, 3))
    for a in range(3):
        for b in range(a, 3):
            C[a, b] = Q[a, b] / W - m[a] * m[b]
            C[b, a] = C[a, b]
    _, vec = np.linalg.eigh(C)
    nn = np.ascontiguousarray(vec[:, 0])
    return nn, nn[0] * (m[0] + ref[0]) + nn[1] * (m[1] + ref[1]) + nn[2] * (m[2] + ref[2])


@jit
def side_planes(uv, P3, w, labels, q0, d, K, rounds, min_points, min_cos):
    """A crease's planes refitted by the *sides* of its image line (through q0, unit d),
    `rounds` times (vfd_hal/fusion/triangulation._side_refine): the points of `labels` ≥ 0
    on the side where most of label 1 lies form plane B, the others A, both refitted
    (weights w); their intersection, projected with K, is the next line. Stops when a side
    holds fewer than `min_points`, the normals agree better than `min_cos` (|na·nb| above
    it: no crease) or the line is not in front of the camera. Returns (rounds done, na, ca,
    nb, cb, labels) of the last round done (the inputs' labels if none)."""
    n = uv.shape[0]
    lab = labels.copy()
    new = labels.copy()
    na = np.zeros(3)
    nb = np.zeros(3)
    ca = cb = 0.0
    done = 0
    qx, qy, dx, dy = q0[0], q0[1], d[0], d[1]
    ref = np.zeros(3)
    for i in range(n):
        if labels[i] >= 0:
            ref[:] = P3[i]
            break
    for _ in range(rounds):
        pos, neg = 0, 0
        for i in range(n):
            if lab[i] == 1:
                if (uv[i, 0] - qx) * -dy + (uv[i, 1] - qy) * dx > 0:
                    pos += 1
                else:
                    neg += 1
        b_pos = pos > neg
        # one pass: each point's side, and the weighted moments of both sides (about the
        # first point: no cancellation in the covariance)
        cnt_a, cnt_b = 0, 0
        W = np.zeros(2)
        S = np.zeros((2, 3))
        Q = np.zeros((2, 3, 3))
        m = np.zeros(3)
        for i in range(n):
            if lab[i] < 0:
                continue
            on_pos = (uv[i, 0] - qx) * -dy + (uv[i, 1] - qy) * dx > 0
            k = 1 if on_pos == b_pos else 0
            new[i] = k
            cnt_b += k
            cnt_a += 1 - k
            x0_, x1_, x2_ = P3[i, 0] - ref[0], P3[i, 1] - ref[1], P3[i, 2] - ref[2]
            m[0] += x0_
            m[1] += x1_
            m[2] += x2_
            wi = w[i]
            W[k] += wi
            S[k, 0] += wi * x0_
            S[k, 1] += wi * x1_
            S[k, 2] += wi * x2_
            Q[k, 0, 0] += wi * x0_ * x0_
            Q[k, 0, 1] += wi * x0_ * x1_
            Q[k, 0, 2] += wi * x0_ * x2_
            Q[k, 1, 1] += wi * x1_ * x1_
            Q[k, 1, 2] += wi * x1_ * x2_
            Q[k, 2, 2] += wi * x2_ * x2_
        if cnt_a < min_points or cnt_b < min_points:
            break
        m = m / (cnt_a + cnt_b) + ref
        ta, sa = _plane_of_moments(W[0], S[0], Q[0], ref)
        tb, sb = _plane_of_moments(W[1], S[1], Q[1], ref)
        if abs(ta[0] * tb[0] + ta[1] * tb[1] + ta[2] * tb[2]) > min_cos:
            break
        u = np.array([ta[1] * tb[2] - ta[2] * tb[1], ta[2] * tb[0] - ta[0] * tb[2],
                      ta[0] * tb[1] - ta[1] * tb[0]])
        u /= math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        A = np.empty((3, 3))
        A[0], A[1], A[2] = ta, tb, u
        x0 = np.linalg.solve(A, np.array([sa, sb, u[0] * m[0] + u[1] * m[1] + u[2] * m[2]]))
        xa, xb = x0 - 0.01 * u, x0 + 0.01 * u
        if x0[2] <= 0 or xa[2] <= 0 or xb[2] <= 0:
            break
        pax = (K[0, 0] * xa[0] + K[0, 1] * xa[1] + K[0, 2] * xa[2]) / xa[2]
        pay = (K[1, 1] * xa[1] + K[1, 2] * xa[2]) / xa[2]
        pbx = (K[0, 0] * xb[0] + K[0, 1] * xb[1] + K[0, 2] * xb[2]) / xb[2]
        pby = (K[1, 1] * xb[1] + K[1, 2] * xb[2]) / xb[2]
        ln = math.hypot(pbx - pax, pby - pay)
        if ln <= 0.0:
            break
        qx, qy, dx, dy = pax, pay, (pbx - pax) / ln, (pby - pay) / ln
        na, ca, nb, cb = ta, sa, tb, sb
        lab[:] = new
        done += 1
    return done, na, ca, nb, cb, lab


@jit
def separating_line(uv, labels, iters):
    """A line between the image points of labels 0 and 1 (−1: ignored): class-balanced
    logistic regression with a small ridge (Newton steps on centred, scaled coordinates).
    Returns (ok, point (2,), unit direction (2,))."""
    n = uv.shape[0]
    c0, c1 = 0, 0
    mx, my = 0.0, 0.0
    for i in range(n):
        if labels[i] == 0:
            c0 += 1
        elif labels[i] == 1:
            c1 += 1
        if labels[i] >= 0:
            mx += uv[i, 0]
            my += uv[i, 1]
    if c0 < 3 or c1 < 3:
        return False, np.zeros(2), np.zeros(2)
    mx, my = mx / (c0 + c1), my / (c0 + c1)
    sc = 0.0
    for i in range(n):
        if labels[i] >= 0:
            sc += (uv[i, 0] - mx) ** 2 + (uv[i, 1] - my) ** 2
    sc = math.sqrt(sc / (c0 + c1)) + 1e-9
    wt0, wt1 = 0.5 / c0, 0.5 / c1
    w = np.zeros(3)
    for _ in range(iters):
        G = np.zeros(3)
        H = np.zeros((3, 3))
        for i in range(n):
            if labels[i] < 0:
                continue
            x0, x1 = (uv[i, 0] - mx) / sc, (uv[i, 1] - my) / sc
            z = w[0] * x0 + w[1] * x1 + w[2]
            pr = 1.0 / (1.0 + math.exp(-min(max(z, -30.0), 30.0)))
            y = 1.0 if labels[i] == 1 else 0.0
            cw = wt1 if labels[i] == 1 else wt0
            gr, hr = cw * (pr - y), cw * pr * (1 - pr)
            G[0] += gr * x0
            G[1] += gr * x1
            G[2] += gr
            H[0, 0] += hr * x0 * x0
            H[0, 1] += hr * x0 * x1
            H[0, 2] += hr * x0
            H[1, 1] += hr * x1 * x1
            H[1, 2] += hr * x1
            H[2, 2] += hr
        H[1, 0], H[2, 0], H[2, 1] = H[0, 1], H[0, 2], H[1, 2]
        for r in range(2):
            G[r] += 1e-3 * w[r]
            H[r, r] += 1e-3
        H[2, 2] += 1e-9
        w -= np.linalg.solve(H, G)
    ln = math.hypot(w[0], w[1])
    if ln < 1e-12:
        return False, np.zeros(2), np.zeros(2)
    nx, ny = w[0] / ln, w[1] / ln
    t = -w[2] / ln * sc
    return True, np.array([mx + t * nx, my + t * ny]), np.array([-ny, nx])


@jit
def contour_corners(pts, start, length, local, k, w, nms, excess_deg, h, wimg, border):
    """The contour pipeline's interest points (vfd_hal/fusion/light.StructuredLightDetector.
    corners), the same steps in loops: tangent angle θ_i of p[i+k] − p[i−k], turning
    Δ_i = θ[i+k] − θ[i−k] (wrapped), pre-screen against the turning's window mean (±w·k, by
    prefix sums as numpy's cumsum), the exact excess over the window's median (samples at
    offsets −w..w times k) for the candidates and their ±nms neighbours, non-maximum
    suppression along the contour (strict on one side), the image border. Indices along the
    contours wrap per contour (start, length, local index). Returns (indices, excess deg)."""
    n = pts.shape[0]
    th = np.empty(n)
    for i in range(n):
        a = start[i] + _md(local[i] + k, length[i])
        b = start[i] + _md(local[i] - k, length[i])
        th[i] = math.atan2(pts[a, 1] - pts[b, 1], pts[a, 0] - pts[b, 0])
    turn = np.empty(n)
    for i in range(n):
        a = start[i] + _md(local[i] + k, length[i])
        b = start[i] + _md(local[i] - k, length[i])
        turn[i] = (th[a] - th[b] + np.pi) % (2.0 * np.pi) - np.pi
    csum = np.zeros(n + 1)
    for i in range(n):
        csum[i + 1] = csum[i] + turn[i]
    W = w * k
    mask = np.zeros(n, np.bool_)
    any_c = False
    for i in range(n):
        L, s0 = length[i], start[i]
        tot = csum[s0 + L] - csum[s0]
        hi = local[i] + W + 1
        lo = local[i] - W
        ph = _fd(hi, L) * tot + csum[s0 + _md(hi, L)] - csum[s0]
        pl = _fd(lo, L) * tot + csum[s0 + _md(lo, L)] - csum[s0]
        mean = (ph - pl) / (2 * W + 1)
        if abs((turn[i] - mean) * R2D) > 0.5 * excess_deg:
            any_c = True
            for r in range(-nms, nms + 1):
                mask[s0 + _md(local[i] + r, L)] = True
    ex = np.zeros(n)
    if not any_c:
        return np.zeros(0, np.int64), np.zeros(0)
    win = np.empty(2 * w + 1)
    for i in range(n):
        if not mask[i]:
            continue
        # the window's median: insertion sort (a dozen values: cheaper than a quicksort)
        for j in range(2 * w + 1):
            v = turn[start[i] + _md(local[i] + (j - w) * k, length[i])]
            q = j - 1
            while q >= 0 and win[q] > v:
                win[q + 1] = win[q]
                q -= 1
            win[q + 1] = v
        ex[i] = abs((turn[i] - win[w]) * R2D)
    out = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        if not (mask[i] and ex[i] > excess_deg):
            continue
        keep = True
        for r in range(1, nms + 1):
            if not (ex[i] > ex[start[i] + _md(local[i] - r, length[i])]
                    and ex[i] >= ex[start[i] + _md(local[i] + r, length[i])]):
                keep = False
                break
        x, y = pts[i, 0], pts[i, 1]
        if keep and x >= border and y >= border and x <= wimg - 1 - border \
                and y <= h - 1 - border:
            out[m] = i
            m += 1
    return out[:m].copy(), ex[out[:m]]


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
        X0, g0, _ = triangulate_g(Kinv, uv, np.array([160.0, 120.0]), c2, o, a, 0.2, 1.0)
        r4 = np.array([0, 1, 2, 3])
        compact(np.array([True, False, True, True]), X0, g0, uv, r4, r4, r4, r4)
        all_readings(Kinv, uv, np.array([160.0, 120.0]), c2, r4, r4, np.full(4, 3), X0, g0,
                     o, a, 0.2, 1.0)
        c2r = np.cos(np.array([0.02, 0.03, 0.04])) ** 2
        Xe, ge, _ = every_reading(Kinv, uv, np.array([160.0, 120.0]), c2r, r4 % 3, X0, g0, o,
                                  a, 0.2, 1.0)
        parallel_offset(Xe, ge, np.array([0.0, 0.0, 1.0]), 0.2, 0.35, 1e-3)
        residual_cap(X0, g0, np.array([0.0, 0.0, 1.0]), 0.2, uv, 0.35, 4, 4, 1, 3)
        sq = np.array([[0.0, 0], [1, 0], [0, 1], [5, 0], [6, 0], [5, 1]])
        separating_line(sq, np.array([0, 0, 0, 1, 1, 1]), 3)
        P3 = np.column_stack((sq, np.array([0.2, 0.2, 0.2, 0.21, 0.22, 0.23])))
        side_planes(sq, P3, np.ones(6), np.array([0, 0, 0, 1, 1, 1]), np.array([3.0, 0.0]),
                    np.array([0.0, 1.0]), K, 2, 3, 0.999)
        ransac_line(sq, 1.0, 64)
        wrong_side(sq, np.array([0, 0, 0, 1, 1, 1]), np.zeros(6, np.bool_), 0, np.array([3.0, 0.0]),
                   np.array([-1.0, 0.0]), 0.5)
        split_line(sq, np.array([True, True, True, False, False, True]),
                   np.array([False, False, True, True, True, True]), 4, 1)
        cp = np.array([[0.0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [1, 2], [0, 2], [0, 1]] * 4)
        ci = np.arange(32)
        contour_corners(cp, ci * 0, ci * 0 + 32, ci, 3, 2, 2, 28.0, 240, 320, 0)
        lab6 = np.array([0, 0, 0, 1, 1, 1])
        P6 = np.column_stack([sq, np.full(6, 0.2)])
        crease_line(np.array([0.0, 0.0, 1.0]), 0.2, np.array([0.0, 0.6, 0.8]), 0.16, P6, lab6,
                    np.zeros(6, np.int64), sq * 10 + 100, K, 4.0)
        segment(np.zeros(2), np.array([1.0, 0.0]), sq, np.zeros(6), 4.0)
        bsel = np.array([True, True, True, False, False, False])
        Xe2 = np.stack([P6, P6], axis=1)
        plane_labels(bsel, ~bsel, np.zeros(6, np.int64), np.ones(6, np.int64),
                     np.zeros((6, 2), np.int64), Xe2)
        pi, pj = np.array([0, 1]), np.array([3, 4])
        best_pair_line(sq, pi, pj, 2.0)
        pi.flags.writeable = pj.flags.writeable = False       # light._pairs: read-only
        best_pair_line(sq, pi, pj, 2.0)
        X = np.array([[0.0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1.1]])
        w = np.ones(4)
        nn, c = fit_plane_w(X, w)
        within(X, nn, c, w)
        idx = np.array([[0, 1, 2], [1, 2, 3]])
        ransac_plane(X, w, w, 0.35, idx, 1)
        Xa = np.stack([X, X], axis=1)
        ga = np.ones((4, 2))
        best_label(Xa, ga, nn, c)
        mx = (160 + np.outer(np.cos(np.arange(8.0)), np.arange(0, 20, 0.5))).astype(np.float32)
        my = (120 + np.outer(np.sin(np.arange(8.0)), np.arange(0, 20, 0.5))).astype(np.float32)
        prof = np.zeros(mx.shape, np.uint8)
        prof[:, 10:12] = prof[:, 20:22] = 200
        prof[0, 30:32] = 200
        ph = np.arange(8.0) * (2 * np.pi / 8)
        # the ray tables are shared read-only arrays (triangulation._ray_tables): numba
        # types those apart from writable ones, so compile that variant here too
        ro = [t.copy() for t in (ph, np.cos(ph), np.sin(ph))]
        for t in ro:
            t.flags.writeable = False
        rtab = np.outer(np.cos(ph), np.arange(0, 20, 0.5))
        rtab.flags.writeable = False
        ray_maps(160.0, 120.0, rtab, rtab, 8)
        for tabs in ((ph, np.cos(ph), np.sin(ph)), ro):
            ray_crossings(prof, 70.0, 0.5, mx, my, 320, 240, *tabs, np.array([160.0, 120.0]),
                          2, 0.25)
        lab = np.array([0, 1, 0, 1])
        ray = np.array([0, 0, 1, 1])
        boundary(lab, ray, uv)
        separated(np.array([-5.0, -6, -7, 5, 6, 7]), np.array([0, 0, 0, 1, 1, 1]), 4.0)
        img = np.zeros((240, 320), np.uint8)
        ez = np.array([1.0, 0.0, 0.0])
        ring_ends(img, K, o, a, ez, np.cross(a, ez), np.array([0.02, 0.04]),
                  np.array([0.0, 0.0, 1.0]), 0.2, np.array([160.0, 120.0]),
                  np.array([0.0, 1.0]), 8.0, 6.0, 70.0, 20.0, 1.0)
        two_planes(Xa, ga, nn, c, nn, c + 0.01, 0.35, 1)
        m2, d2 = line_tls(sq)
        line_scatter(sq, m2, d2)
        signed_distances(sq, m2, d2)
        rms_distance(sq, m2, d2)
        median_distance(sq, lab6, 1, m2, d2)
        grey_median(img, 8)
        _warmed = True
