"""`vfd calibrate truth`: the simulated cell's geometry in the calibration format."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS, SCENARIO
from vfd_hal.calibration import NOMINAL, load_calibration
from vfd_hal.cli.main import main
from vfd_hal.config import load_config


def _project_tip(cal) -> np.ndarray:
    """p_c: the tool tip in the image (a quantity the detector uses)."""
    T_cam_tool = np.linalg.inv(cal.T_tool_camera())
    p = cal.camera.matrix() @ T_cam_tool[:3, 3]
    return p[:2] / p[2]


def test_mock_truth_is_complete_and_is_what_the_mock_cell_renders(tmp_path):
    out = tmp_path / "truth.yaml"
    assert main(["calibrate", "truth", str(CONFIGS / "mock.yaml"), "--out", str(out)]) == 0
    cal = load_calibration(out)
    assert all(getattr(cal, s) is not None for s in cal.SECTIONS)
    # configs/mock.yaml's camera params and the PA-10 model's drawings (NOMINAL)
    assert (cal.camera.fx, cal.camera.fy, cal.camera.cx, cal.camera.cy) == (400, 400, 159.5, 119.5)
    assert not cal.camera.distorted
    np.testing.assert_allclose(cal.T_flange_camera(), NOMINAL.T_flange_camera(), atol=1e-12)
    np.testing.assert_allclose(cal.T_camera_laser(), NOMINAL.T_camera_laser(), atol=1e-12)
    # the tool tip 0.2 m below the camera and 30 mm behind the optical axis: 60 px off
    # the principal point along −u (f = 400 px), as drivers/pa10/model.py describes it
    np.testing.assert_allclose(_project_tip(cal), (159.5 - 60.0, 119.5), atol=1e-9)
    assert cal.source["command"].startswith("vfd calibrate truth")


def test_a_config_naming_the_truth_file_runs_on_that_geometry(tmp_path):
    assert main(["calibrate", "truth", str(CONFIGS / "mock.yaml"), "--out",
                 str(tmp_path / "truth.yaml")]) == 0
    cfg = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    cfg["scenario"] = str(SCENARIO)
    cfg["calibration"] = "truth.yaml"
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(cfg))
    geo = load_config(tmp_path / "cell.yaml").geometry
    truth = load_calibration(tmp_path / "truth.yaml")
    assert all(getattr(geo, s) == getattr(truth, s) for s in truth.SECTIONS)


@pytest.mark.skipif(importlib.util.find_spec("pybullet") is None, reason="needs pybullet")
def test_pybullet_truth(capsys):
    assert main(["calibrate", "truth", str(CONFIGS / "sim.yaml"), "--json"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    assert doc["out"] is None and doc["calibration"]["camera"]["fx"] == 400.0
    assert doc["calibration"]["source"]["what"].endswith("(pybullet backends)")


def test_a_real_camera_has_no_truth(capsys):
    assert main(["calibrate", "truth", str(CONFIGS / "cell.yaml")]) == 2
    err = capsys.readouterr().err
    assert "photonfocus" in err and "does not know a true calibration" in err
