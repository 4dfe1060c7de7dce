"""The F/T sensor's mount from the calibration (`ft_sensor`, T_flange_ft): the controller
reads the contact force along the *tool* axis, so a sensor mounted upside down or tilted
pushes with the same force as one mounted straight."""

from __future__ import annotations

import numpy as np
import pytest

from tests.paths import CONFIGS
from vfd_hal.calibration import RigidTransform
from vfd_hal.config import load_config
from vfd_hal.control.visual_force import contact_force
from vfd_hal.runtime.app_nodes import ControllerNode
from vfd_hal.runtime.runner import CellRun
from vfd_hal.types import Wrench


def _R(rpy_deg) -> np.ndarray:
    return RigidTransform(rpy_deg=rpy_deg).matrix()[:3, :3]


def test_the_contact_force_is_taken_along_the_tool_axis():
    push = np.array([0.5, -0.3, -12.0])                 # tool frame: the surface pushes up
    assert contact_force(push, np.eye(3)) == pytest.approx(12.0)
    for rpy in ([180, 0, 0], [0, 90, 0], [30, -20, 75]):
        R = _R(rpy)                                     # R_tool_ft
        assert contact_force(R.T @ push, R) == pytest.approx(12.0), rpy


def _run(rpy_deg, monkeypatch) -> dict:
    """configs/mock.yaml with the sensor mounted at `rpy_deg` in the calibration, and the
    controller's wrenches turned into that sensor's axes (the mock sensor reads in the
    tool's)."""
    loaded = load_config(CONFIGS / "mock.yaml")
    ft = loaded.geometry.ft_sensor
    loaded.geometry = loaded.geometry.model_copy(update={"ft_sensor": RigidTransform(
        translation_m=ft.translation_m, rpy_deg=rpy_deg)})
    R_tool_ft = _R(rpy_deg)
    subscribe = ControllerNode._subscribe_inputs

    def mounted(self, bus, cell):
        put = self.wrench_inbox.put
        self.wrench_inbox.put = lambda w: put(Wrench(R_tool_ft.T @ w.force,
                                                     R_tool_ft.T @ w.torque, w.header))
        subscribe(self, bus, cell)

    monkeypatch.setattr(ControllerNode, "_subscribe_inputs", mounted)
    return CellRun(loaded, progress=False).run()


def test_a_sensor_mounted_upside_down_presses_as_one_mounted_straight(monkeypatch):
    straight = _run([0, 0, 0], monkeypatch)
    flipped = _run([180, 0, 0], monkeypatch)            # read as a pull without the mount
    assert straight["status"] == flipped["status"] == "ok", flipped["reason"]
    assert len(flipped["detections"]) == len(straight["detections"]) == 1
    a, b = straight["detections"][0], flipped["detections"][0]
    assert b["t_s"] == pytest.approx(a["t_s"], abs=2e-3)
    assert np.allclose(b["position_m"], a["position_m"], atol=1e-5)
