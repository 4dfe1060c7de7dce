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
from vfd_hal.calibration import (
    Calibration,
    CameraCalibration,
    RigidTransform,
)
from vfd_hal.device import Arm, Camera, ForceTorqueSensor, Laser, Params
from vfd_hal.kinematics import matrix_to_quaternion
from vfd_hal.kinematics import warm_up as kinematics_warm_up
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
from vfd_sim.world import MockCamera3D, Renderer, load_truth, shared_world

ARM_UNITS = {"position": "rad", "velocity": "rad/s", "effort": "N·m", "tool_pose": "m, xyzw"}


def pa10_identity(model: str) -> dict:
    """identity() of the simulated PA-10s: the joints, units and the frame `tool_pose` is
    reported in (the one PA-10 model's tool tip on the flange)."""
    tool = RigidTransform.from_matrix(pa10_model.ATTACHMENTS["tool_tip"])
    return {"model": model, "joints": list(pa10_model.JOINT_NAMES), "units": ARM_UNITS,
            "tool_frame": {"parent": "flange", **tool.model_dump(exclude_none=True)}}


class MockArmParams(Params):
    damping: float = Field(1e-3, ge=0, description="damped-least-squares factor")
    speed_scale: float = Field(1.0, gt=0, le=1, description="fraction of the joint speed limits")


class MockArm(Arm):
    """Kinematic PA-10: q̇ from the tool twist by damped least squares, q integrated."""

    Params = MockArmParams

    def _on_configure(self) -> None:
        self.world = shared_world(self.context)
        self._qdot_max = pa10_model.QDOT_MAX * self.params.speed_scale
        # the DLS kernel loaded now (~0.5 s, seconds on a loaded machine), not in the first
        # write(): on the wall clock the plan would run ahead of an arm stalled there
        kinematics_warm_up()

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
            T = w.base_pose("tool")
        t = self.context.now()
        h = Header(t, 0, "base")
        js = JointState(list(pa10_model.JOINT_NAMES), q, qd, np.zeros(7), h)
        pose = Pose(T[:3, 3], matrix_to_quaternion(T[:3, :3]), h)
        return ArmState(js, pose, h)

    def _safe_stop(self) -> None:
        if getattr(self, "world", None) is not None:
            self._set_qdot(np.zeros(7))

    def identity(self) -> dict:
        return {**super().identity(), **pa10_identity("PA-10-7C, kinematic mock")}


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

    def identity(self) -> dict:
        return {**super().identity(), "model": "contact model of the scenario (mock)",
                "units": {"force": "N", "torque": "N·m"}, "frame": "ft_sensor"}


class MockCameraParams(Params):
    width: int = Field(320, ge=16, le=4096, description="image width (px)")
    height: int = Field(240, ge=16, le=4096, description="image height (px)")
    fx: float = Field(400.0, gt=0, description="focal length along u (px)")
    fy: float = Field(400.0, gt=0, description="focal length along v (px)")
    cx: float | None = Field(None, description="principal point u (px); default: image centre")
    cy: float | None = Field(None, description="principal point v (px); default: image centre")
    ring_thickness_deg: float = Field(0.3, gt=0, description="angular width of a ring")
    truth: str | None = Field(
        None, description="calibration file (vfd-calibration/1) with the simulated cell's "
        "true camera intrinsics, hand-eye pose and laser geometry, merged over the nominal "
        "ones; the camera still reports the intrinsics above")
    renderer: Renderer = Field(
        "analytic", description="analytic: rings and marks from the cone/plane geometry "
        "(fast); reference: per-pixel ray casting (the test oracle)")

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.fx, self.fy,
                                self.cx if self.cx is not None else (self.width - 1) / 2,
                                self.cy if self.cy is not None else (self.height - 1) / 2)


def camera_identity(model: str, k: CameraIntrinsics) -> dict:
    return {"model": model, "pixel_format": "mono8", "resolution": [k.width, k.height],
            "intrinsics_px": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "units": {"image": "mono8 grey levels"}}


def cell_truth(params: MockCameraParams, base_dir, backend: str) -> Calibration:
    """The geometry a simulated cell is built with, in the calibration format
    (`vfd calibrate truth`): its `truth:` file merged over the nominal mounts, and the
    camera's own pinhole intrinsics where the truth gives none (no distortion)."""
    truth = load_truth(params.truth, base_dir)
    k = params.intrinsics()
    camera = truth.camera or CameraCalibration(width=k.width, height=k.height, fx=k.fx,
                                               fy=k.fy, cx=k.cx, cy=k.cy,
                                               distortion=(0.0,) * 5)
    return truth.model_copy(update={
        "camera": camera,
        "source": {"what": f"true geometry of the simulated cell ({backend} backends)"}})


class MockCamera(Camera):
    """Renders the grey marks and the laser's 7 rings through the eye-in-hand camera."""

    Params = MockCameraParams

    def _on_configure(self) -> None:
        prm = self.params
        self.intrinsics = prm.intrinsics()
        self.scene = MockCamera3D(shared_world(self.context), self.intrinsics,
                                  prm.ring_thickness_deg,
                                  load_truth(prm.truth, self.context.base_dir), prm.renderer)

    def _read(self) -> Image:
        t = self.context.now()
        self.scene.world.advance(t)
        return Image(self.scene.render(), "mono8", self.intrinsics, Header(t, 0, "camera"))

    def identity(self) -> dict:
        return {**super().identity(), **camera_identity("pinhole renderer (mock)",
                                                        self.params.intrinsics())}

    def true_calibration(self) -> Calibration:
        """The geometry this camera renders with."""
        return cell_truth(self.params, self.context.base_dir, "mock")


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

    def identity(self) -> dict:
        on = getattr(self, "world", None) is not None and bool(self.world.laser_on)
        return {**super().identity(), "model": "on/off flag the simulated camera sees",
                "status": {"on": on}}

    def _safe_stop(self) -> None:
        if getattr(self, "world", None) is not None:
            self.world.laser_on = False
