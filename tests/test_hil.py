"""configs/hil.yaml: the real drivers against their emulators, the whole loop in real time."""

from __future__ import annotations

import numpy as np

from tests.paths import CONFIGS
from vfd_drivers.lasiris.emulator import get_line
from vfd_hal.config import load_config
from vfd_hal.runtime.runner import CellRun


def test_hil_loop_runs_through_the_real_drivers():
    cell = CellRun(load_config(CONFIGS / "hil.yaml"), duration_s=2.5, progress=False)
    s = cell.run()
    assert s["status"] == "ok", s["fault"]
    assert s["clock"] == "wall"
    # the F/T sensor's wrench went over (virtual) CAN through the ATI protocol, and it is the
    # scenario's contact force: the tool came down and pressed
    rec = cell.recorder
    f = -np.array([w for t, w in rec.fz if t > 1.5])
    assert len(f) > 50 and 5.0 < np.median(f) < 14.0
    # the arm moved through the PA-10 protocol: the tool came down onto the surface
    z = np.array([p[3] for p in rec.path])
    assert z[0] - z.min() > 0.0015
    assert s["nodes"]["ft"]["cycles"] > 200 and s["nodes"]["arm"]["cycles"] > 50
    # the laser driver switched its TTL line on: the camera saw the rings ...
    assert (cell.nodes["detector"].last_image > 70).sum() > 500
    # ... and off at the end
    assert s["shutdown"] == {"arm_stopped": True, "laser_off": True, "errors": []}
    assert get_line("hil-laser").level is False
    assert cell.context.shared["mock_world"].laser_source() is False
