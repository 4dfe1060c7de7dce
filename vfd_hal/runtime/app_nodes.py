"""The controller node (visual-force control) and the detector node (fusion).

Both get everything through the bus, and the task (`vfd_hal.task`: marks, path, F_d) from the
runner. The controller: camera image → four mark centroids s; desired s_d(t) from the task's
planned path; the wrench → the contact force; the arm pose → the camera-to-base rotation;
out goes the tool twist (`arm/cmd/twist`, base frame). The detector: every wrench sample →
Kalman + GLR (`detector/glr`); every image → the structured-light lines, pooled in the work
plane (`LineMap`), the best one projected into the frame (`detector/line`, kind "detected"
when this frame saw it, "tracked" otherwise); every GLR alarm → the fusion gate →
`detector/event` ("fused" or "force_only").

Both report the run's health (`vfd_hal.health`) as RunEvents on `vfd/<cell>/<node>/events`:
the controller the pre-flight view check, the marks, contact and the path; the detector the
laser's rings.
"""

from __future__ import annotations

import bisect
import math
import weakref

import numpy as np

from vfd_hal.calibration import Calibration, Undistorter
from vfd_hal.config import HealthConfig
from vfd_hal.control.features import dark_blobs, extract_marks
from vfd_hal.control.trajectory import ImageTrajectory
from vfd_hal.control.visual_force import (
    VisualForceController,
    contact_force,
    contact_normal,
)
from vfd_hal.fusion.force import ForceJumpDetector
from vfd_hal.fusion.force import GlrSample as GlrUpdate  # the detector's result, not the message
from vfd_hal.fusion.gate import FusionGate
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
from vfd_hal.fusion.tracking import LineMap, LineTracker
from vfd_hal.health import HealthMonitor
from vfd_hal.messages import CameraInfo, DetectionEvent, GlrSample, LineObservation, RunEvent
from vfd_hal.runtime.node import Inbox, Node
from vfd_hal.task import Task
from vfd_hal.transport import key
from vfd_hal.types import Header, Image, LaserState, Pose, Twist, Wrench


def cell_light_config(cfg: LightConfig, geometry: Calibration) -> LightConfig:
    """The light config with the laser's calibration (apex, axis, ring angles) taken from
    the cell's geometry where the config gives none (the crease stage triangulates with it)."""
    if cfg.laser_offset_m is not None or geometry.laser is None:
        return cfg
    cfg = cfg.with_laser_mount(geometry.T_camera_laser())
    if cfg.ring_half_angles_deg is None:
        cfg = cfg.model_copy(update={"ring_half_angles_deg": geometry.laser.half_angles_deg})
    return cfg


def _px(points) -> str:
    """Pixel points for a message: (u, v) rounded."""
    return ", ".join(f"({p[0]:.0f}, {p[1]:.0f})" for p in np.asarray(points).reshape(-1, 2))


class PlannerMixin:
    """What the controller and the detector share: the camera, wrench and pose inputs, the
    task, and s_d(t), built once the camera intrinsics are known (from `camera/info`)."""

    def _init_planner(self, task: Task, geometry: Calibration,
                      health: HealthConfig | None) -> None:
        self.task = task
        self.geometry = geometry
        self.T_tool_cam = geometry.T_tool_camera()
        self.trajectory: ImageTrajectory | None = None
        self.image_size: tuple[int, int] | None = None
        self.undistort: Undistorter | None = None  # with a distorted camera's calibration
        self.info_inbox = Inbox()
        self.image_inbox, self.wrench_inbox, self.pose_inbox = Inbox(), Inbox(), Inbox()
        self.health = HealthMonitor(self.name, health or HealthConfig())

    def _subscribe_inputs(self, bus, cell: str) -> None:
        bus.subscribe(key(cell, "ft", "wrench"), Wrench, self.wrench_inbox.put)
        bus.subscribe(key(cell, "camera", "image"), Image, self.image_inbox.put)
        bus.subscribe(key(cell, "camera", "info"), CameraInfo, self.info_inbox.put)
        bus.subscribe(key(cell, "arm", "pose"), Pose, self.pose_inbox.put)

    def _report(self, event: RunEvent | None) -> None:
        """Publish a health event (on `vfd/<cell>/<node>/events`)."""
        if event is not None:
            self.emit(event.header.stamp, event.kind, event.detail, event.severity)

    def _update_planner(self, t: float) -> None:
        info: CameraInfo | None = self.info_inbox.latest(t)
        if info is not None and self.trajectory is None:
            cam = self.geometry.camera  # a calibration beats what the camera reports
            w, h = info.intrinsics.width, info.intrinsics.height
            if cam is not None:
                cam = cam.scaled_to(w, h)
                if cam.distorted:  # everything that uses K works in ideal pinhole pixels
                    self.undistort = Undistorter(cam)
            K = cam.matrix() if cam is not None else info.intrinsics.matrix()
            self.trajectory = self.task.trajectory(K, self.T_tool_cam)
            self.image_size = (w, h)

    def _marks(self, data: np.ndarray, threshold: int, reference: np.ndarray):
        """The four mark centroids, in ideal pinhole pixels."""
        s = extract_marks(data, threshold, reference=reference,
                          blobs=frame_blobs(data, threshold))
        return self.undistort.points(s) if s is not None and self.undistort else s


