"""Mock backends (`mock`): kinematic and analytic, fast and deterministic.

All four share one `MockWorld` per process (sim/world.py), built from the cell's scenario.
The arm integrates commanded twists through the PA-10 kinematics (vfd_drivers.pa10.model) with
joint position and speed limits; the F/T sensor reports the contact wrench the surface
exerts on the tool, in the sensor frame, plus seeded noise; the camera renders the marks and
the laser's rings; the laser is an on/off flag that the camera sees.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from vfd_drivers.pa10 import model as pa10_model
from vfd_hal.device import Arm, Camera, ForceTorqueSensor, Laser, Params
from vfd_hal.kinematics import matrix_to_quaternion
from vfd_hal.types import (
    ArmState,
    CameraIntrinsics,
    Header,
    Image,
    JointState,
    LaserCommand,
    LaserState,
    Pose,
    Twist,
    Wrench,
)
from vfd_sim.render import mock_cell_laser
from vfd_sim.world import MockCamera3D, shared_world


class MockArmParams(Params):
    damping: float = Field(1e-3, ge=0, description="damped-least-squares factor")
    speed_scale: float = Field(1.0, gt=0, le=1, description="fraction of the joint speed limits")


class MockArm(Arm):
    """Kinematic PA-10: q̇ from the tool twist by damped least squares, q integrated."""

    Params = MockArmParams

    def _on_configure(self) -> None:
        self.world = shared_world(self.context)
        self._qdot_max = pa10_model.QDOT_MAX * self.params.speed_scale

    def _on_activate(self) -> None:
        self._set_qdot(np.zeros(7))  # setpoint = current state: no jump on activation

    def _set_qdot(self, qdot: np.ndarray) -> None:
        w = self.world
        with w.lock:
            w.advance(self.context.now())
            w.qdot = qdot

    def _write(self, command: Twist) -> None:
        w = self.world
        with w.lock:
            w.advance(self.context.now())
            v = command.as_vector()
            if not np.any(v):
                w.qdot = np.zeros(7)
                return
            w.qdot = pa10_model.twist_to_joint_velocity(w.q, v, self.params.damping,
                                                        self._qdot_max)

    def _read(self) -> ArmState:
        w = self.world
        with w.lock:
            w.advance(self.context.now())
            q, qd = w.q.copy(), w.qdot.copy()
        T = pa10_model.fk(q)
        t = self.context.now()
        h = Header(t, 0, "base")
        js = JointState(list(pa10_model.JOINT_NAMES), q, qd, np.zeros(7), h)
        pose = Pose(T[:3, 3], matrix_to_quaternion(T[:3, :3]), h)
        return ArmState(js, pose, h)

    def _safe_stop(self) -> None:
        if getattr(self, "world", None) is not None:
            self._set_qdot(np.zeros(7))


class MockFtParams(Params):
    pass


class MockForceTorque(ForceTorqueSensor):
    """Contact wrench from the scenario's surface, in the sensor frame, with seeded noise."""

    Params = MockFtParams

    def _on_configure(self) -> None:
        self.world = shared_world(self.context)

    def _read(self) -> Wrench:
        t = self.context.now()
        force, torque = self.world.sensor_wrench(t)
        return Wrench(force, torque, Header(t, 0, "ft_sensor"))


class MockCameraParams(Params):
    width: int = Field(320, ge=16, le=4096, description="image width (px)")
    height: int = Field(240, ge=16, le=4096, description="image height (px)")
    fx: float = Field(400.0, gt=0, description="focal length along u (px)")
    fy: float = Field(400.0, gt=0, description="focal length along v (px)")
    cx: float | None = Field(None, description="principal point u (px); default: image centre")
    cy: float | None = Field(None, description="principal point v (px); default: image centre")
    ring_thickness_deg: float = Field(0.3, gt=0, description="angular width of a ring")

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.fx, self.fy,
                                self.cx if self.cx is not None else (self.width - 1) / 2,
                                self.cy if self.cy is not None else (self.height - 1) / 2)


class MockCamera(Camera):
    """Renders the grey marks and the laser's 7 rings through the eye-in-hand camera."""

    Params = MockCameraParams

    def _on_configure(self) -> None:
        self.intrinsics = self.params.intrinsics()
        laser = mock_cell_laser(self.params.ring_thickness_deg)
        self.scene = MockCamera3D(shared_world(self.context), self.intrinsics, laser)

    def _read(self) -> Image:
        t = self.context.now()
        self.scene.world.advance(t)
        return Image(self.scene.render(), "mono8", self.intrinsics, Header(t, 0, "camera"))


class MockLaserParams(Params):
    pass


class MockLaser(Laser):
    """On/off flag in the shared world: the mock camera draws the rings only when on."""

    Params = MockLaserParams

    def _on_configure(self) -> None:
        self.world = shared_world(self.context)

    def _write(self, command: LaserCommand) -> None:
        self.world.laser_on = bool(command.on)

    def _read(self) -> LaserState:
        return LaserState(self.world.laser_on, Header(self.context.now(), 0, "laser"))

    def _safe_stop(self) -> None:
        if getattr(self, "world", None) is not None:
            self.world.laser_on = False
