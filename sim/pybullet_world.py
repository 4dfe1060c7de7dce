"""The PyBullet cell's shared world: one physics client per DeviceContext, shared by the
`pybullet` arm, F/T sensor, camera and laser (like sim/world.shared_world for the mock).

Built from the same `Scenario` as the mock cell:

* the surface as static boxes (Scenario.surface_model() gives the geometry): the base plane is
  a box whose top face is z = 0 on the negative side of the discontinuity line; a step is a
  second box on the positive side with its top at the step height (its side face is the
  step face); a crease is a box on the positive side tilted about the line by the crease
  angle, its top face starting at the line. A flat surface is one box.
* contact: the surface boxes carry the scenario's `stiffness_n_per_m` and
  `damping_n_s_per_m` as PyBullet's contactStiffness / contactDamping (Bullet turns them
  into the contact's ERP/CFM: a spring-damper, so the normal force is k·depth + c·depth_rate).
  Bullet needs damping > 0 for a stable soft contact; `MIN_CONTACT_DAMPING` is used when the
  scenario gives 0.
* friction: Bullet multiplies the two bodies' lateral frictions, so the tool tip gets 1.0
  and the surface the scenario's μ. Friction patches are a per-contact friction change: each
  physics step the surface's μ is set to `Scenario.friction_at(tip xy)` (the mock's rule),
  so a patch needs no geometry of its own and cannot lift the tool.
* the PA-10 from sim/pa10.urdf (generated from vfd_drivers.pa10.model) at `robot_base_m`, at
  sim.world.start_configuration(scenario). Only the tool and its ball tip collide with the
  surface (the other links never reach it; filtering them keeps the broad phase cheap).
* physics at 1 kHz (`DT`), stepped lazily: `advance(t)` runs whole 1 ms steps until the
  world's time reaches t. With the sim clock this is lockstep and deterministic; with the
  wall clock the same code paces the physics to real time, because now() is wall time.

PyBullet API: setTimeStep, changeDynamics(contactStiffness, contactDamping, lateralFriction),
enableJointForceTorqueSensor, setCollisionFilterPair, rayTestBatch — PyBullet Quickstart
Guide (E. Coumans, Y. Bai), https://pybullet.org. Reaction-force frame: see `ft_reaction`.
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import threading
from pathlib import Path

import numpy as np

from vfd_drivers.pa10 import model as pa10_model
from vfd_hal.errors import BackendError
from vfd_hal.scenario import Scenario
from vfd_sim.urdf_gen import URDF_PATH
from vfd_sim.world import TIP_RADIUS_M, start_configuration


def _import_pybullet():
    """pybullet, with the build banner its C module prints at import ("pybullet build
    time: …", on stderr) silenced: it would land in the output of every `vfd` command."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no usable standard streams: nothing to protect
        import pybullet
        return pybullet
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            import pybullet
            # C stdio may buffer the banner: flush it into /dev/null before restoring
            ctypes.CDLL(None).fflush(None)
    finally:
        for fd, copy in zip((1, 2), saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)
    return pybullet


p = _import_pybullet()

DT = 1e-3                   # physics step (s): 1 kHz
GRAVITY = 9.81
MIN_CONTACT_DAMPING = 50.0  # N·s/m, used when the scenario's damping is 0 (see above)
SURFACE_HALF_EXTENT_M = 0.5
SURFACE_THICKNESS_M = 0.05
# links downstream of the F/T sensor joint: their weight is the sensor's tare
_TOOL_LINKS = ("ft_sensor", "tool", "tool_tip")
_CONTACT_LINKS = ("tool", "tool_tip")

if abs(TIP_RADIUS_M - pa10_model.TIP_RADIUS) > 1e-12:  # one ball, two modules: keep them equal
    raise ImportError(f"vfd_sim.world.TIP_RADIUS_M ({TIP_RADIUS_M}) != pa10_model.TIP_RADIUS "
                      f"({pa10_model.TIP_RADIUS}): the URDF's ball tip would differ")


def _quat(R: np.ndarray) -> tuple[float, float, float, float]:
    from vfd_hal.kinematics import matrix_to_quaternion

    return tuple(float(v) for v in matrix_to_quaternion(R))


def cross(a, b) -> np.ndarray:
    """3-vector cross product (np.cross costs ~10 µs per call, this ~1 µs)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _matrix(pos, orn) -> np.ndarray:
    m = p.getMatrixFromQuaternion(orn)
    return np.array([[m[0], m[1], m[2], pos[0]], [m[3], m[4], m[5], pos[1]],
                     [m[6], m[7], m[8], pos[2]], [0.0, 0.0, 0.0, 1.0]])


class PyBulletWorld:
    """The physics state the pybullet backends share (thread-safe; advanced lazily)."""

    def __init__(self, scenario: Scenario, seed: int, t0: float = 0.0,
                 urdf_path: str | Path = URDF_PATH) -> None:
        self.scenario = scenario
        self.seed = seed
        self.surface = scenario.surface_model()  # analytic twin of the boxes (camera, truth)
        self.T_world_base = scenario.base_transform()
        self.lock = threading.RLock()
        self.laser_on = False
        self.laser_source = None  # as MockWorld: a callable overriding laser_on (HIL)
        self.rng_ft = np.random.default_rng([seed, 1])
        self.rng_cam = np.random.default_rng([seed, 2])
        self.t0 = float(t0)
        self.steps = 0
        self.qdot_cmd = np.zeros(7)
        self.users = 0  # devices holding the world (the last one to close disconnects)
        self._poses: dict[str, np.ndarray] = {}   # link poses of the current step
        self.cid = p.connect(p.DIRECT)
        if self.cid < 0:
            raise BackendError("pybullet: cannot open a DIRECT physics client")
        try:
            self._build(Path(urdf_path))
        except Exception:
            p.disconnect(self.cid)
            raise

    # -- construction ----------------------------------------------------------------------
    def _build(self, urdf_path: Path) -> None:
        cid, sc = self.cid, self.scenario
        p.resetSimulation(physicsClientId=cid)
        p.setTimeStep(DT, physicsClientId=cid)
        p.setGravity(0, 0, -GRAVITY, physicsClientId=cid)
        # deterministic pair order: two runs with the same inputs give the same contacts
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=cid)
        self.surface_ids = self._build_surface()
        if not urdf_path.is_file():
            raise BackendError(f"pybullet: robot model {urdf_path} not found "
                               "(generate it with `python -m vfd_sim.urdf_gen`)")
        self.robot = p.loadURDF(str(urdf_path), basePosition=list(sc.robot_base_m),
                                useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                physicsClientId=cid)
        n = p.getNumJoints(self.robot, physicsClientId=cid)
        info = [p.getJointInfo(self.robot, j, physicsClientId=cid) for j in range(n)]
        self.joint_index = {i[1].decode(): i[0] for i in info}
        self.link_index = {i[12].decode(): i[0] for i in info}
        self.arm_joints = [self.joint_index[name] for name in pa10_model.JOINT_NAMES]
        self.ft_joint = self.joint_index["ft_sensor_joint"]
        self.tip_link = self.link_index["tool_tip"]
        for link in range(-1, n):
            for body in self.surface_ids:
                name = info[link][12].decode() if link >= 0 else ""
                p.setCollisionFilterPair(self.robot, body, link, -1,
                                         int(name in _CONTACT_LINKS), physicsClientId=cid)
        for name in _CONTACT_LINKS:
            p.changeDynamics(self.robot, self.link_index[name], lateralFriction=1.0,
                             spinningFriction=0.0, rollingFriction=0.0, restitution=0.0,
                             physicsClientId=cid)
        # no joint damping: the velocity motors alone move the arm, like the PA-10's servos
        for j in self.arm_joints:
            p.changeDynamics(self.robot, j, linearDamping=0.0, angularDamping=0.0,
                             jointDamping=0.0, physicsClientId=cid)
        self.reset_joints(start_configuration(sc))
        p.enableJointForceTorqueSensor(self.robot, self.ft_joint, True, physicsClientId=cid)
        self._tool_mass, self._tool_mass_com = self._tool_inertia()
        self._mu = None
        self._update_friction()

    def _tool_inertia(self) -> tuple[float, np.ndarray]:
        """Mass of the links beyond the F/T joint and m·(their centre of mass) in the sensor
        frame (both constant: the tool is rigid), for the tare."""
        T_s = self.world_pose("ft_sensor")
        m_total, m_com = 0.0, np.zeros(3)
        for name in _TOOL_LINKS:
            link = self.link_index[name]
            m = p.getDynamicsInfo(self.robot, link, physicsClientId=self.cid)[0]
            com_w = np.asarray(p.getLinkState(self.robot, link, computeForwardKinematics=True,
                                              physicsClientId=self.cid)[0])
            m_total += m
            m_com += m * (T_s[:3, :3].T @ (com_w - T_s[:3, 3]))
        return m_total, m_com

    def _build_surface(self) -> list[int]:
        cid, sc, surf = self.cid, self.scenario, self.surface
        E, H = SURFACE_HALF_EXTENT_M, SURFACE_THICKNESS_M / 2
        d2, n2 = surf.direction, surf.line_normal
        d = np.array([d2[0], d2[1], 0.0])
        nrm = np.array([n2[0], n2[1], 0.0])
        z = np.array([0.0, 0.0, 1.0])
        # centre the boxes on the foot of the path's midpoint on the line
        mid = (np.asarray(sc.path.start_m) + np.asarray(sc.path.end_m)) / 2
        p0 = np.asarray(surf.point, dtype=np.float64)
        foot = np.array([*(p0 + float((mid - p0) @ d2) * d2), 0.0])
        # box frame: x along the line, y across it towards the raised/tilted side, z up; a
        # proper rotation (det +1): the frame [across, along, up] is a reflection, which a
        # quaternion cannot hold (it came out as the identity: every line along world y,
        # every crease a flat box in mid-air)
        R_line = np.column_stack([d, nrm, z])

        def box(center: np.ndarray, R: np.ndarray, half: tuple[float, float, float]) -> int:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half),
                                           physicsClientId=cid)
            return p.createMultiBody(0.0, shape, -1, list(center), _quat(R),
                                     physicsClientId=cid)

        kind = surf.kind
        if kind == "flat":
            ids = [box(foot - H * z, R_line, (E, E, H))]
        else:
            ids = [box(foot - E / 2 * nrm - H * z, R_line, (E, E / 2, H))]
            if kind == "step":
                h = surf.height_m
                ids.append(box(foot + E / 2 * nrm + (h - H) * z, R_line, (E, E / 2, H)))
            else:  # crease: tilted about the line; the top face starts at the line
                a = surf.angle_rad
                ex = math.cos(a) * nrm + math.sin(a) * z      # up the slope
                ez = -math.sin(a) * nrm + math.cos(a) * z     # the tilted face's normal
                half_len = E / 2 / math.cos(a)
                ids.append(box(foot + half_len * ex - H * ez, np.column_stack([d, ex, ez]),
                               (E, half_len, H)))
        k = sc.surface.stiffness_n_per_m
        c = sc.surface.damping_n_s_per_m or MIN_CONTACT_DAMPING
        for b in ids:
            p.changeDynamics(b, -1, lateralFriction=sc.surface.friction, restitution=0.0,
                             spinningFriction=0.0, rollingFriction=0.0,
                             contactStiffness=k, contactDamping=c, physicsClientId=cid)
        return ids

    # -- time ------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """The world's time: t0 plus the whole steps taken."""
        return self.t0 + self.steps * DT

    def advance(self, t: float) -> int:
        """Step the physics in whole 1 ms steps until the world's time reaches t (or the
        last step before it); returns the number of steps taken."""
        with self.lock:
            target = math.floor((t - self.t0) / DT + 1e-9)
            n = target - self.steps
            if n > 0:
                self._poses.clear()
            for _ in range(max(n, 0)):
                self._update_friction()
                p.stepSimulation(physicsClientId=self.cid)
                self.steps += 1
            return max(n, 0)

    def _update_friction(self) -> None:
        """Friction patches: the surface's μ follows the patch under the tool tip."""
        if not self.scenario.surface.patches:
            if self._mu is None:
                self._mu = self.scenario.surface.friction
            return
        tip = p.getLinkState(self.robot, self.tip_link, physicsClientId=self.cid)[4]
        mu = self.scenario.friction_at(np.asarray(tip))
        if mu != self._mu:
            for b in self.surface_ids:
                p.changeDynamics(b, -1, lateralFriction=mu, physicsClientId=self.cid)
            self._mu = mu

    # -- arm -------------------------------------------------------------------------------
    def reset_joints(self, q) -> None:
        """Put the arm at q at rest (joint limits are the caller's business)."""
        with self.lock:
            self._poses.clear()
            for j, qi in zip(self.arm_joints, np.asarray(q, dtype=np.float64), strict=True):
                p.resetJointState(self.robot, j, float(qi), 0.0, physicsClientId=self.cid)
            self.set_joint_velocity(np.zeros(7))

    def set_joint_velocity(self, qdot: np.ndarray, force_scale: float = 1.0) -> None:
        """Velocity motors on the seven joints, with the PA-10's torque limits."""
        with self.lock:
            self.qdot_cmd = np.asarray(qdot, dtype=np.float64).copy()
            p.setJointMotorControlArray(
                self.robot, self.arm_joints, p.VELOCITY_CONTROL,
                targetVelocities=[float(v) for v in self.qdot_cmd],
                forces=[float(f) for f in pa10_model.EFFORT_MAX * force_scale],
                physicsClientId=self.cid)

    def joint_states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, applied motor torque) of the seven arm joints."""
        with self.lock:
            st = p.getJointStates(self.robot, self.arm_joints, physicsClientId=self.cid)
        return (np.array([s[0] for s in st]), np.array([s[1] for s in st]),
                np.array([s[3] for s in st]))

    def world_pose(self, frame: str) -> np.ndarray:
        """World pose (4×4, read-only) of a URDF link frame: 'tool' (= tool_tip), 'camera',
        'laser', 'ft_sensor', 'flange', 'link1' … 'link7'. Cached until the next physics
        step (the F/T, the arm and the camera ask for the same instant)."""
        name = "tool_tip" if frame == "tool" else frame
        T = self._poses.get(name)
        if T is not None:
            return T
        if name not in self.link_index:
            raise KeyError(f"pybullet world: unknown frame {frame!r}; frames: "
                           f"{', '.join(sorted(self.link_index))}")
        with self.lock:
            st = p.getLinkState(self.robot, self.link_index[name],
                                computeForwardKinematics=True, physicsClientId=self.cid)
            T = _matrix(st[4], st[5])
            T.flags.writeable = False
            self._poses[name] = T
        return T

    # -- contact and F/T -------------------------------------------------------------------
    def contact(self) -> tuple[float, np.ndarray]:
        """Total normal contact force on the tool (N) and its mean normal (world, towards
        the tool), from Bullet's contact points of the last step."""
        fn, nsum = 0.0, np.zeros(3)
        with self.lock:
            for b in self.surface_ids:
                for c in p.getContactPoints(self.robot, b, physicsClientId=self.cid):
                    # contactNormalOnB points from B (the surface) to A (the robot)
                    fn += c[9]
                    nsum += c[9] * np.asarray(c[7])
        if fn <= 0.0:
            return 0.0, np.array([0.0, 0.0, 1.0])
        return fn, nsum / np.linalg.norm(nsum)

    def ft_reaction(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Wrench (force, torque about the sensor origin) that the environment exerts on the
        tool, in the sensor frame, tool weight removed (a tared sensor); and the sensor's
        world pose (4×4).

        Bullet's reaction at a fixed joint (getJointState()[2], default feedback mode) is the
        force and torque that the parent (the flange) exerts on the child (the sensor body
        and everything beyond it), in the child's joint frame: the URDF link `ft_sensor`,
        our sensor frame. We checked that at rest in free air it is the tool's weight held
        up (−m·g along the world's −z) and that pressing on a surface lowers it by the
        contact force. By the tool's balance, environment wrench = −reading − weight: pressing
        along the tool's z gives f_z < 0, as the mock does.
        """
        with self.lock:
            r = np.asarray(p.getJointState(self.robot, self.ft_joint,
                                           physicsClientId=self.cid)[2])
            T_s = self.world_pose("ft_sensor")
        R = T_s[:3, :3]
        g_s = R.T @ np.array([0.0, 0.0, -GRAVITY])   # gravity in the sensor frame
        force = -r[:3] - self._tool_mass * g_s
        torque = -r[3:] - cross(self._tool_mass_com, g_s)
        return force, torque, T_s

    def close(self) -> None:
        with self.lock:
            if self.cid >= 0:
                p.disconnect(self.cid)
                self.cid = -1


def shared_world(context) -> PyBulletWorld:
    """The PyBulletWorld for this context (created on first use, at the context's now())."""
    return context.simulated_world(
        "pybullet_world",
        lambda: PyBulletWorld(context.scenario, context.seed, t0=context.now()), "pybullet")
