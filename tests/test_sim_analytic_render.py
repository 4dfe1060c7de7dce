"""The analytic renderer against the per-pixel reference (SceneRenderer), on randomised
surfaces, poses, lasers and marks; and its polygon rasteriser against point-in-polygon."""

import cv2
import numpy as np
import pytest

from vfd_hal.surface import Surface
from vfd_sim.analytic_render import AnalyticRenderer, fill_even_odd, fill_many
from vfd_sim.render import (
    DEMO_LASER,
    Mark,
    RingLaser,
    SceneRenderer,
    demo_intrinsics,
    look_down_pose,
    mock_cell_intrinsics,
    mock_cell_laser,
    pose_matrix,
)

MARK_GREYS = (3, 6, 9, 12)      # below any shading (≥ 0.55·background), one per mark


def _random_scene(rng: np.random.Generator):
    kind = ("flat", "step", "step", "crease", "crease")[rng.integers(5)]
    a = rng.uniform(-np.pi, np.pi)
    point = tuple(rng.uniform(-0.012, 0.012, 2))
    if kind == "step":
        h = rng.choice([-1, 1]) * rng.uniform(0.002, 0.008)
        surf = Surface(kind="step", point=point, direction_rad=a, height_m=h)
    elif kind == "crease":
        ang = rng.choice([-1, 1]) * np.deg2rad(rng.uniform(8.0, 40.0))
        surf = Surface(kind="crease", point=point, direction_rad=a, angle_rad=ang)
    else:
        surf = Surface()
    standoff = rng.uniform(0.17, 0.23)
    T = look_down_pose(*rng.uniform(-0.006, 0.006, 2), standoff, rng.uniform(-np.pi, np.pi))
    tilt = cv2.Rodrigues(np.array([*rng.uniform(-0.15, 0.15, 2), 0.0]))[0]
    T = T @ pose_matrix(tilt, [0.0, 0.0, 0.0])
    if rng.random() < 0.5:
        laser = mock_cell_laser(rng.uniform(0.2, 0.4))
        intr = mock_cell_intrinsics()
    else:
        laser = RingLaser(offset_m=DEMO_LASER.offset_m, axis=DEMO_LASER.axis,
                          half_angles_deg=DEMO_LASER.half_angles_deg,
                          thickness_deg=rng.uniform(0.2, 0.4))
        intr = demo_intrinsics()
    marks = [Mark((*(T[:2, 3] + rng.uniform(-0.03, 0.03, 2)), 0.0),
                  size_m=rng.uniform(0.008, 0.02), grey=g,
                  shape=("disc", "square")[rng.integers(2)]) for g in MARK_GREYS]
    return intr, surf, laser, marks, T


def _both(seed: int, laser_on: bool):
    intr, surf, laser, marks, T = _random_scene(np.random.default_rng(seed))
    ref = SceneRenderer(intr, surf, marks, laser, background=45)
    fast = AnalyticRenderer(intr, surf, marks, laser, background=45)
    return ref.render(T, laser_on), fast.render(T, laser_on), surf


def _farthest_px(a: np.ndarray, b: np.ndarray) -> float:
    """Largest chessboard distance (px) from a pixel of `a` to the nearest pixel of `b`
    (1: every pixel of `a` is in `b` or one of its 8 neighbours)."""
    if not a.any():
        return 0.0
    if not b.any():
        return np.inf
    dist = cv2.distanceTransform((~b).astype(np.uint8), cv2.DIST_C, 3)
    return float(dist[a].max())


@pytest.mark.parametrize("seed", range(40))
def test_rings_match_the_reference_within_a_pixel(seed):
    ref, fast, _ = _both(seed, laser_on=True)
    lit_r, lit_f = ref >= 200, fast >= 200
    assert lit_r.sum() > 300                      # the scene shows rings
    assert _farthest_px(lit_r, lit_f) <= 1.0
    assert _farthest_px(lit_f, lit_r) <= 1.0
    # only pixel centres within a chord error of a band's edge may differ
    assert (lit_r ^ lit_f).sum() <= 0.01 * lit_r.sum() + 4