# (the frame, weakly; its threshold; its dark blobs): one tuple, replaced whole
_LAST_BLOBS: tuple[weakref.ref, int, list] | None = None


def frame_blobs(data: np.ndarray, threshold: int) -> list:
    """`dark_blobs` of a camera frame, found once per frame and threshold in this process.

    In one process the detector and the controller receive the same decoded `Image` (the
    bus decodes a sample once for all its local subscribers, and messages are read-only):
    its marks were extracted twice, 0.18 s of a 4.1 s lockstep PyBullet run. Across
    processes each finds its own."""
    global _LAST_BLOBS
    last = _LAST_BLOBS
    if last is not None and last[0]() is data and last[1] == threshold:
        return last[2]
    blobs = dark_blobs(data, threshold)
    _LAST_BLOBS = (weakref.ref(data), threshold, blobs)
    return blobs


class ControllerNode(Node, PlannerMixin):
    """The visual-force loop, and the health of the run as the loop needs it: the marks in
    view (pre-flight: they fit the image all along the path; then they are seen), contact
    reached and kept, the tool on its path (`vfd_hal.health`)."""

    name = "controller"

    def __init__(self, cell: str, cfg, task: Task, geometry: Calibration,
                 health: HealthConfig | None = None) -> None:
        super().__init__(cfg.rate_hz)
        self.cell, self.cfg = cell, cfg
        self._init_planner(task, geometry, health)
        # the force loop pushes along the tool axis, expressed in the camera frame
        self.normal_cam = self.T_tool_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        self.law: VisualForceController | None = None
        self.s: np.ndarray | None = None
        self.pose: Pose | None = None
        self.force_n = 0.0
        self.max_force_n = 0.0
        self._view_checked = False
        self._last_gray: np.ndarray | None = None
        self._seq = 0
        self._force_stamp: float | None = None   # of the newest F/T sample
        self._stale_since: float | None = None   # F/T data too old since (s)
        self.stale_holds = 0                      # steps held for want of fresh F/T data
        self.R_tool_ft = geometry.R_tool_ft()  # the F/T sensor's axes in the tool frame

    @property
    def force_desired_n(self) -> float:
        f = self.cfg.control.force_desired_n
        return float(f if f is not None else self.task.contact_force_n)

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        self._subscribe_inputs(bus, self.cell)
        self.pub = bus.publisher(key(self.cell, "arm", "cmd/twist"), Twist)
        self.event_inbox = Inbox()
        self.stopped_at: float | None = None  # on_discontinuity: stop: since when …
        self.retract_base = np.zeros(3)       # … and which way the tool backs off (base)
        self.force_tool = np.zeros(3)         # the mean measured force of the last step
        if self.cfg.on_discontinuity == "stop":
            bus.subscribe(key(self.cell, "detector", "event"), DetectionEvent,
                          self.event_inbox.put)

    def step(self, t: float) -> None:
        self._update_planner(t)
        pose = self.pose_inbox.latest(t)
        if pose is not None:
            self.pose = pose
        wrenches = self.wrench_inbox.drain(t)
        if wrenches:  # mean over the samples since the last step: less noise in the loop
            self.force_tool = self.R_tool_ft @ np.mean([w.force for w in wrenches], axis=0)
            if self.cfg.control.normal == "force":
                self._force_normal()
            else:
                self.force_n = float(np.mean([contact_force(w.force, self.R_tool_ft)
                                              for w in wrenches]))
            self.max_force_n = max(self.max_force_n, self.force_n)
            self._force_stamp = wrenches[-1].header.stamp
        img = self.image_inbox.latest(t)
        traj = self.trajectory
        if self.health.failed:
            return self._hold(t)
        if traj is None or self.pose is None:
            return  # nothing to command yet: the arm's watchdog holds it
        if not self._view_checked:
            self._view_checked = True
            self._check_view(t, traj)
            if self.health.failed:
                return self._hold(t)
        if self.law is None:
            self.law = VisualForceController(self.cfg.control, traj.K, self.force_desired_n)
        s_d = traj.s_d(t)
        if img is not None:
            self._last_gray = img.data
            s = self._marks(img.data, self.cfg.feature_threshold,
                            self.s if self.s is not None else s_d)
            if s is not None:  # marks not all seen: keep the last features
                self.s = s
            self._report(self.health.update("features", t, s is not None, {
                "features": lambda: f"four marks at {_px(self.s)} px",
                "no_features": lambda: self._features_detail(s_d),
                "features_lost": lambda: self._features_detail(s_d)}))
        if self.health.failed:
            return self._hold(t)
        if self.s is None or not self.health.watch("features").acquired:
            return
        if self._stop_at_discontinuity(t):
            return
        self._watch_contact_and_path(t)
        if self.health.failed or self._force_stale(t):
            return self._hold(t)
        R_base_tool = self.pose.rotation_matrix()
        twist = self.law.compute(self.s, s_d, traj.ds_d(t), traj.depths(t), self.force_n,
                                 self.normal_cam)
        R_base_cam = R_base_tool @ self.T_tool_cam[:3, :3]
        v_cam, w_cam = R_base_cam @ twist[:3], R_base_cam @ twist[3:]
        r_cam_to_tip = R_base_tool @ (-self.T_tool_cam[:3, 3])  # tip − camera, base frame
        v_tip = v_cam + np.cross(w_cam, r_cam_to_tip)
        self._seq += 1
        self.pub.put(Twist(v_tip, w_cam, Header(t, self._seq, "base")))

    def _stop_at_discontinuity(self, t: float) -> bool:
        """`on_discontinuity: stop`: from the first fused detection on, back off
        (`retract_m` at `retract_speed_mps`) half the way the contact pushes the tool (from
        a face ahead) and half up the tool axis (off the surface), or only up with less
        than `normal_min_force_n` of force; then hold. The contact and path watches end
        there (leaving the surface is the point). True while stopped."""
        if self.cfg.on_discontinuity != "stop":
            return False
        if self.stopped_at is None:
            fused = [e for e in self.event_inbox.drain(t) if e.kind == "fused"]
            if not fused:
                return False
            self.stopped_at = t
            up = np.array([0.0, 0.0, -1.0])      # off the surface: the force loop pushes +z_tool
            f = float(np.linalg.norm(self.force_tool))
            # the way the contact pushes the tool (back from a face ahead) and off the
            # surface it rides on, in equal parts: a face's push alone moved the tool back
            # along the surface, still pressed on it
            away = up + (self.force_tool / f if f >= self.cfg.control.normal_min_force_n
                         else up)
            n = float(np.linalg.norm(away))
            self.retract_base = self.pose.rotation_matrix() @ (away / n if n > 1e-6 else up)
            p = fused[0].position
            self._report(self.health.emit(
                t, "stopped", f"stopped at the discontinuity detected at t = {fused[0].t_s:.3f}"
                f" s, tool at ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m: backing off "
                f"{1e3 * self.cfg.retract_m:g} mm from the contact ({f:.1f} N), then "
                "holding (controller.on_discontinuity: stop)", "info"))
        c = self.cfg
        moving = t - self.stopped_at < c.retract_m / c.retract_speed_mps
        v = c.retract_speed_mps * self.retract_base if moving else np.zeros(3)
        self._seq += 1
        self.pub.put(Twist(v, np.zeros(3), Header(t, self._seq, "base")))
        return True

    def _force_normal(self) -> None:
        """`control.normal: force`: the force loop's normal and force from the mean measured
        force of the step's samples, in the tool frame (`force_tool`, `contact_normal`)."""
        c = self.cfg.control
        n_tool, self.force_n = contact_normal(self.force_tool, min_force_n=
                                              c.normal_min_force_n,
                                              max_tilt_deg=c.normal_max_tilt_deg)
        self.normal_cam = self.T_tool_cam[:3, :3].T @ n_tool

    def _force_stale(self, t: float) -> bool:
        """Whether the newest F/T sample is older than `max_force_age_ms`: then the loop
        must not move the arm: a force read before contact and left stale asks for more
        push (a wall-clock run beside CPU hogs, its F/T process starved, reached the 60 N
        protective stop: 12 mm into a 5 kN/m surface). A warning event per episode, an
        info when fresh data is back."""
        max_age = self.cfg.max_force_age_ms * 1e-3
        age = math.inf if self._force_stamp is None else t - self._force_stamp
        if age <= max_age:
            if self._stale_since is not None and self._force_stamp is not None:
                self._report(self.health.emit(
                    t, "force", f"F/T data fresh again after {t - self._stale_since:.3f} s "
                    "held", "info"))
            self._stale_since = None
            return False
        self.stale_holds += 1
        if self._stale_since is None:
            self._stale_since = t
            if self._force_stamp is not None:  # none yet: the contact watch says it
                self._report(self.health.emit(
                    t, "force_stale", f"the newest F/T sample is {1e3 * age:.0f} ms old "
                    f"(controller.max_force_age_ms = {self.cfg.max_force_age_ms:g}): the arm "
                    "is held until fresh data comes", "warning"))
        return True

    def _hold(self, t: float) -> None:
        """After a fatal event: command zero velocity (the arm stops now, not at its
        watchdog) until the runner ends the run."""
        self._seq += 1
        self.pub.put(Twist(np.zeros(3), np.zeros(3), Header(t, self._seq, "base")))

    # -- health ----------------------------------------------------------------------------
    def _check_view(self, t: float, traj: ImageTrajectory) -> None:
        """Pre-flight: the marks must fit the image, whole, from the ready pose and all along
        the planned path; a layout that does not cannot work."""
        w, h = self.image_size
        hc = self.health.config
        problems = self.task.view_problems(traj.K, w, h, self.T_tool_cam,
                                           hc.ready_clearance_m, hc.view_margin_px)
        if problems:
            self._report(self.health.emit(
                t, "no_features", "pre-flight: the marks do not fit the camera's view "
                f"(fx {traj.K[0, 0]:.0f} px, {w}×{h}) for the task's {self.task.describe()}: "
                + "; ".join(problems) + ". Move the marks or the path, or use a shorter path "
                "(the camera rides on the tool).", "fatal"))

    def _features_detail(self, s_d: np.ndarray) -> str:
        thr = self.cfg.feature_threshold
        seen = "no image"
        if self._last_gray is not None:
            blobs = dark_blobs(self._last_gray, thr)
            seen = (f"the last image has {len(blobs)} dark blob(s)"
                    + (f" at {_px([c for _, c in blobs[:6]])} px (areas "
                       f"{', '.join(str(a) for a, _ in blobs[:6])} px)" if blobs else "")
                    + f", its darkest pixel is {int(self._last_gray.min())}")
        return (f"expected four dark marks (grey < {thr}, controller.feature_threshold) near "
                f"{_px(s_d)} px; {seen}")

    def _tool_world(self) -> np.ndarray:
        T = self.task.T_world_base
        return T[:3, :3] @ self.pose.position + T[:3, 3]

    def _watch_contact_and_path(self, t: float) -> None:
        hc, F_d = self.health.config, self.force_desired_n
        watch = self.health.watch("contact")
        frac = hc.contact_lost_fraction if watch.acquired else hc.contact_fraction
        p = self._tool_world()

        def where() -> str:
            return f"tool at ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m (world)"

        self._report(self.health.update("contact", t, self.force_n >= frac * F_d, {
            "contact": lambda: f"{self.force_n:.1f} N (F_d = {F_d:g} N), {where()}",
            "no_contact": lambda: (
                f"the force stayed below {frac * F_d:.1f} N ({frac:g} × F_d = {F_d:g} N; "
                f"largest {self.max_force_n:.2f} N) while the loop pushed from the ready pose; "
                f"{where()}, the path starts at ({self.task.start_m[0]:.4f}, "
                f"{self.task.start_m[1]:.4f}, {self.task.start_m[2]:.4f}) m: is the surface "
                f"there, within reach, and the F/T sensor reading?"),
            "contact_lost": lambda: (
                f"the force is {self.force_n:.2f} N < {frac * F_d:.1f} N ({frac:g} × F_d), "
                f"{where()}")}))
        plan = self.task.tip(t)
        err = float(np.hypot(*(p[:2] - plan[:2])))
        self._report(self.health.path_error(t, err, lambda: (
            f"the tool stayed more than {1e3 * hc.path_error_m:g} mm from its planned "
            f"position for {hc.path_error_s:g} s: {1e3 * err:.1f} mm at t = {t:.2f} s, "
            f"{where()}, planned ({plan[0]:.4f}, {plan[1]:.4f}) m; the arm cannot follow the "
            f"path (out of reach or at a joint limit?)")))


