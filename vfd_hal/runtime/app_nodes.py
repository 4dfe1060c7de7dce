"""The controller node (visual-force control) and the detector node (fusion).

Both get everything through the bus. The controller: camera image → four mark centroids s;
desired s_d(t) from the planned path; the wrench → the contact force; the arm pose → the
camera-to-base rotation; out goes the tool twist (`arm/cmd/twist`, base frame).
The detector: every wrench sample → Kalman + GLR (`detector/glr`); every image → the
structured-light line (`detector/line`, kind "detected") or, where the rings no longer see
it, the line moved by the homography (kind "tracked"); every GLR alarm → the fusion gate →
`detector/event` ("fused" or "force_only").
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from vfd_hal.calibration import Calibration, Undistorter
from vfd_hal.control.features import extract_marks
from vfd_hal.control.trajectory import ImageTrajectory
from vfd_hal.control.visual_force import VisualForceController
from vfd_hal.fusion.force import ForceJumpDetector
from vfd_hal.fusion.gate import FusionGate
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
from vfd_hal.fusion.tracking import LineTracker
from vfd_hal.messages import CameraInfo, DetectionEvent, GlrSample, LineObservation
from vfd_hal.runtime.node import Inbox, Node
from vfd_hal.transport import key
from vfd_hal.types import Header, Image, Pose, Twist, Wrench


def cell_light_config(cfg: LightConfig, geometry: Calibration) -> LightConfig:
    """The light config with the laser's calibration (apex, axis, ring angles) taken from
    the cell's geometry where the config gives none (the crease stage triangulates with it)."""
    if cfg.laser_offset_m is not None or geometry.laser is None:
        return cfg
    cfg = cfg.with_laser_mount(geometry.T_camera_laser())
    if cfg.ring_half_angles_deg is None:
        cfg = cfg.model_copy(update={"ring_half_angles_deg": geometry.laser.half_angles_deg})
    return cfg


def contact_force(w: Wrench) -> float:
    """Normal contact force (N, > 0 pressing): the surface pushes the tool along −z_sensor."""
    return -float(w.force[2])


class PlannerMixin:
    """What the controller and the detector share: the camera, wrench and pose inputs, and
    s_d(t), built lazily once the camera intrinsics are known (from `camera/info`)."""

    def _init_planner(self, make_trajectory, geometry: Calibration) -> None:
        self._make_trajectory = make_trajectory
        self.geometry = geometry
        self.T_tool_cam = geometry.T_tool_camera()
        self.trajectory: ImageTrajectory | None = None
        self.undistort: Undistorter | None = None  # with a distorted camera's calibration
        self.info_inbox = Inbox()
        self.image_inbox, self.wrench_inbox, self.pose_inbox = Inbox(), Inbox(), Inbox()

    def _subscribe_inputs(self, bus, cell: str) -> None:
        bus.subscribe(key(cell, "ft", "wrench"), Wrench, self.wrench_inbox.put)
        bus.subscribe(key(cell, "camera", "image"), Image, self.image_inbox.put)
        bus.subscribe(key(cell, "camera", "info"), CameraInfo, self.info_inbox.put)
        bus.subscribe(key(cell, "arm", "pose"), Pose, self.pose_inbox.put)

    def _update_planner(self, t: float) -> None:
        info: CameraInfo | None = self.info_inbox.latest(t)
        if info is not None and self.trajectory is None:
            cam = self.geometry.camera  # a calibration beats what the camera reports
            if cam is not None:
                cam = cam.scaled_to(info.intrinsics.width, info.intrinsics.height)
                if cam.distorted:  # everything that uses K works in ideal pinhole pixels
                    self.undistort = Undistorter(cam)
            K = cam.matrix() if cam is not None else info.intrinsics.matrix()
            self.trajectory = self._make_trajectory(K)

    def _marks(self, data: np.ndarray, threshold: int, reference: np.ndarray):
        """The four mark centroids, in ideal pinhole pixels."""
        s = extract_marks(data, threshold, reference=reference)
        return self.undistort.points(s) if s is not None and self.undistort else s


