"""Simulated cameras render through the cell's true geometry (`truth:` calibration file),
which may differ from the nominal one; both default to the fast analytic renderer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.paths import SCENARIO
from vfd_hal.calibration import NOMINAL, Calibration, RigidTransform, save_calibration
from vfd_hal.device import DeviceContext
from vfd_hal.errors import ConfigError
from vfd_hal.registry import open_device
from vfd_hal.scenario import load_scenario
from vfd_hal.types import LaserCommand
from vfd_sim.analytic_render import AnalyticRenderer
from vfd_sim.render import SceneRenderer, project_points

PARAMS = {"width": 320, "height": 240, "fx": 400.0, "fy": 400.0}


def _mark_centroids(img: np.ndarray, grey: int, shade: int) -> np.ndarray:
    dark = (img < (grey + 0.55 * shade) / 2).astype(np.uint8)
    n, _, stats, cent = cv2.connectedComponentsWithStats(dark)
    return cent[1:][stats[1:, cv2.CC_STAT_AREA] > 30]


def _camera(backend: str, tmp_path, **params):
    sc = load_scenario(SCENARIO)
    ctx = DeviceContext(clock=lambda: 0.0, scenario=sc, seed=1, base_dir=tmp_path)
    devs = [open_device(k, backend, context=ctx, **(dict(PARAMS, **params) if k == "camera"
                                                     else {}))
            for k in ("arm", "camera", "laser")]
    for d in devs:
        d.configure()
        d.activate()
    return sc, devs


def _truth(tmp_path) -> Calibration:
    """A truth 4 mm and 1.5° off the nominal hand-eye, fx 5 % long, the laser moved."""
    T = NOMINAL.T_flange_camera() @ RigidTransform(
        translation_m=(0.004, -0.002, 0.001), rpy_deg=(0.0, 0.0, 1.5)).matrix()
    las = NOMINAL.laser.model_copy(update={"apex_m": (0.005, 0.095, 0.0)})
    cal = Calibration(camera={"width": 320, "height": 240, "fx": 420.0, "fy": 420.0,
                              "cx": 161.0, "cy": 118.0},
                      hand_eye=RigidTransform.from_matrix(T), laser=las)
    save_calibration(cal, tmp_path / "truth.yaml")
    return NOMINAL.merged(cal)


@pytest.mark.parametrize("backend", ["mock", "pybullet"])
def test_camera_renders_the_marks_where_the_true_geometry_projects_them(backend, tmp_path):
    if backend == "pybullet":
        pytest.importorskip("pybullet")
    truth = _truth(tmp_path)
    sc, (arm, cam, laser) = _camera(backend, tmp_path, truth="truth.yaml")
    try:
        laser.write(LaserCommand(False))
        frame = cam.read()
        assert isinstance(cam.scene.renderer, AnalyticRenderer)
        # the camera reports the intrinsics of its params, not the hidden truth
        assert frame.intrinsics.fx == 400.0
        T_true = cam.scene.world.world_pose("flange") @ truth.T_flange_camera()
        T_nom = cam.scene.world.world_pose("flange") @ NOMINAL.T_flange_camera()
        marks = sc.marks_world()
        want = project_points(truth.camera.matrix(), np.linalg.inv(T_true), marks)
        nominal = project_points(np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]]),
                                 np.linalg.inv(T_nom), marks)
        got = _mark_centroids(frame.data, sc.marks.grey, sc.surface.shade)
        inside = ((want[:, 0] > 15) & (want[:, 0] < 305) & (want[:, 1] > 15)
                  & (want[:, 1] < 225))
        assert inside.sum() >= 2 and len(got) == inside.sum()
        for w, n in zip(want[inside], nominal[inside], strict=True):
            d = np.linalg.norm(got - w, axis=1).min()
            assert d < 0.5                           # a disc's centroid is its centre's image
            assert np.linalg.norm(w - n) > 2.0       # and the truth is visibly not nominal
    finally:
        for d in (arm, cam, laser):
            d.close()


def test_reference_renderer_is_selectable_and_agrees(tmp_path):
    _, (arm, cam, laser) = _camera("mock", tmp_path, renderer="reference")
    try:
        assert type(cam.scene.renderer) is SceneRenderer
        laser.write(LaserCommand(True))
        ref = cam.scene.renderer.render(cam.scene.pose(), True)
        fast = AnalyticRenderer(cam.scene.renderer.intrinsics, cam.scene.renderer.surface,
                                cam.scene.renderer.marks, cam.scene.renderer.laser,
                                background=cam.scene.renderer.background).render(
                                    cam.scene.pose(), True)
        assert np.count_nonzero(ref > 200) > 300
        assert np.count_nonzero((ref > 200) ^ (fast > 200)) < 0.01 * np.count_nonzero(ref > 200)
    finally:
        for d in (arm, cam, laser):
            d.close()


@pytest.mark.parametrize("section, text, key", [
    ("tool", "tool: {translation_m: [0, 0, 0.25]}", "tool"),
    ("distortion", "camera: {width: 320, height: 240, fx: 400, fy: 400, cx: 159.5, "
                   "cy: 119.5, distortion: [0.1, 0, 0, 0, 0]}", "camera.distortion"),
])
def test_truth_that_the_worlds_cannot_render_is_refused_by_name(tmp_path, section, text, key):
    (tmp_path / "bad.yaml").write_text("format: vfd-calibration/1\n" + text + "\n")
    with pytest.raises(ConfigError, match=key) as err:
        _camera("mock", tmp_path, truth="bad.yaml")
    assert "bad.yaml" in str(err.value)


def test_missing_truth_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nothere.yaml"):
        _camera("mock", tmp_path, truth="nothere.yaml")
