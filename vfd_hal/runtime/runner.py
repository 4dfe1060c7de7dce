"""`vfd run`: build the cell from a config, run it, score it, write summary.json and plots.

One process by default: every node on one zenoh session, talking through zenoh all the
same. With `node=NAME` only that node runs here (a worker); with `remote=[NAME…]` this
process runs the others and expects NAME over zenoh (lockstep ticks on
`vfd/<cell>/clock/tick/<node>`, acknowledged on `vfd/<cell>/clock/ack/<node>` after the
node's own messages, which zenoh delivers in order on the one link).
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from vfd_hal import registry
from vfd_hal.config import LoadedConfig
from vfd_hal.device import DeviceContext
from vfd_hal.errors import ConfigError
from vfd_hal.messages import DetectionEvent, GlrSample, LineObservation
from vfd_hal.runtime.app_nodes import ControllerNode, DetectorNode
from vfd_hal.runtime.clock import SimClock, WallClock
from vfd_hal.runtime.device_nodes import ArmNode, CameraNode, FtNode, LaserNode
from vfd_hal.runtime.evaluation import actual_crossings, evaluate
from vfd_hal.runtime.node import Node
from vfd_hal.runtime.safety import ArmSafety
from vfd_hal.runtime.scheduler import Scheduler
from vfd_hal.transport import Bus, key
from vfd_hal.types import Pose, Wrench

# Order of the nodes within one lockstep tick: sensors, then their consumers, then the arm.
NODE_ORDER = ("ft", "camera", "laser", "detector", "controller", "arm")
BARRIER_TIMEOUT_S = 5.0


@dataclass
class Recorder:
    """What the coordinating process keeps for the summary and the plots."""

    events: list[DetectionEvent] = field(default_factory=list)
    glr: list[tuple[float, float, bool]] = field(default_factory=list)
    wrench: list[tuple[float, ...]] = field(default_factory=list)  # t, fx, fy, fz, tx, ty, tz
    path: list[tuple[float, float, float, float]] = field(default_factory=list)
    lines: list[LineObservation] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def fz(self) -> list[tuple[float, float]]:
        """(t, f_z) of every wrench sample."""
        return [(w[0], w[3]) for w in self.wrench]

    def attach(self, bus: Bus, cell: str) -> None:
        def on_event(m: DetectionEvent) -> None:
            with self.lock:
                self.events.append(m)

        def on_glr(m: GlrSample) -> None:
            with self.lock:
                self.glr.append((m.header.stamp, m.glr, m.alarm))

        def on_wrench(m: Wrench) -> None:
            with self.lock:
                self.wrench.append((m.header.stamp, *m.force.tolist(), *m.torque.tolist()))

        def on_pose(m: Pose) -> None:
            with self.lock:
                self.path.append((m.header.stamp, *map(float, m.position)))

        def on_line(m: LineObservation) -> None:
            with self.lock:
                self.lines.append(m)

        bus.subscribe(key(cell, "detector", "event"), DetectionEvent, on_event)
        bus.subscribe(key(cell, "detector", "glr"), GlrSample, on_glr)
        bus.subscribe(key(cell, "ft", "wrench"), Wrench, on_wrench)
        bus.subscribe(key(cell, "arm", "pose"), Pose, on_pose)
        bus.subscribe(key(cell, "detector", "line"), LineObservation, on_line)


class Progress:
    """One status line on a terminal (rewritten in place), else a line every 10 %."""

    def __init__(self, stream=sys.stderr, enabled: bool = True) -> None:
        self.stream, self.enabled = stream, enabled
        self.tty = stream.isatty()
        self._last_decile = -1
        self._t0 = time.perf_counter()

    def __call__(self, t: float, duration: float) -> None:
        if not self.enabled or duration <= 0:
            return
        frac = min(t / duration, 1.0)
        wall = time.perf_counter() - self._t0
        msg = f"  t = {t:6.2f} / {duration:.2f} s  ({100 * frac:3.0f} %, {wall:5.1f} s wall)"
        if self.tty:
            self.stream.write("\r" + msg)
            self.stream.flush()
        elif int(frac * 10) > self._last_decile:
            self._last_decile = int(frac * 10)
            print(msg, file=self.stream, flush=True)

    def done(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")


class CellRun:
    """A cell built from a validated config: devices, nodes, bus, scheduler."""

    def __init__(self, loaded: LoadedConfig, *, duration_s: float | None = None,
                 only_node: str | None = None, remote: tuple[str, ...] = (),
                 progress: bool = True, listen: list[str] | None = None,
                 connect: list[str] | None = None, record: Path | None = None) -> None:
        self.loaded = loaded
        cfg = self.cfg = loaded.model
        self.scenario = None
        if loaded.scenario_path is not None:
            from vfd_hal.scenario import load_scenario

            self.scenario = load_scenario(loaded.scenario_path)
        if duration_s is None:
            duration_s = cfg.duration_s
        if duration_s is None:
            if cfg.task is None and self.scenario is None:
                raise ConfigError("no duration: give --duration or `duration_s:`, a scenario "
                                  "or a task", file=str(loaded.path))
            duration_s = round((cfg.task.task().duration_s if cfg.task is not None
                                else self.scenario.path_duration_s) + 0.5, 3)
        self.duration_s = float(duration_s)
        self.clock = SimClock() if cfg.clock == "sim" else WallClock()
        for name in (only_node,) + tuple(remote):
            if name is not None and name not in NODE_ORDER:
                raise ConfigError(f"unknown node {name!r}; nodes: {', '.join(NODE_ORDER)}")
        self.only_node, self.remote = only_node, tuple(remote)
        for name in (only_node,) + tuple(remote):
            if name in ("arm", "ft", "camera", "laser"):
                backend = getattr(cfg.devices, name).backend
                if backend in ("mock", "pybullet"):
                    raise ConfigError(
                        f"node {name!r} uses the {backend} backend, whose devices share one "
                        f"simulated world: it cannot run in another process (split the "
                        f"detector or the controller instead)")
        self.transport = self._transport(listen, connect)
        self.record_path = record
        self.bag = None
        self.recorder = Recorder()
        self.progress = Progress(enabled=progress)
        self.bus: Bus | None = None
        self.nodes: dict[str, Node] = {}

    # -- building --------------------------------------------------------------------------
    def _transport(self, listen: list[str] | None, connect: list[str] | None):
        """The config's transport; split runs listen / connect on loopback by default."""
        from vfd_hal.transport import DEFAULT_ENDPOINT, TransportConfig

        t = self.cfg.transport.model_dump()
        if listen:
            t["listen"] = list(listen)
        if connect:
            t["connect"] = list(connect)
        if self.remote and not t["listen"]:
            t["listen"] = [DEFAULT_ENDPOINT]
        if self.only_node is not None and not t["connect"]:
            t["connect"] = [DEFAULT_ENDPOINT]
        try:
            return TransportConfig(**t)
        except ValidationError as exc:
            err = exc.errors()[0]
            raise ConfigError(f"transport.{'.'.join(map(str, err['loc']))}: "
                              f"{err['msg'].removeprefix('Value error, ')}",
                              file=str(self.loaded.path)) from None

    def _hosted(self, name: str) -> bool:
        if self.only_node is not None:
            return name == self.only_node
        return name not in self.remote

    def _task(self):
        from vfd_hal.task import task_of

        task = task_of(self.loaded)
        if task is None:
            raise ConfigError("the controller and detector need the task's marks and path: "
                              "name a scenario file (`scenario:`) or give a `task:` section",
                              file=str(self.loaded.path))
        return task

    def _base_to_world(self) -> np.ndarray:
        T = np.eye(4)
        if self.scenario is not None:
            T[:3, 3] = self.scenario.robot_base_m
        return T

    def build(self) -> None:
        cfg = self.cfg
        self.context = DeviceContext(clock=self.clock.now, scenario=self.scenario,
                                     base_dir=self.loaded.base_dir, seed=cfg.seed)
        if self.scenario is not None and any(getattr(p, "emulate", False)
                                             for p in self.loaded.device_params.values()):
            # the emulators of the real drivers are fed by the scenario's models
            registry.load_plant("hil")(self.context, self.loaded.device_params)
        self.bus = Bus(self.transport, cell=cfg.cell)
        c = cfg.cell
        devs = cfg.devices
        made: dict[str, Node] = {}
        for name in ("ft", "camera", "laser", "arm"):
            if not self._hosted(name):
                continue
            dc = getattr(devs, name)
            cls = registry.load(name, dc.backend)
            device = cls(self.loaded.device_params[name], self.context)
            if name == "ft":
                made[name] = FtNode(c, name, device, dc.rate_hz, dc.timeout_ms)
            elif name == "camera":
                made[name] = CameraNode(c, name, device, dc.rate_hz, dc.timeout_ms)
            elif name == "laser":
                made[name] = LaserNode(c, name, device, dc.rate_hz, dc.timeout_ms)
            else:
                made[name] = ArmNode(c, name, device, dc.rate_hz, dc.timeout_ms,
                                     safety=ArmSafety.from_config(cfg.safety),
                                     estop_stream=cfg.safety.estop_key)
        if self._hosted("detector"):
            made["detector"] = DetectorNode(c, cfg.detector, self._task(), devs.camera.rate_hz,
                                            cfg.controller.feature_threshold,
                                            self.loaded.geometry, cfg.health)
        if self._hosted("controller"):
            made["controller"] = ControllerNode(c, cfg.controller, self._task(),
                                                self.loaded.geometry, cfg.health)
        self.nodes = {n: made[n] for n in NODE_ORDER if n in made}
        for node in self.nodes.values():
            node.setup(self.bus, self.clock)
        if self.record_path is not None:
            from vfd_hal.recording import BagRecorder

            self.bag = BagRecorder(self.bus.session, c, self.record_path)
        if self.only_node is None:
            self.recorder.attach(self.bus, c)
            for node in self.nodes.values():
                self.bus.declare_alive(node.name)
        self.remote_nodes = None
        if self.remote and isinstance(self.clock, SimClock):
            from vfd_hal.runtime.distributed import RemoteNodes

            self.remote_nodes = RemoteNodes(self.bus, c, self.remote)

    def _rate(self, name: str) -> float:
        if name == "detector":
            return self.cfg.detector.rate_hz
        if name == "controller":
            return self.cfg.controller.rate_hz
        return getattr(self.cfg.devices, name).rate_hz

    # -- running ---------------------------------------------------------------------------
    def _barrier(self) -> None:
        if not self.bus.wait_delivered(BARRIER_TIMEOUT_S):
            raise RuntimeError(f"lockstep: {self.bus.pending()} message(s) not delivered "
                               f"within {BARRIER_TIMEOUT_S} s")

    def run(self) -> dict[str, Any]:
        try:
            self.build()
        except BaseException:
            if self.bus is not None:
                self.bus.close()
            raise
        remote = self.remote_nodes
        sched = Scheduler(list(self.nodes.values()), self.clock, barrier=self._barrier,
                          remote={n: self._rate(n) for n in self.remote} if remote else None,
                          remote_step=remote.step if remote else None,
                          progress=self.progress if self.only_node is None else None)
        self.scheduler = sched
        interrupted = False
        previous = signal.getsignal(signal.SIGINT)
        wall0 = time.perf_counter()

        def on_sigint(signum, frame) -> None:
            nonlocal interrupted
            interrupted = True
            sched.request_stop()

        in_main = threading.current_thread() is threading.main_thread()
        if in_main:
            signal.signal(signal.SIGINT, on_sigint)
        try:
            for node in self.nodes.values():
                start = getattr(node, "start_device", None)
                if start is not None:
                    start()
            if self.only_node is not None and isinstance(self.clock, SimClock):
                from vfd_hal.runtime.distributed import run_worker

                run_worker(self.nodes[self.only_node], self.bus, self.clock, self.cfg.cell,
                           sched.stop_event)
            elif isinstance(self.clock, SimClock):
                if remote is not None:
                    remote.wait_joined()
                try:
                    sched.run_lockstep(self.duration_s)
                finally:
                    if remote is not None:
                        remote.stop()
            else:
                sched.run_wall(self.duration_s)
        finally:
            self.shutdown()
            if in_main:
                signal.signal(signal.SIGINT, previous)
            self.progress.done()
        wall = time.perf_counter() - wall0
        if self.bag is not None:
            self.bag.close()
        summary = self.summary(wall, interrupted)
        self.bus.close()
        return summary

    def shutdown(self) -> None:
        """Arm first (stop and hold), then the laser (off), then everything else."""
        order = ["arm", "laser"] + [n for n in self.nodes if n not in ("arm", "laser")]
        errors = []
        for name in order:
            node = self.nodes.get(name)
            if node is None:
                continue
            try:
                node.shutdown()
            except Exception as exc:  # noqa: BLE001 - keep shutting the rest down
                errors.append(f"{name}: {exc}")
        self.shutdown_errors = errors

    # -- results ---------------------------------------------------------------------------
    def summary(self, wall_s: float, interrupted: bool) -> dict[str, Any]:
        cfg = self.cfg
        rec = self.recorder
        sim_t = self.clock.now()
        truth = self.scenario.ground_truth() if self.scenario is not None else []

        def ev(kind: str) -> list[dict]:
            return [{"t_s": round(e.t_s, 6), "alarm_t_s": round(e.header.stamp, 6),
                     "position_m": [round(float(x), 6) for x in e.position],
                     "glr": round(e.glr, 3),
                     "jump_n": round(float(e.jump[-1]), 4) if len(e.jump) else None,
                     "distance_px": None if math.isnan(e.distance_px) else round(
                         e.distance_px, 3)}
                    for e in rec.events if e.kind == kind]

        fused, force_only = ev("fused"), ev("force_only")
        match_mm = self.scenario.match_distance_mm if self.scenario is not None else 10.0
        crossings = (actual_crossings(self.scenario, rec.path, self._base_to_world())
                     if self.scenario is not None else None)
        failure = self.scheduler.failure
        arm = self.nodes.get("arm")
        summary: dict[str, Any] = {
            "config": str(self.loaded.path),
            "scenario": self.scenario.name if self.scenario is not None else None,
            "clock": cfg.clock,
            "seed": cfg.seed,
            "duration_s": round(sim_t, 6),
            "ground_truth": truth,
            "detections": fused,
            "force_only_alarms": force_only,
            "evaluation": {
                "match_distance_mm": match_mm,
                "crossing_t_s": crossings,
                "fused": evaluate(fused, truth, match_mm, crossings),
                "force_only": evaluate(force_only, truth, match_mm, crossings),
            },
            "lines": {"detected": sum(1 for m in rec.lines if m.kind == "detected"),
                      "tracked": sum(1 for m in rec.lines if m.kind == "tracked")},
            "nodes": {**{n: node.stats.summary() for n, node in self.nodes.items()},
                      **{n: {"rate_hz": self._rate(n), "remote": True,
                             "cycles": self.remote_nodes.cycles[n] if self.remote_nodes else None}
                         for n in self.remote}},
            "safety": [e.as_dict() for e in arm.safety.events] if arm is not None else [],
            "dropped_payloads": {k: s.malformed for k, s in self.bus.stats().items()
                                 if s.malformed},
            "recording": ({"path": str(self.bag.path), "messages": self.bag.count}
                          if self.bag is not None else None),
            "shutdown": {
                "arm_stopped": bool(getattr(self.nodes.get("arm"), "stopped", False)),
                "laser_off": bool(getattr(self.nodes.get("laser"), "switched_off", False)),
                "errors": self.shutdown_errors,
            },
            "status": ("fault" if failure else "interrupted" if interrupted else "ok"),
            "fault": str(failure) if failure else None,
            "wall_time_s": round(wall_s, 3),
            "real_time_factor": round(sim_t / wall_s, 3) if wall_s > 0 else None,
        }
        return summary


