"""Generic serial-chain kinematics (numpy; the DLS solve compiled by numba).

A chain is a list of revolute joints in URDF semantics: joint i's frame is its parent's frame
times a fixed `origin` transform times a rotation of `q[i]` about the joint's `axis` (in the
joint frame). After the last joint, a fixed `flange` transform and named attachments relative
to the flange (tool tip, sensor, camera, ...) complete the chain. The same data generate the
URDF (see `vfd_drivers.pa10.model.urdf`), so PyBullet and this module agree by construction.

Conventions: poses are 4×4 homogeneous matrices in the chain's base frame; the geometric
Jacobian is 6×n, linear rows first, angular rows second, both in the base frame, for the
velocity of the tool point (not of the flange).

`twist_to_joint_velocity` is damped least squares (Nakamura & Hanafusa 1986; Wampler 1986)
with two safety layers: joints that move toward a position limit are weighted down linearly
inside `limit_margin` (and blocked at the limit) and the solution is re-solved with the
remaining joints; then the whole vector is scaled uniformly so every joint respects its
velocity limit (uniform scaling keeps the twist's direction).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from vfd_hal.jit import jit

_AXES = {(1.0, 0.0, 0.0): 0, (0.0, 1.0, 0.0): 1, (0.0, 0.0, 1.0): 2}


@jit
def _chain_axes(q, p0, ax):
    """`SerialChain._chain_lists` for a chain whose joints all turn about a frame axis
    (ax[i] in 0, 1, 2) with no fixed rotation: the same operations in the same order.
    Returns the row-major rotations (n, 9) and origins (n, 3) of the joint frames."""
    n = q.shape[0]
    Rs = np.empty((n, 9))
    ps = np.empty((n, 3))
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    px = py = pz = 0.0
    for i in range(n):
        ox, oy, oz = p0[i, 0], p0[i, 1], p0[i, 2]
        px += r00 * ox + r01 * oy + r02 * oz
        py += r10 * ox + r11 * oy + r12 * oz
        pz += r20 * ox + r21 * oy + r22 * oz
        c, s = math.cos(q[i]), math.sin(q[i])
        a = ax[i]
        if a == 2:
            r00, r01 = r00 * c + r01 * s, r01 * c - r00 * s
            r10, r11 = r10 * c + r11 * s, r11 * c - r10 * s
            r20, r21 = r20 * c + r21 * s, r21 * c - r20 * s
        elif a == 0:
            r01, r02 = r01 * c + r02 * s, r02 * c - r01 * s
            r11, r12 = r11 * c + r12 * s, r12 * c - r11 * s
            r21, r22 = r21 * c + r22 * s, r22 * c - r21 * s
        else:
            r00, r02 = r00 * c - r02 * s, r00 * s + r02 * c
            r10, r12 = r10 * c - r12 * s, r10 * s + r12 * c
            r20, r22 = r20 * c - r22 * s, r20 * s + r22 * c
        Rs[i, 0], Rs[i, 1], Rs[i, 2] = r00, r01, r02
        Rs[i, 3], Rs[i, 4], Rs[i, 5] = r10, r11, r12
        Rs[i, 6], Rs[i, 7], Rs[i, 8] = r20, r21, r22
        ps[i, 0], ps[i, 1], ps[i, 2] = px, py, pz
    return Rs, ps


@jit
def _jacobian_axes(Rs, ps, ax, tx, ty, tz):
    """`fk_jacobian`'s columns for such a chain at the tool point (tx, ty, tz)."""
    n = Rs.shape[0]
    J = np.empty((6, n))
    for i in range(n):
        a = ax[i]
        zx, zy, zz = Rs[i, a], Rs[i, 3 + a], Rs[i, 6 + a]
        dx, dy, dz = tx - ps[i, 0], ty - ps[i, 1], tz - ps[i, 2]
        J[0, i] = zy * dz - zz * dy
        J[1, i] = zz * dx - zx * dz
        J[2, i] = zx * dy - zy * dx
        J[3, i], J[4, i], J[5, i] = zx, zy, zz
    return J


