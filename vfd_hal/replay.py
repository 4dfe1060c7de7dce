"""`vfd replay`: a recorded bag's device streams fed back through the detector (and, in open
loop, the controller), with the recorded timestamps, through the same runtime as `vfd run`.

The devices are replaced by one node, `BagPlayer`, that publishes the recorded wrench,
pose, joint state, images, camera info and laser state on the cell's keys; the detector and
the controller are the runtime's own `DetectorNode` and `ControllerNode` on the same `Bus`,
scheduled by the same `Scheduler` (`ReplayRun` is a `CellRun` whose device nodes are the
player), so the summary and the plots are those of `vfd run`.

Lockstep (the default) is deterministic: at the tick at time t the player publishes the
messages stamped in [t, t + tick). A node reads only messages stamped before its step
(`Inbox`), so at the tick at t + tick it sees exactly what it saw in the recorded run,
whatever the thread timing: a bag recorded from a lockstep run replays to the same GLR
samples, lines and detections, bit for bit, with the same config. `realtime` replays at
1x on the wall clock instead (for watching: `--view`), publishing each message when its
time has come.

The recorded run's detector output (`detector/*`) and commands (`arm/cmd/twist`) are not
replayed: they are what the replay recomputes. With the controller, its twists are compared
with the recorded ones (`summary.replay.controller`).

Stamps: a bag whose first stamp is past `OFFSET_AFTER_S` (a wall-clock run stamped with
host time) is replayed from its first tick: every stamp shifted by the same offset
(`summary.replay.time_offset_s`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from vfd_hal import codec
from vfd_hal.config import LoadedConfig, load_config
from vfd_hal.errors import InputError
from vfd_hal.recording import BagInfo, read_bag, restore_config, scan_bag
from vfd_hal.runtime.app_nodes import ControllerNode, DetectorNode
from vfd_hal.runtime.clock import SimClock, WallClock
from vfd_hal.runtime.node import Node
from vfd_hal.runtime.runner import CellRun
from vfd_hal.runtime.scheduler import period_ns
from vfd_hal.transport import Bus, TransportConfig, key
from vfd_hal.types import Twist

#: The device streams a replay feeds back (`<device>/<stream>` under `vfd/<cell>/`).
DEVICE_STREAMS: tuple[str, ...] = ("ft/wrench", "arm/pose", "arm/state", "camera/image",
                                   "camera/info", "laser/state")
OFFSET_AFTER_S = 3600.0


def _stream_of(topic: str) -> tuple[str, str] | None:
    """`/vfd/<cell>/<device>/<stream…>` → (cell, "<device>/<stream…>")."""
    parts = topic.lstrip("/").split("/")
    if len(parts) < 4 or parts[0] != "vfd":
        return None
    return parts[1], "/".join(parts[2:])


class BagPlayer(Node):
    """Publishes a bag's device streams on the cell's keys at their recorded stamps."""

    name = "player"

    def __init__(self, cell: str, bag: str | Path, info: BagInfo, rate_hz: float,
                 offset_ns: int, lead: bool) -> None:
        super().__init__(rate_hz)
        self.cell, self.bag_path, self.info = cell, Path(bag), info
        self.offset_ns = offset_ns
        self.lead_ns = period_ns(rate_hz) if lead else 0
        self.streams = {t: s for t in info.topics
                        if (s := _stream_of(t)) is not None and s[1] in DEVICE_STREAMS}
        cells = {c for c, _ in self.streams.values()}
        if len(cells) > 1:
            raise InputError(f"{bag}: device streams of several cells ({', '.join(cells)})")
        self.recorded_twists: list[tuple[int, np.ndarray]] = []
        self.published = 0
        self.done = False
        self._pubs: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self._next = None
        self._it = None

    def setup(self, bus, clock) -> None:
        super().setup(bus, clock)
        for topic, (_, stream) in self.streams.items():
            type_name = self.info.topics[topic][0]
            self._pubs[topic] = bus.publisher(key(self.cell, *stream.split("/", 1)), type_name)
            self._seq[topic] = 0
        self._it = read_bag(self.bag_path)
        self._advance()

    def _advance(self) -> None:
        for m in self._it:
            if m.topic in self._pubs:
                self._next = m
                return
            s = _stream_of(m.topic)
            if s is not None and s[1] == "arm/cmd/twist":
                tw = codec.decode(Twist, m.data)
                self.recorded_twists.append((m.stamp_ns - self.offset_ns, tw.as_vector()))
        self._next = None
        self.done = True

    def step(self, t: float) -> None:
        limit = round(t * 1e9) + self.lead_ns
        while self._next is not None and self._next.stamp_ns - self.offset_ns < limit + (
                0 if self.lead_ns else 1):
            m = self._next
            msg = codec.decode(m.type_name, m.data)
            if self.offset_ns:
                msg.header.stamp = (m.stamp_ns - self.offset_ns) * 1e-9
            self._seq[m.topic] += 1
            msg.header.seq = self._seq[m.topic]
            self._pubs[m.topic].put(msg)
            self.published += 1
            self._advance()


class TwistLog:
    """The controller's twists in the replay (it drives no arm: open loop)."""

    def __init__(self) -> None:
        self.twists: list[tuple[int, np.ndarray]] = []

    def __call__(self, m: Twist) -> None:
        self.twists.append((round(m.header.stamp * 1e9), m.as_vector()))


