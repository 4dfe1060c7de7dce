"""The backend contract (vfd_hal.testing) on the simulated backends."""

from __future__ import annotations

from tests.paths import SCENARIO
from vfd_hal.device import DeviceContext
from vfd_hal.scenario import load_scenario
from vfd_hal.testing import BackendContract


class _Simulated(BackendContract):
    def context(self) -> DeviceContext:
        return DeviceContext(clock=lambda: 0.0, scenario=load_scenario(SCENARIO), seed=3)


class TestMockArm(_Simulated):
    KIND, BACKEND = "arm", "mock"
    BAD_PARAMS = [({"speed_scale": 2.0}, "speed_scale")]


class TestMockFt(_Simulated):
    KIND, BACKEND = "ft", "mock"


class TestMockCamera(_Simulated):
    KIND, BACKEND = "camera", "mock"
    BAD_PARAMS = [({"width": 8}, "width"), ({"fx": -1.0}, "fx")]


class TestMockLaser(_Simulated):
    KIND, BACKEND = "laser", "mock"


class TestPyBulletFt(_Simulated):
    KIND, BACKEND = "ft", "pybullet"