@jit
def _dls(J: np.ndarray, v: np.ndarray, w: np.ndarray, lam2: float, rest: np.ndarray,
         use_rest: bool) -> np.ndarray:
    """Weighted damped least squares: w·(Jw)ᵀ(Jw·Jwᵀ + λ²I)⁻¹v with Jw = J·diag(w), plus the
    posture task `rest` projected onto the null space of Jw."""
    Jw = J * w
    A = Jw @ Jw.T + lam2 * np.eye(J.shape[0])
    qd = w * (Jw.T @ np.linalg.solve(A, v))
    if use_rest:
        Jp = Jw.T @ np.linalg.solve(A, Jw)
        rw = rest * w
        qd = qd + w * (rw - Jp @ rw)
    return qd


@jit
def _limited_dls(J: np.ndarray, v: np.ndarray, lam2: float, q: np.ndarray,
                 lower: np.ndarray, upper: np.ndarray, limits: np.ndarray,
                 limit_margin: float, dt: float, rest: np.ndarray,
                 use_rest: bool) -> np.ndarray:
    """`SerialChain.twist_to_joint_velocity`'s two safety layers around `_dls` (compiled: in
    numpy its dozen 7-element operations cost 60 µs at the arm's 500 Hz)."""
    n = q.size
    w = np.ones(n)
    qd = _dls(J, v, w, lam2, rest, use_rest)
    room_up = upper - q
    room_lo = q - lower
    slowed = False
    for i in range(n):  # joints moving toward a limit inside the margin are weighted down
        toward = room_up[i] if qd[i] > 0 else room_lo[i]
        w[i] = min(max(toward / limit_margin, 0.0), 1.0)
        slowed = slowed or w[i] < 1.0
    if slowed:
        qd = _dls(J, v, w, lam2, rest, use_rest)
    ratio = 0.0
    for i in range(n):
        # hard guarantee: never command motion further past a limit
        if (qd[i] > 0 and room_up[i] <= 0) or (qd[i] < 0 and room_lo[i] <= 0):
            qd[i] = 0.0
        # no joint past its speed limit, nor across its position limit within one horizon
        ratio = max(ratio, abs(qd[i]) / limits[i])
        room = max(room_up[i] if qd[i] > 0 else room_lo[i], 0.0)
        if room > 0:
            ratio = max(ratio, abs(qd[i]) * dt / room)
    if ratio > 1.0:  # uniform scaling keeps the twist's direction
        qd = qd / ratio
    return qd


def warm_up() -> None:
    """Compile (or load from the cache) the DLS and FK kernels on a tiny input."""
    z = np.zeros(2)
    _limited_dls(np.eye(6, 2), np.zeros(6), 1e-6, z, z - 1, z + 1, z + 1, 0.1, 0.01, z, True)
    Rs, ps = _chain_axes(z, np.zeros((2, 3)), np.array([2, 0]))
    _jacobian_axes(Rs, ps, np.array([2, 0]), 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Joint:
    """A revolute joint: fixed origin (parent → joint frame at q = 0), axis, limits."""

    name: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    velocity: float  # rad/s
    effort: float = 0.0  # N·m, informational (URDF, simulator)

    def __post_init__(self) -> None:
        origin = np.asarray(self.origin, dtype=float)
        axis = np.asarray(self.axis, dtype=float)
        if origin.shape != (4, 4):
            raise ValueError(f"joint {self.name}: origin must be 4x4, got {origin.shape}")
        if axis.shape != (3,) or not np.isclose(np.linalg.norm(axis), 1.0):
            raise ValueError(f"joint {self.name}: axis must be a unit 3-vector, got {axis}")
        if not self.lower < self.upper:
            raise ValueError(f"joint {self.name}: lower limit {self.lower} >= upper {self.upper}")
        if self.velocity <= 0:
            raise ValueError(f"joint {self.name}: velocity limit must be > 0")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "axis", axis)


