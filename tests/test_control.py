"""Visual-force control law (paper §II): interaction matrix, closed-loop convergence,
feed-forward, force loop, fusion of eq. 3, limits, sign conventions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vfd_hal.control.interaction import (
    normalised_to_pixels,
    pixels_to_normalised,
    point_interaction_matrix,
)
from vfd_hal.control.visual_force import ControlConfig, VisualForceController

K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
# Four marks on the world plane z = 0 (the surface), 10 cm square.
MARKS = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])
DOWN = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0]  # camera z along world −z


def rot(rv) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rv, dtype=np.float64))[0]


class Camera:
    """Camera pose in the world (R_wc: camera→world rotation, p: position), driven by twists."""

    def __init__(self, R_wc: np.ndarray, p: np.ndarray) -> None:
        self.R, self.p = R_wc.copy(), np.asarray(p, dtype=np.float64).copy()

    def points_cam(self, X_w: np.ndarray) -> np.ndarray:
        return (X_w - self.p) @ self.R

    def project(self, X_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Xc = self.points_cam(X_w)
        return normalised_to_pixels(Xc[:, :2] / Xc[:, 2:], K), Xc[:, 2]

    def move(self, twist: np.ndarray, dt: float) -> None:
        # Twist in the camera frame: exact for constant twist to first order in dt².
        self.p = self.p + self.R @ twist[:3] * dt
        self.R = self.R @ rot(twist[3:] * dt)


def test_pixel_normalised_round_trip():
    s = np.array([[10.0, 20.0], [300.0, 5.0], [160.0, 120.0], [0.0, 239.0]])
    m = pixels_to_normalised(s, K)
    assert np.allclose(m[2], [0.0, 0.0])
    assert np.allclose(m[0], [(10 - 160) / 400, (20 - 120) / 400])
    assert np.allclose(normalised_to_pixels(m, K), s)


def test_interaction_matrix_matches_finite_differences():
    rng = np.random.default_rng(1)
    X_w = MARKS + rng.normal(0, 0.01, MARKS.shape)      # off-plane too: L holds for any point
    cam = Camera(DOWN @ rot([0.1, -0.2, 0.3]), [0.02, -0.01, 0.35])
    Xc = cam.points_cam(X_w)
    m0 = Xc[:, :2] / Xc[:, 2:]
    L = point_interaction_matrix(m0, Xc[:, 2])
    assert L.shape == (8, 6)
    dt = 1e-6
    for _ in range(5):
        v = rng.normal(0, 1, 6) * np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5])
        plus, minus = Camera(cam.R, cam.p), Camera(cam.R, cam.p)
        plus.move(v, dt)
        minus.move(-v, dt)
        Xp, Xm = plus.points_cam(X_w), minus.points_cam(X_w)
        fd = ((Xp[:, :2] / Xp[:, 2:]) - (Xm[:, :2] / Xm[:, 2:])).reshape(-1) / (2 * dt)
        np.testing.assert_allclose(L @ v, fd, rtol=1e-5, atol=1e-7)


def test_interaction_matrix_rejects_bad_depth_and_shape():
    with pytest.raises(ValueError, match="Z"):
        point_interaction_matrix(np.zeros((4, 2)), [0.3, 0.3, -0.1, 0.3])
    with pytest.raises(ValueError, match="Z"):
        point_interaction_matrix(np.zeros((4, 2)), [0.3, 0.3])
    with pytest.raises(ValueError, match="N×2"):
        point_interaction_matrix(np.zeros((4, 3)), 0.3)


def test_closed_loop_drives_feature_error_to_zero():
    desired = Camera(DOWN, [0.0, 0.0, 0.3])
    s_d, _ = desired.project(MARKS)
    cam = Camera(DOWN @ rot([0.08, -0.06, 0.25]), [0.03, -0.02, 0.38])
    ctl = VisualForceController(ControlConfig(lambda_v=2.0, max_linear_mps=1.0,
                                              max_angular_rps=2.0), K)
    dt, errors = 0.01, []
    for _ in range(700):
        s, Z = cam.project(MARKS)
        errors.append(float(np.sqrt(np.mean(np.sum((s - s_d) ** 2, axis=1)))))
        cam.move(ctl.compute(s, s_d, Z=Z), dt)
    assert errors[0] > 20.0
    assert errors[-1] < 1e-3
    # Monotone-ish: no step grows the error by more than 1 %.
    e = np.array(errors)
    assert np.all(e[1:] <= e[:-1] * 1.01)
    assert np.allclose(cam.p, desired.p, atol=1e-5)
    assert np.allclose(cam.R, desired.R, atol=1e-5)


def _track(feedforward: bool) -> float:
    """RMS feature lag (px) over the last half of a constant-velocity desired trajectory."""
    speed = np.array([0.02, 0.01, 0.0])  # m/s in the world, parallel to the surface

    def s_d_at(t: float) -> np.ndarray:
        return Camera(DOWN, np.array([0.0, 0.0, 0.3]) + speed * t).project(MARKS)[0]

    ctl = VisualForceController(ControlConfig(lambda_v=2.0, feedforward=feedforward), K)
    cam = Camera(DOWN, [0.0, 0.0, 0.3])
    dt, h, lags = 0.01, 1e-4, []
    for k in range(400):
        t = k * dt
        s, Z = cam.project(MARKS)
        s_d = s_d_at(t)
        ds_d = (s_d_at(t + h) - s_d_at(t - h)) / (2 * h)
        if k >= 200:
            lags.append(float(np.sqrt(np.mean(np.sum((s - s_d) ** 2, axis=1)))))
        cam.move(ctl.compute(s, s_d, ds_d, Z=Z), dt)
    return float(np.mean(lags))


def test_feedforward_removes_tracking_lag():
    lag_ff, lag_p = _track(True), _track(False)
    # Without feed-forward the proportional loop lags by |ṡ_d|/λ ≈ 15 px here.
    assert lag_p > 10.0
    assert lag_ff < 0.02 * lag_p


def test_force_below_desired_moves_toward_surface():
    ctl = VisualForceController(ControlConfig(force_desired_n=10.0), K)
    s = Camera(DOWN, [0.0, 0.0, 0.3]).project(MARKS)[0]
    n = np.array([0.0, 0.0, 1.0])  # camera looking down: into the surface is +z_cam
    assert ctl.compute(s, s, force_n=2.0, normal_cam=n)[2] > 0
    assert ctl.compute(s, s, force_n=20.0, normal_cam=n)[2] < 0
    assert ctl.compute(s, s, force_n=10.0, normal_cam=n)[2] == pytest.approx(0.0, abs=1e-15)
    tilted = np.array([0.3, -0.2, 1.0])
    v = ctl.compute(s, s, force_n=2.0, normal_cam=tilted)
    assert v[:3] @ tilted > 0
    assert np.allclose(np.cross(v[:3], tilted), 0.0, atol=1e-12)  # purely along n


def test_force_loop_converges_on_spring_contact():
    k_spring, tool_len = 2000.0, 0.25  # N/m; tool tip on the optical axis, 25 cm ahead
    F_d = 10.0
    h_eq = tool_len - F_d / k_spring    # camera height at which the force is F_d
    desired = Camera(DOWN, [0.0, 0.0, h_eq])
    s_d, _ = desired.project(MARKS)
    cam = Camera(DOWN @ rot([0.05, -0.04, 0.15]), [0.02, 0.015, tool_len + 0.01])
    ctl = VisualForceController(ControlConfig(lambda_v=2.0, lambda_f=0.002, force_desired_n=F_d,
                                              max_linear_mps=0.05), K)
    dt, forces = 0.01, []
    for _ in range(800):
        tip_z = (cam.p + cam.R @ np.array([0.0, 0.0, tool_len]))[2]
        F = k_spring * max(0.0, -tip_z)
        forces.append(F)
        s, Z = cam.project(MARKS)
        n_cam = cam.R.T @ np.array([0.0, 0.0, -1.0])  # into the surface, camera frame
        cam.move(ctl.compute(s, s_d, Z=Z, force_n=F, normal_cam=n_cam), dt)
    assert forces[0] == 0.0
    assert abs(forces[-1] - F_d) < 0.01
    assert np.max(forces) < 1.5 * F_d
    s, _ = cam.project(MARKS)
    assert np.sqrt(np.mean(np.sum((s - s_d) ** 2, axis=1))) < 0.01


def test_optical_axis_projection_is_paper_eq3():
    p1, p2 = 0.2, -0.1  # plane p1·x + p2·y − z + p4 = 0 in the camera frame
    n = np.array([-p1, -p2, 1.0])  # its normal, pointing away from the camera
    cfg = ControlConfig(lambda_v=1.5, lambda_f=0.003, tangent_projection="optical_axis",
                        max_linear_mps=10.0, max_angular_rps=10.0, force_desired_n=10.0)
    ctl = VisualForceController(cfg, K)
    rng = np.random.default_rng(3)
    s_d = Camera(DOWN, [0.0, 0.0, 0.3]).project(MARKS)[0]
    s = s_d + rng.normal(0, 5, s_d.shape)
    ds_d = rng.normal(0, 10, s_d.shape)
    F = 7.0
    out = ctl.compute_detailed(s, s_d, ds_d, Z=0.3, force_n=F, normal_cam=n)
    # Eq. 3 written out: v_I = −[[1,0],[0,1],[p1,p2]]·(λ_V·Ĵ⁺(s − s_d) − Ĵ⁺·ṡ_d).
    m, m_d = pixels_to_normalised(s, K), pixels_to_normalised(s_d, K)
    dm = ds_d / 400.0
    J_pinv = np.linalg.pinv(point_interaction_matrix(m, 0.3))
    inner = cfg.lambda_v * J_pinv @ (m - m_d).reshape(-1) - J_pinv @ dm.reshape(-1)
    v_I = -np.array([[1.0, 0.0], [0.0, 1.0], [p1, p2]]) @ inner[:2]
    v_F = -cfg.lambda_f * (F - cfg.force_desired_n) * n / np.linalg.norm(n)
    np.testing.assert_allclose(out.twist[:3], v_I + v_F, atol=1e-12)
    np.testing.assert_allclose(out.twist[3:], -inner[3:], atol=1e-12)


def test_orthogonal_projection_keeps_visual_motion_tangent():
    ctl = VisualForceController(ControlConfig(max_linear_mps=10.0, max_angular_rps=10.0), K,
                                force_desired_n=10.0)
    s_d = Camera(DOWN, [0.0, 0.0, 0.3]).project(MARKS)[0]
    s = s_d + np.array([8.0, -3.0])
    n = np.array([0.1, 0.2, 1.0])
    out = ctl.compute_detailed(s, s_d, force_n=ctl.force_desired_n, normal_cam=n)
    assert abs(out.twist[:3] @ n) < 1e-12
    assert np.linalg.norm(out.twist[:3]) > 1e-4


def test_velocity_limits_scale_whole_twist():
    cfg = ControlConfig(lambda_v=5.0, max_linear_mps=0.05, max_angular_rps=0.2)
    ctl = VisualForceController(cfg, K)
    s_d = Camera(DOWN, [0.0, 0.0, 0.3]).project(MARKS)[0]
    s = Camera(DOWN @ rot([0.2, 0.1, 0.8]), [0.05, 0.0, 0.45]).project(MARKS)[0]
    out = ctl.compute_detailed(s, s_d)
    assert out.scale < 1.0
    assert np.linalg.norm(out.twist[:3]) <= cfg.max_linear_mps + 1e-12
    assert np.linalg.norm(out.twist[3:]) <= cfg.max_angular_rps + 1e-12
    assert np.allclose(out.twist, out.visual * out.scale)
    cos = out.twist @ out.visual / (np.linalg.norm(out.twist) * np.linalg.norm(out.visual))
    assert cos == pytest.approx(1.0, abs=1e-12)


def test_bad_inputs_raise_clear_errors():
    ctl = VisualForceController(ControlConfig(), K)
    s = np.zeros((4, 2)) + 100.0
    with pytest.raises(ValueError, match="no desired force"):
        ctl.compute(s + [[0, 0], [50, 0], [50, 50], [0, 50]], s, force_n=3.0,
                    normal_cam=[0.0, 0.0, 1.0])
    ctl = VisualForceController(ControlConfig(), K, force_desired_n=10.0)
    with pytest.raises(ValueError, match="N ≥ 4"):
        ctl.compute(s[:3], s[:3])
    with pytest.raises(ValueError, match="both normal_cam and force_n"):
        ctl.compute(s, s, force_n=3.0)
    with pytest.raises(ValueError, match="zero-length"):
        ctl.compute(s, s, force_n=3.0, normal_cam=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="K"):
        VisualForceController(ControlConfig(), np.eye(2))


def test_out_of_contact_the_tool_approaches_at_least_at_approach_mps():
    cfg = ControlConfig(lambda_f=0.002, approach_mps=0.02, approach_below_fraction=0.2,
                        max_linear_mps=1.0, max_angular_rps=10.0)
    ctl = VisualForceController(cfg, K, force_desired_n=5.0)
    s_d = Camera(DOWN, [0.0, 0.0, 0.3]).project(MARKS)[0]
    n = np.array([0.0, 0.0, 1.0])
    # F = 0: eq. 3 gives 0.002·5 = 10 mm/s towards the surface; the guarded approach 20 mm/s
    out = ctl.compute_detailed(s_d, s_d, force_n=0.0, normal_cam=n)
    np.testing.assert_allclose(out.force, [0.0, 0.0, 0.02], atol=1e-12)
    # F = 0.9 N < 0.2·F_d = 1 N: still out of contact, still 20 mm/s
    assert ctl.compute_detailed(s_d, s_d, force_n=0.9, normal_cam=n).force[2] == 0.02
    # in contact (F ≥ 1 N) eq. 3 alone: 0.002·(5 − 3) = 4 mm/s
    out = ctl.compute_detailed(s_d, s_d, force_n=3.0, normal_cam=n)
    np.testing.assert_allclose(out.force, [0.0, 0.0, 0.004], atol=1e-12)
    # and the paper's law by default (approach_mps 0): 10 mm/s at F = 0
    plain = VisualForceController(ControlConfig(max_linear_mps=1.0), K, force_desired_n=5.0)
    np.testing.assert_allclose(plain.compute_detailed(s_d, s_d, force_n=0.0, normal_cam=n)
                               .force, [0.0, 0.0, 0.01], atol=1e-12)


def test_intrinsics_check_is_np_allclose_on_the_last_row():
    """`check_intrinsics` tests K's last row as np.allclose(row, [0, 0, 1]) does (it is
    written out element by element for speed): the same verdict on rows near and at the
    bound, and on NaN."""
    from vfd_hal.control.interaction import check_intrinsics
    rng = np.random.default_rng(11)
    for _ in range(3000):
        row = np.array([0.0, 0.0, 1.0]) + rng.choice([0.0, 1.0], 3) * rng.normal(0.0, 2e-5, 3)
        K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], row])
        try:
            check_intrinsics(K)
            ok = True
        except ValueError:
            ok = False
        assert ok == bool(np.allclose(row, [0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="pinhole"):
        check_intrinsics(np.array([[400.0, 0, 160], [0, 400, 120], [0, 0, np.nan]]))
