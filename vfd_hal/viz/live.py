"""The live view: a cell's bus served to Foxglove over its WebSocket protocol (foxglove-sdk).

`LiveView` subscribes to `vfd/<cell>/**` on a zenoh session (the run's own, for
`vfd run --view`; a session connected to a running cell, for `vfd view`) and serves:

* every message as it came off the bus, on the topic of the bag (`/vfd/<cell>/ft/wrench`,
  …), message encoding `cdr` with its `ros2msg` schema: no transcoding, and the same topics
  and schemas as a recorded bag, so one Foxglove layout (configs/foxglove/vfd.json) shows
  the live cell and its recordings alike;
* derived topics under `/vfd/<cell>/view/`: `contact_force` (JSON, N, pressing > 0, along
  the tool axis through the calibration's F/T mount, as the controller reads it),
  `image_annotations` (the rings, interest points, detected/tracked line, p_c drawn on
  `camera/image`), `scene` (tool path, tool, detections, ground truth in 3-D), `log`
  (detections, laser switching, e-stops and, in-process, every safety event).

The view's subscription is a plain zenoh subscriber, outside the bus's delivery accounting:
watching never slows the lockstep barrier down, and a slow WebSocket client only loses its
own messages (foxglove-sdk's per-client backlog). The rings and interest points are
recomputed here, from the frame on the bus, with the cell's own light config, at most
`ANNOTATE_HZ` times a second (wall) and only while a client watches them.

The server binds to 127.0.0.1 by default; another address needs `allow_remote`.
Protocol: the Foxglove WebSocket protocol v1 (https://github.com/foxglove/ws-protocol,
docs/spec.md; foxglove-sdk ≥ 0.30 names its subprotocol `foxglove.sdk.v1`).
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vfd_hal import codec
from vfd_hal.control.visual_force import contact_force
from vfd_hal.errors import InputError, VfdError
from vfd_hal.messages import CameraInfo, DetectionEvent, GlrSample, LineObservation
from vfd_hal.recording import SKIP_KEYS, cdr_sample, typestore
from vfd_hal.types import Image, LaserState, Pose, Wrench

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765
ANNOTATE_HZ = 15.0  # wall rate of the recomputed image annotations
SCENE_HZ = 5.0  # wall rate of the 3-D scene
PATH_STEP_M = 2e-4  # the tool path keeps a point every 0.2 mm
MAX_PATH_POINTS = 20_000


def check_host(host: str, allow_remote: bool) -> str:
    """`host` if it is loopback (or `allow_remote`); InputError otherwise."""
    if allow_remote:
        return host
    if host == "localhost":
        return host
    try:
        if ipaddress.ip_address(host).is_loopback:
            return host
    except ValueError:
        pass
    raise InputError(f"--host {host!r} is not a loopback address; serving the view to other "
                     "hosts needs --allow-remote")


def view_topics(cell: str) -> dict[str, str]:
    """The derived topics of the view, by role."""
    base = f"/vfd/{cell}/view"
    return {"contact_force": f"{base}/contact_force", "annotations": f"{base}/image_annotations",
            "scene": f"{base}/scene", "log": f"{base}/log"}


@dataclass
class ViewContext:
    """What the view knows about the cell beyond its bus (from the run or its config)."""

    light: Any = None  # LightConfig: redo the rings and interest points
    p_c: Callable[[np.ndarray | None], np.ndarray | None] = lambda K: None  # contact point
    base_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    truth: list[dict] = field(default_factory=list)
    safety_events: Callable[[], list] | None = None  # in-process only
    estop_key: str = "estop"
    geometry: Any = None

    @classmethod
    def from_run(cls, run) -> ViewContext:
        """In-process: the run's own detector (its p_c), safety supervisor and scenario."""
        from vfd_hal.runtime.app_nodes import cell_light_config

        det = run.nodes.get("detector")
        arm = run.nodes.get("arm")
        # a supervised run hosts no nodes here: its context comes from the config alone
        fallback = cls.from_config(run.loaded, run if hasattr(run, "_task") else None)
        return cls(light=cell_light_config(run.cfg.detector.light, run.loaded.geometry),
                   p_c=(lambda K: det.p_c) if det is not None else fallback.p_c,
                   base_to_world=run._base_to_world(),
                   truth=run.scenario.ground_truth() if run.scenario is not None else [],
                   safety_events=(lambda: arm.safety.events) if arm is not None else None,
                   estop_key=run.cfg.safety.estop_key, geometry=run.loaded.geometry)

    @classmethod
    def from_config(cls, loaded, run=None) -> ViewContext:
        """Attached to a running cell: p_c and the truth from its config and scenario."""
        from vfd_hal.runtime.app_nodes import cell_light_config
        from vfd_hal.runtime.runner import CellRun

        cfg = loaded.model
        if run is None:  # not built: only for its scenario, trajectory and base frame
            run = CellRun(loaded, duration_s=1.0, progress=False)
        from vfd_hal.task import task_of

        task = task_of(loaded)
        make = ((lambda K: task.trajectory(K, loaded.geometry.T_tool_camera()))
                if task is not None else None)
        fixed = cfg.detector.contact_point_px

        def p_c(K: np.ndarray | None) -> np.ndarray | None:
            if fixed is not None:
                return np.asarray(fixed, dtype=np.float64)
            if make is None or K is None:
                return None
            return make(K).contact_point_px()

        return cls(light=cell_light_config(cfg.detector.light, loaded.geometry), p_c=p_c,
                   base_to_world=run._base_to_world(),
                   truth=run.scenario.ground_truth() if run.scenario is not None else [],
                   estop_key=cfg.safety.estop_key, geometry=loaded.geometry)


