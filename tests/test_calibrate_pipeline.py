"""The calibration files feed the run: configs/mock.yaml calibrated from images (camera,
hand–eye, laser, each measured from synthetic views of the simulated cell) detects what it
detects with its true calibration (`vfd calibrate truth`); and a camera with a distorted
lens, with its calibration, detects what the pinhole camera does (the controller and the
detector undistort the marks and the light path's image)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS, SCENARIO
from vfd_hal import DeviceContext
from vfd_hal.calibrate.camera import calibrate_camera
from vfd_hal.calibrate.chessboard import Chessboard, board_pose, find_corners
from vfd_hal.calibrate.collect import Collector
from vfd_hal.calibrate.hand_eye import HandEyeView, rotation_angle_deg, solve_hand_eye
from vfd_hal.calibrate.laser import RingView, calibrate_laser, plane_from_board, ring_crossings_of
from vfd_hal.calibration import Calibration, RigidTransform, save_calibration
from vfd_hal.cli.main import main
from vfd_hal.config import load_config
from vfd_hal.kinematics import rot_axis
from vfd_hal.runtime.clock import SimClock
from vfd_hal.runtime.runner import CellRun
from vfd_hal.runtime.safety import ArmSafety
from vfd_hal.scenario import load_scenario
from vfd_hal.surface import Surface
from vfd_sim.board import (
    BoardCamera,
    BoardRenderer,
    LensWarp,
    board_on_base_plane,
    random_board_views,
)
from vfd_sim.mock_backends import MockArm, MockCamera
from vfd_sim.render import RingLaser, SceneRenderer, look_down_pose

pytestmark = pytest.mark.slow
DURATION_S = 6.5  # the step is crossed at about 5.5 s


def _measure(truth: Calibration, tmp_path):
    """camera.yaml, hand_eye.yaml, laser.yaml measured from synthetic views of the cell."""
    rng = np.random.default_rng(2024)
    # 1. intrinsics: a 9x6 board of 25 mm squares held 0.45-0.8 m in front of the camera
    big = Chessboard(9, 6, 0.025)
    r = BoardRenderer(big, truth.camera)
    imgs = [(f"c{i}", r.render(T, noise_sigma=3.0, rng=rng, blur_sigma_px=0.6))
            for i, T in enumerate(random_board_views(big, truth.camera, 20, rng,
                                                     distance_m=(0.45, 0.8), tilt_deg=50))]
    cam = calibrate_camera(imgs, big).calibration
    # 2. hand-eye: the arm drives itself around its start pose over a 9x6, 12 mm board
    small = Chessboard(9, 6, 0.012)
    clock = SimClock()
    ctx = DeviceContext(clock=clock.now, scenario=load_scenario(SCENARIO), seed=5)
    arm = MockArm(None, ctx)
    arm.configure()
    arm.activate()
    w = arm.world
    from vfd_drivers.pa10 import model

    X = truth.T_flange_camera()
    T_cam = w.T_world_base @ model.PA10.flange_pose(w.q) @ X
    hit = T_cam[:3, 3] - T_cam[:3, 2] * (T_cam[2, 3] / T_cam[2, 2])
    board_cam = BoardCamera(BoardRenderer(small, truth.camera),
                            board_on_base_plane(hit[0], hit[1], small, 0.05), X,
                            noise_sigma=3.0, context=ctx)
    board_cam.configure()
    board_cam.activate()
    got = Collector(arm, board_cam, ArmSafety(0.05, 0.02, 0.2, 30.0, 60.0), clock=clock.now,
                    sleep=lambda dt: clock.set_ns(clock.now_ns() + int(dt * 1e9))).run()
    arm.close()
    T_ft = truth.T_flange_tool()
    he = solve_hand_eye([HandEyeView(f"h{i}", v.T_base_tool @ np.linalg.inv(T_ft),
                                     find_corners(v.image, small))
                         for i, v in enumerate(got.views)], small, cam)
    # 3. laser: the rings on the board at six poses, the board's plane from its image
    las = truth.laser
    rings = SceneRenderer(truth.camera.intrinsics(), Surface(kind="flat"), noise_sigma=2.0,
                          laser=RingLaser(offset_m=las.apex_m, axis=tuple(las.unit_axis()),
                                          half_angles_deg=las.half_angles_deg,
                                          thickness_deg=0.3))
    boards = BoardRenderer(small, truth.camera)
    T_board = board_on_base_plane(0.0, 0.0, small)
    views = []
    for i, (h, ax, ay) in enumerate([(0.17, 0, 0), (0.20, 6, 0), (0.23, 0, 6),
                                     (0.26, -6, 0), (0.19, 0, -6), (0.22, 4, 4)]):
        T = look_down_pose(0.0, 0.0, h)
        T[:3, :3] = rot_axis((1, 0, 0), np.deg2rad(ax)) @ rot_axis((0, 1, 0), np.deg2rad(ay)) \
            @ T[:3, :3]
        b = boards.render(np.linalg.inv(T) @ T_board, noise_sigma=3.0, rng=rng)
        n, d = plane_from_board(board_pose(find_corners(b, small), small, cam)[0])
        uv, ring = ring_crossings_of(rings.render(T, rng=rng), len(las.half_angles_deg))
        views.append(RingView(f"l{i}", uv, ring, n, d))
    laser = calibrate_laser(views, cam, len(las.half_angles_deg)).calibration
    files = []
    for name, cal in (("camera", Calibration(camera=cam)),
                      ("hand_eye", Calibration(hand_eye=RigidTransform.from_matrix(
                          he.T_flange_camera))),
                      ("laser", Calibration(laser=laser))):
        files.append(save_calibration(cal, tmp_path / f"{name}.yaml", command="test"))
    return files


def _config(tmp_path, name: str, calibration: list[str]) -> str:
    data = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    data["scenario"] = str(SCENARIO)
    data["calibration"] = [str(c) for c in calibration]
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def _run(config: str) -> tuple[dict, np.ndarray]:
    """The summary and the tool path (t, x, y, z per arm sample; lockstep: repeatable)."""
    cell = CellRun(load_config(config), duration_s=DURATION_S, progress=False)
    summary = cell.run()
    return summary, np.array(sorted(cell.recorder.path))


def _same_detections(a: dict, b: dict) -> None:
    assert a["status"] == b["status"] == "ok"
    da, db = a["detections"], b["detections"]
    assert len(da) == len(db) >= 1
    for x, y in zip(da, db, strict=True):
        assert abs(x["t_s"] - y["t_s"]) <= 0.021          # two camera frames
        assert np.linalg.norm(np.subtract(x["position_m"], y["position_m"])) <= 1e-3
    ea, eb = a["evaluation"]["fused"], b["evaluation"]["fused"]
    assert (ea["tp"], ea["fp"], ea["fn"]) == (eb["tp"], eb["fp"], eb["fn"])


@pytest.fixture(scope="module")
def truth_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("truth")
    truth_file = tmp / "truth.yaml"
    assert main(["calibrate", "truth", str(CONFIGS / "mock.yaml"), "--out",
                 str(truth_file)]) == 0
    from vfd_hal.calibration import load_calibration

    truth = load_calibration(truth_file)
    summary, path = _run(_config(tmp, "cell_truth", [truth_file]))
    assert summary["evaluation"]["fused"]["tp"] == 1   # the truth run itself finds the step
    return truth, summary, path


def test_calibrated_from_images_detects_as_the_true_calibration(tmp_path, truth_run):
    truth, summary_truth, _ = truth_run
    files = _measure(truth, tmp_path)
    cal = load_config(_config(tmp_path, "cell_measured", files)).geometry
    # what was measured is close to the truth (and is what the run uses)
    assert abs(cal.camera.fx / truth.camera.fx - 1) < 0.01
    dX = np.linalg.inv(truth.T_flange_camera()) @ cal.T_flange_camera()
    assert np.linalg.norm(dX[:3, 3]) < 1e-3 and rotation_angle_deg(dX[:3, :3]) < 0.5
    assert np.linalg.norm(np.subtract(cal.laser.apex_m, truth.laser.apex_m)) < 1e-3
    _same_detections(_run(_config(tmp_path, "cell_measured", files))[0], summary_truth)


class _LensCamera(MockCamera):
    """The mock camera behind a barrel lens (its pinhole rendering warped)."""

    LENS = (-0.3, 0.1, 0.0005, -0.0004, 0.0)

    def _read(self):
        img = super()._read()
        img.data = self._lens(img.data)
        return img

    def _on_configure(self) -> None:
        super()._on_configure()
        from vfd_hal.calibration import CameraCalibration

        k = self.intrinsics
        self._lens = LensWarp(CameraCalibration(width=k.width, height=k.height, fx=k.fx,
                                                fy=k.fy, cx=k.cx, cy=k.cy,
                                                distortion=self.LENS))


def test_a_distorted_camera_with_its_calibration_detects_as_the_pinhole_one(
        tmp_path, truth_run, monkeypatch):
    from vfd_hal import registry

    truth, summary_truth, path_truth = truth_run
    lens = truth.model_copy(update={"camera": truth.camera.model_copy(
        update={"distortion": _LensCamera.LENS})})
    save_calibration(lens, tmp_path / "lens.yaml")
    real_load = registry.load
    monkeypatch.setattr(registry, "load", lambda kind, name: _LensCamera
                        if (kind, name) == ("camera", "mock") else real_load(kind, name))
    summary, path = _run(_config(tmp_path, "cell_lens", [tmp_path / "lens.yaml"]))
    _same_detections(summary, summary_truth)
    # the servo took the tool where the pinhole camera took it: within 0.08 mm all along
    # (measured 0.04 mm; with the lens uncorrected the path is 0.12 mm off in x, 0.32 mm
    # in z, while the step is detected all the same: detection alone cannot tell)
    n = min(len(path), len(path_truth))
    assert np.abs(path[:n] - path_truth[:n])[:, 0].max() == 0.0   # same sample times
    assert np.abs(path[:n, 1:] - path_truth[:n, 1:]).max() < 8e-5
