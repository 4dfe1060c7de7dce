"""`vfd calibrate camera`: intrinsics and distortion from chessboard images rendered through
a known camera (sim/board.py), with noise; the corner order; the undistortion helpers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS, SCENARIO
from vfd_hal.calibrate.camera import calibrate_camera
from vfd_hal.calibrate.chessboard import Chessboard, board_pose, find_corners
from vfd_hal.calibration import CameraCalibration, Undistorter, load_calibration
from vfd_hal.cli.main import main
from vfd_hal.config import load_config
from vfd_sim.board import BoardRenderer, distort_image, random_board_views

# another camera than the project's (f, principal point off centre, a barrel lens)
TRUTH = CameraCalibration(width=320, height=240, fx=412.0, fy=405.0, cx=163.2, cy=116.1,
                          distortion=(-0.25, 0.12, 0.0008, -0.0005, 0.0))
BOARD = Chessboard(9, 6, 0.025)


def _views(n: int, seed: int, camera=TRUTH, board=BOARD, noise=3.0):
    rng = np.random.default_rng(seed)
    r = BoardRenderer(board, camera)
    poses = random_board_views(board, camera, n, rng, distance_m=(0.45, 0.8), tilt_deg=50.0)
    return [(f"view_{i:02d}.png", r.render(T, noise_sigma=noise, rng=rng, blur_sigma_px=0.6))
            for i, T in enumerate(poses)], poses


@pytest.fixture(scope="module")
def views():
    return _views(25, seed=7)


def test_intrinsics_within_1_percent_and_2_px(views):
    res = calibrate_camera(views[0], BOARD)
    c = res.calibration
    assert abs(c.fx / TRUTH.fx - 1) < 0.01 and abs(c.fy / TRUTH.fy - 1) < 0.01
    assert abs(c.cx - TRUTH.cx) < 2.0 and abs(c.cy - TRUTH.cy) < 2.0
    assert (c.width, c.height) == (320, 240)
    assert res.rms_px < 0.3 and not res.rejected and len(res.used) == 25
    # the lens model: where the true camera puts a ray, the calibrated one puts it too
    # (forward projection of the same rays through both models, over the whole image)
    uu, vv = np.meshgrid(np.linspace(5, 314, 12), np.linspace(5, 234, 9))
    ideal = TRUTH.undistort_points(np.column_stack([uu.ravel(), vv.ravel()]))
    rays = np.column_stack([(ideal[:, 0] - TRUTH.cx) / TRUTH.fx,
                            (ideal[:, 1] - TRUTH.cy) / TRUTH.fy, np.ones(len(ideal))])
    got = c.project(np.eye(4), rays)
    assert np.abs(got - np.column_stack([uu.ravel(), vv.ravel()])).max() < 1.5


def test_cli_writes_a_file_that_a_cell_config_names(tmp_path, views):
    paths = []
    for name, img in views[0][:12]:
        cv2.imwrite(str(tmp_path / name), img)
        paths.append(str(tmp_path / name))
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", "camera", *paths, "--board", "9x6", "--square-mm", "25",
                 "--out", str(out)]) == 0
    cal = load_calibration(out)
    assert cal.hand_eye is None and cal.laser is None  # the camera section only
    assert abs(cal.camera.fx / TRUTH.fx - 1) < 0.01
    assert cal.source["command"].startswith("vfd calibrate camera")
    cfg = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    cfg["scenario"] = str(SCENARIO)
    cfg["calibration"] = ["camera.yaml"]           # relative to the config
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(cfg))
    assert load_config(tmp_path / "cell.yaml").geometry.camera == cal.camera


def test_a_fit_worse_than_the_limit_is_not_written(tmp_path, views, capsys):
    paths = []
    for name, img in views[0][:8]:
        cv2.imwrite(str(tmp_path / name), img)
        paths.append(str(tmp_path / name))
    out = tmp_path / "camera.yaml"
    rc = main(["calibrate", "camera", *paths, "--board", "9x6", "--square-mm", "25",
               "--max-rms", "0.001", "--out", str(out)])
    assert rc == 1 and not out.exists()
    assert "--max-rms" in capsys.readouterr().err


def test_too_few_boards_is_a_clear_input_error(tmp_path, capsys):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((240, 320), 90, np.uint8))
    assert main(["calibrate", "camera", str(blank), "--board", "9x6", "--square-mm", "25"]) == 2
    err = capsys.readouterr().err
    assert "found in 0 of 1 images" in err and "blank.png" in err
    assert main(["calibrate", "camera", str(blank), "--board", "9-6", "--square-mm", "25"]) == 2
    assert "COLSxROWS" in capsys.readouterr().err


@pytest.mark.parametrize("turn_deg", [0.0, 180.0, 90.0])
def test_corners_come_in_the_board_frame_order_however_the_board_lies(turn_deg):
    """The first corner is the board's origin (its first square black), whichever way
    the board is turned in the image: projecting the true pose's corners is the oracle."""
    cam = CameraCalibration(width=320, height=240, fx=400, fy=400, cx=159.5, cy=119.5)
    board = Chessboard(7, 4, 0.02)
    T = np.eye(4)
    a = np.deg2rad(turn_deg + 7.0)
    T[:3, :3] = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    T[:3, 3] = np.array([0.0, 0.0, 0.4]) - T[:3, :3] @ board.centre_m()
    img = BoardRenderer(board, cam).render(T, noise_sigma=1.0)
    got = find_corners(img, board)
    want = cam.project(T, board.object_points())
    assert np.abs(got - want).max() < 0.3
    T_est, rms = board_pose(got, board, cam)
    assert np.abs(T_est[:3, 3] - T[:3, 3]).max() < 1e-3 and rms < 0.3


def test_undistortion_inverts_opencv_projection():
    """cv2.projectPoints (the forward model) is the oracle for undistort_points."""
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-0.2, 0.2, 200), rng.uniform(-0.15, 0.15, 200),
                         np.full(200, 0.5)])
    measured = TRUTH.project(np.eye(4), X)
    ideal = TRUTH.undistort_points(measured)
    pinhole = X[:, :2] / X[:, 2:] * [TRUTH.fx, TRUTH.fy] + [TRUTH.cx, TRUTH.cy]
    np.testing.assert_allclose(ideal, pinhole, atol=1e-6)
    np.testing.assert_allclose(TRUTH.distort_points(ideal), measured, atol=1e-6)


def test_undistorted_image_is_the_pinhole_image():
    """A board through the distorted lens, rectified, looks like the board through the
    ideal pinhole: its corners land where the pinhole projects them."""
    pin = TRUTH.model_copy(update={"distortion": (0.0,) * 5})
    _, poses = _views(1, seed=3, camera=pin, noise=0.0)
    img_pin = BoardRenderer(BOARD, pin).render(poses[0])
    img_dist = distort_image(img_pin, TRUTH)
    rect = Undistorter(TRUTH).image(img_dist)
    got = find_corners(rect, BOARD)
    want = pin.project(poses[0], BOARD.object_points())
    assert np.abs(got - want).max() < 0.4     # two bilinear resamplings
    assert np.abs(find_corners(img_dist, BOARD) - want).max() > 2.0  # it was distorted
