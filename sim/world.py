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
from pathlib import Path
from typing import Literal

import numpy as np

from vfd_drivers.pa10 import model as pa10_model
from vfd_hal.calibration import NOMINAL, Calibration, load_geometry
from vfd_hal.errors import ConfigError
from vfd_hal.scenario import Scenario
from vfd_hal.surface import warm_up as surface_warm_up
from vfd_hal.task import READY_CLEARANCE_M, Task
from vfd_hal.types import CameraIntrinsics
from vfd_sim.analytic_render import AnalyticRenderer
from vfd_sim.render import Mark, SceneRenderer, mock_cell_laser

TIP_RADIUS_M = pa10_model.TIP_RADIUS  # radius of the tool's ball tip (the one model)


def _cross(a, b) -> np.ndarray:
    """3-vector cross product (np.cross costs ~10 µs per call, this ~1 µs)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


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
        self.seed = seed
        self.surface = scenario.surface_model()
        surface_warm_up()            # the contact's kernel: loaded here, not in the first tick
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
        self._kin_key: bytes | None = None
        self._kin: tuple[np.ndarray, np.ndarray] | None = None
        self._tool_to: dict[str, np.ndarray] = {}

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

    def _kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """Tool-tip pose in the base frame and the tool Jacobian at the current q, computed
        once per q (the F/T, the arm and the camera all ask at the same instant)."""
        key = self.q.tobytes()
        if key != self._kin_key:
            self._kin = pa10_model.PA10.fk_jacobian(self.q)
            self._kin_key = key
        return self._kin

    def base_pose(self, frame: str) -> np.ndarray:
        """Pose of a frame of the arm in the base frame: 'tool' or a PA-10 attachment or
        'flange'."""
        with self.lock:
            T_tool = self._kinematics()[0]
        if frame == "tool":
            return T_tool.copy()
        return T_tool @ self._from_tool(frame)

    def world_pose(self, frame: str) -> np.ndarray:
        return self.T_world_base @ self.base_pose(frame)

    def _from_tool(self, frame: str) -> np.ndarray:
        T = self._tool_to.get(frame)
        if T is None:
            att = pa10_model.PA10.attachments
            if frame != "flange" and frame not in att:
                raise KeyError(f"unknown frame {frame!r}; frames: tool, flange, "
                               f"{', '.join(att)}")
            T_ft = np.linalg.inv(att[pa10_model.PA10.tool])      # tool → flange
            T = T_ft if frame == "flange" else T_ft @ att[frame]
            self._tool_to[frame] = T
        return T

    def tip_velocity_world(self) -> np.ndarray:
        with self.lock:
            return self._kinematics()[1][:3] @ self.qdot

    # -- contact ---------------------------------------------------------------------------
    def contact(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Force on the tool (world frame, N) and the tip position (world, m)."""
        sc = self.scenario
        T = self.world_pose("tool")
        tip = T[:3, 3]
        # the ball tip rests on the surface point that lifts it most: a point at distance ρ
        # from the tip's axis touches the ball at height h(p) + sqrt(r² − ρ²) − r, so the
        # tool rides over a step edge gradually instead of cutting into the face
        top, _, n = self.surface.ball_rest(_FOOTPRINT_X, _FOOTPRINT_Y, _FOOTPRINT_LIFT,
                                           tip[0], tip[1])
        depth = top - (tip[2] - TIP_RADIUS_M)
        if depth <= 0:
            return np.zeros(3), tip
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
        torque = R.T @ _cross(tip - T_s[:3, 3], f_world) + noise_t
        return force, torque


Renderer = Literal["analytic", "reference"]
TRUTH_SECTIONS = ("camera", "hand_eye", "laser")


def load_truth(path: str | Path | None, base_dir: str | Path = ".") -> Calibration:
    """The simulated cell's true geometry: the nominal one (`vfd_hal.calibration.NOMINAL`)
    with the sections of the calibration file at `path` (relative to `base_dir`) merged in.

    The simulated cameras render with its `camera` (intrinsics; default: the backend's
    params), `hand_eye` (T_flange_camera) and `laser` (apex, axis, ring half-angles), so that
    calibration can be tested against a known truth that differs from nominal. The worlds'
    kinematics and physics keep the nominal tool and F/T mounts, so a truth that changes them
    is refused rather than half applied; so is lens distortion (the renderers are pinhole).
    """
    if path is None:
        return NOMINAL
    p = Path(path).expanduser()
    if not p.is_absolute():
        p = Path(base_dir) / p
    if not p.is_file():
        raise ConfigError(f"calibration file not found: {p}", key="truth")
    cal = load_geometry([p])
    for sec in ("tool", "ft_sensor"):
        if not np.allclose(getattr(cal, sec).matrix(), getattr(NOMINAL, sec).matrix(),
                           atol=1e-9):
            raise ConfigError(f"the simulated worlds model the nominal {sec} mount; a truth "
                              f"file may change {', '.join(TRUTH_SECTIONS)} only",
                              file=str(p), key=sec)
    if cal.camera is not None and cal.camera.distorted:
        raise ConfigError("the simulated cameras are pinhole cameras; give zero distortion",
                          file=str(p), key="camera.distortion")
    return cal


class MockCamera3D:
    """The simulated camera: renders the scenario's surface, marks and the laser's rings
    from the world's flange pose, through the true geometry (`load_truth`)."""

    def __init__(self, world, intrinsics: CameraIntrinsics, thickness_deg: float = 0.3,
                 truth: Calibration = NOMINAL, renderer: Renderer = "analytic",
                 mark_shape: str = "disc") -> None:
        sc = world.scenario
        marks = [Mark(center=tuple(p), size_m=sc.marks.size_m, grey=sc.marks.grey,
                      shape=mark_shape) for p in sc.marks_world()]
        cam = truth.camera
        render_intr = (cam.scaled_to(intrinsics.width, intrinsics.height).intrinsics()
                       if cam is not None else intrinsics)
        cls = AnalyticRenderer if renderer == "analytic" else SceneRenderer
        self.renderer = cls(render_intr, world.surface, marks,
                            mock_cell_laser(thickness_deg, truth),
                            background=sc.surface.shade, noise_sigma=sc.image_noise_std,
                            **({"noise_seed": world.seed} if renderer == "analytic" else {}))
        self.T_flange_camera = truth.T_flange_camera()
        self.world = world

    def pose(self) -> np.ndarray:
        """The camera's true world pose (4×4)."""
        return self.world.world_pose("flange") @ self.T_flange_camera

    def render(self) -> np.ndarray:
        w = self.world
        with w.lock:
            T = self.pose()
            on = w.laser_on if w.laser_source is None else w.laser_source()
        return self.renderer.render(T, laser_on=on, rng=w.rng_cam)


def shared_world(context) -> MockWorld:
    """The process's MockWorld for this context (created on first use)."""
    return context.simulated_world(
        "mock_world", lambda: MockWorld(context.scenario, context.seed), "mock")