WALL_KEYS = ("wall_time_s", "real_time_factor")
WALL_NODE_KEYS = ("exec_p50_us", "exec_p99_us", "lateness_p50_us", "lateness_p99_us")


def without_wall_times(summary: dict) -> dict:
    """The summary minus the fields that measure wall time (for determinism checks)."""
    s = json.loads(json.dumps(summary))
    for k in WALL_KEYS:
        s.pop(k, None)
    for node in s.get("nodes", {}).values():
        for k in WALL_NODE_KEYS:
            node.pop(k, None)
    s.pop("config", None)
    return s


def write_outputs(run: CellRun, summary: dict, out_dir: Path, plots: bool = True) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [out_dir / "summary.json"]
    written[0].write_text(json.dumps(summary, indent=2) + "\n")
    if run.recorder.wrench:  # the force record, in the format `vfd analyze force` reads
        path = out_dir / "wrench.csv"
        rows = sorted(run.recorder.wrench)
        with path.open("w") as f:
            f.write("t,fx,fy,fz,tx,ty,tz\n")
            f.writelines(",".join(f"{v:.9g}" for v in r) + "\n" for r in rows)
        written.append(path)
    if plots:
        from vfd_hal.runtime.plots import write_plots

        written += write_plots(run, summary, out_dir)
    return written