def _compare_twists(replayed: list, recorded: list) -> dict[str, Any]:
    rec = dict(recorded)
    common = [(v, rec[t]) for t, v in replayed if t in rec]
    out: dict[str, Any] = {"twists": len(replayed), "recorded": len(recorded),
                           "matched_stamps": len(common)}
    if common:
        a = np.array([c[0] for c in common])
        b = np.array([c[1] for c in common])
        d = a - b
        out["rms_diff_linear_mps"] = float(np.sqrt(np.mean(np.sum(d[:, :3] ** 2, axis=1))))
        out["rms_diff_angular_rps"] = float(np.sqrt(np.mean(np.sum(d[:, 3:] ** 2, axis=1))))
        out["max_abs_diff"] = float(np.max(np.abs(d)))
    return out


def load_replay_config(bag: str | Path, config: str | Path | None,
                       info: BagInfo) -> LoadedConfig:
    """The cell config to replay with: `config` if given, else the one stored in the bag."""
    if config is not None:
        return load_config(config, load_backends=False)
    if info.config is None:
        raise InputError(f"{bag}: the bag carries no cell config (recorded before vfd-hal "
                         "stored it): give one with --config")
    return load_config(restore_config(info.config), load_backends=False)


class ReplayRun(CellRun):
    """A `CellRun` whose devices are a bag: the player, then the detector (and controller)."""

    def __init__(self, bag: str | Path, loaded: LoadedConfig | None = None, *,
                 config: str | Path | None = None, realtime: bool = False,
                 controller: bool = False, progress: bool = True,
                 listen: list[str] | None = None, out_dir: Path | None = None) -> None:
        self.bag_path = Path(bag)
        self.info = scan_bag(bag)
        if self.info.messages == 0:
            why = f" ({self.info.truncated})" if self.info.truncated else ""
            raise InputError(f"{bag}: no message could be read{why}")
        if loaded is None:
            loaded = load_replay_config(bag, config, self.info)
        first = self.info.start_ns or 0
        tick = period_ns(max(loaded.model.detector.rate_hz,
                             loaded.model.controller.rate_hz if controller else 0.0))
        self.offset_ns = (first // tick) * tick if first > OFFSET_AFTER_S * 1e9 else 0
        duration = (self.info.end_ns - self.offset_ns) * 1e-9
        super().__init__(loaded, duration_s=duration, progress=progress, out_dir=out_dir)
        # a replay is a cell of its own: never on the bus of a live cell (it would feed it
        # recorded sensor data), only on a listener asked for (for `vfd view`, a bridge)
        self.transport = TransportConfig(listen=list(listen or []))
        self.clock = WallClock() if realtime else SimClock()
        self.realtime = realtime
        self.with_controller = controller
        self.player_rate_hz = 1e9 / tick
        self.twist_log = TwistLog()

    def build(self) -> None:
        cfg = self.cfg
        c = cfg.cell
        self.bus = Bus(self.transport, cell=c)
        player = BagPlayer(c, self.bag_path, self.info, self.player_rate_hz, self.offset_ns,
                           lead=not self.realtime)
        made: dict[str, Node] = {"player": player}
        made["detector"] = DetectorNode(c, cfg.detector, self._task(),
                                        cfg.devices.camera.rate_hz,
                                        cfg.controller.feature_threshold, self.loaded.geometry,
                                        cfg.health)
        if self.with_controller:
            made["controller"] = ControllerNode(c, cfg.controller, self._task(),
                                                self.loaded.geometry, cfg.health)
        self.nodes = made
        self.player = player
        for node in made.values():
            node.setup(self.bus, self.clock)
        if self.with_controller:
            self.bus.subscribe(key(c, "arm", "cmd/twist"), Twist, self.twist_log)
        self.recorder.attach(self.bus, c)
        for node in made.values():
            self.bus.declare_alive(node.name)
        self.remote_nodes = None
        if not player.streams:
            raise InputError(f"{self.bag_path}: no device stream to replay "
                             f"(looked for {', '.join(DEVICE_STREAMS)})")

    def summary(self, wall_s: float, interrupted: bool) -> dict[str, Any]:
        s = super().summary(wall_s, interrupted)
        s.pop("shutdown", None)  # no device was driven
        info, player = self.info, self.player
        s["replay"] = {
            "bag": str(info.path),
            "mode": "realtime" if self.realtime else "lockstep",
            "messages_in_bag": info.messages,
            "messages_replayed": player.published,
            "streams": sorted(s_[1] for s_ in player.streams.values()),
            "complete": info.complete,
            "truncated": info.truncated,
            "time_offset_s": self.offset_ns * 1e-9,
            "end_of_bag_reached": player.done,
        }
        if self.with_controller:
            s["replay"]["controller"] = _compare_twists(self.twist_log.twists,
                                                        player.recorded_twists)
        return s


def replay_message(info: BagInfo) -> str | None:
    """The warning for a bag that was cut short, or None."""
    if info.complete:
        return None
    end = (info.end_ns or 0) * 1e-9
    why = info.truncated or "no summary section"
    return (f"warning: {info.path} is incomplete ({why}); replaying its {info.messages} "
            f"messages up to its last complete chunk (t = {end:.3f} s)")


def run_replay(args) -> int:
    """The `vfd replay` command (see vfd_hal.cli.replay)."""
    from vfd_hal.runtime.report import print_report
    from vfd_hal.runtime.runner import write_outputs

    out = Path(args.out) if args.out else Path("runs") / ("replay-" + Path(
        str(args.bag).rstrip("/")).name)
    run = ReplayRun(args.bag, config=args.config, realtime=args.realtime,
                    controller=args.controller, progress=not args.quiet,
                    listen=args.listen, out_dir=out)
    msg = replay_message(run.info)
    if msg:
        print(msg, file=sys.stderr)
    print(f"vfd replay {args.bag}: cell {run.cfg.cell}, {run.duration_s:.3f} s of recording, "
          f"{'1x' if args.realtime else 'lockstep'}", file=sys.stderr)
    if args.view is not None:
        from vfd_hal.viz.live import view_on_build

        view_on_build(run, args.view, allow_remote=args.allow_remote)
    summary = run.run()
    files = write_outputs(run, summary, out, plots=not args.no_plots)
    print_report(summary, files)
    if msg:  # again at the end, where it is seen
        print(msg.replace("warning: ", "note: ", 1), file=sys.stderr)
    return {"ok": 0, "interrupted": 130}.get(summary["status"], 1)