@pytest.mark.parametrize("seed", range(40))
def test_marks_and_shading_match_the_reference(seed):
    ref, fast, _ = _both(seed, laser_on=False)
    for g in MARK_GREYS:
        mr, mf = ref == g, fast == g
        if mr.sum() < 100:                        # off the image, hidden, or a sliver
            assert abs(int(mr.sum()) - int(mf.sum())) <= 3
            continue
        cr = np.argwhere(mr).mean(axis=0)
        cf = np.argwhere(mf).mean(axis=0)
        assert np.hypot(*(cr - cf)) < 0.1, g
        assert abs(int(mr.sum()) - int(mf.sum())) <= 0.01 * mr.sum() + 3
    # shading: equal up to rounding, except at the few pixels on a region boundary
    diff = np.abs(ref.astype(int) - fast.astype(int))
    assert (diff > 1).sum() <= 0.004 * diff.size


def test_step_breaks_show_the_shadow_of_the_face():
    """A step whose face the laser lights from the high side casts a shadow on the low side:
    both renderers leave the same band between the edge and the shadow's line dark."""
    surf = Surface(kind="step", point=(0.0, 0.0), direction_rad=0.0, height_m=-0.008)
    intr, laser = mock_cell_intrinsics(), mock_cell_laser()
    T = look_down_pose(0.0, 0.0, 0.2)
    ref = SceneRenderer(intr, surf, laser=laser).render(T)
    fast = AnalyticRenderer(intr, surf, laser=laser).render(T)
    lit_r, lit_f = ref >= 200, fast >= 200
    assert _farthest_px(lit_r, lit_f) <= 1.0 and _farthest_px(lit_f, lit_r) <= 1.0
    # the reference ray cast from the laser says which lit pixels a shadow removed:
    # compare against the laser switched on over a flat surface at the same heights
    flat = AnalyticRenderer(intr, Surface(), laser=laser).render(T) >= 200
    assert (flat & ~lit_f).sum() > 50


def test_noise_is_seeded_and_has_the_configured_sigma():
    intr, laser = mock_cell_intrinsics(), mock_cell_laser()
    r = AnalyticRenderer(intr, Surface(), laser=laser, noise_sigma=3.0)
    T = look_down_pose(0.0, 0.0, 0.2)
    a = r.render(T, False, np.random.default_rng(7))
    b = r.render(T, False, np.random.default_rng(7))
    c = r.render(T, False, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    clean = r.render(T, False).astype(float)
    assert np.std(a - clean) == pytest.approx(3.0, rel=0.05)
    assert abs(float(np.mean(a - clean))) < 0.05


def _inside_polygon(poly: np.ndarray, shape) -> np.ndarray:
    """Even-odd point-in-polygon at pixel centres, by crossing count (the oracle)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    inside = np.zeros(shape, dtype=bool)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        with np.errstate(divide="ignore", invalid="ignore"):
            cond = (y0 <= yy) != (y1 <= yy)
            x_at = x0 + (yy - y0) * (x1 - x0) / (y1 - y0)
        inside ^= cond & (x_at <= xx)
    return inside


@pytest.mark.parametrize("seed", range(10))
def test_rasteriser_fills_exactly_the_pixel_centres_inside(seed):
    rng = np.random.default_rng(seed)
    shape = (60, 80)
    k = int(rng.integers(3, 12))
    poly = np.column_stack([rng.uniform(-10, 90, k), rng.uniform(-10, 70, k)])
    A, B = poly, np.roll(poly, -1, axis=0)
    want = _inside_polygon(poly, shape)
    got = np.zeros(shape[0] * shape[1], dtype=bool)
    got[fill_even_odd(A, B, shape)] = True
    assert np.array_equal(got.reshape(shape), want)
    # several sets in one pass: each is filled on its own (a shifted copy overlaps it)
    shifted = poly + [7.3, -4.1]
    one, two = fill_many([(A, B), (shifted, np.roll(shifted, -1, axis=0))], shape)
    assert np.array_equal(np.sort(one), np.flatnonzero(want))
    assert np.array_equal(np.sort(two), np.flatnonzero(_inside_polygon(shifted, shape)))
