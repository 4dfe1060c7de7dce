"""Structured-light discontinuity finder on rendered ring images (seeded)."""

import numpy as np
import pytest

from tests.light_images import cell_detector, top_edge_px
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector, overlay, polyline_theta
from vfd_sim.render import (
    DEMO_LASER,
    DEMO_STANDOFF_M,
    SceneRenderer,
    demo_intrinsics,
    demo_ring_image,
    demo_surface,
    look_down_pose,
    mock_ring_image,
    project_points,
)


def zone_centre_px(surf, T_world_cam, K):
    """Truth for a step, in pixels: the middle of the discontinuity zone on the image, between
    the top edge (where the raised arcs end) and where the low arcs end (the bottom edge, or
    the boundary of the face's shadow when the laser is on the raised side)."""
    top = surf.line_points(0.05, z=surf.height_m)
    L = T_world_cam[:3, :3] @ np.asarray(DEMO_LASER.offset_m) + T_world_cam[:3, 3]
    if surf.signed_distance_to_line(L[0], L[1]) > 0:
        low = L + (top - L) * (L[2] / (L[2] - surf.height_m))    # shadow of the top edge
    else:
        low = surf.line_points(0.05, z=0.0)
    Tcw = np.linalg.inv(T_world_cam)
    return (project_points(K, Tcw, top) + project_points(K, Tcw, low)) / 2


def line_errors(line, truth):
    d = truth[1] - truth[0]
    d /= np.linalg.norm(d)
    off = max(abs(d[0] * (p - truth[0])[1] - d[1] * (p - truth[0])[0]) for p in (line.p1, line.p2))
    ta = np.degrees(np.arctan2(d[1], d[0])) % 180
    return off, abs((line.angle_deg - ta + 90) % 180 - 90)


@pytest.mark.parametrize("edge_deg", [30.0, 45.0, 60.0, 90.0, 135.0])
def test_step_line_within_2px_and_2deg(edge_deg):
    intr = demo_intrinsics()
    surf = demo_surface("step", edge_deg)
    T = look_down_pose(0, 0, DEMO_STANDOFF_M)
    img = SceneRenderer(intr, surf, laser=DEMO_LASER, noise_sigma=2.0).render(
        T, True, np.random.default_rng(int(edge_deg)))
    res = StructuredLightDetector().detect(img)
    assert len(res.lines) == 1
    off, ang = line_errors(res.lines[0], zone_centre_px(surf, T, intr.matrix()))
    assert off <= 2.0 and ang <= 2.0
    # the segment spans the crossed rings (outer ring diameter ≈ 2·f·tan(5.4°) ≈ 106 px)
    assert np.hypot(*(res.lines[0].p2 - res.lines[0].p1)) > 60


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_line_on_flat_surface(seed):
    img, truth = demo_ring_image(320, 240, "flat", seed=seed)
    res = StructuredLightDetector().detect(img)
    assert truth is None and res.lines == []
    assert len(res.polylines) >= 7            # the rings are seen, but none is broken


def test_arc_clipped_by_border_makes_no_interest_point():
    img, _ = demo_ring_image(320, 240, "flat", seed=0)
    shifted = np.full_like(img, 40)
    shifted[:, :-130] = img[:, 130:]          # rings now leave the image on the left
    res = StructuredLightDetector().detect(shifted)
    assert len(res.interest_points) == 0 and res.lines == []


def test_polyline_theta_of_thin_lines():
    for deg in (0.0, 30.0, 90.0, 135.0):
        a = np.deg2rad(deg)
        pts = np.outer(np.linspace(0, 40, 5), [np.cos(a), np.sin(a)])
        assert np.degrees(polyline_theta(pts)) % 180 == pytest.approx(deg, abs=1e-9)


def test_config_rejects_unknown_and_even_kernel():
    with pytest.raises(ValueError):
        LightConfig(treshold=70)
    with pytest.raises(ValueError):
        LightConfig(blur_ksize=4)


def test_overlay_is_bgr_and_marks_the_line():
    img, _ = demo_ring_image(320, 240, "step", edge_deg=60.0, seed=0)
    res = StructuredLightDetector().detect(img)
    ov = overlay(img, res)
    assert ov.shape == (240, 320, 3)
    mid = np.rint((res.lines[0].p1 + res.lines[0].p2) / 2).astype(int)
    assert tuple(ov[mid[1], mid[0]]) == (0, 255, 255)


def test_full_size_image():
    img, truth = demo_ring_image(752, 582, "step", edge_deg=60.0, seed=0)
    res = StructuredLightDetector().detect(img)
    assert len(res.lines) == 1
    assert line_errors(res.lines[0], truth)[1] <= 2.0


