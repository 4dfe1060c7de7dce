"""Crease stage of the structured-light finder: triangulation of the rings (seeded renders
of the mock cell: f = 400 px, laser 0.10 m along image +y, standoff 0.20 m)."""

import cv2
import numpy as np
import pytest

from vfd_drivers.pa10.model import CAMERA_STANDOFF
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
from vfd_hal.fusion.triangulation import CreaseFinder, RingLaserCalibration, triangulate
from vfd_sim.render import mock_cell_intrinsics, mock_cell_laser, mock_ring_image

K = mock_cell_intrinsics().matrix()
LASER = mock_cell_laser()
CAL = RingLaserCalibration.create(LASER.offset_m, LASER.axis, LASER.half_angles_deg)
CFG = LightConfig(laser_offset_m=LASER.offset_m, laser_axis=LASER.axis, laser_side=(0.0, 1.0),
                  crease_check_breaks=True)


def detector(cfg: LightConfig = CFG) -> StructuredLightDetector:
    det = StructuredLightDetector(cfg)
    det.set_camera(K)
    return det


def smooth_and_binary(img):
    s = cv2.GaussianBlur(img, (3, 3), 0)
    return s, cv2.threshold(s, 70, 255, cv2.THRESH_BINARY)[1]


def test_cone_intersection_recovers_points_on_the_cone():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.02, 0.02, 50), rng.uniform(-0.02, 0.02, 50),
                         rng.uniform(0.18, 0.22, 50)])
    v = X - CAL.offset_m
    ang = np.arccos(v @ CAL.axis / np.linalg.norm(v, axis=1))
    keep = ang < CAL.half_angles_rad[-1]
    X, ang = X[keep], ang[keep]
    # put each point exactly on the cone of its nearest ring by rotating about the apex
    ring = np.argmin(np.abs(ang[:, None] - CAL.half_angles_rad[None, :]), axis=1)
    perp = v[keep] - (v[keep] @ CAL.axis)[:, None] * CAL.axis
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    th = CAL.half_angles_rad[ring]
    X = CAL.offset_m + 0.22 * (np.cos(th)[:, None] * CAL.axis + np.sin(th)[:, None] * perp)
    uv = (X @ K.T)[:, :2] / X[:, 2:3]
    # a camera ray through a cone meets it twice; the hint (here the true depth) picks one
    got, ok = triangulate(K, uv, ring, CAL, s_hint=X[:, 2])
    assert ok.all()
    assert np.abs(got - X).max() < 1e-9


@pytest.mark.parametrize("seed", range(4))
def test_flat_surface_points_lie_on_the_true_plane(seed):
    rng = np.random.default_rng(seed)
    img, _ = mock_ring_image("flat", seed=seed, camera_xy=tuple(rng.uniform(-2e-3, 2e-3, 2)),
                             yaw_deg=float(rng.uniform(0, 360)), noise_sigma=2.0)
    X, g, cr = CreaseFinder(CAL).points(*smooth_and_binary(img), K)
    dz = X[:, 2] - CAMERA_STANDOFF
    assert len(X) >= 500 and len(np.unique(cr.ray)) >= 80
    assert np.sqrt(np.mean(dz**2)) <= 0.2e-3          # measured ≈ 0.13 mm
    assert np.abs(dz).max() <= 0.6e-3


def test_crease_grid_uses_every_ring_reading():
    """A 45° crease compresses the rings on one side: read by rank alone, the outer
    crossings of the rays that lost a ring would be mislabelled; the stage reads each
    crossing from both ends of its ray and must split the points into two planes at the
    truth's angle (an independent figure: the planes' normals)."""
    img, _ = mock_ring_image("crease", edge_deg=90.0, crease_deg=45.0, seed=135, offset_m=0.004)
    det = detector()
    s, b = smooth_and_binary(img)
    fit = det.crease_finder.find(s, b, K)
    assert fit is not None and fit.kind == "crease"
    assert fit.angle_deg == pytest.approx(45.0, abs=2.0)
    assert (fit.labels >= 0).mean() >= 0.9


@pytest.mark.parametrize("crease_deg", [3.0, -3.0])
def test_three_degree_crease_is_below_the_resolution(crease_deg):
    img, _ = mock_ring_image("crease", edge_deg=90.0, crease_deg=crease_deg, seed=5,
                             offset_m=0.004)
    assert detector().detect(img).lines == []


