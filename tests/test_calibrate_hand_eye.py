"""`vfd calibrate hand-eye`: T_flange_camera from board views at known arm poses, from a
views file and by driving the (mock) arm itself, within the safety limits and stops."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS, SCENARIO
from vfd_hal import DeviceContext
from vfd_hal.calibrate.chessboard import Chessboard, find_corners
from vfd_hal.calibrate.collect import CollectAborted, Collector, CollectSettings
from vfd_hal.calibrate.hand_eye import (
    HandEyeView,
    rotation_angle_deg,
    solve_hand_eye,
    write_views,
)
from vfd_hal.calibration import NOMINAL, CameraCalibration, RigidTransform, load_calibration
from vfd_hal.cli.main import main
from vfd_hal.errors import InputError
from vfd_hal.runtime.clock import SimClock
from vfd_hal.runtime.safety import ArmSafety
from vfd_hal.scenario import load_scenario
from vfd_hal.types import Wrench
from vfd_sim.board import BoardCamera, BoardRenderer, board_on_base_plane
from vfd_sim.mock_backends import MockArm, MockCamera, MockForceTorque

CAM = CameraCalibration(width=320, height=240, fx=400.0, fy=400.0, cx=159.5, cy=119.5)
BOARD = Chessboard(9, 6, 0.012)
# a camera mount other than the nominal one: 4 mm / 3 mm off, turned by about 2.7°
TRUE_X = RigidTransform(translation_m=(0.034, -0.003, 0.037), rpy_deg=(1.5, -1.0, 2.0)).matrix()
R_DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])


def _rot(axis, deg):
    from vfd_hal.kinematics import rot_axis

    return rot_axis(axis, np.deg2rad(deg))


def _flange_poses(tilt=10.0, yaw=15.0):
    """Flange poses around a tool tip at (0.6, 0, 0.03), tool pointing down."""
    out = []
    for a, b, c in [(0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (1, 1, 1),
                    (-1, 1, -1), (1, -1, -1), (-1, -1, 1), (0, 0, 1), (0, 0, -1)]:
        T = np.eye(4)
        T[:3, :3] = _rot((1, 0, 0), a * tilt) @ _rot((0, 1, 0), b * tilt) @ R_DOWN \
            @ _rot((0, 0, 1), c * yaw)
        T[:3, 3] = (0.6, 0.0, 0.03)
        out.append(T @ np.linalg.inv(NOMINAL.T_flange_tool()))
    return out


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(11)
    r = BoardRenderer(BOARD, CAM)
    Z = board_on_base_plane(0.635, 0.0, BOARD, yaw_rad=0.1)
    out = []
    for i, F in enumerate(_flange_poses()):
        img = r.render(np.linalg.inv(F @ TRUE_X) @ Z, noise_sigma=3.0, rng=rng,
                       blur_sigma_px=0.6)
        out.append((f"view_{i:03d}.png", F, img))
    return out


def _errors(T):
    dt = float(np.linalg.norm(T[:3, 3] - TRUE_X[:3, 3])) * 1e3
    return dt, rotation_angle_deg(T[:3, :3].T @ TRUE_X[:3, :3])


def test_hand_eye_within_1_mm_and_half_a_degree(views):
    hv = [HandEyeView(n, F, find_corners(img, BOARD)) for n, F, img in views]
    assert sum(v.corners is not None for v in hv) >= 9
    res = solve_hand_eye(hv, BOARD, CAM)
    dt, dr = _errors(res.T_flange_camera)
    assert dt < 1.0 and dr < 0.5, (dt, dr)
    assert res.rms_px < 0.5 and res.board_spread_mm < 1.0 and res.board_spread_deg < 0.5
    # nominal is 5.1 mm / 2.7° away: the result is the truth, not the nominal mount
    assert _errors(NOMINAL.T_flange_camera())[0] > 4.0
    # the board where the views put it, against where it was
    Z = board_on_base_plane(0.635, 0.0, BOARD, yaw_rad=0.1)
    assert np.linalg.norm(res.T_base_board[:3, 3] - Z[:3, 3]) < 1e-3


def test_the_closed_form_methods_agree_and_refinement_does_not_hurt(views):
    hv = [HandEyeView(n, F, find_corners(img, BOARD)) for n, F, img in views]
    got = {m: _errors(solve_hand_eye(hv, BOARD, CAM, method=m, refine=False).T_flange_camera)
           for m in ("park", "tsai", "horaud", "daniilidis")}
    for m, (dt, dr) in got.items():
        assert dt < 1.0 and dr < 0.5, (m, dt, dr)
    refined = _errors(solve_hand_eye(hv, BOARD, CAM, method="park").T_flange_camera)
    assert refined[1] <= got["park"][1] + 0.02


def test_views_file_through_the_cli(tmp_path, views):
    T_ft = NOMINAL.T_flange_tool()
    entries = []
    for name, F, img in views:
        cv2.imwrite(str(tmp_path / name), img)
        entries.append((name, F @ T_ft))          # as the arm reports: the tool pose
    write_views(tmp_path / "views.yaml", entries, frame="tool", tool_frame=T_ft)
    cam_file = tmp_path / "camera.yaml"
    from vfd_hal.calibration import Calibration, save_calibration

    save_calibration(Calibration(camera=CAM), cam_file)
    out = tmp_path / "hand_eye.yaml"
    assert main(["calibrate", "hand-eye", "--views", str(tmp_path / "views.yaml"), "--camera",
                 str(cam_file), "--board", "9x6", "--square-mm", "12", "--out", str(out)]) == 0
    cal = load_calibration(out)
    dt, dr = _errors(cal.T_flange_camera())
    assert dt < 1.0 and dr < 0.5
    assert cal.camera is None and cal.source["report"]["method"] == "park"


def test_symmetric_board_is_refused(views):
    with pytest.raises(InputError, match="symmetric"):
        solve_hand_eye([], Chessboard(8, 6, 0.012), CAM)


# -- collecting the views by driving the arm -------------------------------------------------
class _Cell:
    """Mock arm and F/T on one sim clock, a board camera with a true mount."""

    def __init__(self, force=None, T_flange_camera=TRUE_X):
        self.clock = SimClock()
        self.ctx = DeviceContext(clock=self.clock.now, scenario=load_scenario(SCENARIO), seed=3)
        self.arm = MockArm(None, self.ctx)
        self.arm.configure()
        self.arm.activate()
        world = self.arm.world
        # the board on the table where the camera looks at the start
        T_cam = world.T_world_base @ _flange(world.q) @ T_flange_camera
        o, z = T_cam[:3, 3], T_cam[:3, 2]
        hit = o - z * (o[2] / z[2])
        self.T_world_board = board_on_base_plane(hit[0], hit[1], BOARD, yaw_rad=0.05)
        self.camera = BoardCamera(BoardRenderer(BOARD, CAM), self.T_world_board,
                                  T_flange_camera, noise_sigma=3.0, context=self.ctx)
        self.camera.configure()
        self.camera.activate()
        self.ft = _ForceTorque(self.ctx, force)
        self.writes = []
        orig = self.arm.write

        def spy(cmd):
            self.writes.append(cmd.as_vector())
            orig(cmd)

        self.arm.write = spy

    def sleep(self, dt):
        self.clock.set_ns(self.clock.now_ns() + int(dt * 1e9))

    def collector(self, safety=None, **kw):
        safety = safety or ArmSafety(0.05, 0.05, 0.3, 30.0, 60.0)
        return Collector(self.arm, self.camera, safety, ft=self.ft, clock=self.clock.now,
                         sleep=self.sleep, **kw)


def _flange(q):
    from vfd_drivers.pa10 import model

    return model.PA10.flange_pose(q)


class _ForceTorque(MockForceTorque):
    def __init__(self, ctx, force):
        super().__init__(None, ctx)
        self.configure()
        self.force = force  # callable t -> N, or None: the mock contact model

    def _read(self):
        w = super()._read()
        if self.force is not None:
            w = Wrench(np.array([0.0, 0.0, -self.force(self.context.now())]), w.torque, w.header)
        return w


def test_collect_drives_safe_poses_and_calibrates_within_1_mm_half_a_degree():
    cell = _Cell()
    start = cell.arm.read().tool_pose
    start_tip, start_R = start.position.copy(), start.rotation_matrix()
    settings = CollectSettings(linear_mps=0.02, angular_rps=0.2)
    got = cell.collector(settings=settings).run()
    assert len(got.views) == 12
    # speeds stayed within the caps, and the arm went back to where it started
    v = np.array(cell.writes)
    assert np.linalg.norm(v[:, :3], axis=1).max() <= 0.02 + 1e-9
    assert np.linalg.norm(v[:, 3:], axis=1).max() <= 0.2 + 1e-9
    end = cell.arm.read().tool_pose   # (the 7-DOF arm's joints may differ: redundancy)
    assert np.linalg.norm(end.position - start_tip) < 5e-4
    assert rotation_angle_deg(end.rotation_matrix().T @ start_R) < 0.15
    assert not np.any(cell.writes[-1])
    # the tip never went below where it started (it only lifts, then turns about itself)
    tips = [vw.T_base_tool[2, 3] for vw in got.views]
    assert min(tips) > start_tip[2] + 0.029
    T_ft = NOMINAL.T_flange_tool()
    hv = [HandEyeView(f"v{i}", vw.T_base_tool @ np.linalg.inv(T_ft),
                      find_corners(vw.image, BOARD)) for i, vw in enumerate(got.views)]
    assert sum(h.corners is not None for h in hv) >= 9
    res = solve_hand_eye(hv, BOARD, CAM)
    dt, dr = _errors(res.T_flange_camera)
    assert dt < 1.0 and dr < 0.5, (dt, dr)


def test_a_force_above_the_stop_limit_stops_the_arm_and_aborts():
    cell = _Cell(force=lambda t: 0.0 if t < 1.5 else 80.0)
    with pytest.raises(CollectAborted, match=r"protective_stop: \|F\| = 80.0 N > 60.0 N"):
        cell.collector().run()
    assert not np.any(cell.arm.world.qdot)  # stopped where it was


def test_an_estop_aborts_and_an_unreachable_pose_times_out():
    cell = _Cell()
    t_stop = 1.0
    with pytest.raises(CollectAborted, match="estop"):
        cell.collector(estop=lambda: cell.clock.now() > t_stop).run()
    assert not np.any(cell.arm.world.qdot)
    cell = _Cell()
    far = np.eye(4)
    far[:3, 3] = (3.0, 0.0, 0.5)                     # out of the PA-10's reach
    with pytest.raises(CollectAborted, match="pose 0 not reached within 5 s"):
        cell.collector(settings=CollectSettings(move_timeout_s=5.0)).run(poses=[far])
    assert not np.any(cell.arm.world.qdot)


class _MockBoardCamera(MockCamera):
    """The config's mock camera, showing a chessboard on the table (for the CLI path)."""

    def _on_configure(self) -> None:
        super()._on_configure()
        world = self.scene.world
        T_cam = world.T_world_base @ _flange(world.q) @ NOMINAL.T_flange_camera()
        o, z = T_cam[:3, 3], T_cam[:3, 2]
        hit = o - z * (o[2] / z[2])
        self.board_cam = BoardCamera(BoardRenderer(BOARD, CAM),
                                     board_on_base_plane(hit[0], hit[1], BOARD),
                                     NOMINAL.T_flange_camera(), context=self.context)
        self.board_cam.world = world

    def _read(self):
        return self.board_cam._read()


