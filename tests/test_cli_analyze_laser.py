"""`vfd analyze laser` through vfd_hal.cli.main.main."""

import json

import cv2
import numpy as np
import pytest

from vfd_hal.cli.main import main
from vfd_sim.render import demo_ring_image


def test_json_lists_the_step_line(tmp_path, capsys):
    img, truth = demo_ring_image(320, 240, "step", edge_deg=60.0, seed=0)
    path = tmp_path / "rings.png"
    cv2.imwrite(str(path), img)
    ov = tmp_path / "ov.png"
    assert main(["analyze", "laser", str(path), "--json", "--overlay", str(ov)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["width"] == 320 and len(doc["lines"]) == 1
    line = doc["lines"][0]
    assert abs(line["angle_deg"] - 60.0) < 2.0 and len(line["p1"]) == 2
    assert cv2.imread(str(ov)).shape == (240, 320, 3)


def test_text_output_flat(tmp_path, capsys):
    img, _ = demo_ring_image(320, 240, "flat", seed=0)
    path = tmp_path / "flat.png"
    cv2.imwrite(str(path), img)
    assert main(["analyze", "laser", str(path)]) == 0
    assert "0 line(s)" in capsys.readouterr().out


def test_unreadable_image_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    assert main(["analyze", "laser", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.png" in err and "not a readable image" in err
    assert main(["analyze", "laser", str(tmp_path / "missing.png")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_colour_image_is_accepted(tmp_path, capsys):
    img, _ = demo_ring_image(320, 240, "step", edge_deg=90.0, seed=0)
    path = tmp_path / "c.png"
    cv2.imwrite(str(path), np.dstack([img] * 3))
    assert main(["analyze", "laser", str(path), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["lines"]) == 1


def _crease_case():
    from vfd_hal.bench.light_family import draw_case
    return draw_case(np.random.default_rng(7), "crease", "synth")      # 752×582, f ≈ 1570 px


def test_geometry_options_find_a_crease_from_another_setup(tmp_path, capsys):
    from vfd_hal.bench.light_family import line_error
    c = _crease_case()
    path = tmp_path / "c.png"
    cv2.imwrite(str(path), c.image)
    K = c.K
    args = ["analyze", "laser", str(path), "--json", "--fx", str(K[0, 0]), "--fy", str(K[1, 1]),
            "--cx", str(K[0, 2]), "--cy", str(K[1, 2]),
            "--laser-offset", *map(str, c.laser_offset_m), "--laser-axis", *map(str, c.laser_axis)]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["geometry"]["K"][0][0] == pytest.approx(K[0, 0])
    assert doc["geometry"]["ring_spacing_px"] > 10          # f ≈ 1570 px: wide rings
    assert len(doc["lines"]) == 1 and doc["lines"][0]["kind"] == "crease"
    off, ang = line_error(doc["lines"][0]["p1"], doc["lines"][0]["p2"], c.truth)
    assert off <= 2.0 and ang <= 2.0
    # without the geometry the paper's pipeline alone sees no line in it
    assert main(["analyze", "laser", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["geometry"] is None


def test_calibration_file_gives_the_same_result(tmp_path, capsys):
    from vfd_hal.calibration import (
        Calibration,
        CameraCalibration,
        LaserCalibration,
        save_calibration,
    )
    c = _crease_case()
    path = tmp_path / "c.png"
    cv2.imwrite(str(path), c.image)
    K = c.K
    # written at half the resolution: the CLI scales it to the image (same aspect ratio)
    cam = CameraCalibration(width=752, height=582, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2],
                            cy=K[1, 2]).scaled_to(376, 291)
    cal = save_calibration(Calibration(camera=cam, laser=LaserCalibration(
        apex_m=c.laser_offset_m, axis=c.laser_axis)), tmp_path / "cal.yaml")
    assert main(["analyze", "laser", str(path), "--json", "--calibration", str(cal)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["geometry"]["K"][0][0] == pytest.approx(K[0, 0], rel=1e-9)
    assert len(doc["lines"]) == 1 and doc["lines"][0]["kind"] == "crease"


@pytest.mark.parametrize(("extra", "message"), [
    (["--laser-offset", "0", "0.1", "0"], "needs both --laser-offset and --laser-axis"),
    (["--laser-offset", "0", "0.1", "0", "--laser-axis", "0", "-0.4", "0.9"],
     "needs the camera intrinsics"),
    (["--fx", "400", "--fy", "400", "--laser-offset", "0", "0.1", "0", "--laser-axis", "0", "0",
      "0"], "must not be zero"),
    (["--ring-angles", "1,0.5"], "must increase"),
    (["--threshold", "300"], "0..254"),
    (["--cx", "100"], "--cx/--cy need"),
    (["--calibration", "missing.yaml"], "missing.yaml"),
])
def test_bad_geometry_options_exit_2(tmp_path, capsys, extra, message):
    img, _ = demo_ring_image(320, 240, "flat", seed=0)
    path = tmp_path / "f.png"
    cv2.imwrite(str(path), img)
    assert main(["analyze", "laser", str(path), *extra]) == 2
    assert message in capsys.readouterr().err


def test_cell_config_runs_the_surface_stage(tmp_path, capsys):
    from tests.paths import CONFIGS
    from vfd_sim.render import mock_ring_image
    img, _ = mock_ring_image("crease", edge_deg=90.0, crease_deg=30.0, seed=1, offset_m=0.004)
    path = tmp_path / "m.png"
    cv2.imwrite(str(path), img)
    assert main(["analyze", "laser", str(path), "--json", "--config",
                 str(CONFIGS / "mock.yaml")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["geometry"]["laser_offset_m"] == pytest.approx([0.0, 0.1, 0.0])
    assert doc["threshold"] == 70                      # the config's fixed level
    assert [ln["kind"] for ln in doc["lines"]] == ["crease"]
