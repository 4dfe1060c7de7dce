"""PyBullet backends (`pybullet`): the PA-10 cell with contact physics.

All four share one `PyBulletWorld` per DeviceContext (sim/pybullet_world.py), built from
the cell's scenario, and mirror the mock backends (sim/mock_backends.py): the same params,
header frames and sign conventions.

* arm: a tool-tip twist in the base frame → joint speeds by vfd_drivers.pa10.model's damped
  least squares (our kinematics, not PyBullet's IK), driven by PyBullet velocity motors
  with the PA-10's torque limits; joint limits through the DLS margins and the URDF limits.
  `read()` reports PyBullet's joint states and the tool tip's link pose in the base frame.
* F/T: the reaction wrench of the fixed `ft_sensor_joint`, as the wrench the environment
  exerts on the tool in the sensor frame with the tool's weight tared (pressing along the
  tool gives f_z < 0), plus the scenario's noise model (bias, white noise, and the
  stick-slip chatter the mock adds in friction patches — Bullet's Coulomb friction has
  none), seeded from the cell's seed.
* camera: sim.world.MockCamera3D (the analytic renderer of sim/analytic_render.py by
  default, `renderer: reference` for the per-pixel one) from the flange link's PyBullet
  pose and the true hand-eye transform (`truth`, as the mock camera). PyBullet's
  getCameraImage (TinyRenderer) costs tens of ms per 320×240 frame on this machine, too
  slow for 100 Hz (see `vfd bench sim`). The laser rings keep the renderer's analytic
  shadowing by the surface (exact for the world's boxes; default `laser_occlusion:
  analytic`); `raycast` also tests the lit pixels whose beam passes the tool with
  p.rayTestBatch, so the tool's own shadow appears, at a few ms per frame.
* laser: an on/off flag in the world that the camera sees.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from vfd_drivers.pa10 import model as pa10_model
from vfd_hal.device import Arm, Camera, ForceTorqueSensor, Params
from vfd_hal.kinematics import matrix_to_quaternion
from vfd_hal.kinematics import warm_up as kinematics_warm_up
from vfd_hal.types import (
    ArmState,
    Header,
    Image,
    JointState,
    Pose,
    Twist,
    Wrench,
)
from vfd_sim.analytic_render import AnalyticRenderer
from vfd_sim.mock_backends import (
    MockArmParams,
    MockCameraParams,
    MockLaser,
    camera_identity,
    cell_truth,
    pa10_identity,
)
from vfd_sim.pybullet_world import PyBulletWorld, cross, p, shared_world
from vfd_sim.render import SceneRenderer
from vfd_sim.world import MockCamera3D, load_truth

_RAY_BATCH = 16384          # PyBullet's MAX_RAY_INTERSECTION_BATCH_SIZE
_RAY_BACKOFF_M = 5e-4       # rays stop short of the lit point so that it cannot hit itself
_TOOL_CAPSULE_RADIUS_M = 0.015  # bounds the tool body (r 10 mm) below the sensor origin


def _acquire(dev) -> PyBulletWorld:
    world = shared_world(dev.context)
    world.users += 1
    return world


def _release(dev) -> None:
    """Drop the device's use of the world; the last user disconnects it."""
    world = getattr(dev, "world", None)
    if world is None:
        return
    world.users -= 1
    if world.users <= 0:
        world.close()
        if dev.context.shared.get("pybullet_world") is world:
            del dev.context.shared["pybullet_world"]
    dev.world = None


class PyBulletArmParams(MockArmParams):
    torque_scale: float = Field(1.0, gt=0, le=10,
                                description="fraction of the PA-10 torque limits the motors use")