@pytest.mark.parametrize("seed", range(10))
def test_no_line_on_flat_surface_in_the_mock_cell(seed):
    rng = np.random.default_rng(seed)
    img, truth = mock_ring_image("flat", seed=seed, camera_xy=tuple(rng.uniform(-2e-3, 2e-3, 2)),
                                 yaw_deg=float(rng.uniform(0.0, 360.0)), noise_sigma=4.0)
    res = StructuredLightDetector().detect(img)
    assert truth is None and res.lines == [] and len(res.interest_points) == 0
    closed = [pl for pl in res.polylines if pl.closed]
    assert len(closed) == 7                   # the seven rings, each one unbroken loop



# --- the mock cell's geometry (laser 0.10 m along image +y, standoff 0.20 m, f = 400 px) ----
# The specification (issue #8): steps of both signs from 1 mm and creases of both signs from
# 10°, the line within ±30° of perpendicular to the path (image u), found within 2 px / 2° of
# the truth (a step: the upper side's edge). Each case of the grid below is asserted; the ones
# the detector misses today are marked xfail (strict: a fix makes them fail until the mark is
# removed), with the reason measured (docs/light.md, "Limits").

def _spec_grid(kind, values):
    return [(v, e, o) for v in values for e in (60, 90, 120) for o in (-6, 4)]


ALIASED = "step shift near a whole ring spacing: the rings look continuous, few ring ends"
STEP_MISSES = {
    # 1 mm = 1 px of parallax: the planes 0.6 px apart; 9 of the 12 are found by the split
    # by side (triangulation._split_step), these three not:
    (1, 90, -6): "1 mm: the pair of planes is read as a crease, its line 7.7 px off",
    (1, 120, 4): "1 mm: the best split leaves 142 of 546 points on the wrong side: no line",
    (-1, 60, 4): "1 mm: the best split leaves 107 of 541 points on the wrong side: no line",
    (5, 60, -6): "line 3.3 px / 2.6° off (5 of 6 ring ends on one line; cause not known)",
    (10, 60, -6): ALIASED + " (2 found): 16 px off",
    (10, 90, 4): ALIASED + ": 11 px off",
    (10, 60, 4): ALIASED + ": 10 px / 13° off, the ring ends' line not taken",
    (-10, 90, -6): ALIASED + ": 6 px off",
    (-3, 120, -6): "line 2.3 px off (8 of 9 ring ends on one line; cause not known)",
}
CREASE_MISSES = {(10, 120, -6): "10° at the pattern's edge: the line 2–3 px off"}


def _mark(case, misses):
    return pytest.param(*case, marks=pytest.mark.xfail(strict=True, reason=misses[case])) \
        if case in misses else case


@pytest.mark.parametrize(("height_mm", "edge_deg", "offset_mm"),
                         [_mark(c, STEP_MISSES)
                          for c in _spec_grid("step", (1, 2, 3, 5, 10, -1, -2, -3, -5, -10))])
def test_step_in_the_mock_cell(height_mm, edge_deg, offset_mm):
    img, _ = mock_ring_image("step", edge_deg=edge_deg, height_m=height_mm / 1000,
                             offset_m=offset_mm / 1000, seed=edge_deg + abs(height_mm))
    lines = cell_detector().detect(img).lines     # the first is the one the detector node uses
    assert lines and lines[0].kind in ("step", "break")
    off, ang = line_errors(lines[0], top_edge_px(edge_deg, height_mm / 1000, offset_mm / 1000))
    assert off <= 2.0 and ang <= 2.0


@pytest.mark.parametrize(("crease_deg", "edge_deg", "offset_mm"),
                         [_mark(c, CREASE_MISSES)
                          for c in _spec_grid("crease", (10, 20, 30, 45, -10, -20, -30, -45))])
def test_crease_in_the_mock_cell(crease_deg, edge_deg, offset_mm):
    img, truth = mock_ring_image("crease", edge_deg=edge_deg, crease_deg=crease_deg,
                                 offset_m=offset_mm / 1000, seed=edge_deg + abs(crease_deg))
    lines = cell_detector().detect(img).lines
    assert len(lines) == 1 and lines[0].kind == "crease"
    off, ang = line_errors(lines[0], truth)
    assert off <= 2.0 and ang <= 2.0


@pytest.mark.parametrize("seed", range(10))
def test_no_line_on_flat_surface_in_the_mock_cell_with_laser_side(seed):
    rng = np.random.default_rng(100 + seed)
    img, _ = mock_ring_image("flat", seed=seed, camera_xy=tuple(rng.uniform(-2e-3, 2e-3, 2)),
                             yaw_deg=float(rng.uniform(0.0, 360.0)), noise_sigma=4.0)
    res = StructuredLightDetector(LightConfig(laser_side=(0.0, 1.0))).detect(img)
    assert res.lines == [] and len(res.interest_points) == 0
    assert cell_detector().detect(img).lines == []


def test_window_sum_wraps_around_each_contour():
    from vfd_hal.fusion.light import _Contours
    c = _Contours.build([np.zeros((5, 2)), np.zeros((7, 2))])
    x = np.arange(12, dtype=float)
    got = c.window_sum(x, 2)
    want = [sum(x[c.at(o)][i] for o in range(-2, 3)) for i in range(12)]
    assert got == pytest.approx(want)