def transform(xyz: Sequence[float] = (0.0, 0.0, 0.0), R: np.ndarray | None = None) -> np.ndarray:
    """A 4×4 homogeneous transform from a translation and an optional rotation matrix."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = xyz
    return T


def rot_axis(axis: Sequence[float], angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    k = np.asarray(axis, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) · Ry(pitch) · Rx(roll)."""
    return rot_axis((0, 0, 1), yaw) @ rot_axis((0, 1, 0), pitch) @ rot_axis((1, 0, 0), roll)


def matrix_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `rpy_matrix` (pitch in [-π/2, π/2])."""
    pitch = float(np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])))
    if abs(np.cos(pitch)) < 1e-9:  # gimbal lock: put everything into yaw
        return 0.0, pitch, float(np.arctan2(-R[0, 1], R[1, 1]))
    return float(np.arctan2(R[2, 1], R[2, 2])), pitch, float(np.arctan2(R[1, 0], R[0, 0]))


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s,
                      (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s,
                      (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s,
                      (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


@dataclass
class SerialChain:
    """Revolute serial chain with a flange, a tool point and named attachments.

    `attachments` maps a frame name to its fixed pose relative to the flange; `tool` names the
    attachment whose origin is the tool point of `fk` and `jacobian`.
    """

    joints: list[Joint]
    flange: np.ndarray
    attachments: Mapping[str, np.ndarray] = field(default_factory=dict)
    tool: str | None = None

    def __post_init__(self) -> None:
        if not self.joints:
            raise ValueError("a serial chain needs at least one joint")
        self.flange = np.asarray(self.flange, dtype=float)
        self.attachments = {k: np.asarray(v, dtype=float) for k, v in self.attachments.items()}
        if self.tool is not None and self.tool not in self.attachments:
            raise ValueError(f"tool frame {self.tool!r} is not an attachment "
                             f"({', '.join(self.attachments) or 'none'})")
        self.n = len(self.joints)
        self.names = [j.name for j in self.joints]
        self.lower = np.array([j.lower for j in self.joints])
        self.upper = np.array([j.upper for j in self.joints])
        self.qdot_max = np.array([j.velocity for j in self.joints])
        self._p0l = [tuple(j.origin[:3, 3].tolist()) for j in self.joints]
        self._R0 = [None if np.allclose(j.origin[:3, :3], np.eye(3)) else j.origin[:3, :3].copy()
                    for j in self.joints]
        self._ax = [_AXES.get(tuple(float(a) for a in j.axis), -1) for j in self.joints]
        self._axis = np.array([j.axis for j in self.joints])
        self._tool_T = self.flange @ (self.attachments[self.tool] if self.tool else np.eye(4))
        # every joint about a frame axis, no fixed rotation (the PA-10): compiled FK
        self._axes_only = all(r is None for r in self._R0) and min(self._ax, default=0) >= 0
        self._p0a = np.array(self._p0l, dtype=np.float64).reshape(self.n, 3)
        self._axa = np.array(self._ax, dtype=np.int64)

    # -- forward kinematics ---------------------------------------------------------------
    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            raise ValueError(f"expected {self.n} joint values, got shape {q.shape}")
        return q

    def _chain(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (n,3,3) and origins (n,3) of every joint frame in the base frame."""
        if self._axes_only:          # the same numbers, compiled (`_chain_axes`)
            Rs, ps = _chain_axes(q, self._p0a, self._axa)
            return Rs.reshape(self.n, 3, 3), ps
        Rs, ps = self._chain_lists(q)
        return np.array(Rs).reshape(self.n, 3, 3), np.array(ps)

    def _chain_lists(self, q: np.ndarray) -> tuple[list[tuple[float, ...]],
                                                   list[tuple[float, float, float]]]:
        """Row-major rotations and origins of the joint frames as Python tuples.

        Plain Python floats: for 3×3 blocks they beat numpy's per-call overhead by ~3×, and
        this runs at the control rate.
        """
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
        px = py = pz = 0.0
        Rs: list[tuple[float, ...]] = []
        ps: list[tuple[float, float, float]] = []
        for i, qi in enumerate(q.tolist()):
            ox, oy, oz = self._p0l[i]
            px += r00 * ox + r01 * oy + r02 * oz
            py += r10 * ox + r11 * oy + r12 * oz
            pz += r20 * ox + r21 * oy + r22 * oz
            a = self._ax[i]
            R0 = self._R0[i]
            if R0 is not None or a < 0:
                M = (R0 if R0 is not None else np.eye(3)) @ rot_axis(self._axis[i], qi)
                (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = M.tolist()
                r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
                    r00 * m00 + r01 * m10 + r02 * m20, r00 * m01 + r01 * m11 + r02 * m21,
                    r00 * m02 + r01 * m12 + r02 * m22, r10 * m00 + r11 * m10 + r12 * m20,
                    r10 * m01 + r11 * m11 + r12 * m21, r10 * m02 + r11 * m12 + r12 * m22,
                    r20 * m00 + r21 * m10 + r22 * m20, r20 * m01 + r21 * m11 + r22 * m21,
                    r20 * m02 + r21 * m12 + r22 * m22)
            else:
                c, s = math.cos(qi), math.sin(qi)
                if a == 2:  # R · Rz: columns 0, 1 mix
                    r00, r01 = r00 * c + r01 * s, r01 * c - r00 * s
                    r10, r11 = r10 * c + r11 * s, r11 * c - r10 * s
                    r20, r21 = r20 * c + r21 * s, r21 * c - r20 * s
                elif a == 0:  # R · Rx: columns 1, 2 mix
                    r01, r02 = r01 * c + r02 * s, r02 * c - r01 * s
                    r11, r12 = r11 * c + r12 * s, r12 * c - r11 * s
                    r21, r22 = r21 * c + r22 * s, r22 * c - r21 * s
                else:  # R · Ry: columns 0, 2 mix
                    r00, r02 = r00 * c - r02 * s, r00 * s + r02 * c
                    r10, r12 = r10 * c - r12 * s, r10 * s + r12 * c
                    r20, r22 = r20 * c - r22 * s, r20 * s + r22 * c
            Rs.append((r00, r01, r02, r10, r11, r12, r20, r21, r22))
            ps.append((px, py, pz))
        return Rs, ps

    def frames(self, q) -> np.ndarray:
        """Poses (n+1, 4, 4) of every joint frame (link frame) and of the flange."""
        Rs, ps = self._chain(self._check_q(q))
        out = np.zeros((self.n + 1, 4, 4))
        out[:, 3, 3] = 1.0
        out[: self.n, :3, :3] = Rs
        out[: self.n, :3, 3] = ps
        last = out[self.n - 1]
        out[self.n] = last @ self.flange
        return out

    def flange_pose(self, q) -> np.ndarray:
        return self.frames(q)[-1]

    def pose(self, q, frame: str) -> np.ndarray:
        """Pose of a named attachment (relative to the flange) in the base frame."""
        if frame not in self.attachments:
            raise KeyError(f"unknown frame {frame!r}; frames: {', '.join(self.attachments)}")
        return self.flange_pose(q) @ self.attachments[frame]

    def fk(self, q) -> np.ndarray:
        """Pose of the tool frame in the base frame (4×4)."""
        Rs, ps = self._chain(self._check_q(q))
        T = np.eye(4)
        T[:3, :3] = Rs[-1]
        T[:3, 3] = ps[-1]
        return T @ self._tool_T

    def fk_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Tool pose and the 6×n geometric Jacobian at the tool point, in one pass."""
        q = self._check_q(q)
        if self._axes_only:          # the same numbers, compiled (~20 → ~10 µs)
            Rs, ps = self._chain(q)
            T = np.eye(4)
            T[:3, :3] = Rs[-1]
            T[:3, 3] = ps[-1]
            T = T @ self._tool_T
            return T, _jacobian_axes(Rs.reshape(self.n, 9), ps, self._axa,
                                     T[0, 3], T[1, 3], T[2, 3])
        Rs, ps = self._chain_lists(q)
        T = np.eye(4)
        T[:3, :3] = np.array(Rs[-1]).reshape(3, 3)
        T[:3, 3] = ps[-1]
        T = T @ self._tool_T
        tx, ty, tz = T[:3, 3].tolist()
        cols = []
        for i in range(self.n):
            r = Rs[i]
            a = self._ax[i]
            if a >= 0:
                zx, zy, zz = r[a], r[3 + a], r[6 + a]  # the axis is a column of R
            else:
                zx, zy, zz = (np.array(r).reshape(3, 3) @ self._axis[i]).tolist()
            dx, dy, dz = tx - ps[i][0], ty - ps[i][1], tz - ps[i][2]
            cols.append((zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx, zx, zy, zz))
        return T, np.array(cols).T

    def jacobian(self, q) -> np.ndarray:
        return self.fk_jacobian(q)[1]

    # -- differential inverse kinematics --------------------------------------------------
    def twist_to_joint_velocity(
        self,
        q,
        twist,
        damping: float = 1e-3,
        qdot_limits=None,
        limit_margin: float = 0.1,
        q_rest=None,
        null_gain: float = 0.0,
        dt: float = 0.01,
    ) -> np.ndarray:
        """Joint velocities that realise a tool-point twist (linear; angular) in the base frame.

        `damping` is the DLS factor λ (m, rad); `qdot_limits` defaults to the joints' limits;
        joints inside `limit_margin` (rad) of a position limit and moving toward it are
        slowed linearly and blocked at the limit. With `q_rest` and `null_gain` > 0 the
        redundancy drives the posture toward `q_rest` without disturbing the twist. `dt` is
        the horizon (s) over which the result may be applied: the vector is scaled so no
        joint passes a limit within it.
        """
        q = self._check_q(q)
        v = np.asarray(twist, dtype=float)
        if v.shape != (6,) or not np.all(np.isfinite(v)):
            raise ValueError(f"twist must be 6 finite numbers (linear, angular), got {v!r}")
        if damping < 0 or limit_margin <= 0:
            raise ValueError("damping must be >= 0 and limit_margin > 0")
        limits = self.qdot_max if qdot_limits is None else np.asarray(qdot_limits, dtype=float)
        if limits.shape != (self.n,) or np.any(limits <= 0):
            raise ValueError(f"qdot_limits must be {self.n} positive numbers, got {limits!r}")
        J = np.ascontiguousarray(self.jacobian(q))  # one compiled signature: C-order
        use_rest = q_rest is not None and null_gain > 0
        rest = null_gain * (self._check_q(q_rest) - q) if use_rest else np.zeros(self.n)
        return _limited_dls(J, v, damping * damping, q, self.lower, self.upper, limits,
                            float(limit_margin), float(dt), rest, use_rest)

    def solve_ik(self, T_target: np.ndarray, q0, iterations: int = 200, tol: float = 1e-10,
                 damping: float = 1e-4) -> np.ndarray:
        """Joint vector near `q0` whose tool pose is `T_target` (Gauss–Newton with DLS)."""
        q = self._check_q(q0).copy()
        for _ in range(iterations):
            T, J = self.fk_jacobian(q)
            e = np.concatenate([T_target[:3, 3] - T[:3, 3], _rot_error(T[:3, :3],
                                                                      T_target[:3, :3])])
            if e @ e < tol:
                return q
            q = q + J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
        raise ValueError(f"IK did not converge from q0={q0} (residual {np.linalg.norm(e):.3g})")


def _rot_error(R: np.ndarray, R_target: np.ndarray) -> np.ndarray:
    """Rotation vector (base frame) that turns R into R_target."""
    E = R_target @ R.T
    angle = np.arccos(np.clip((np.trace(E) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-12:
        return 0.5 * axis
    return axis / n * angle