class PyBulletArm(Arm):
    """PA-10 in PyBullet: q̇ from the tool twist by damped least squares, velocity motors."""

    Params = PyBulletArmParams

    def _on_configure(self) -> None:
        self.world = _acquire(self)
        self._qdot_max = pa10_model.QDOT_MAX * self.params.speed_scale
        # the DLS kernel loaded now (~0.5 s, seconds on a loaded machine), not in the first
        # write(): on the wall clock the plan would run ahead of an arm stalled there
        kinematics_warm_up()

    def _on_activate(self) -> None:
        self._set_qdot(np.zeros(7))  # setpoint = hold the current state: no jump

    def _set_qdot(self, qdot: np.ndarray) -> None:
        w = self.world
        with w.lock:
            w.advance(self.context.now())
            w.set_joint_velocity(qdot, self.params.torque_scale)

    def _write(self, command: Twist) -> None:
        w = self.world
        with w.lock:
            w.advance(self.context.now())
            v = command.as_vector()
            if not np.any(v):
                w.set_joint_velocity(np.zeros(7), self.params.torque_scale)
                return
            q, _, _ = w.joint_states()
            qdot = pa10_model.twist_to_joint_velocity(q, v, self.params.damping,
                                                      self._qdot_max)
            w.set_joint_velocity(qdot, self.params.torque_scale)

    def _read(self) -> ArmState:
        w = self.world
        t = self.context.now()
        with w.lock:
            w.advance(t)
            q, qd, tau = w.joint_states()
            T = np.linalg.inv(w.T_world_base) @ w.world_pose("tool")
        h = Header(t, 0, "base")
        js = JointState(list(pa10_model.JOINT_NAMES), q, qd, tau, h)
        pose = Pose(T[:3, 3], matrix_to_quaternion(T[:3, :3]), h)
        return ArmState(js, pose, h)

    def _safe_stop(self) -> None:
        if getattr(self, "world", None) is not None:
            self._set_qdot(np.zeros(7))

    def _on_close(self) -> None:
        _release(self)

    def identity(self) -> dict:
        return {**super().identity(), **pa10_identity("PA-10-7C in PyBullet (velocity motors)")}


class PyBulletFtParams(Params):
    pass


class PyBulletForceTorque(ForceTorqueSensor):
    """Wrist joint reaction in the sensor frame, tared, plus the scenario's noise model."""

    Params = PyBulletFtParams

    def _on_configure(self) -> None:
        self.world = _acquire(self)

    def _read(self) -> Wrench:
        w = self.world
        sc = w.scenario
        t = self.context.now()
        with w.lock:
            w.advance(t)
            force, torque, T_s = w.ft_reaction()
            tip = w.world_pose("tool")[:3, 3]
            # stick-slip in high-friction patches, as the mock models it: the tool digs in
            # and chatters along the contact normal while it sticks (the contact query only
            # where it matters)
            excess = max(sc.friction_at(tip) - sc.surface.friction, 0.0)
            fn, n = w.contact() if excess > 0.0 else (0.0, None)
            rng = w.rng_ft
            noise_f = rng.standard_normal(3) * sc.noise.std_n
            noise_t = rng.standard_normal(3) * sc.noise.torque_std_nm
        if excess > 0.0 and fn > 0.0:
            ns = sc.noise
            chatter = ns.stick_slip_n * excess * fn / max(sc.contact_force_n, 1e-9) * (
                1.0 + 0.5 * math.sin(2 * math.pi * ns.stick_slip_hz * t))
            R = T_s[:3, :3]
            force = force + R.T @ (chatter * n)
            torque = torque + R.T @ cross(tip - T_s[:3, 3], chatter * n)
        force = force + np.asarray(sc.noise.bias_n) + noise_f
        torque = torque + noise_t
        return Wrench(force, torque, Header(t, 0, "ft_sensor"))

    def identity(self) -> dict:
        return {**super().identity(), "model": "ft_sensor_joint reaction in PyBullet",
                "units": {"force": "N", "torque": "N·m"}, "frame": "ft_sensor"}

    def _on_close(self) -> None:
        _release(self)


class PyBulletCameraParams(MockCameraParams):
    laser_occlusion: Literal["analytic", "raycast"] = Field(
        "analytic", description="analytic: shadows of the surface only; raycast: also of "
        "the robot's bodies (one PyBullet ray per lit pixel)")


