"""The mock cell's shared state: one per process, shared by the mock arm, F/T, camera, laser.

Kinematic and analytic (no physics engine): the arm integrates its joint velocities, the
contact force comes from the surface under the tool tip (stiffness, friction, friction
patches, stick-slip, seeded noise), the camera renders the scene through the pinhole model.
Everything is a function of the scenario, the seed and the (sim or wall) clock.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np

from vfd_drivers.pa10 import model as pa10_model
from vfd_hal.calibration import NOMINAL
from vfd_hal.scenario import Scenario
from vfd_hal.task import READY_CLEARANCE_M, Task
from vfd_hal.types import CameraIntrinsics
from vfd_sim.render import Mark, RingLaser, SceneRenderer

TIP_RADIUS_M = pa10_model.TIP_RADIUS  # radius of the tool's ball tip (the one model)


def _footprint(r: float, rings: int = 4, per_ring: int = 12):
    """Sample points of the ball's footprint and the lift of the ball at each (m)."""
    xs, ys, lift = [0.0], [0.0], [0.0]
    for k in range(1, rings + 1):
        rho = r * k / rings
        a = np.linspace(0, 2 * np.pi, per_ring, endpoint=False)
        xs += list(rho * np.cos(a))
        ys += list(rho * np.sin(a))
        lift += [np.sqrt(max(r * r - rho * rho, 0.0)) - r] * per_ring
    return np.array(xs), np.array(ys), np.array(lift)


_FOOTPRINT_X, _FOOTPRINT_Y, _FOOTPRINT_LIFT = _footprint(TIP_RADIUS_M)


def start_configuration(sc: Scenario, lift_m: float = READY_CLEARANCE_M) -> np.ndarray:
    """Joint vector at the task's ready pose: the ball tip `lift_m` above the path's start."""
    T_base_tool = Task.from_scenario(sc).ready_pose_base(NOMINAL.T_tool_camera(),
                                                         lift_m + TIP_RADIUS_M)
    return pa10_model.PA10.solve_ik(T_base_tool, pa10_model.READY_Q)


class MockWorld:
    """The state the mock backends share (thread-safe; advanced lazily to `now`)."""

    def __init__(self, scenario: Scenario, seed: int) -> None:
        self.scenario = scenario
        self.surface = scenario.surface_model()
        self.T_world_base = scenario.base_transform()
        self.q = start_configuration(scenario)
        self.qdot = np.zeros(7)
        self.t = 0.0
        self.laser_on = False
        self.lock = threading.RLock()
        self.rng_ft = np.random.default_rng([seed, 1])
        self.rng_cam = np.random.default_rng([seed, 2])
        # In hardware-in-the-loop runs the joints come from the arm's emulator instead of
        # being integrated here (see sim/hil.py): a callable returning (q, qdot).
        self.q_source: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None
        # ... and whether the laser emits comes from its (emulated) TTL line
        self.laser_source: Callable[[], bool] | None = None

    # -- arm -------------------------------------------------------------------------------
    def advance(self, t: float) -> None:
        """Integrate the joints from the last update to t (joint limits clamp)."""
        with self.lock:
            if self.q_source is not None:
                self.q, self.qdot = self.q_source()
                self.t = max(self.t, t)
                return
            dt = t - self.t
            if dt <= 0:
                return
            q = self.q + self.qdot * dt
            self.q = np.clip(q, pa10_model.Q_MIN, pa10_model.Q_MAX)
            self.t = t

    def world_pose(self, frame: str) -> np.ndarray:
        with self.lock:
            if frame == "tool":
                T = pa10_model.fk(self.q)
            else:
                T = pa10_model.PA10.pose(self.q, frame)
            return self.T_world_base @ T

    def tip_velocity_world(self) -> np.ndarray:
        with self.lock:
            return pa10_model.jacobian(self.q)[:3] @ self.qdot

    # -- contact ---------------------------------------------------------------------------
    def contact(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Force on the tool (world frame, N) and the tip position (world, m)."""
        sc = self.scenario
        T = self.world_pose("tool")
        tip = T[:3, 3]
        # the ball tip rests on the surface point that lifts it most: a point at distance ρ
        # from the tip's axis touches the ball at height h(p) + sqrt(r² − ρ²) − r, so the
        # tool rides over a step edge gradually instead of cutting into the face
        xs, ys, lift = _FOOTPRINT_X + tip[0], _FOOTPRINT_Y + tip[1], _FOOTPRINT_LIFT
        hs = self.surface.height(xs, ys) + lift
        i = int(np.argmax(hs))
        depth = float(hs[i]) - (tip[2] - TIP_RADIUS_M)
        if depth <= 0:
            return np.zeros(3), tip
        n = np.asarray(self.surface.normal(np.array([xs[i]]), np.array([ys[i]]))).reshape(3)
        v = self.tip_velocity_world()
        fn = sc.surface.stiffness_n_per_m * depth - sc.surface.damping_n_s_per_m * float(n @ v)
        fn = max(fn, 0.0)
        mu = sc.friction_at(tip[:2])
        vt = v - float(n @ v) * n
        speed = float(np.linalg.norm(vt))
        friction = -mu * fn * vt / speed * math.tanh(speed / 1e-3) if speed > 1e-9 else 0 * vt
        # stick-slip in high-friction patches: the tool chatters along the normal
        excess = max(mu - sc.surface.friction, 0.0)
        chatter = 0.0
        if excess > 0:
            ns = sc.noise
            # the tool digs in (a level shift) and chatters (an oscillation) while it sticks
            chatter = ns.stick_slip_n * excess * fn / max(sc.contact_force_n, 1e-9) * (
                1.0 + 0.5 * math.sin(2 * math.pi * ns.stick_slip_hz * t))
        return (fn + chatter) * n + friction, tip


    def sensor_wrench(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Force (N) and torque (N·m) on the tool in the F/T sensor frame, with noise."""
        sc = self.scenario
        with self.lock:
            self.advance(t)
            f_world, tip = self.contact(t)
            T_s = self.world_pose("ft_sensor")
            noise_f = self.rng_ft.standard_normal(3) * sc.noise.std_n
            noise_t = self.rng_ft.standard_normal(3) * sc.noise.torque_std_nm
        R = T_s[:3, :3]
        force = R.T @ f_world + np.asarray(sc.noise.bias_n) + noise_f
        torque = R.T @ np.cross(tip - T_s[:3, 3], f_world) + noise_t
        return force, torque


class MockCamera3D:
    """The mock camera's renderer, built from the scenario and the mount of pa10_model."""

    def __init__(self, world: MockWorld, intrinsics: CameraIntrinsics, laser: RingLaser,
                 mark_shape: str = "disc") -> None:
        sc = world.scenario
        marks = [Mark(center=tuple(p), size_m=sc.marks.size_m, grey=sc.marks.grey,
                      shape=mark_shape) for p in sc.marks_world()]
        self.renderer = SceneRenderer(intrinsics, world.surface, marks, laser,
                                      background=sc.surface.shade,
                                      noise_sigma=sc.image_noise_std)
        self.world = world

    def render(self) -> np.ndarray:
        w = self.world
        with w.lock:
            T = w.world_pose("camera")
            on = w.laser_on if w.laser_source is None else w.laser_source()
        return self.renderer.render(T, laser_on=on, rng=w.rng_cam)


def shared_world(context) -> MockWorld:
    """The process's MockWorld for this context (created on first use)."""
    return context.simulated_world(
        "mock_world", lambda: MockWorld(context.scenario, context.seed), "mock")
