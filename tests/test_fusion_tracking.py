"""Line tracker (paper §V): homography, decomposition choice, eq. (10), direct mapping."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vfd_hal.control.interaction import normalised_to_pixels, pixels_to_normalised
from vfd_hal.fusion.tracking import (
    LineTracker,
    Motion,
    decompose,
    decompose_homography_svd,
    homography_between,
    line_coefficients,
    map_line_coefficients,
    map_points,
    propagate_points,
)

K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
MARKS = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])
LINE_W = np.array([[-0.08, 0.03, 0.0], [0.07, -0.02, 0.0]])  # discontinuity on the plane z = 0
DOWN = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0]
AWAY = np.array([0.0, 0.0, -1.0])  # world plane normal pointing away from a camera above it


def rot(rv) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rv, dtype=np.float64))[0]


def project(R_wc: np.ndarray, p: np.ndarray, X_w: np.ndarray) -> np.ndarray:
    Xc = (X_w - p) @ R_wc
    assert np.all(Xc[:, 2] > 0)
    return normalised_to_pixels(Xc[:, :2] / Xc[:, 2:], K)


def true_motion(pose_cur, pose_next) -> Motion:
    """X_cur = R·X_next + t, t / d_next, n in the next frame (the tracker's convention)."""
    (Rc, pc), (Rn, pn) = pose_cur, pose_next
    return Motion(Rc.T @ Rn, Rc.T @ (pn - pc) / pn[2], Rn.T @ AWAY)


def camera_path(steps: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A 100 Hz-like camera path over the surface: drift, wobble, slight height changes."""
    rng = np.random.default_rng(seed)
    R, p = DOWN @ rot([0.15, -0.1, 0.3]), np.array([-0.02, 0.01, 0.32])
    poses = [(R, p)]
    for _ in range(steps):
        R = R @ rot(rng.normal(0, 0.004, 3))
        p = p + np.array([0.0015, 0.0005, 0.0]) + rng.normal(0, 0.0004, 3)
        poses.append((R, p))
    return poses


def test_line_propagation_matches_known_camera_motion():
    poses = camera_path(60, seed=7)
    tracker = LineTracker(K)
    tracker.set_line(*project(*poses[0], LINE_W))
    worst = 0.0
    for cur, nxt in zip(poses[:-1], poses[1:], strict=True):
        p1, p2 = tracker.step(project(*cur, MARKS), project(*nxt, MARKS))
        truth = project(*nxt, LINE_W)
        worst = max(worst, float(np.max(np.linalg.norm(np.array([p1, p2]) - truth, axis=1))))
        want = true_motion(cur, nxt)
        m = tracker.motion
        assert np.allclose(m.R, want.R, atol=1e-6)
        assert np.allclose(m.t, want.t, atol=1e-6)
        assert np.allclose(m.n, want.n, atol=1e-4)
    assert worst < 0.5
    # The line moved a lot in the image over the path, so the check is not trivial.
    start = project(*poses[0], LINE_W)
    end = project(*poses[-1], LINE_W)
    assert np.min(np.linalg.norm(end - start, axis=1)) > 30.0


def test_small_per_frame_motion_does_not_drift():
    """100 fps servoing: t/d ≈ 1e-3 per frame, where OpenCV's decomposition degenerates to
    "pure rotation" (R = H). The tracker must still follow the line without drift."""
    rng = np.random.default_rng(5)
    R = DOWN @ rot([0.15, -0.1, 0.3])
    poses = []
    for k in range(400):
        R = R @ rot(rng.normal(0, 0.002, 3))
        p = np.array([-0.02 + 0.03 * np.sin(k * 0.01), 0.01 + 0.02 * np.sin(k * 0.007),
                      0.32 + 0.01 * np.sin(k * 0.013)])
        poses.append((R, p))
    s0, s1 = project(*poses[0], MARKS), project(*poses[1], MARKS)
    _, Rs, _, _ = cv2.decomposeHomographyMat(homography_between(s1, s0, K), K)
    assert len(Rs) == 1  # the regime this test is about
    tracker = LineTracker(K)
    tracker.set_line(*project(*poses[0], LINE_W))
    for cur, nxt in zip(poses[:-1], poses[1:], strict=True):
        tracker.step(project(*cur, MARKS), project(*nxt, MARKS))
        m = tracker.motion
        assert np.allclose(m.R @ m.R.T, np.eye(3), atol=1e-9)
        assert np.allclose(m.R, true_motion(cur, nxt).R, atol=1e-5)
    err = np.linalg.norm(np.array(tracker.line) - project(*poses[-1], LINE_W), axis=1)
    assert np.max(err) < 0.01
    assert np.max(np.linalg.norm(project(*poses[-1], LINE_W) - project(*poses[0], LINE_W),
                                 axis=1)) > 20.0


def test_svd_decomposition_matches_opencv_for_large_motion():
    cur = (DOWN @ rot([0.1, 0.2, 0.0]), np.array([0.0, 0.0, 0.3]))
    nxt = (cur[0] @ rot([0.05, -0.1, 0.2]), cur[1] + np.array([0.04, -0.03, 0.05]))
    G = homography_between(project(*nxt, MARKS), project(*cur, MARKS), K)
    _, Rs, ts, ns = cv2.decomposeHomographyMat(G, K)
    H = np.linalg.inv(K) @ G @ K
    mine = decompose_homography_svd(H)
    assert len(Rs) == 4 and len(mine[0]) == 4
    for R, t, n in zip(*mine, strict=True):
        dist = [np.linalg.norm(R - R2) + np.linalg.norm(t - t2) + np.linalg.norm(n - n2)
                for R2, t2, n2 in zip(Rs, ts, ns, strict=True)]
        assert min(dist) < 1e-8


def test_eq10_agrees_with_direct_homography_mapping():
    rng = np.random.default_rng(11)
    for _ in range(20):
        cur = (DOWN @ rot(rng.normal(0, 0.15, 3)), np.r_[rng.normal(0, 0.02, 2), 0.3])
        nxt = (cur[0] @ rot(rng.normal(0, 0.05, 3)),
               cur[1] + np.r_[rng.normal(0, 0.02, 2), rng.normal(0, 0.01)])
        s_cur, s_next = project(*cur, MARKS), project(*nxt, MARKS)
        ends_w = np.c_[rng.uniform(-0.08, 0.08, (2, 2)), np.zeros(2)]
        ends = project(*cur, ends_w)
        G_next_to_cur = homography_between(s_next, s_cur, K)
        motion = decompose(G_next_to_cur, K, pixels_to_normalised(s_next, K))
        by_eq10 = propagate_points(ends, motion, K)
        G_cur_to_next = homography_between(s_cur, s_next, K)
        by_points = map_points(ends, G_cur_to_next)
        assert np.max(np.linalg.norm(by_eq10 - by_points, axis=1)) < 0.5
        # Lines mapped by G⁻ᵀ contain the mapped points.
        l_next = map_line_coefficients(line_coefficients(*ends), G_cur_to_next)
        assert np.max(np.abs(np.c_[by_eq10, np.ones(2)] @ l_next)) < 0.5
        assert np.max(np.linalg.norm(by_eq10 - project(*nxt, ends_w), axis=1)) < 0.5


def test_decomposition_keeps_points_in_front_and_follows_previous_normal():
    cur = (DOWN @ rot([0.2, 0.1, 0.0]), np.array([0.01, 0.0, 0.3]))
    nxt = (cur[0] @ rot([0.01, -0.02, 0.01]), cur[1] + np.array([0.01, 0.004, -0.003]))
    s_cur, s_next = project(*cur, MARKS), project(*nxt, MARKS)
    m_next, m_cur = pixels_to_normalised(s_next, K), pixels_to_normalised(s_cur, K)
    G = homography_between(s_next, s_cur, K)
    _, Rs, ts, ns = cv2.decomposeHomographyMat(G, K)
    assert len(Rs) == 4
    want = true_motion(cur, nxt)
    # The other visible solution has a very different normal; a previous choice close to it
    # must be followed (consistency), the default hint picks the surface facing the camera.
    chosen = decompose(G, K, m_next, s_b_normalised=m_cur)
    assert np.allclose(chosen.n, want.n, atol=1e-4)
    mh = np.c_[m_next, np.ones(4)]
    assert np.all(mh @ chosen.n > 0)
    assert np.all(np.c_[m_cur, np.ones(4)] @ (chosen.R @ chosen.n) > 0)
    others = [ns[i].ravel() for i in range(4) if abs(ns[i].ravel() @ want.n) < 0.99]
    visible_other = [n for n in others if np.all(mh @ n > 0)]
    assert len(visible_other) == 1
    prev = Motion(np.eye(3), np.zeros(3), visible_other[0])
    alt = decompose(G, K, m_next, prev, s_b_normalised=m_cur)
    assert np.allclose(alt.n, visible_other[0], atol=1e-9)
    assert not np.allclose(alt.R, want.R, atol=1e-3)


def test_homography_maps_features_exactly():
    cur = (DOWN @ rot([0.1, 0.0, 0.4]), np.array([0.0, 0.01, 0.28]))
    nxt = (cur[0] @ rot([0.0, 0.03, -0.02]), cur[1] + np.array([0.02, 0.0, 0.01]))
    s_cur, s_next = project(*cur, MARKS), project(*nxt, MARKS)
    G = homography_between(s_cur, s_next, K)
    assert G[2, 2] == pytest.approx(1.0)
    np.testing.assert_allclose(map_points(s_cur, G), s_next, atol=1e-8)


def test_pure_rotation_keeps_previous_normal():
    cur = (DOWN, np.array([0.0, 0.0, 0.3]))
    nxt = (DOWN @ rot([0.01, 0.02, 0.03]), cur[1])
    tracker = LineTracker(K)
    ends = project(*cur, LINE_W)
    tracker.set_line(*ends)
    p1, p2 = tracker.step(project(*cur, MARKS), project(*nxt, MARKS))
    np.testing.assert_allclose(np.array([p1, p2]), project(*nxt, LINE_W), atol=1e-3)
    assert np.linalg.norm(tracker.motion.t) < 1e-6


def test_bad_input_is_rejected():
    tracker = LineTracker(K)
    s = project(DOWN, np.array([0.0, 0.0, 0.3]), MARKS)
    with pytest.raises(ValueError, match="no line"):
        tracker.step(s, s)
    with pytest.raises(ValueError, match="distinct"):
        tracker.set_line([10.0, 10.0], [10.0, 10.0])
    collinear = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [50.0, 10.0]])
    with pytest.raises(ValueError, match="collinear"):
        homography_between(collinear, s, K)
    with pytest.raises(ValueError, match="N ≥ 4"):
        homography_between(s[:3], s[:3], K)
    with pytest.raises(ValueError, match="no physical camera motion"):
        # Point order scrambled: no physical camera motion explains the correspondences.
        G = homography_between(s, s[[1, 0, 2, 3]], K)
        decompose(G, K, pixels_to_normalised(s, K))


# -- LineMap: the laser's lines pooled on the work plane ---------------------------------------
def _look_down(x: float, y: float, h: float = 0.2):
    """A camera at (x, y, h) looking straight down: u along world +x, v along world −y."""
    def px(p):
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        return np.column_stack([160.0 + 400.0 * (p[:, 0] - x) / (h - p[:, 2]),
                                120.0 - 400.0 * (p[:, 1] - y) / (h - p[:, 2])])
    return px


def test_line_map_pools_the_true_line_and_ignores_scattered_ones():
    from vfd_hal.fusion.tracking import LineMap, LineMapConfig

    marks = MARKS[:, :2] + [0.04, 0.0]
    # the discontinuity: through (0.01, 0.002), 20° off perpendicular to the path (world +x)
    a = np.radians(90.0 + 20.0)
    true_pt, true_dir = np.array([0.01, 0.002]), np.array([np.cos(a), np.sin(a)])
    lm = LineMap(marks, [-0.05, 0.002], [0.03, 0.002], LineMapConfig(min_support=3))
    rng = np.random.default_rng(5)
    for k, x in enumerate(np.linspace(-0.05, -0.02, 30)):   # the camera 3 cm ahead of the tool
        cam = _look_down(x + 0.03, 0.0)
        H = lm.homography(cam(np.c_[marks, np.zeros(4)]))
        lm.new_frame()
        ends = np.c_[true_pt + np.outer([-0.01, 0.01], true_dir), np.zeros(2)]
        if k % 3 == 0:  # the laser sees the line in a third of the frames, 1 px of noise
            p1, p2 = cam(ends) + rng.normal(0.0, 1.0, (2, 2))
            lm.add(H, p1, p2)
        for _ in range(2):  # and two spurious lines in every frame, anywhere in the image
            p1, p2 = rng.uniform([0, 0], [320, 240], (2, 2))
            lm.add(H, p1, p2)
    best = lm.best()
    # where the line crosses the path (y = 0.002) and its angle to the path: by hand
    assert best.s_m == pytest.approx(0.06, abs=0.0015)
    assert best.angle_deg == pytest.approx(110.0 - 180.0, abs=3.0)  # a line has no sign
    assert best.support >= 8
    # projected into another view, it is where that camera sees the true line
    cam = _look_down(0.0, 0.0)
    H = lm.homography(cam(np.c_[marks, np.zeros(4)]))
    p1, p2 = LineMap.image_line(best, H)
    ends = cam(np.c_[true_pt + np.outer([-0.02, 0.02], true_dir), np.zeros(2)])
    n = np.array([-(ends[1] - ends[0])[1], (ends[1] - ends[0])[0]])
    n /= np.linalg.norm(n)
    assert abs((p1 - ends[0]) @ n) < 1.5 and abs((p2 - ends[0]) @ n) < 1.5   # px
    # once the tool is more than `behind_m` past it, the line is done
    assert lm.best(tool_s_m=0.06 + 0.011) is None
    # the tool's signed distance to it: negative before, positive after (along the path)
    d = lm.signed_distance(best, np.array([[0.0, 0.002], [0.02, 0.002]]))
    assert d[0] < 0 < d[1]


def test_line_map_needs_support_and_crossing_lines():
    from vfd_hal.fusion.tracking import LineMap, LineMapConfig

    marks = MARKS[:, :2]
    lm = LineMap(marks, [-0.05, 0.0], [0.03, 0.0], LineMapConfig(min_support=3))
    cam = _look_down(0.0, 0.0)
    H = lm.homography(cam(np.c_[marks, np.zeros(4)]))
    along = cam(np.array([[-0.02, 0.01, 0.0], [0.02, 0.011, 0.0]]))  # ~parallel to the path
    assert not lm.add(H, *along)
    across = cam(np.array([[0.0, -0.02, 0.0], [0.001, 0.02, 0.0]]))
    assert lm.add(H, *across) and lm.add(H, *across) and lm.best() is None  # one frame
    lm.new_frame()
    assert lm.add(H, *across) and lm.best() is None                          # 2 frames < 3
    lm.new_frame()
    assert lm.add(H, *across) and lm.best().s_m == pytest.approx(0.05, abs=1e-3)
    assert lm.best().support == 3


def test_line_map_votes_count_frames_not_lines_across_the_angle_wrap():
    """The consensus kernel against a plain-Python count on random detection sets: a
    detection's votes are the frames with a line within the along / angle tolerances of it,
    angles compared modulo 180° (a line at 89° is 2° from one at −89°), and several lines
    of one frame count once."""
    from vfd_hal.fusion.tracking import _votes

    rng = np.random.default_rng(17)
    for _ in range(40):
        n = int(rng.integers(1, 300))
        f = np.sort(rng.integers(0, n // 2 + 1, n))  # frames in order, several lines each
        s = rng.choice([0.02, 0.021, 0.05], n) + rng.normal(0, 0.002, n)
        a = rng.choice([-89.0, 89.0, 30.0], n) + rng.normal(0, 3.0, n)
        tol_s, tol_a = 0.002, 6.0
        want = []
        for i in range(n):
            frames = {int(f[j]) for j in range(n)
                      if abs(s[i] - s[j]) <= tol_s
                      and abs(((a[i] - a[j]) + 90.0) % 180.0 - 90.0) <= tol_a}
            want.append(len(frames))
        votes, members = _votes(s, a, f, tol_s, tol_a)
        np.testing.assert_array_equal(votes, want)
        best = int(np.argmax(want))
        near_best = [abs(s[best] - s[j]) <= tol_s
                     and abs(((a[best] - a[j]) + 90.0) % 180.0 - 90.0) <= tol_a for j in range(n)]
        np.testing.assert_array_equal(members, near_best)
    # by hand: 89° and −89° are 2° apart; frame 0's two lines vote once
    s = np.array([0.0, 0.0005, 0.001, 0.0])
    a = np.array([89.0, -89.0, 88.0, 10.0])
    f = np.array([0, 0, 1, 2])
    assert _votes(s, a, f, 0.002, 6.0)[0].tolist() == [2, 2, 2, 1]
