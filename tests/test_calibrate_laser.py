"""`vfd calibrate laser`: the ring laser's apex, axis and half-angles from views of the
rings on a flat board (rendered by sim/render.py's SceneRenderer with a known laser), the
board's plane from a chessboard view at the same pose (sim/board.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from vfd_hal.calibrate.chessboard import Chessboard, board_pose, find_corners
from vfd_hal.calibrate.laser import (
    RingView,
    calibrate_laser,
    plane_from_board,
    ring_crossings_of,
)
from vfd_hal.calibration import (
    NOMINAL,
    Calibration,
    CameraCalibration,
    LaserCalibration,
    load_calibration,
    paper_half_angles,
    save_calibration,
)
from vfd_hal.cli.main import main
from vfd_hal.errors import InputError
from vfd_hal.kinematics import rot_axis
from vfd_hal.surface import Surface
from vfd_sim.board import BoardRenderer, board_on_base_plane, distort_image
from vfd_sim.render import RingLaser, SceneRenderer, look_down_pose

PINHOLE = CameraCalibration(width=320, height=240, fx=400.0, fy=400.0, cx=159.5, cy=119.5)
BOARD = Chessboard(9, 6, 0.012)
# a laser mounted off its nominal place: apex 6 mm away, axis turned by 1.4°, rings 2 % wider
_axis = rot_axis((0, 1, 0), np.deg2rad(1.2)) @ rot_axis((1, 0, 0), np.deg2rad(-0.8)) \
    @ NOMINAL.laser.unit_axis()
TRUTH = LaserCalibration(apex_m=(0.004, 0.097, -0.003), axis=tuple(_axis),
                         half_angles_deg=tuple(1.02 * np.array(paper_half_angles())))
# board poses: camera height above the board and tilts about x, y (deg)
POSES = [(0.17, 0, 0), (0.20, 6, 0), (0.23, 0, 6), (0.26, -6, 0), (0.19, 0, -6), (0.22, 4, 4)]


def _render(camera: CameraCalibration, seed: int = 0):
    """(ring image, board image) per pose, through `camera` (distortion by resampling the
    pinhole rendering of the rings; the board through the lens directly)."""
    pin = camera.model_copy(update={"distortion": (0.0,) * 5})
    laser = RingLaser(offset_m=TRUTH.apex_m, axis=tuple(TRUTH.unit_axis()),
                      half_angles_deg=TRUTH.half_angles_deg, thickness_deg=0.3)
    rings = SceneRenderer(pin.intrinsics(), Surface(kind="flat"), laser=laser, noise_sigma=3.0)
    boards = BoardRenderer(BOARD, camera)
    T_board = board_on_base_plane(0.0, 0.0, BOARD)
    rng = np.random.default_rng(seed)
    out = []
    for h, ax, ay in POSES:
        T = look_down_pose(0.0, 0.0, h)
        T[:3, :3] = rot_axis((1, 0, 0), np.deg2rad(ax)) @ rot_axis((0, 1, 0), np.deg2rad(ay)) \
            @ T[:3, :3]
        r = distort_image(rings.render(T, laser_on=True, rng=rng), camera)
        b = boards.render(np.linalg.inv(T) @ T_board, noise_sigma=3.0, rng=rng,
                          blur_sigma_px=0.6)
        out.append((r, b, T))
    return out


def _views(images, camera):
    views = []
    for i, (r, b, _T) in enumerate(images):
        plane = plane_from_board(board_pose(find_corners(b, BOARD), BOARD, camera)[0])
        uv, ring = ring_crossings_of(r, 7)
        views.append(RingView(f"v{i}", uv, ring, plane[0], plane[1]))
    return views


def _check(cal: LaserCalibration, apex_mm=1.0, axis_deg=0.5):
    d_apex = 1e3 * float(np.linalg.norm(np.subtract(cal.apex_m, TRUTH.apex_m)))
    d_axis = float(np.degrees(np.arccos(np.clip(cal.unit_axis() @ TRUTH.unit_axis(), -1, 1))))
    assert d_apex < apex_mm and d_axis < axis_deg, (d_apex, d_axis)
    np.testing.assert_allclose(cal.half_angles_deg, TRUTH.half_angles_deg, atol=0.02)
    return d_apex, d_axis


@pytest.fixture(scope="module")
def pinhole_images():
    return _render(PINHOLE)


def test_apex_within_1_mm_axis_within_half_a_degree(pinhole_images):
    res = calibrate_laser(_views(pinhole_images, PINHOLE), PINHOLE, 7)
    _check(res.calibration)
    assert len(res.residual_px) == 7 and max(res.residual_px) < 0.5
    assert res.points_per_ring == [6 * 360] * 7
    # the nominal mount is far off: the fit found the truth, not the default
    assert np.linalg.norm(np.subtract(NOMINAL.laser.apex_m, TRUTH.apex_m)) > 5e-3


def test_a_distorted_camera_with_its_calibration(pinhole_images):
    """Ring points and board corners are undistorted with the camera's calibration."""
    lens = PINHOLE.model_copy(update={"distortion": (-0.3, 0.12, 0.0, 0.0, 0.0)})
    res = calibrate_laser(_views(_render(lens, seed=1), lens), lens, 7)
    _check(res.calibration)