def test_cli_collect_on_the_mock_cell(tmp_path, monkeypatch, capsys):
    from vfd_hal import registry

    real_load = registry.load
    monkeypatch.setattr(registry, "load", lambda kind, name: _MockBoardCamera
                        if (kind, name) == ("camera", "mock") else real_load(kind, name))
    from vfd_hal.calibration import Calibration, save_calibration

    cfg = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    cfg["scenario"] = str(SCENARIO)
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(cfg))
    save_calibration(Calibration(camera=CAM), tmp_path / "camera.yaml")
    args = ["calibrate", "hand-eye", str(tmp_path / "cell.yaml"), "--collect", "--camera",
            str(tmp_path / "camera.yaml"), "--board", "9x6", "--square-mm", "12",
            "--views-dir", str(tmp_path / "views"), "--out", str(tmp_path / "he.yaml")]
    # it moves the arm: without a terminal to ask, it wants --yes; the tool only goes up
    assert main(args) == 2
    assert "--yes" in capsys.readouterr().err
    assert main(args + ["--yes", "--lift-mm", "-5"]) == 2
    assert "--lift-mm -5 outside [10, 200]" in capsys.readouterr().err
    assert main(args + ["--yes"]) == 0, capsys.readouterr().err
    assert len(list((tmp_path / "views").glob("view_*.png"))) == 12
    views = yaml.safe_load((tmp_path / "views" / "views.yaml").read_text())
    assert views["frame"] == "tool" and views["tool_frame"]["translation_m"] == [0, 0, 0.235]
    cal = load_calibration(tmp_path / "he.yaml")
    T = cal.T_flange_camera()
    assert np.linalg.norm(T[:3, 3] - NOMINAL.T_flange_camera()[:3, 3]) < 1e-3
