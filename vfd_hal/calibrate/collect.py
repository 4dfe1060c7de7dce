"""`vfd calibrate hand-eye --collect`: drive the arm through safe poses and take the views.

Poses (`safe_poses`), all relative to where the arm is when the collection starts (the
tool a few centimetres above the board, the board in view): first the tool tip straight
up by `lift_m`; then rotations of the tool about its (lifted) tip — tilts of ±`tilt_deg`
about the base x and y axes, turns of ±`yaw_deg` about the tool axis, and mixes. Turning
about the tip keeps the tip, the tool's lowest point, at the lifted height, and keeps
the camera (0.2 m up the tool) looking at about the same spot of the board; the rotations
about several axes are what a hand–eye solution needs. At the end the arm goes back to
where it started.

Motion: a Cartesian proportional loop on the arm's reported tool pose (gain `gain` 1/s),
capped at `linear_mps` / `angular_rps`, through the cell's safety filter
(`vfd_hal.runtime.safety.ArmSafety`: its speed limits, the two-level force limit on the
F/T sensor's readings with its latched protective stop, the e-stop) — the same stops as
a run. Any stop, device fault, unreached pose (`move_timeout_s`) or Ctrl-C stops the arm
where it is and aborts the collection (it does not drive back on its own after a fault).
At each pose the arm holds still for `settle_s`, then a frame taken after it stopped is
kept with the pose the arm reports then.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vfd_hal.device import Arm, Camera, ForceTorqueSensor
from vfd_hal.errors import VfdError
from vfd_hal.kinematics import rot_axis
from vfd_hal.runtime.safety import ArmSafety
from vfd_hal.types import Header, Image, Pose, Twist


class CollectAborted(VfdError):
    """The collection stopped the arm before it was done (a stop, a fault, a timeout)."""


@dataclass(frozen=True)
class CollectSettings:
    lift_m: float = 0.03
    tilt_deg: float = 12.0
    yaw_deg: float = 20.0
    linear_mps: float = 0.02
    angular_rps: float = 0.2
    gain: float = 2.0
    pos_tol_m: float = 3e-4
    rot_tol_deg: float = 0.1
    move_timeout_s: float = 30.0
    settle_s: float = 0.3
    frame_timeout_s: float = 2.0
    rate_hz: float = 50.0


@dataclass
class CollectedView:
    image: np.ndarray
    T_base_tool: np.ndarray
    t_s: float


@dataclass
class Collection:
    views: list[CollectedView] = field(default_factory=list)
    start: np.ndarray | None = None
    log: list[str] = field(default_factory=list)


def pose_matrix(pose: Pose) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = pose.rotation_matrix()
    T[:3, 3] = pose.position
    return T


def safe_poses(T_start: np.ndarray, s: CollectSettings = CollectSettings()) -> list[np.ndarray]:
    """Tool poses (base frame) around `T_start` (see the module docstring)."""
    lifted = np.array(T_start, dtype=np.float64)
    lifted[2, 3] += s.lift_m
    t, y = np.deg2rad(s.tilt_deg), np.deg2rad(s.yaw_deg)
    combos = [(0, 0, 0), (t, 0, 0), (-t, 0, 0), (0, t, 0), (0, -t, 0), (0, 0, y), (0, 0, -y),
              (t, t, y), (-t, t, -y), (t, -t, -y), (-t, -t, y), (t / 2, -t / 2, y / 2)]
    out = []
    for a, b, c in combos:
        T = lifted.copy()
        T[:3, :3] = rot_axis((1, 0, 0), a) @ rot_axis((0, 1, 0), b) @ lifted[:3, :3] @ \
            rot_axis((0, 0, 1), c)
        out.append(T)
    return out


def _rotvec(R: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


class Collector:
    """Drives `arm` and takes frames from `camera` (both ACTIVE; `ft` optional, INACTIVE or
    ACTIVE). `clock()` is the devices' clock (seconds); `sleep(dt)` waits that long on it
    (a lockstep clock advances instead); `estop()` says whether an e-stop came."""

    def __init__(self, arm: Arm, camera: Camera, safety: ArmSafety, *,
                 settings: CollectSettings = CollectSettings(),
                 ft: ForceTorqueSensor | None = None, estop: Callable[[], bool] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 log: Callable[[str], None] | None = None) -> None:
        self.arm, self.camera, self.safety, self.s = arm, camera, safety, settings
        self.ft, self.estop, self.clock, self.sleep = ft, estop, clock, sleep
        self.out = Collection()
        self._log = log
        self._seq = 0

    def note(self, msg: str) -> None:
        self.out.log.append(msg)
        if self._log is not None:
            self._log(msg)

    def _command(self, t: float, v: np.ndarray) -> None:
        self.safety.command_received(t)
        cmd = self.safety.filter(t, v)
        self._seq += 1
        self.arm.write(Twist(cmd[:3], cmd[3:], Header(t, self._seq, "base")))

    def _check(self, t: float) -> None:
        if self.estop is not None and self.estop():
            self.safety.estop(t, "e-stop during the hand-eye collection")
        if self.ft is not None:
            self.safety.check_force(t, self.ft.read().force)
        if self.safety.latched:
            ev = self.safety.events[-1] if self.safety.events else None
            raise CollectAborted(f"{self.safety.state.value}"
                                 + (f": {ev.detail}" if ev is not None else ""))

    def hold(self, duration_s: float) -> None:
        """Zero velocity (fresh commands, so the watchdog sees the loop alive)."""
        t_end = self.clock() + duration_s
        while (t := self.clock()) < t_end:
            self._check(t)
            self._command(t, np.zeros(6))
            self.sleep(1.0 / self.s.rate_hz)

    def move_to(self, T_target: np.ndarray, what: str) -> None:
        s = self.s
        t0 = self.clock()
        while True:
            t = self.clock()
            self._check(t)
            T = pose_matrix(self.arm.read().tool_pose)
            dp = T_target[:3, 3] - T[:3, 3]
            w = _rotvec(T_target[:3, :3] @ T[:3, :3].T)
            if np.linalg.norm(dp) < s.pos_tol_m and np.degrees(np.linalg.norm(w)) < s.rot_tol_deg:
                break
            if t - t0 > s.move_timeout_s:
                raise CollectAborted(f"{what} not reached within {s.move_timeout_s:g} s "
                                     f"(still {1e3 * np.linalg.norm(dp):.1f} mm, "
                                     f"{np.degrees(np.linalg.norm(w)):.2f}° away)")
            v, om = s.gain * dp, s.gain * w
            v *= min(1.0, s.linear_mps / max(np.linalg.norm(v), 1e-12))
            om *= min(1.0, s.angular_rps / max(np.linalg.norm(om), 1e-12))
            self._command(t, np.r_[v, om])
            self.sleep(1.0 / s.rate_hz)
        self._command(self.clock(), np.zeros(6))

    def frame_after(self, t_still: float) -> Image:
        """The first frame stamped at or after `t_still`."""
        deadline = self.clock() + self.s.frame_timeout_s
        while True:
            img = self.camera.read()
            if img is not None and img.header.stamp >= t_still:
                return img
            if self.clock() > deadline:
                raise CollectAborted(f"no camera frame within {self.s.frame_timeout_s:g} s "
                                     f"after the arm stopped")
            self._command(self.clock(), np.zeros(6))
            self.sleep(1.0 / self.s.rate_hz)

    def run(self, poses: list[np.ndarray] | None = None) -> Collection:
        """Visit the poses (default: `safe_poses` around the current pose), take a view at
        each, and return to the start. On any failure the arm is stopped and the error
        re-raised (CollectAborted, DeviceFault, KeyboardInterrupt)."""
        try:
            start = pose_matrix(self.arm.read().tool_pose)
            self.out.start = start
            targets = safe_poses(start, self.s) if poses is None else poses
            lifted = start.copy()
            lifted[2, 3] += self.s.lift_m
            self.note(f"lifting the tool by {self.s.lift_m * 1e3:.0f} mm")
            self.move_to(lifted, "the lifted start pose")
            for i, T in enumerate(targets):
                self.move_to(T, f"pose {i}")
                self.hold(self.s.settle_s)
                t_still = self.clock()
                img = self.frame_after(t_still)
                T_now = pose_matrix(self.arm.read().tool_pose)
                self.out.views.append(CollectedView(np.array(img.data, copy=True), T_now,
                                                    img.header.stamp))
                self.note(f"view {i}: tool at {np.round(T_now[:3, 3], 4).tolist()} m")
            self.move_to(lifted, "the lifted start pose")
            self.move_to(start, "the start pose")
            self.arm.stop()
            self.note("back at the start pose")
        except BaseException:
            self.arm.stop()
            raise
        return self.out
