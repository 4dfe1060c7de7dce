"""Surface ray casting and the pinhole renderer of the laser rings (seeded)."""

import cv2
import numpy as np
import pytest

from vfd_hal.surface import Surface
from vfd_sim.render import (
    DEMO_LASER,
    DEMO_STANDOFF_M,
    SceneRenderer,
    demo_intrinsics,
    demo_surface,
    look_down_pose,
    project_points,
)


def test_step_height_normals_and_face_hit():
    s = Surface(kind="step", point=(0.0, 0.0), direction_rad=0.0, height_m=0.01)
    assert s.height(0.0, 0.02) == pytest.approx(0.01)      # +y is left of +x: raised
    assert s.height(0.0, -0.02) == 0.0
    # a horizontal ray from the low side at z = 5 mm hits the vertical face at y = 0
    pts, hit, nrm = s.intersect(np.array([0.0, -0.1, 0.005]), np.array([[0.0, 1.0, 0.0]]))
    assert hit[0] and pts[0, 1] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(nrm[0], [0.0, -1.0, 0.0])
    # vertical rays land on the right level
    o = np.array([[0.0, 0.03, 1.0], [0.0, -0.03, 1.0]])
    pts, hit, _ = s.intersect(o, np.array([[0, 0, -1.0], [0, 0, -1.0]]))
    np.testing.assert_allclose(pts[:, 2], [0.01, 0.0])


def test_crease_height_and_normal():
    a = np.deg2rad(20)
    s = Surface(kind="crease", point=(0.1, 0.0), direction_rad=np.pi / 2, angle_rad=a)
    # direction +y: the positive side (left) is −x
    assert s.height(0.1 - 0.05, 0.0) == pytest.approx(0.05 * np.tan(a))
    n = s.normal(0.0, 0.0)
    assert n[2] == pytest.approx(np.cos(a)) and n[0] > 0
    pts, hit, _ = s.intersect(np.array([0.0, 0.3, 1.0]), np.array([[0.0, 0.0, -1.0]]))
    assert pts[0, 2] == pytest.approx(0.1 * np.tan(a))


def test_project_points_matches_intrinsics():
    intr = demo_intrinsics()
    T = look_down_pose(0.0, 0.0, 0.2)
    uv = project_points(intr.matrix(), np.linalg.inv(T), np.array([[0.0, 0.0, 0.0],
                                                                   [0.01, 0.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [intr.cx, intr.cy])
    assert uv[1, 0] - uv[0, 0] == pytest.approx(intr.fx * 0.01 / 0.2)


def _ring_components(img):
    b = (img > 70).astype(np.uint8)
    _, hier = cv2.findContours(b, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    h = hier[0]
    outer = h[:, 3] < 0
    with_hole = outer & np.array([c >= 0 for c in h[:, 2]])
    return int(outer.sum()), int(with_hole.sum())


def _render(kind, edge_deg=60.0, laser_on=True):
    r = SceneRenderer(demo_intrinsics(), demo_surface(kind, edge_deg), laser=DEMO_LASER,
                      noise_sigma=2.0)
    return r.render(look_down_pose(0, 0, DEMO_STANDOFF_M), laser_on,
                    np.random.default_rng(3))


def test_flat_shows_seven_unbroken_rings():
    n_outer, n_closed = _ring_components(_render("flat"))
    assert (n_outer, n_closed) == (7, 7)


def test_step_breaks_the_rings():
    n_outer, n_closed = _ring_components(_render("step"))
    assert n_closed <= 1            # at most the innermost ring, which the line misses
    assert n_outer >= 12            # the crossed rings fall apart into arcs


def test_laser_off_leaves_every_pixel_below_threshold():
    img = _render("step", laser_on=False)
    assert img.max() <= 70


def test_marks_are_painted():
    from vfd_sim.render import Mark
    r = SceneRenderer(demo_intrinsics(), Surface(), [Mark((0.02, 0.0, 0.0), 0.01, grey=10)],
                      laser=DEMO_LASER)
    T = look_down_pose(0, 0, DEMO_STANDOFF_M)
    img = r.render(T, laser_on=False)
    u, v = np.rint(project_points(demo_intrinsics().matrix(), np.linalg.inv(T),
                                  [[0.02, 0.0, 0.0]])[0]).astype(int)
    assert img[v, u] == 10 and img[v, u + 30] > 20
