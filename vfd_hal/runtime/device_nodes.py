"""Device nodes: each reads its backend at its rate and publishes; actuators take commands.

The arm node is also where safety lives: the command watchdog, the speed limits, the
two-level force limit and the e-stop (see `vfd_hal.runtime.safety`). On any fault or
shutdown the arm stops and the laser goes off.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from vfd_hal.device import Device, State
from vfd_hal.errors import DeviceTimeout
from vfd_hal.messages import CameraInfo
from vfd_hal.runtime.node import Inbox, Node
from vfd_hal.runtime.safety import ArmSafety
from vfd_hal.transport import StampPolicy, key
from vfd_hal.types import (
    ArmState,
    Header,
    Image,
    JointState,
    LaserCommand,
    LaserState,
    Pose,
    Twist,
    Wrench,
)

log = logging.getLogger(__name__)


class DeviceNode(Node):
    """Common part: lifecycle around the run, the read timeout, fault → safe state."""

    def __init__(self, cell: str, name: str, device: Device, rate_hz: float,
                 timeout_ms: float) -> None:
        super().__init__(rate_hz)
        self.cell, self.name, self.device = cell, name, device
        self.timeout_s = timeout_ms * 1e-3
        self._last_sample_t: float | None = None
        self._seq = 0

    def key(self, stream: str) -> str:
        return key(self.cell, self.name, stream)

    def start_device(self) -> None:
        if self.device.state is State.UNCONFIGURED:
            self.device.configure()
        if self.device.state is State.INACTIVE:
            self.device.activate()

    def header(self, t: float, frame: str) -> Header:
        self._seq += 1
        return Header(t, self._seq, frame)

    def sample_arrived(self, t: float, ok: bool) -> None:
        """Track freshness: no sample for `timeout_ms` faults the device (and the run)."""
        if ok:
            self._last_sample_t = t
            return
        since = self._last_sample_t if self._last_sample_t is not None else 0.0
        if t - since > self.timeout_s:
            reason = f"{self.name}: no sample for {1e3 * (t - since):.0f} ms"
            self.device.fault(reason)
            raise DeviceTimeout(reason)

    def shutdown(self) -> None:
        try:
            self.device.deactivate()
        finally:
            self.device.close()


class FtNode(DeviceNode):
    """Publishes the wrench (`ft/wrench`, geometry_msgs/WrenchStamped) at its rate."""

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        self.pub = bus.publisher(self.key("wrench"), Wrench)

    def step(self, t: float) -> None:
        w = self.device.read()
        self.sample_arrived(t, w is not None)
        if w is not None:
            w.header = self.header(t, w.header.frame_id or "ft_sensor")
            self.pub.put(w)


class CameraNode(DeviceNode):
    """Publishes frames (`camera/image`) and their intrinsics (`camera/info`)."""

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        self.pub = bus.publisher(self.key("image"), Image)
        self.info_pub = bus.publisher(self.key("info"), CameraInfo)

    def step(self, t: float) -> None:
        img = self.device.read()
        self.sample_arrived(t, img is not None)
        if img is None:
            return
        img.header = self.header(t, "camera")
        self.pub.put(img)
        if img.intrinsics is not None and self._seq % 10 == 1:
            self.info_pub.put(CameraInfo(img.intrinsics, img.header))


class LaserNode(DeviceNode):
    """Switches the laser on `laser/cmd`; publishes `laser/state`. Off on shutdown.

    On the wall clock an off command acts when it arrives, not at the node's next step (at
    the usual 10 Hz up to 100 ms later): the safe direction never waits. On commands, and
    everything in lockstep, take effect at the step (deterministic).
    """

    def __init__(self, *args, initial_on: bool = True, **kw) -> None:
        super().__init__(*args, **kw)
        self.inbox = Inbox()
        self.initial_on = initial_on
        self._device_lock = threading.RLock()  # the step and an immediate off

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        self.pub = bus.publisher(self.key("state"), LaserState)
        self._off_at_once = clock.kind == "wall"
        bus.subscribe(self.key("cmd"), LaserCommand, self._on_cmd,
                      stamps=StampPolicy(clock.now))

    def _on_cmd(self, cmd: LaserCommand) -> None:
        self.inbox.put(cmd)
        if self._off_at_once and not cmd.on:
            with self._device_lock:
                if self.device.state is State.ACTIVE:
                    self._apply(self.clock.now(), LaserCommand(False))

    def _apply(self, t: float, cmd: LaserCommand | None) -> None:
        """Switch the laser as `cmd` says (if any), then publish its state at t."""
        with self._device_lock:
            if cmd is not None:
                self.device.write(LaserCommand(bool(cmd.on)))
            st = self.device.read()
            self.sample_arrived(t, st is not None)
            st.header = self.header(t, "laser")
            self.pub.put(st)

    def start_device(self) -> None:
        super().start_device()
        if self.initial_on:
            self.device.write(LaserCommand(True))

    def step(self, t: float) -> None:
        cmd = self.inbox.latest(t)
        lost = self.lost_nodes()
        if lost and not getattr(self, "_orphaned", False):
            self._orphaned = True  # the detector that wanted the rings is gone: off, for good
            self.emit(t, "node_lost", f"{', '.join(lost)} gone: laser switched off", "fatal")
        if getattr(self, "_orphaned", False):
            cmd = LaserCommand(False)
        self._apply(t, cmd)

    def shutdown(self) -> None:
        try:
            if self.device.state is State.ACTIVE:
                self.device.write(LaserCommand(False))
        finally:
            super().shutdown()  # deactivation and close switch it off too (safe state)
        self.switched_off = True


class ArmNode(DeviceNode):
    """Executes `arm/cmd/twist` through the safety filter; publishes `arm/state`/`arm/pose`.

    Listens to `ft/wrench` for the force limit and to `<estop_key>` for the e-stop.
    """

    def __init__(self, *args, safety: ArmSafety, estop_stream: str, **kw) -> None:
        super().__init__(*args, **kw)
        self.safety = safety
        self.estop_stream = estop_stream
        self.cmd_inbox = Inbox()
        self.force_inbox = Inbox()
        self._estop = threading.Event()  # set by any message on the e-stop key
        self._last_twist: np.ndarray | None = None
        self.state: ArmState | None = None
        self._reported = 0  # safety events published so far

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        self.state_pub = bus.publisher(self.key("state"), JointState)
        self.pose_pub = bus.publisher(self.key("pose"), Pose)
        fresh = StampPolicy(clock.now)
        bus.subscribe(self.key("cmd/twist"), Twist, self.cmd_inbox.put, stamps=fresh)
        bus.subscribe(key(self.cell, "ft", "wrench"), Wrench, self.force_inbox.put,
                      stamps=fresh)
        # any message on the e-stop key stops the arm, whatever its type or content (only
        # authorised identities can put there on a secured bus)
        bus.subscribe(f"vfd/{self.cell}/{self.estop_stream}", None, self._on_estop)

    def _on_estop(self, sample) -> None:
        self._estop.set()

    def step(self, t: float) -> None:
        # an e-stop acts at once, whatever its stamp says (a button has no lockstep clock)
        if self._estop.is_set():
            self.safety.estop(t, f"e-stop on vfd/{self.cell}/{self.estop_stream}")
        lost = self.lost_nodes()
        if lost:  # the controller's process is gone: stop now, not after the watchdog
            self.safety.estop(t, f"node lost: {', '.join(lost)}")
        for w in self.force_inbox.drain(t):
            self.safety.check_force(t, w.force)
        cmds = self.cmd_inbox.drain(t)
        if cmds:
            self._last_twist = cmds[-1].as_vector()
            self.safety.command_received(t)
        v = self.safety.filter(t, self._last_twist)
        if self.safety.latched:
            self._last_twist = None  # a latched stop forgets the command: no restart on reset
        self.device.write(Twist(v[:3], v[3:], Header(t, 0, "base")))
        st = self.device.read()
        self.sample_arrived(t, st is not None)
        self.state = st
        h = self.header(t, "base")
        st.joints.header = h
        st.tool_pose.header = h
        self.state_pub.put(st.joints)
        self.pose_pub.put(st.tool_pose)
        self._report_safety(t)

    def _report_safety(self, t: float) -> None:
        """Publish the safety filter's new events; a latched stop ends the run."""
        events = self.safety.events
        for e in events[self._reported:]:
            fatal = e.kind in ("protective_stop", "estop")
            kind = "node_lost" if e.detail.startswith("node lost") else e.kind
            self.emit(e.t_s, kind, e.detail, "fatal" if fatal else "warning")
        self._reported = len(events)

    def shutdown(self) -> None:
        try:
            if self.device.state not in (State.FINALIZED, State.UNCONFIGURED):
                self.device.stop()
        finally:
            super().shutdown()
        self.stopped = True