class DetectorNode(Node, PlannerMixin):
    """Fusion (paper §III–V), and the rings' health: with the laser on they must be seen
    (`no_rings` otherwise)."""

    name = "detector"

    def __init__(self, cell: str, cfg, task: Task, camera_rate_hz: float,
                 feature_threshold: int, geometry: Calibration,
                 health: HealthConfig | None = None) -> None:
        super().__init__(cfg.rate_hz)
        self.feature_threshold = feature_threshold
        self.cell, self.cfg = cell, cfg
        self._init_planner(task, geometry, health)
        self.camera_dt = 1.0 / camera_rate_hz
        self.base_to_world = task.T_world_base
        self.force = ForceJumpDetector(cfg.force)
        self.light = StructuredLightDetector(cell_light_config(cfg.light, geometry))
        self.gate = FusionGate(cfg.gate)
        self.tracker: LineTracker | None = None
        lm = cfg.line_map
        self.line_map = (LineMap(task.marks_world[:, :2], task.start_m, task.end_m, lm)
                         if lm.enabled else None)
        self.plane_line = None
        self._H: np.ndarray | None = None
        self._pending: tuple | None = None  # a fused detection waiting for its crossing
        self._last_t: float | None = None
        self.p_c: np.ndarray | None = None
        self.line: tuple[np.ndarray, np.ndarray] | None = None  # for the current frame
        self._predicted: tuple[np.ndarray, np.ndarray] | None = None  # for the next frame
        self._line_confirmed = False  # a fused detection has used the current line
        self._confirmed_s: float | None = None  # where that line crosses the path (m)
        self.s: np.ndarray | None = None
        self._pose_t: list[float] = []
        self._pose_p: list[np.ndarray] = []
        self.laser_inbox = Inbox()
        self.laser_on = False
        self.last_image: np.ndarray | None = None
        self.last_detection_frame: tuple[np.ndarray, object] | None = None
        self._seq = 0

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        c = self.cell
        self._subscribe_inputs(bus, c)
        bus.subscribe(key(c, "laser", "state"), LaserState, self.laser_inbox.put)
        self.glr_pub = bus.publisher(key(c, "detector", "glr"), GlrSample)
        self.line_pub = bus.publisher(key(c, "detector", "line"), LineObservation)
        self.event_pub = bus.publisher(key(c, "detector", "event"), DetectionEvent)

    def header(self, t: float) -> Header:
        self._seq += 1
        return Header(t, self._seq, "camera")

    def step(self, t: float) -> None:
        self._update_planner(t)
        if self.trajectory is not None and self.p_c is None:
            self.p_c = (np.asarray(self.cfg.contact_point_px, dtype=np.float64)
                        if self.cfg.contact_point_px is not None
                        else self.trajectory.contact_point_px())
            self.tracker = LineTracker(self.trajectory.K)
            self.light.set_camera(self.trajectory.K)
        laser = self.laser_inbox.latest(t)
        if laser is not None:
            self.laser_on = bool(laser.on)
        for pose in self.pose_inbox.drain(t):
            p = self.base_to_world[:3, :3] @ pose.position + self.base_to_world[:3, 3]
            self._pose_t.append(pose.header.stamp)
            self._pose_p.append(p)
        img = self.image_inbox.latest(t)
        if img is not None and self.tracker is not None:
            self._image(img)
        for w in self.wrench_inbox.drain(t):
            self._wrench(w)
        if self._pending is not None:
            self._settle_pending(t)
        self._last_t = t

    # -- light path ------------------------------------------------------------------------
    def _image(self, img: Image) -> None:
        t = img.header.stamp
        traj = self.trajectory
        prev_s = self.s
        s = self._marks(img.data, self.feature_threshold,
                        prev_s if prev_s is not None else traj.s_d(t))
        # the light path on the undistorted image: its lines (and the crease stage's rays)
        # come out in the ideal pixels the tracker, p_c and the gate use
        data = self.undistort.image(img.data) if self.undistort else img.data
        result = self.light.detect(data)
        self.last_image = data
        if self.laser_on:
            lit = self._ring_pixels(data)
            seen = lit >= 2 * self.light.config.min_contour_px
            self._report(self.health.update("rings", t, seen, {
                "rings": lambda: f"{lit} px above the binarisation threshold "
                                 f"{self.light.last_threshold}",
                "no_rings": lambda: self._rings_detail(data),
                "rings_lost": lambda: self._rings_detail(data)}))
        if self.line_map is not None:
            self._map_lines(t, s, result, data)
        elif result.lines:
            best = max(result.lines, key=lambda ln: ln.n_points)
            self.line = (np.asarray(best.p1, float), np.asarray(best.p2, float))
            self._line_confirmed = False  # a line the laser sees is ahead of p_c: a new one
            self.line_pub.put(LineObservation(self.line[0], self.line[1], "detected", True,
                                              float(best.residual_px), self.header(t)))
            self.last_detection_frame = (data.copy(), result)
        elif self.line is not None:
            if self.cfg.tracking == "measured":
                if prev_s is not None and s is not None:
                    self.line = self._move_line(self.line, prev_s, s)
            elif self._predicted is not None:
                self.line = self._predicted
            self.line_pub.put(LineObservation(self.line[0], self.line[1], "tracked", True, 0.0,
                                              self.header(t)))
        if s is not None:
            self.s = s
        if self.cfg.tracking == "desired" and self.line is not None and self.s is not None:
            # the paper's prediction (eq. 10): G_k from s_k to the next desired features
            self._predicted = self._move_line(self.line, self.s, traj.s_d(t + self.camera_dt))

    def _map_lines(self, t: float, s: np.ndarray | None, result, data: np.ndarray) -> None:
        """Pool the frame's lines in the work plane; the gate's line is the best supported
        one ahead of the tool, projected into this frame (`LineMap`)."""
        H = self.line_map.homography(s) if s is not None else None
        if H is not None:
            self._H = H
        if self._H is None:
            return
        self.line_map.new_frame()
        added = [ln for ln in result.lines
                 if self.line_map.add(self._H, np.asarray(ln.p1, float), np.asarray(ln.p2, float))]
        if added:
            self.last_detection_frame = (data.copy(), result)
        best = self.line_map.best(self._tool_s())
        if best is None:
            self.line, self.plane_line = None, None
            return
        if self._line_confirmed and (self._confirmed_s is None or abs(
                best.s_m - self._confirmed_s) > self.line_map.config.same_discontinuity_m):
            self._line_confirmed = False  # another discontinuity than the one detected
        self.plane_line = best
        self.line = LineMap.image_line(best, self._H)
        kind = "detected" if added else "tracked"
        residual = float(min(ln.residual_px for ln in added)) if added else 0.0
        self.line_pub.put(LineObservation(self.line[0], self.line[1], kind, True, residual,
                                          self.header(t)))

    def _tool_s(self) -> float:
        """The tool's measured progress along the planned path (m), −inf before any pose."""
        if not self._pose_p:
            return -math.inf
        p = self._pose_p[-1][:2] - self.line_map.start
        return float(p @ self.line_map.dir)

    def _crossing_time(self, t_from: float, t_to: float) -> float | None:
        """When the tool (measured poses) crossed the pooled line within [t_from, t_to]: the
        last sign change of its signed distance, interpolated; None if it did not."""
        if self.plane_line is None or not self._pose_t:
            return None
        i0 = max(bisect.bisect_left(self._pose_t, t_from) - 1, 0)
        i1 = bisect.bisect_right(self._pose_t, t_to)
        if i1 - i0 < 2:
            return None
        ts = np.asarray(self._pose_t[i0:i1])
        d = self.line_map.signed_distance(self.plane_line, np.asarray(self._pose_p[i0:i1]))
        flips = np.flatnonzero((d[:-1] < 0) & (d[1:] >= 0))
        if len(flips) == 0:
            return None
        j = int(flips[-1])
        a = d[j] / (d[j] - d[j + 1]) if d[j] != d[j + 1] else 0.0
        return float(ts[j] + a * (ts[j + 1] - ts[j]))

    def _ring_pixels(self, gray: np.ndarray) -> int:
        """Pixels of the frame above the light path's binarisation level (0: no stripes)."""
        thr = self.light.last_threshold
        return 0 if thr is None else int(np.count_nonzero(gray > thr))

    def _rings_detail(self, gray: np.ndarray) -> str:
        thr = self.light.config.threshold
        return (f"the laser is on but fewer than {2 * self.light.config.min_contour_px} "
                f"pixels are above the binarisation level (detector.light.threshold {thr}, "
                f"this frame {self.light.last_threshold}); the brightest pixel is "
                f"{int(gray.max())}, the median {int(np.median(gray))}: check the laser's aim "
                f"and power, the camera's exposure and the threshold")

    def _move_line(self, line, s_from: np.ndarray, s_to: np.ndarray):
        """The line moved by the camera motion that takes the features s_from to s_to."""
        try:
            self.tracker.set_line(*line)
            return self.tracker.step(s_from, s_to)
        except ValueError:
            return line  # degenerate homography (e.g. no motion): keep the line

    # -- force path ------------------------------------------------------------------------
    def _wrench(self, w: Wrench) -> None:
        t = w.header.stamp
        g = self.force.update(t, w.force)
        if self.p_c is not None:
            # the detections first: a listener waits for an event, the GLR trace can wait
            # for the gate (`vfd bench loop`: sample → event)
            self._gate(t, g, w.header.seq)
        self.glr_pub.put(GlrSample(g.glr, g.jump_time, np.atleast_1d(g.jump_vector), g.alarm,
                                   self.force.config.threshold, Header(t, w.header.seq, "ft")))

    def _gate(self, t: float, g: GlrUpdate, seq: int) -> None:
        """The fusion gate on one force sample's GLR result `g`: fused and force-only
        detections."""
        decision = self.gate.update(t, g, self.line, self.p_c)
        t_jump = g.jump_time if math.isfinite(g.jump_time) else t
        if not decision.force_only_alarm:
            # The paper's zone rule (§V): the GLR test counts where p_c meets the line. A GLR
            # that stays above U (friction on a patch at the line, a busy lateral axis) makes
            # no new alarm there, and is a detection all the same; so is one above the zone's
            # own threshold (gate.zone_threshold_fraction × U): the paper runs the GLR only
            # there, while here U also sets the force-only alarms everywhere else.
            zone_u = self.force.config.threshold * self.gate.config.zone_threshold_fraction
            if (decision.near_line and g.glr > zone_u and not self._line_confirmed
                    and self.plane_line is not None and self._tool_near_line(t)):
                self._confirm_line()
                self._fused(t, t_jump, (g.glr, np.atleast_1d(g.jump_vector),
                                        float(decision.distance_px)), seq)
            return
        dist = decision.window_distance_px
        # One discontinuity, one detection: once an alarm has confirmed the tracked line,
        # later alarms on it (the force loop settling after the step) stay force-only.
        fused = decision.detection and not self._line_confirmed and self._tool_near_line(t)
        if fused:
            self._confirm_line()
        event = (g.glr, np.atleast_1d(g.jump_vector), float("nan") if dist is None else dist)
        self._emit_detection("force_only", t_jump, event, t, seq)
        if fused:
            self._fused(t, t_jump, event, seq)

    def _tool_near_line(self, t: float) -> bool:
        """Is the tool within `gate.max_tool_distance_m` of the pooled line (work plane) at
        t? The paper's gate measures p_c ↔ line in the image, and a camera tilted by the
        visual loop (a tool diving after a features loss) brings a line 4 cm ahead under
        p_c: that alarm is not this line's. True without a pooled line or a pose."""
        if self.plane_line is None:
            return True
        p = self._position_at(t)
        if not np.all(np.isfinite(p)):
            return True
        d = float(self.line_map.signed_distance(self.plane_line, p[:2]))
        return abs(d) <= self.gate.config.max_tool_distance_m

    def _confirm_line(self) -> None:
        """The current line has its detection: one discontinuity, one detection."""
        self._line_confirmed = True
        self._confirmed_s = self.plane_line.s_m if self.plane_line is not None else None

    def _fused(self, t: float, t_jump: float, event, seq: int) -> None:
        """Report a fused detection where the laser put the discontinuity: the moment the
        tool crossed the pooled line (the force only confirms that it is real). One before the
        crossing (the ball meets a step's face first, a patch just before the line) waits for
        it a while."""
        if self.plane_line is None:
            self._emit_detection("fused", t_jump, event, t, seq)
            return
        crossed = self._crossing_time(t - self.gate.config.max_lookback_s, t)
        if crossed is not None:
            self._emit_detection("fused", crossed, event, t, seq)
        else:
            self._pending = (t_jump, event, t + self.line_map.config.confirm_within_s, seq)

    def _settle_pending(self, t: float) -> None:
        """A fused detection waiting for the tool to cross its line: at the crossing, or at
        the deadline with the GLR's jump time (a tool that never gets there: a step up)."""
        t_jump, event, deadline, seq = self._pending
        crossed = self._crossing_time(t_jump - self.gate.config.time_tolerance_s, t)
        if crossed is not None:
            self._emit_detection("fused", crossed, event, t, seq)
        elif t >= deadline:
            self._emit_detection("fused", t_jump, event, t, seq, self._ahead_on_line(t_jump))
        else:
            return
        self._pending = None

    def shutdown(self) -> None:
        """A fused detection still waiting for its crossing is reported now (the run ended
        first: a tool stopped at a step's face, a protective stop)."""
        if self._pending is not None and self._last_t is not None:
            t_jump, event, _, seq = self._pending
            self._pending = None
            self._emit_detection("fused", t_jump, event, self._last_t, seq,
                                 self._ahead_on_line(t_jump))
            wait = getattr(self.bus, "wait_delivered", None)
            if wait is not None:  # the summary is assembled next: let it arrive first
                wait(1.0)
        super().shutdown()

    def _emit_detection(self, kind: str, t_event: float, event, t: float, seq: int,
                        position: np.ndarray | None = None) -> None:
        glr, jump, dist = event
        if position is None:
            position = self._position_at(t_event)
        self.event_pub.put(DetectionEvent(kind, t_event, glr, jump, position, dist,
                                          Header(t, seq, "world")))

    def _ahead_on_line(self, t: float) -> np.ndarray | None:
        """Where the tool's path meets the pooled line, seen from the tool at time t (a tool
        stopped before it, e.g. at a step's face: the force felt the discontinuity there, the
        laser says where it is); None without a line."""
        p = self._position_at(t)
        if self.plane_line is None or not np.all(np.isfinite(p)):
            return None
        d = self.line_map.signed_distance(self.plane_line, p[:2])
        rate = float(self.line_map.signed_distance(self.plane_line, self.line_map.start
                                                   + self.line_map.dir)
                     - self.line_map.signed_distance(self.plane_line, self.line_map.start))
        if abs(rate) < 1e-9:
            return None
        out = p.copy()
        out[:2] = p[:2] - d / rate * self.line_map.dir
        return out

    def _position_at(self, t: float) -> np.ndarray:
        """Tool position (world) at time t, interpolated in the recorded poses."""
        ts = self._pose_t
        if not ts:
            return np.full(3, np.nan)
        i = bisect.bisect_left(ts, t)
        if i <= 0:
            return self._pose_p[0]
        if i >= len(ts):
            return self._pose_p[-1]
        a = (t - ts[i - 1]) / max(ts[i] - ts[i - 1], 1e-12)
        return (1 - a) * self._pose_p[i - 1] + a * self._pose_p[i]
