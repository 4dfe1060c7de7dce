"""PA-10 kinematics: FK, Jacobian, DLS with limits, the ready pose and the generated URDF."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vfd_drivers.pa10 import model as M
from vfd_hal.kinematics import matrix_rpy, matrix_to_quaternion, rpy_matrix

RNG = np.random.default_rng(20240611)


def random_q(n: int = 1, shrink: float = 0.9) -> np.ndarray:
    return RNG.uniform(M.Q_MIN * shrink, M.Q_MAX * shrink, size=(n, 7))


def test_zero_configuration_points_up_with_public_link_lengths():
    T = M.PA10.flange_pose(np.zeros(7))
    assert np.allclose(T[:3, 3], [0, 0, 0.315 + 0.45 + 0.50 + 0.08])
    tip = M.fk(np.zeros(7))
    assert np.allclose(tip[:3, 3], [0, 0, 1.345 + M.FT_SENSOR_OFFSET + M.TOOL_LENGTH])
    assert np.allclose(tip[:3, :3], np.eye(3))


def test_elbow_bend_moves_forearm_about_x():
    q = np.zeros(7)
    q[3] = np.pi / 2  # E1 about x: the forearm swings from +z to -y
    p = M.PA10.flange_pose(q)[:3, 3]
    assert np.allclose(p, [0, -(0.50 + 0.08), 0.315 + 0.45])


def test_jacobian_matches_finite_differences():
    h = 1e-6
    for q in random_q(20):
        T, J = M.PA10.fk_jacobian(q)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            Tp, Tm = M.fk(q + dq), M.fk(q - dq)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T  # = [w]x
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            assert np.allclose(J[:3, i], v, atol=1e-6)
            assert np.allclose(J[3:, i], w, atol=1e-6)
        assert np.allclose(M.jacobian(q), J)


def test_twist_is_achieved_away_from_singularities():
    checked = 0
    for q in random_q(50, shrink=0.6):
        J = M.jacobian(q)
        if np.linalg.svd(J, compute_uv=False)[-1] < 0.05:
            continue
        twist = RNG.normal(size=6) * np.array([0.05, 0.05, 0.05, 0.1, 0.1, 0.1])
        qd = M.twist_to_joint_velocity(q, twist, damping=1e-4,
                                       qdot_limits=np.full(7, 100.0), limit_margin=1e-3)
        assert np.allclose(J @ qd, twist, atol=1e-5 * max(1.0, np.abs(twist).max()))
        checked += 1
    assert checked >= 20


def test_velocity_limits_scale_uniformly():
    q = M.READY_Q
    twist = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 1 m/s: far beyond the limits
    limits = np.full(7, 0.2)
    qd = M.twist_to_joint_velocity(q, twist, qdot_limits=limits)
    assert np.max(np.abs(qd)) == pytest.approx(0.2)
    v = M.jacobian(q) @ qd
    assert np.allclose(v[1:], 0, atol=1e-4)  # direction kept
    assert v[0] > 0


def test_joint_limits_block_motion_toward_them():
    q = M.READY_Q.copy()
    q[1] = M.Q_MAX[1]  # S2 at its upper limit
    for _ in range(30):
        twist = RNG.normal(size=6) * 0.1
        qd = M.twist_to_joint_velocity(q, twist)
        assert qd[1] <= 0.0
    q[1] = M.Q_MAX[1] - 0.05  # inside the 0.1 rad margin: slowed to at most half
    base = M.twist_to_joint_velocity(M.READY_Q, np.array([0.3, 0, 0, 0, 0, 0]))
    near = M.twist_to_joint_velocity(q, np.array([0.3, 0, 0, 0, 0, 0]))
    if base[1] > 0:
        assert near[1] <= 0.5 * base[1] + 1e-9


def test_integrated_motion_never_leaves_the_limits():
    q = M.READY_Q.copy()
    dt = 0.01
    for _ in range(400):  # push forward for 4 s at 0.3 m/s: the arm runs out of reach
        qd = M.twist_to_joint_velocity(q, np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]))
        q = q + qd * dt
        assert np.all(q <= M.Q_MAX + 1e-9) and np.all(q >= M.Q_MIN - 1e-9)


def test_ready_pose_points_down_at_the_surface_and_is_well_conditioned():
    T = M.fk(M.READY_Q)
    assert np.allclose(T[:3, 3], M.READY_TIP, atol=1e-9)
    assert np.allclose(T[:3, 2], [0, 0, -1], atol=1e-9)  # tool z straight down
    assert np.min(np.minimum(M.Q_MAX - M.READY_Q, M.READY_Q - M.Q_MIN)) > np.deg2rad(30)
    assert np.linalg.svd(M.jacobian(M.READY_Q), compute_uv=False)[-1] > 0.2
    cam = M.camera_pose(M.READY_Q)
    # the camera looks straight down from the standoff, the tool tip in view behind its axis
    assert np.allclose(cam[:3, 2], [0, 0, -1], atol=1e-9)
    assert np.isclose(cam[2, 3] - T[2, 3], M.CAMERA_STANDOFF, atol=1e-9)
    tip_cam = np.linalg.inv(cam) @ np.append(T[:3, 3], 1.0)
    assert tip_cam[2] > 0 and abs(tip_cam[0] / tip_cam[2]) < 0.3  # inside a 320 px / 400 px view
    ft = M.ft_sensor_pose(M.READY_Q)
    assert np.allclose(ft[:3, 3], T[:3, 3] + [0, 0, M.TOOL_LENGTH], atol=1e-9)
    # the laser's axis crosses the optical axis at the standoff
    las = M.laser_pose(M.READY_Q)
    target = cam[:3, 3] + M.CAMERA_STANDOFF * cam[:3, 2]
    to_target = (target - las[:3, 3]) / np.linalg.norm(target - las[:3, 3])
    assert np.allclose(las[:3, 2], to_target, atol=1e-9)


def test_rotation_helpers_round_trip():
    for r, p, y in RNG.uniform(-1.5, 1.5, size=(20, 3)):
        R = rpy_matrix(r, p, y)
        assert np.allclose(rpy_matrix(*matrix_rpy(R)), R)
        x, yq, z, w = matrix_to_quaternion(R)
        Rq = np.array([[1 - 2 * (yq * yq + z * z), 2 * (x * yq - z * w), 2 * (x * z + yq * w)],
                       [2 * (x * yq + z * w), 1 - 2 * (x * x + z * z), 2 * (yq * z - x * w)],
                       [2 * (x * z - yq * w), 2 * (yq * z + x * w), 1 - 2 * (x * x + yq * yq)]])
        assert np.allclose(Rq, R)


def test_bad_input_is_rejected_with_clear_errors():
    with pytest.raises(ValueError, match="7 joint values"):
        M.fk(np.zeros(6))
    with pytest.raises(ValueError, match="twist"):
        M.twist_to_joint_velocity(M.READY_Q, [0, 0, np.nan, 0, 0, 0])
    with pytest.raises(KeyError, match="unknown frame"):
        M.PA10.pose(M.READY_Q, "gripper")


def test_committed_urdf_equals_generated_text():
    from vfd_sim.urdf_gen import URDF_PATH

    assert Path(URDF_PATH).read_text(encoding="utf-8") == M.urdf(), (
        "sim/pa10.urdf is stale: run `python -m vfd_sim.urdf_gen`")


def test_pybullet_fk_matches_the_model():
    p = pytest.importorskip("pybullet")
    from vfd_sim.urdf_gen import URDF_PATH

    cid = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(URDF_PATH), useFixedBase=True, physicsClientId=cid)
        names = {p.getJointInfo(robot, j, physicsClientId=cid)[1].decode(): j
                 for j in range(p.getNumJoints(robot, physicsClientId=cid))}
        links = {p.getJointInfo(robot, j, physicsClientId=cid)[12].decode(): j
                 for j in range(p.getNumJoints(robot, physicsClientId=cid))}
        for q in random_q(25, shrink=1.0):
            for name, qi in zip(M.JOINT_NAMES, q, strict=True):
                p.resetJointState(robot, names[name], qi, physicsClientId=cid)
            ours = {"tool_tip": M.fk(q), "camera": M.camera_pose(q),
                    "ft_sensor": M.ft_sensor_pose(q), "flange": M.PA10.flange_pose(q),
                    "laser": M.laser_pose(q)}
            for i, F in enumerate(M.frames(q)[:7]):
                ours[f"link{i + 1}"] = F
            for link, T in ours.items():
                st = p.getLinkState(robot, links[link], computeForwardKinematics=True,
                                    physicsClientId=cid)
                pos, orn = np.array(st[4]), np.array(st[5])
                assert np.linalg.norm(pos - T[:3, 3]) < 1e-6, link
                R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
                assert np.allclose(R, T[:3, :3], atol=1e-6), link
    finally:
        p.disconnect(cid)


def test_compiled_fk_is_the_python_chain_bit_for_bit():
    """The PA-10's joints all turn about frame axes: `fk`, `frames` and `fk_jacobian` run
    the compiled chain (`_chain_axes`, `_jacobian_axes`). Same poses and Jacobian as the
    plain-Python chain, bit for bit, over 2000 random configurations (and the
    finite-difference test above checks the Jacobian itself)."""
    chain = M.PA10
    assert chain._axes_only
    rng = np.random.default_rng(21)
    try:
        for q in rng.uniform(chain.lower, chain.upper, (2000, chain.n)):
            T1, J1 = chain.fk_jacobian(q)
            F1, P1 = chain.frames(q), chain.fk(q)
            chain._axes_only = False
            T0, J0 = chain.fk_jacobian(q)
            F0, P0 = chain.frames(q), chain.fk(q)
            chain._axes_only = True
            assert np.array_equal(T0, T1) and np.array_equal(J0, J1)
            assert np.array_equal(F0, F1) and np.array_equal(P0, P1)
    finally:
        chain._axes_only = True