@pytest.mark.parametrize(("crease_deg", "found"), [(5.0, False), (-5.0, True), (6.0, True),
                                                   (-6.0, True)])
def test_crease_near_the_resolution_is_found_in_place_or_not_at_all(crease_deg, found):
    # 5–6°: below the specification's 10°; the side refit of an intersection that did not
    # separate the planes' points finds them (5° and less were "flat" or no line before)
    img, truth = mock_ring_image("crease", edge_deg=90.0, crease_deg=crease_deg, seed=5,
                                 offset_m=0.004)
    lines = detector().detect(img).lines
    assert bool(lines) == found
    for ln in lines:
        d = (truth[1] - truth[0]) / np.linalg.norm(truth[1] - truth[0])
        off = max(abs(float(d[0] * (q - truth[0])[1] - d[1] * (q - truth[0])[0]))
                  for q in (ln.p1, ln.p2))
        ang = abs((ln.angle_deg - np.degrees(np.arctan2(d[1], d[0])) + 90) % 180 - 90)
        assert ln.kind == "crease" and off <= 2.0 and ang <= 2.0


@pytest.mark.parametrize("seed", range(10))
def test_no_line_on_flat_surface(seed):
    rng = np.random.default_rng(200 + seed)
    img, _ = mock_ring_image("flat", seed=seed, camera_xy=tuple(rng.uniform(-2e-3, 2e-3, 2)),
                             yaw_deg=float(rng.uniform(0.0, 360.0)), noise_sigma=4.0)
    trace: list[str] = []
    det = detector()
    assert det.detect(img).lines == []
    det.crease_finder.find(*smooth_and_binary(img), K, trace)
    assert trace and trace[0].startswith("flat")


@pytest.mark.parametrize("height_mm", [2, 3, -2, -3])
def test_surface_stage_calls_a_step_a_step(height_mm):
    """Two parallel planes at the step's height apart, not a crease."""
    for edge in (60, 90, 120):
        img, _ = mock_ring_image("step", edge_deg=edge, height_m=height_mm / 1000,
                                 seed=edge + abs(height_mm), offset_m=-0.006)
        s, b = smooth_and_binary(img)
        fit = detector().crease_finder.find(s, b, K)
        assert fit is not None and fit.kind == "step"
        assert fit.angle_deg <= 3.0
        # the upper plane is nearer the camera by the step height (both signs)
        assert abs(fit.step_m) == pytest.approx(abs(height_mm) / 1000, abs=0.5e-3)


def test_off_without_laser_or_camera():
    img, _ = mock_ring_image("crease", edge_deg=60.0, crease_deg=20.0, seed=1, offset_m=0.004)
    assert StructuredLightDetector().detect(img).lines == []            # no calibration
    assert StructuredLightDetector(CFG).detect(img).lines == []         # no K
    res = StructuredLightDetector(CFG).detect(img, K=K)                 # K at detect time
    assert len(res.lines) == 1 and res.lines[0].to_dict()["kind"] == "crease"


def test_bad_calibration_and_camera_are_rejected():
    with pytest.raises(ValueError, match="together"):
        LightConfig(laser_offset_m=(0.0, 0.1, 0.0))
    with pytest.raises(ValueError, match="half-angles"):
        RingLaserCalibration.create((0, 0.1, 0), (0, -0.4, 0.9), (1.0, 0.5))
    with pytest.raises(ValueError, match="zero"):
        RingLaserCalibration.create((0, 0.1, 0), (0, 0, 0), (0.77,))
    with pytest.raises(ValueError, match="3×3"):
        StructuredLightDetector(CFG).set_camera(np.eye(2))
    with pytest.raises(ValueError, match="surface stage needs"):
        StructuredLightDetector().crease_line(np.zeros((240, 320), np.uint8))


