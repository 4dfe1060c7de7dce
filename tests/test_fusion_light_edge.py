"""The surface stage near the ring pattern's edge: the rings' edge centre where no ring is
closed, the residual cap of a shallow crease that the flat test accepts, and the crease line
refitted by sides (vfd_hal/fusion/triangulation.py; docs/light.md)."""

import cv2
import numpy as np
import pytest

from vfd_hal.bench.light_family import cell_case, line_error
from vfd_hal.fusion import ring_kernels as rk
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
from vfd_hal.fusion.triangulation import gradient_centre


def _rings(centre, radii, shape=(240, 320), gap_deg=None, dark_side=False):
    """Concentric anti-aliased rings (8× supersampled by cv2's shift), 3 px thick, optionally
    each broken by a gap (no ring closed) and with the left half dimmed (a dark patch)."""
    img = np.full(shape, 30, np.uint8)
    s = 8
    c = (int(round(centre[0] * s)), int(round(centre[1] * s)))
    for r in radii:
        if gap_deg is None:
            cv2.circle(img, c, int(round(r * s)), 200, 3, cv2.LINE_AA, 3)
        else:
            cv2.ellipse(img, c, (int(round(r * s)),) * 2, 0, gap_deg, 360 - gap_deg, 200, 3,
                        cv2.LINE_AA, 3)
    if dark_side:
        img[:, : int(centre[0]) - 10] = (img[:, : int(centre[0]) - 10] * 0.3).astype(np.uint8)
    smooth = cv2.GaussianBlur(img, (3, 3), 0)
    return smooth, cv2.threshold(smooth, 70, 255, cv2.THRESH_BINARY)[1]


def test_gradient_centre_is_the_rings_centre_where_the_centroid_is_not():
    truth = np.array([161.3, 118.6])
    # open rings (no hole for the hole rule) and the left half too dark to pass the threshold
    smooth, binary = _rings(truth, (12, 22, 32, 42, 52), gap_deg=20, dark_side=True)
    rect = cv2.boundingRect(binary)
    m = cv2.moments(binary, True)
    centroid = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    assert np.hypot(*(centroid - truth)) > 8.0          # the stripes' centroid moved right
    got = gradient_centre(smooth, binary, centroid, rect)
    assert got is not None and np.hypot(*(got - truth)) < 0.7


def test_gradient_centre_needs_edges():
    z = np.zeros((40, 40), np.uint8)
    assert gradient_centre(z, z, np.array([20.0, 20.0]), (0, 0, 40, 40)) is None


def _cap_points(rng, n=800, offset=0.0, sigma=0.08):
    """Points of the plane z = 0.2 m seen along +z (g = 1e-4 m per px), image positions on a
    disc of radius 50 px; the ones beyond u > 40 px raised by `offset` px."""
    a = rng.uniform(0, 2 * np.pi, n)
    rad = 50 * np.sqrt(rng.uniform(0, 1, n))
    uv = np.column_stack([160 + rad * np.cos(a), 120 + rad * np.sin(a)])
    g = np.full(n, 1e-4)
    r_px = rng.normal(0.0, sigma, n) + offset * (uv[:, 0] - 160 > 40)
    X = np.column_stack([uv[:, 0] * 1e-3, uv[:, 1] * 1e-3, 0.2 + r_px * g])
    return X, g, uv, uv[:, 0] - 160 > 40


def test_residual_cap_finds_a_cap_offset_within_the_plane_tolerance():
    rng = np.random.default_rng(5)
    X, g, uv, truth = _cap_points(rng, offset=0.2)      # 0.2 px, under the 0.35 px tolerance
    assert 0.03 < truth.mean() < 0.1
    n = len(X)
    z, mean, sig, t, side, cut = rk.residual_cap(X, g, np.array([0.0, 0.0, 1.0]), 0.2, uv,
                                                 0.35, 24, 64, 12, int(0.15 * n))
    assert z > 12 and mean == pytest.approx(0.2, abs=0.05) and sig == pytest.approx(0.08, 0.2)
    th = np.pi * t / 24
    cap = side * ((uv - uv.mean(axis=0)) @ np.array([np.cos(th), np.sin(th)]) - cut) > 0
    assert np.count_nonzero(cap & truth) >= 0.8 * np.count_nonzero(truth)
    assert np.count_nonzero(cap & ~truth) <= 0.2 * np.count_nonzero(truth)


@pytest.mark.parametrize("seed", range(5))
def test_residual_cap_of_noise_alone_is_not_significant(seed):
    rng = np.random.default_rng(100 + seed)
    X, g, uv, _ = _cap_points(rng)
    z = rk.residual_cap(X, g, np.array([0.0, 0.0, 1.0]), 0.2, uv, 0.35, 24, 64, 12, 120)[0]
    assert 0 < z < 6          # the stage's threshold is 8 (CreaseParams.cap_z)


def _detect(case):
    cfg = LightConfig.for_geometry(case.K, case.laser_offset_m, case.laser_axis,
                                   case.half_angles_deg, (case.image.shape[1],
                                                          case.image.shape[0]))
    det = StructuredLightDetector(cfg)
    det.set_camera(case.K)
    return det.detect(case.image).lines


@pytest.mark.parametrize(("crease_deg", "offset_m"), [(10, 0.015), (-12, -0.015), (15, 0.015)])
def test_shallow_crease_at_the_pattern_edge_is_found(crease_deg, offset_m):
    # the mock cell's geometry; the far side is a cap of the two outer rings whose residuals
    # to one plane stay within the plane tolerance (a "flat" frame before the cap test)
    case = cell_case("crease", 7, 90.0, offset_m, crease_deg=crease_deg)
    lines = _detect(case)
    assert len(lines) == 1 and lines[0].kind == "crease"
    off, ang = line_error(lines[0].p1, lines[0].p2, case.truth)
    assert off <= 2.0 and ang <= 2.0


@pytest.mark.parametrize("seed", range(4))
def test_flat_at_the_cell_stays_flat(seed):
    case = cell_case("flat", 400 + seed, noise=4.0, renderer=("synth", "scene")[seed % 2])
    assert _detect(case) == []
