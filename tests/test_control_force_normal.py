"""`control.normal: force`: the force loop's normal from the measured contact force
(vfd_hal/control/visual_force.contact_normal), against the paper's fixed tool axis."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests.paths import CONFIGS
from vfd_hal.bench.detection import with_scenario
from vfd_hal.config import load_config
from vfd_hal.control.visual_force import ControlConfig, contact_normal
from vfd_hal.runtime.runner import CellRun

STEEP_CREASE = Path(__file__).parent / "data" / "scenarios" / "crease_up_44deg.yaml"


def test_the_normal_is_the_direction_the_tool_pushes():
    # pressing straight down: the surface pushes the tool along −z
    n, f = contact_normal([0.0, 0.0, -12.0])
    assert np.allclose(n, [0, 0, 1]) and f == pytest.approx(12.0)
    # a face rising ahead (+x) pushes the tool back and up: n leans forward, |F| is the force
    n, f = contact_normal([-6.0, 0.0, -8.0])
    assert np.allclose(n, [0.6, 0.0, 0.8]) and f == pytest.approx(10.0)


def test_little_force_keeps_the_tool_axis():
    n, f = contact_normal([1.5, 0.0, -0.5], min_force_n=2.0)
    assert np.allclose(n, [0, 0, 1]) and f == pytest.approx(0.5)


def test_the_tilt_is_capped_and_the_force_taken_along_the_capped_normal():
    n, f = contact_normal([-20.0, 0.0, -1.0], max_tilt_deg=60.0)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    assert math.degrees(math.acos(n[2])) == pytest.approx(60.0)
    assert n[0] > 0 and n[1] == pytest.approx(0.0)
    assert f == pytest.approx(20.0 * math.sin(math.radians(60)) + 1.0 * 0.5)


def test_a_pull_along_the_axis_keeps_the_axis_and_reads_as_no_push():
    n, f = contact_normal([0.0, 0.0, 5.0])          # the surface pulls the tool (adhesion)
    assert np.allclose(n, [0, 0, 1]) and f == pytest.approx(-5.0)


def test_the_config_keeps_the_papers_axis_by_default():
    assert ControlConfig().normal == "tool_axis"
    with pytest.raises(ValueError):
        ControlConfig(normal_max_tilt_deg=90.0)


def _steep_crease_run(**control) -> dict:
    loaded = with_scenario(load_config(CONFIGS / "sim.yaml"), STEEP_CREASE)
    ctl = loaded.model.controller
    loaded.model.controller = ctl.model_copy(
        update={"control": ctl.control.model_copy(update=control)})
    return CellRun(loaded, progress=False).run()


@pytest.mark.slow
def test_a_steep_rising_crease_is_climbed_with_the_force_normal():
    """PyBullet, a +44.5° crease at 20 mm/s into a 16.6 kN/m surface: the fixed-axis force
    loop regulates only the force along the tool axis, the rising face's push grows until
    the 60 N protective stop; with the normal from the force (and the paper's projection
    along the optical axis, which keeps the path's pace on the slope) the run ends `ok`,
    the crease found within 3 mm, the force never at the 30 N warning level."""
    pytest.importorskip("pybullet")
    fixed = _steep_crease_run()
    assert fixed["status"] == "protective_stop", fixed["reason"]
    climbed = _steep_crease_run(normal="force", tangent_projection="optical_axis")
    assert climbed["status"] == "ok", climbed["reason"]
    fused = climbed["evaluation"]["fused"]
    assert fused["tp"] == 1 and fused["fp"] == 0, climbed["detections"]
    assert max(fused["localization_error_mm"]) <= 3.0
    assert climbed["safety"] == [], climbed["safety"]        # not even a force warning
    assert any(e["kind"] == "force_warning" for e in fixed["safety"])