class LiveView:
    """Serves one cell's bus on a Foxglove WebSocket server until `close()`."""

    def __init__(self, session, cell: str, context: ViewContext | None = None, *,
                 host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 allow_remote: bool = False, name: str | None = None) -> None:
        import foxglove
        from foxglove.channels import ImageAnnotationsChannel, LogChannel, SceneUpdateChannel

        self.cell = cell
        self.ctx = context or ViewContext()
        self.prefix = f"vfd/{cell}/"
        self.topics = view_topics(cell)
        self._fg = foxglove
        self._store = typestore()
        self._context = foxglove.Context()
        self._lock = threading.Lock()
        self._raw: dict[str, Any] = {}
        self.forwarded: collections.Counter[str] = collections.Counter()
        self.errors = 0
        geometry = self.ctx.geometry
        self._R_tool_ft = geometry.R_tool_ft() if geometry is not None else np.eye(3)
        self._contact = foxglove.Channel(self.topics["contact_force"], schema={
            "type": "object", "properties": {"contact_force_n": {"type": "number"}}},
            context=self._context)
        self._annotations = ImageAnnotationsChannel(self.topics["annotations"],
                                                    context=self._context)
        self._scene = SceneUpdateChannel(self.topics["scene"], context=self._context)
        self._log = LogChannel(self.topics["log"], context=self._context)
        # state shared between zenoh's threads and the worker
        # the cell's standard streams exist from the start (a client can subscribe before the
        # first message; the layout's topics are there); other keys appear as they come
        from vfd_hal.cli.echo import STREAM_TYPES
        from vfd_hal.types import LaserCommand

        streams = {**STREAM_TYPES, self.ctx.estop_key: LaserCommand}
        for stream, cls in streams.items():
            self._raw_channel(f"/vfd/{cell}/{stream}", codec.type_name(cls))
        self._image: tuple[int, bytes] | None = None
        self._image_done = -1
        self._K: np.ndarray | None = None
        self._lines: collections.deque[LineObservation] = collections.deque(maxlen=64)
        self._glr: GlrSample | None = None
        self._events: list[DetectionEvent] = []
        self._path: list[np.ndarray] = []
        self._laser_on: bool | None = None
        self._latest_ns = 0
        self._safety_seen = 0
        self._light = None
        if self.ctx.light is not None:
            from vfd_hal.fusion.light import StructuredLightDetector

            self._light = StructuredLightDetector(self.ctx.light)
        host = check_host(host, allow_remote)
        try:
            self.server = foxglove.start_server(
                name=name or f"vfd-hal {cell}", host=host, port=port,
                capabilities=[foxglove.Capability.Time], context=self._context)
        except Exception as exc:  # the SDK raises RuntimeError (e.g. port in use)
            raise VfdError(f"live view: cannot serve on {host}:{port}: {exc}") from exc
        self.host, self.port = host, self.server.port
        self._stop = threading.Event()
        self._sub = session.declare_subscriber(f"vfd/{cell}/**", self._on_sample)
        self._worker = threading.Thread(target=self._work, name="live-view", daemon=True)
        self._worker.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # -- bus side (zenoh threads) ----------------------------------------------------------
    def _raw_channel(self, topic: str, type_name: str):
        ch = self._raw.get(topic)
        if ch is None:
            with self._lock:
                ch = self._raw.get(topic)
                if ch is None:
                    msgdef, _ = self._store.generate_msgdef(type_name, ros_version=2)
                    ch = self._fg.Channel(topic, message_encoding="cdr", context=self._context,
                                          schema=self._fg.Schema(name=type_name,
                                                                 encoding="ros2msg",
                                                                 data=msgdef.encode()))
                    self._raw[topic] = ch
        return ch

    def _on_sample(self, sample) -> None:
        try:
            k = str(sample.key_expr)
            if any(s in k for s in SKIP_KEYS):
                return
            got = cdr_sample(sample)
            if got is None:
                return
            type_name, data, stamp = got
            stamp = max(0, stamp)
            topic = "/" + k
            self._raw_channel(topic, type_name).log(data, log_time=stamp)
            self.forwarded[topic] += 1
            self._derive(k[len(self.prefix):], type_name, stamp, data)
        except Exception:  # never into zenoh; a bad payload is not the view's to fix
            self.errors += 1
            if self.errors == 1:
                log.exception("live view: a sample could not be shown; further ones counted")

    def _derive(self, stream: str, type_name: str, stamp: int, data: bytes) -> None:
        if stream == "ft/wrench" and type_name == codec.type_name(Wrench):
            w = codec.decode(Wrench, data)
            self._latest_ns = max(self._latest_ns, stamp)
            self._contact.log({"contact_force_n": contact_force(w.force, self._R_tool_ft)},
                              log_time=stamp)
        elif stream == "detector/glr":
            self._glr = codec.decode(GlrSample, data)
        elif stream == "detector/line":
            self._lines.append(codec.decode(LineObservation, data))
        elif stream == "detector/event":
            e = codec.decode(DetectionEvent, data)
            with self._lock:
                self._events.append(e)
            x, y, z = (1e3 * e.position).tolist()
            self._say(stamp, "Info" if e.kind == "force_only" else "Warning",
                      f"{e.kind} detection at t = {e.t_s:.3f} s, ({x:.1f}, {y:.1f}, {z:.1f}) mm, "
                      f"GLR {e.glr:.0f}", "detector")
        elif stream == "arm/pose" and type_name == codec.type_name(Pose):
            p = codec.decode(Pose, data).position
            T = self.ctx.base_to_world
            w = T[:3, :3] @ p + T[:3, 3]
            with self._lock:
                if not self._path or np.linalg.norm(w - self._path[-1]) >= PATH_STEP_M:
                    self._path.append(w)
                    if len(self._path) > MAX_PATH_POINTS:
                        self._path = self._path[::2]
        elif stream == "camera/image":
            self._image = (stamp, data)
        elif stream == "camera/info":
            info = codec.decode(CameraInfo, data)
            cam = self.ctx.geometry.camera if self.ctx.geometry is not None else None
            i = info.intrinsics
            self._K = (cam.scaled_to(i.width, i.height).matrix() if cam is not None
                       else i.matrix())
        elif stream == "laser/state":
            on = codec.decode(LaserState, data).on
            if on != self._laser_on:
                if self._laser_on is not None or not on:
                    self._say(stamp, "Info", f"laser {'on' if on else 'off'}", "laser")
                self._laser_on = on
        elif stream == self.ctx.estop_key:
            self._say(stamp, "Error", f"e-stop message on vfd/{self.cell}/{stream}", "safety")

    def _say(self, stamp: int, level: str, text: str, name: str) -> None:
        from foxglove.messages import Log, LogLevel

        from vfd_hal.viz.scene import timestamp

        self._log.log(Log(timestamp=timestamp(stamp), level=getattr(LogLevel, level),
                          message=text, name=name), log_time=stamp)

    # -- worker ----------------------------------------------------------------------------
    def _work(self) -> None:
        from vfd_hal.viz.scene import image_annotations, scene_update

        next_scene = 0.0
        while not self._stop.wait(1.0 / ANNOTATE_HZ):
            try:
                self._annotate(image_annotations)
                now = time.monotonic()
                if now >= next_scene:
                    next_scene = now + 1.0 / SCENE_HZ
                    with self._lock:
                        path, events = list(self._path), list(self._events)
                    if self._scene.has_sinks():
                        self._scene.log(scene_update(self._latest_ns, path, events,
                                                     self.ctx.truth), log_time=self._latest_ns)
                    self._poll_safety()
                    if self._latest_ns:
                        self.server.broadcast_time(self._latest_ns)
            except Exception:
                self.errors += 1
                if self.errors == 1:
                    log.exception("live view: worker step failed; further ones counted")

    def _annotate(self, build) -> None:
        img = self._image
        if img is None or img[0] == self._image_done or not self._annotations.has_sinks():
            return
        stamp, data = img
        self._image_done = stamp
        frame = codec.decode(Image, data)
        result = None
        if self._light is not None and frame.encoding in ("mono8", "8UC1"):
            if self._K is not None and self._light.K is None:
                self._light.set_camera(self._K)
            result = self._light.detect(frame.data)
            if not result.polylines:
                # the surface stage decided the frame without the rings' poly-lines: draw
                # them anyway (steps 1–4 only; the view shows what the light path saw)
                result.polylines, result.interest_points, result.interest_theta = \
                    self._light.polylines(frame.data)
        stamp_s = stamp * 1e-9
        lines = [m for m in list(self._lines) if m.header.stamp <= stamp_s + 1e-7]
        line = lines[-1] if lines else None
        glr = self._glr
        p_c = self.ctx.p_c(self._K)
        self._annotations.log(build(stamp, result, line, p_c,
                                    glr.glr if glr else None, glr.threshold if glr else None),
                              log_time=stamp)

    def _poll_safety(self) -> None:
        if self.ctx.safety_events is None:
            return
        events = self.ctx.safety_events()
        for e in events[self._safety_seen:]:
            level = "Warning" if e.kind in ("force_warning", "watchdog", "speed_limited") else (
                "Error")
            self._say(round(e.t_s * 1e9), level, f"{e.kind}: {e.detail}", "safety")
        self._safety_seen = len(events)

    def close(self) -> None:
        """Show the last safety events and the final scene, then stop serving."""
        if self._stop.is_set():
            return
        try:
            self._poll_safety()
        finally:
            self._stop.set()
            self._sub.undeclare()
            self._worker.join(timeout=2.0)
            self.server.stop()


def view_on_build(run, port: int, host: str = "127.0.0.1", allow_remote: bool = False,
                  stream=sys.stderr) -> None:
    """Serve the live view of `run` from the moment it is built until it has stopped."""
    check_host(host, allow_remote)  # refuse before anything starts

    def attach(r) -> LiveView:
        v = LiveView(r.bus.session, r.cfg.cell, ViewContext.from_run(r), host=host, port=port,
                     allow_remote=allow_remote)
        print(f"live view: {v.url} (Foxglove: open connection → Foxglove WebSocket; layout "
              f"configs/foxglove/vfd.json)", file=stream)
        return v

    run.on_built.append(attach)