def segment_distances(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray
                      ) -> np.ndarray:
    """Shortest distances between segments a0[i]–a1[i] (N, 3) and one segment b0–b1 (3,)
    (closest points with both parameters clamped to [0, 1]; C. Ericson, Real-Time
    Collision Detection, §5.1.9)."""
    d1 = a1 - a0
    d2 = b1 - b0
    r = a0 - b0
    a = np.einsum("ij,ij->i", d1, d1)
    e = float(d2 @ d2)
    f = r @ d2
    c = np.einsum("ij,ij->i", r, d1)
    b = d1 @ d2
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-18, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0, np.clip(
            (b - c) / a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    gap = a0 + s[:, None] * d1 - (b0 + t[:, None] * d2)
    return np.sqrt(np.einsum("ij,ij->i", gap, gap))


class _ToolShadow:
    """Which laser beams the tool blocks: the beams L → P[i] that pass within the tool's
    bounding capsule are cast with p.rayTestBatch against the PyBullet bodies.

    Only the tool below the sensor (tool body, stylus, ball) can lie between the projector,
    which sits beside the sensor at the height of its origin, and the surface. PyBullet ray
    tests cost 5–25 µs each here, so this adds a few ms per frame (see `vfd bench sim`).
    """

    def __init__(self, world: PyBulletWorld) -> None:
        self.world = world
        self.rays_cast = 0    # diagnostics of the last frame
        self.lit_blocked = 0

    def blocked(self, L: np.ndarray, P: np.ndarray) -> np.ndarray:
        self.rays_cast = self.lit_blocked = 0
        out = np.zeros(len(P), dtype=bool)
        if len(P) == 0:
            return out
        v = P - L
        P = P - v * (_RAY_BACKOFF_M / np.linalg.norm(v, axis=1))[:, None]
        w = self.world
        S = w.world_pose("ft_sensor")[:3, 3]
        Q = w.world_pose("tool")[:3, 3]
        near = np.flatnonzero(segment_distances(np.broadcast_to(L, P.shape), P, S, Q)
                              < _TOOL_CAPSULE_RADIUS_M)
        self.rays_cast = int(near.size)
        Ls = [L.tolist()]
        for i in range(0, near.size, _RAY_BATCH):
            sel = near[i:i + _RAY_BATCH]
            res = p.rayTestBatch(Ls * len(sel), P[sel].tolist(), physicsClientId=w.cid)
            out[sel] = [r[0] != -1 for r in res]
        self.lit_blocked = int(out.sum())
        return out


class _AnalyticRayCast(AnalyticRenderer):
    """The analytic renderer, its lit pixels also tested against the PyBullet bodies."""

    def __init__(self, base: AnalyticRenderer, world: PyBulletWorld) -> None:
        self.__dict__.update(base.__dict__)
        self.shadow = _ToolShadow(world)

    def _filter_lit(self, lit: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        L = R @ self._offset + C
        return lit[~self.shadow.blocked(L, self.hit_points(lit, R, C))]


class _ReferenceRayCast(SceneRenderer):
    """The per-pixel renderer, its lit pixels also tested against the PyBullet bodies."""

    def __init__(self, base: SceneRenderer, world: PyBulletWorld) -> None:
        self.__dict__.update(base.__dict__)
        self.shadow = _ToolShadow(world)

    def _paint_laser(self, img, px, py, pz, hit, R, t) -> None:
        before = img.copy()
        super()._paint_laser(img, px, py, pz, hit, R, t)
        lit = np.flatnonzero(img != before)
        L = R @ np.asarray(self.laser.offset_m, dtype=np.float64) + t
        P = np.column_stack([px[lit], py[lit], pz[lit]]).astype(np.float64)
        gone = lit[self.shadow.blocked(L, P)]
        img[gone] = before[gone]


class PyBulletCamera(Camera):
    """Renders the grey marks and the laser's 7 rings from the camera link's pose."""

    Params = PyBulletCameraParams

    def _on_configure(self) -> None:
        prm = self.params
        self.intrinsics = prm.intrinsics()
        self.world = _acquire(self)
        self.scene = MockCamera3D(self.world, self.intrinsics, prm.ring_thickness_deg,
                                  load_truth(prm.truth, self.context.base_dir), prm.renderer)
        if prm.laser_occlusion == "raycast":
            wrap = _AnalyticRayCast if prm.renderer == "analytic" else _ReferenceRayCast
            self.scene.renderer = wrap(self.scene.renderer, self.world)

    def _read(self) -> Image:
        t = self.context.now()
        self.world.advance(t)
        return Image(self.scene.render(), "mono8", self.intrinsics, Header(t, 0, "camera"))

    def _on_close(self) -> None:
        _release(self)

    def identity(self) -> dict:
        return {**super().identity(), **camera_identity(
            f"renderer at the PyBullet camera link (laser occlusion "
            f"{self.params.laser_occlusion})", self.params.intrinsics())}

    def true_calibration(self):
        """The geometry this camera renders with."""
        return cell_truth(self.params, self.context.base_dir, "pybullet")


class PyBulletLaserParams(Params):
    pass


class PyBulletLaser(MockLaser):
    """On/off flag in the shared PyBullet world: the camera draws the rings only when on."""

    Params = PyBulletLaserParams

    def _on_configure(self) -> None:
        self.world = _acquire(self)

    def _on_close(self) -> None:
        _release(self)