def _reference_crossings(smooth, binary, n_rings, p):
    """Stripe crossings ray by ray, the plain way (one remap per ray, runs by a Python scan):
    {ray: radii} of the rays with exactly `n_rings` runs, none cut by the image border."""
    from vfd_hal.fusion.triangulation import ring_centre
    c = ring_centre(binary)
    h, w = smooth.shape
    bx, by, bw, bh = cv2.boundingRect(binary)
    reach = max(np.hypot(x - c[0], y - c[1]) for x in (bx, bx + bw) for y in (by, by + bh)) + 2
    r = np.arange(0.0, min(reach, p.max_radius_px), p.ray_step_px)
    out = {}
    for k in range(p.n_rays):
        phi = k * (2 * np.pi / p.n_rays)
        mx = (c[0] + np.cos(phi) * r).astype(np.float32)[None]
        my = (c[1] + np.sin(phi) * r).astype(np.float32)[None]
        prof = cv2.remap(smooth, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)[0].astype(float)
        on = prof > p.threshold
        on[0] = on[-1] = False
        runs, j = [], 0
        while j < len(r):
            if on[j]:
                e = j
                while on[e]:
                    e += 1
                runs.append((j, e))
                j = e
            else:
                j += 1
        end_ok = all(1 <= mx[0, min(e, len(r) - 1)] <= w - 2 and
                     1 <= my[0, min(e, len(r) - 1)] <= h - 2 for _, e in runs)
        if len(runs) == n_rings and end_ok:
            wgt = prof - p.threshold
            out[k] = [float((wgt[a:e] * r[a:e]).sum() / wgt[a:e].sum()) for a, e in runs]
    return c, out


@pytest.mark.parametrize(("kind", "edge_deg"), [("crease", 30.0), ("crease", 120.0),
                                                ("step", 60.0), ("flat", 0.0)])
def test_vectorised_crossings_match_the_per_ray_reference(kind, edge_deg):
    from vfd_hal.fusion.triangulation import CreaseParams, ring_crossings
    img, _ = mock_ring_image(kind, edge_deg=edge_deg, seed=int(edge_deg) + 3)
    s, b = smooth_and_binary(img)
    p = CreaseParams()
    centre, ref = _reference_crossings(s, b, len(CAL.half_angles_rad), p)
    cr = ring_crossings(s, b, len(CAL.half_angles_rad), p)
    assert len(ref) >= 40                                  # most rays are complete
    for k, radii in ref.items():
        got = cr.uv[cr.ray == k]
        assert got.shape == (len(CAL.half_angles_rad), 2)
        assert (cr.ring[cr.ray == k] == np.arange(len(radii))).all()
        rad = np.hypot(*(got - centre).T)
        assert np.abs(rad - radii).max() < 1e-9


@pytest.mark.parametrize("edge_deg", [30, 90, 150])
def test_detect_gives_the_standalone_crease_line(edge_deg):
    """detect() hands its smoothed image and contours to the crease stage: the line must be
    exactly the one crease_line() finds on its own."""
    img, _ = mock_ring_image("crease", edge_deg=edge_deg, crease_deg=20.0, seed=edge_deg,
                             offset_m=0.004)
    det = detector()
    a, b = det.detect(img).lines, det.crease_line(img)
    assert len(a) == 1 and b is not None
    assert a[0].to_dict() == b.to_dict()


@pytest.mark.parametrize("n", [30, 150])
def test_interest_point_clusters_are_the_link_graph_components(n):
    rng = np.random.default_rng(n)
    P = rng.uniform(0, 320, (n, 2))
    T = rng.uniform(-np.pi / 2, np.pi / 2, n)
    det = StructuredLightDetector(LightConfig(link_angle_deg=30.0))
    got = det.cluster(P, T)
    # reference: union–find over the links (distance and θ criteria)
    parent = list(range(n))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i
    for i in range(n):
        for j in range(i + 1, n):
            dth = abs((T[i] - T[j] + np.pi / 2) % np.pi - np.pi / 2)
            if np.hypot(*(P[i] - P[j])) <= 25.0 and dth <= np.deg2rad(30.0):
                parent[root(i)] = root(j)
    comps: dict[int, list[int]] = {}
    for i in range(n):
        comps.setdefault(root(i), []).append(i)
    want = sorted(comps.values())
    assert sorted(g.tolist() for g in got) == want
    assert 1 < len(want) < n                                # some links, not all


