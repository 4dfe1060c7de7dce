"""`controller.on_discontinuity: stop`: after the first fused detection the tool backs off the
surface along its axis and holds, where the paper's task (continue along the path) runs a
tool into a step rising ahead until the protective stop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.paths import CONFIGS
from vfd_hal.bench.detection import with_scenario
from vfd_hal.config import load_config
from vfd_hal.errors import ConfigError
from vfd_hal.runtime.runner import CellRun

STEP_UP = Path(__file__).parent / "data" / "scenarios" / "step_up_7mm.yaml"


def _run(**controller) -> tuple[dict, CellRun]:
    # PyBullet: its contact is compliant, so the push into the face builds up over 0.4 s
    # (the mock's face answers within a sample: 107 N before any node can react)
    loaded = with_scenario(load_config(CONFIGS / "sim.yaml"), STEP_UP)
    loaded.model.controller = loaded.model.controller.model_copy(update=controller)
    cell = CellRun(loaded, progress=False)
    return cell.run(), cell


def test_a_rising_step_stops_the_arm_where_the_task_continues_into_it():
    s, _ = _run()                                        # the paper's task: continue
    assert s["status"] == "protective_stop"
    stopped, cell = _run(on_discontinuity="stop", retract_m=0.004)
    assert stopped["status"] == "ok", stopped["reason"]
    assert len(stopped["detections"]) == 1
    assert stopped["evaluation"]["fused"]["tp"] == 1
    ev = [e for e in stopped["events"] if e["kind"] == "stopped"]
    assert len(ev) == 1 and ev[0]["source"] == "controller"
    t_stop = ev[0]["t_s"]
    assert t_stop >= stopped["detections"][0]["t_s"]
    # the tool backs off 4 mm the way the contact pushed it (back from the face and up),
    # and then holds
    path = np.array(cell.recorder.path)
    p_stop = np.array([np.interp(t_stop, path[:, 0], path[:, k]) for k in (1, 2, 3)])
    after = path[path[:, 0] > t_stop + 0.6]
    assert len(after) > 10
    moved = after[:, 1:] - p_stop
    assert np.allclose(np.linalg.norm(moved, axis=1), 0.004, atol=1e-3)
    assert moved[0, 2] > 0.0                          # up, off the surface
    assert np.ptp(after[:, 1:], axis=0).max() < 1e-4
    # and the contact force is gone: no push into the face after the stop
    w = np.array(cell.recorder.wrench)
    assert np.abs(w[w[:, 0] > t_stop + 0.6, 3]).max() < 1.0
    assert np.linalg.norm(w[:, 1:4], axis=1).max() < 60.0


def test_the_option_is_checked():
    with pytest.raises((ConfigError, ValueError)):
        load_config(CONFIGS / "mock.yaml").model.controller.model_validate(
            {"on_discontinuity": "lift"})
