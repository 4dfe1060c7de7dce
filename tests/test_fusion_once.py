"""One discontinuity, one detection (vfd_hal/runtime/app_nodes.py, DetectorNode): after a
fused detection, lines that cross the path within `line_map.same_discontinuity_m` of its
line are the same discontinuity.

Scenario 6 of the randomised suite's seed 9001, a 7.7 mm step down: on the lower side the
edge of the step's cast shadow pools as a second line 6.7 mm past the step, and the force
loop settling there raised a GLR alarm beside it (GLR 571, over configs/mock.yaml's U = 500),
which was fused as a second detection, a false positive.
"""

from __future__ import annotations

import numpy as np

from tests.paths import CONFIGS
from vfd_hal.bench.random_suite import cell_camera, draw_scenario, scenario_text
from vfd_hal.config import load_config
from vfd_hal.runtime.runner import CellRun


def test_a_step_and_the_edge_of_its_shadow_are_one_detection(tmp_path):
    loaded = load_config(CONFIGS / "mock.yaml")
    K, w, h = cell_camera(loaded)
    doc = draw_scenario(9001, 6, K, w, h, loaded.geometry.T_tool_camera())
    assert doc["surface"]["discontinuity"]["kind"] == "step"
    path = tmp_path / "random9001_006.yaml"
    path.write_text(scenario_text(doc, 9001, 6))
    loaded.scenario_path = path
    s = CellRun(loaded, progress=False).run()
    assert s["status"] == "ok", s["reason"]
    (truth,) = s["ground_truth"]
    fused = s["detections"]
    assert len(fused) == 1, fused
    assert abs(fused[0]["position_m"][0] - truth["position_m"][0]) < 0.003
    # the second alarm is still there, force-only, past the step on the lower side
    late = [a for a in s["force_only_alarms"] if a["t_s"] > fused[0]["t_s"] + 0.5]
    assert late and np.all([a["t_s"] < s["duration_s"] for a in late])
    e = s["evaluation"]["fused"]
    assert (e["tp"], e["fp"], e["fn"]) == (1, 0, 0)


def test_a_gentle_crease_is_detected_by_the_zone_threshold_on_its_pooled_line(tmp_path):
    """The gate's zone threshold (gate.zone_threshold_fraction): scenario 31 of the
    randomised suite's seed 4711 in PyBullet, an −11.5° crease ridden at 5.8 mm/s with
    σ = 0.33 N, peaks at GLR ≈ 430 where the tool crosses the laser's pooled line — under
    U = 500, over the sim config's zone threshold 0.5 U — while the run's quiet stretch
    stays under 60. With the paper's single threshold it is missed; with the zone's, it is
    one detection at the line."""
    import pytest

    from vfd_hal.fusion.gate import GateConfig

    loaded = load_config(CONFIGS / "sim.yaml")
    assert loaded.model.detector.gate.zone_threshold_fraction == 0.5
    K, w, h = cell_camera(loaded)
    doc = draw_scenario(4711, 31, K, w, h, loaded.geometry.T_tool_camera())
    assert doc["surface"]["discontinuity"]["kind"] == "crease"
    assert doc["surface"]["discontinuity"]["angle_deg"] == pytest.approx(-11.51, abs=0.01)
    path = tmp_path / "random4711_031.yaml"
    path.write_text(scenario_text(doc, 4711, 31))
    loaded.scenario_path = path
    outcomes = {}
    for fraction in (1.0, 0.5):
        loaded.model.detector.gate = GateConfig(distance_px=8,
                                                 zone_threshold_fraction=fraction)
        s = CellRun(loaded, progress=False).run()
        assert s["status"] == "ok", s["reason"]
        e = s["evaluation"]["fused"]
        outcomes[fraction] = (e["tp"], e["fp"], e["fn"])
        if fraction == 0.5:
            (truth,) = s["ground_truth"]
            (fused,) = s["detections"]
            assert abs(fused["position_m"][0] - truth["position_m"][0]) < 0.003
            assert fused["glr"] < loaded.model.detector.force.threshold
    assert outcomes == {1.0: (0, 0, 1), 0.5: (1, 0, 0)}


def test_an_alarm_far_from_the_pooled_line_is_not_fused(tmp_path, monkeypatch):
    """Scenario 6 of the randomised suite's seed 8484 (mock), an 8.9 mm step up 54 mm ahead,
    with the marks taken as the four largest dark blobs whatever their sizes (the rule
    before `extract_marks`' `min_area_ratio`): a speck between the laser's stripes is taken
    for a mark that a step's edge line hides, the visual loop tilts the tool and drives it
    into the surface 43 mm before the line, the force rises to the protective stop, and its
    GLR alarm came with the line ahead under p_c (the tilted camera). The image-space gate
    passed it and the run reported a "fused" detection at the line; the tool's distance to
    the pooled line in the work plane (`gate.max_tool_distance_m`, 10 mm) refuses it."""
    import functools

    from vfd_hal.control import features
    from vfd_hal.fusion.gate import GateConfig
    from vfd_hal.runtime import app_nodes

    monkeypatch.setattr(app_nodes, "extract_marks", functools.partial(
        features.extract_marks, min_area_ratio=0.0, open_px=0))
    loaded = load_config(CONFIGS / "mock.yaml")
    K, w, h = cell_camera(loaded)
    doc = draw_scenario(8484, 6, K, w, h, loaded.geometry.T_tool_camera())
    path = tmp_path / "random8484_006.yaml"
    path.write_text(scenario_text(doc, 8484, 6))
    loaded.scenario_path = path
    gate = loaded.model.detector.gate
    outcomes = {}
    for far in (1.0, gate.max_tool_distance_m):
        loaded.model.detector.gate = GateConfig(**{**gate.model_dump(),
                                                   "max_tool_distance_m": far})
        s = CellRun(loaded, progress=False).run()
        assert s["status"] == "protective_stop"
        (truth,) = s["ground_truth"]
        alarms = [a for a in s["force_only_alarms"]
                  if abs(a["position_m"][0] - truth["position_m"][0]) > 0.03]
        assert alarms                                   # the dive's alarm, far from the step
        outcomes[far] = len(s["detections"])
    assert outcomes == {1.0: 1, gate.max_tool_distance_m: 0}