def test_boundary_kernel_matches_a_lexsort():
    """The compiled boundary search (consecutive crossings of one ray, ordered by their
    distance from the crossings' mean, that change plane) against numpy's lexsort."""
    from vfd_hal.fusion import ring_kernels as rk
    rng = np.random.default_rng(0)
    for t in range(100):
        n = int(rng.integers(2, 300))
        ray = np.sort(rng.integers(0, 40, n))
        if t % 4 == 1:
            ray = rng.permutation(ray)                      # not grouped: the other path
        uv = rng.normal(size=(n, 2)) * 20
        labels = rng.integers(-1, 2, n)
        key = np.hypot(*(uv - uv.mean(0)).T)
        order = np.lexsort((key, ray))
        lo, hi = order[:-1], order[1:]
        chg = (ray[lo] == ray[hi]) & (labels[lo] >= 0) & (labels[hi] >= 0) & \
            (labels[lo] != labels[hi])
        mid, got_lo, got_hi = rk.boundary(labels, ray, uv)
        assert np.array_equal(got_lo, lo[chg]) and np.array_equal(got_hi, hi[chg])
        assert np.allclose(mid, (uv[lo[chg]] + uv[hi[chg]]) / 2)


def test_a_contours_area_is_its_moments_m00():
    """ring_centre filters the holes by cv2.contourArea and takes the centroid from
    cv2.moments: the two must agree exactly (both exact sums over integer vertices), for
    both chain approximations, on random seeded blobs with holes."""
    rng = np.random.default_rng(5)
    n = 0
    for k in range(60):
        noise = rng.random((120, 160)).astype(np.float32)
        img = (cv2.GaussianBlur(noise, (0, 0), 2 + k % 5) > 0.5).astype(np.uint8) * 255
        for mode in (cv2.CHAIN_APPROX_NONE, cv2.CHAIN_APPROX_SIMPLE):
            for c in cv2.findContours(img, cv2.RETR_CCOMP, mode)[0]:
                assert cv2.contourArea(c) == cv2.moments(c)["m00"]
                n += 1
    assert n > 1000


def test_ransac_line_with_many_points_finds_the_line_as_well_as_all_pairs():
    """ransac_line tries the pairs of at most `LINE_PAIR_POINTS` points (evenly strided), so
    a step frame's 150–280 boundary midpoints cost O(m² n), not O(n³): on seeded sets of a
    line (10–30 % of the points, 0.5 px noise) among uniform outliers it finds the line as
    well as all pairs do (mostly the very same inliers); with no more points than the cap
    it is all pairs."""
    from vfd_hal.fusion import ring_kernels as rk
    from vfd_hal.fusion.triangulation import LINE_PAIR_POINTS
    rng = np.random.default_rng(11)

    def error(P, inliers, th):                              # (angle °, offset px)
        m, d = rk.line_tls(P[inliers])
        nt = np.array([-np.sin(th), np.cos(th)])
        return np.degrees(np.arcsin(min(1.0, abs(d @ nt)))), abs((m - [160, 120]) @ nt)

    same = 0
    for t in range(40):
        n = int(rng.integers(LINE_PAIR_POINTS + 1, 300))
        k = int(n * rng.uniform(0.1, 0.3))
        th = rng.uniform(0, np.pi)
        s = rng.uniform(-60, 60, k)
        on = np.c_[160 + s * np.cos(th), 120 + s * np.sin(th)] + rng.normal(0, 0.5, (k, 2))
        order = rng.permutation(n)
        P = np.ascontiguousarray(np.r_[on, rng.uniform(0, 320, (n - k, 2))][order])
        got = rk.ransac_line(P, 2.0, LINE_PAIR_POINTS)
        every = rk.ransac_line(P, 2.0, n)
        assert (got & (order < k)).sum() >= 0.9 * k, t     # the line's points are found
        (a, o), (a_all, o_all) = error(P, got, th), error(P, every, th)
        assert a <= a_all + 0.5 and o <= o_all + 0.5, (t, a, a_all, o, o_all)
        same += np.array_equal(got, every)
    assert same >= 35
    P = rng.uniform(0, 100, (LINE_PAIR_POINTS, 2))
    assert np.array_equal(rk.ransac_line(P, 2.0, LINE_PAIR_POINTS), rk.ransac_line(P, 2.0, 10**6))