def test_cli_pairs_and_views_file(tmp_path, pinhole_images):
    save_calibration(Calibration(camera=PINHOLE), tmp_path / "camera.yaml")
    pairs, planes = [], []
    for i, (r, b, T) in enumerate(pinhole_images):
        cv2.imwrite(str(tmp_path / f"rings_{i}.png"), r)
        cv2.imwrite(str(tmp_path / f"board_{i}.png"), b)
        pairs += ["--pair", str(tmp_path / f"rings_{i}.png"), str(tmp_path / f"board_{i}.png")]
        # the true plane z = 0 of the world in the camera frame: n·X = d
        Tc = np.linalg.inv(T)
        n = Tc[:3, :3] @ np.array([0.0, 0.0, -1.0])
        planes.append({"rings": f"rings_{i}.png",
                       "plane": {"normal": n.tolist(), "distance_m": float(n @ Tc[:3, 3])}})
    out = tmp_path / "laser.yaml"
    assert main(["calibrate", "laser", "--camera", str(tmp_path / "camera.yaml"), "--board",
                 "9x6", "--square-mm", "12", *pairs, "--out", str(out)]) == 0
    cal = load_calibration(out)
    _check(cal.laser)
    assert cal.laser.residual_px is not None and len(cal.laser.residual_px) == 7
    (tmp_path / "views.yaml").write_text(yaml.safe_dump({"views": planes}))
    out2 = tmp_path / "laser2.yaml"
    assert main(["calibrate", "laser", "--camera", str(tmp_path / "camera.yaml"), "--views",
                 str(tmp_path / "views.yaml"), "--out", str(out2)]) == 0
    _check(load_calibration(out2).laser)


def test_views_at_one_distance_cannot_fix_the_apex(pinhole_images):
    v = _views(pinhole_images[:1], PINHOLE)
    with pytest.raises(InputError, match="at least 2 views"):
        calibrate_laser(v, PINHOLE, 7)
    with pytest.raises(InputError, match="apart"):
        calibrate_laser(v + v, PINHOLE, 7)


def test_an_image_without_rings_names_the_file(tmp_path, capsys):
    save_calibration(Calibration(camera=PINHOLE), tmp_path / "camera.yaml")
    dark = tmp_path / "dark.png"
    cv2.imwrite(str(dark), np.full((240, 320), 40, np.uint8))
    (tmp_path / "v.yaml").write_text(yaml.safe_dump({"views": [
        {"rings": "dark.png", "plane": {"normal": [0, 0, 1], "distance_m": 0.2}},
        {"rings": "dark.png", "plane": {"normal": [0, 0, 1], "distance_m": 0.25}}]}))
    assert main(["calibrate", "laser", "--camera", str(tmp_path / "camera.yaml"), "--views",
                 str(tmp_path / "v.yaml")]) == 2
    err = capsys.readouterr().err
    assert "dark.png" in err and "no set of 7 concentric rings" in err
