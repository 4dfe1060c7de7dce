"""`vfd analyze laser` through vfd_hal.cli.main.main."""

import json

import cv2
import numpy as np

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