class ControllerNode(Node, PlannerMixin):
    name = "controller"

    def __init__(self, cell: str, cfg, make_trajectory, geometry: Calibration) -> None:
        super().__init__(cfg.rate_hz)
        self.cell, self.cfg = cell, cfg
        self._init_planner(make_trajectory, geometry)
        # the force loop pushes along the tool axis, expressed in the camera frame
        self.normal_cam = self.T_tool_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        self.law: VisualForceController | None = None
        self.s: np.ndarray | None = None
        self.pose: Pose | None = None
        self.force_n = 0.0
        self._seq = 0
        self._contact = False
        self.law_force_desired = float(cfg.control.force_desired_n)

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        self._subscribe_inputs(bus, self.cell)
        self.pub = bus.publisher(key(self.cell, "arm", "cmd/twist"), Twist)

    def step(self, t: float) -> None:
        self._update_planner(t)
        pose = self.pose_inbox.latest(t)
        if pose is not None:
            self.pose = pose
        wrenches = self.wrench_inbox.drain(t)
        if wrenches:  # mean over the samples since the last step: less noise in the loop
            self.force_n = float(np.mean([contact_force(w) for w in wrenches]))
        if not self._contact and self.force_n >= 0.5 * self.law_force_desired:
            self._contact = True
            self.emit(t, "contact", f"contact force {self.force_n:.1f} N")
        img = self.image_inbox.latest(t)
        traj = self.trajectory
        if traj is None or self.pose is None:
            return  # nothing to command yet: the arm's watchdog holds it
        if self.law is None:
            self.law = VisualForceController(self.cfg.control, traj.K)
        s_d = traj.s_d(t)
        if img is not None:
            s = self._marks(img.data, self.cfg.feature_threshold,
                            self.s if self.s is not None else s_d)
            if s is not None:  # marks not all seen: keep the last features
                if self.s is None:
                    self.emit(t, "features", "the four marks are in view")
                self.s = s
        if self.s is None:
            return
        R_base_tool = self.pose.rotation_matrix()
        twist = self.law.compute(self.s, s_d, traj.ds_d(t), traj.depths(t), self.force_n,
                                 self.normal_cam)
        R_base_cam = R_base_tool @ self.T_tool_cam[:3, :3]
        v_cam, w_cam = R_base_cam @ twist[:3], R_base_cam @ twist[3:]
        r_cam_to_tip = R_base_tool @ (-self.T_tool_cam[:3, 3])  # tip − camera, base frame
        v_tip = v_cam + np.cross(w_cam, r_cam_to_tip)
        self._seq += 1
        self.pub.put(Twist(v_tip, w_cam, Header(t, self._seq, "base")))


class DetectorNode(Node, PlannerMixin):
    name = "detector"

    def __init__(self, cell: str, cfg, make_trajectory, camera_rate_hz: float,
                 base_to_world: np.ndarray, feature_threshold: int,
                 geometry: Calibration) -> None:
        super().__init__(cfg.rate_hz)
        self.feature_threshold = feature_threshold
        self.cell, self.cfg = cell, cfg
        self._init_planner(make_trajectory, geometry)
        self.camera_dt = 1.0 / camera_rate_hz
        self.base_to_world = base_to_world
        self.force = ForceJumpDetector(cfg.force)
        self.light = StructuredLightDetector(cell_light_config(cfg.light, geometry))
        self.gate = FusionGate(cfg.gate)
        self.tracker: LineTracker | None = None
        self.p_c: np.ndarray | None = None
        self.line: tuple[np.ndarray, np.ndarray] | None = None  # for the current frame
        self._predicted: tuple[np.ndarray, np.ndarray] | None = None  # for the next frame
        self._line_confirmed = False  # a fused detection has used the current line
        self.s: np.ndarray | None = None
        self._pose_t: list[float] = []
        self._pose_p: list[np.ndarray] = []
        self.last_image: np.ndarray | None = None
        self.last_detection_frame: tuple[np.ndarray, object] | None = None
        self._seq = 0

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        c = self.cell
        self._subscribe_inputs(bus, c)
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
        for pose in self.pose_inbox.drain(t):
            p = self.base_to_world[:3, :3] @ pose.position + self.base_to_world[:3, 3]
            self._pose_t.append(pose.header.stamp)
            self._pose_p.append(p)
        img = self.image_inbox.latest(t)
        if img is not None and self.tracker is not None:
            self._image(img)
        for w in self.wrench_inbox.drain(t):
            self._wrench(w)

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
        if result.lines:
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
        self.glr_pub.put(GlrSample(g.glr, g.jump_time, np.atleast_1d(g.jump_vector), g.alarm,
                                   self.force.config.threshold, Header(t, w.header.seq, "ft")))
        if self.p_c is None:
            return
        decision = self.gate.update(t, g, self.line, self.p_c)
        if not decision.force_only_alarm:
            return
        t_event = g.jump_time if math.isfinite(g.jump_time) else t
        position = self._position_at(t_event)
        dist = decision.window_distance_px
        # One discontinuity, one detection: once an alarm has confirmed the tracked line,
        # later alarms on it (the force loop settling after the step) stay force-only.
        fused = decision.detection and not self._line_confirmed
        self._line_confirmed |= fused
        kinds = ["force_only"] + (["fused"] if fused else [])
        for kind in kinds:
            self.event_pub.put(DetectionEvent(
                kind, t_event, g.glr, np.atleast_1d(g.jump_vector), position,
                float("nan") if dist is None else dist, Header(t, w.header.seq, "world")))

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
