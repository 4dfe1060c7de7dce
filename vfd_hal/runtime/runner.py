"""`vfd run`: build the nodes of a cell from a config, run them, score the run.

`CellRun` hosts nodes in this process, all of them by default, every node on one zenoh
session, talking through zenoh all the same. It is also the building block of the other
arrangements:

* lockstep split (`vfd run --node NAME` / `--remote NAME`): a coordinator hosts every node
  but NAME and ticks it over zenoh (`vfd_hal.runtime.distributed`);
* supervised wall-clock runs (`clock: wall`): the supervisor (`vfd_hal.runtime.supervisor`)
  starts one process per real-time node; each hosts its node(s) in a `CellRun`
  (`vfd_hal.runtime.worker`).

Where a hosted device node depends on a node in another process, it watches that node's
liveliness token: the arm stops (latched) when its controller goes, the laser goes off
when the detector goes.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from vfd_hal import registry
from vfd_hal.config import LoadedConfig
from vfd_hal.device import DeviceContext
from vfd_hal.emulation import emulates
from vfd_hal.errors import ConfigError
from vfd_hal.runtime.app_nodes import ControllerNode, DetectorNode
from vfd_hal.runtime.clock import SimClock, WallClock
from vfd_hal.runtime.device_nodes import ArmNode, CameraNode, FtNode, LaserNode
from vfd_hal.runtime.distributed import PeerLost
from vfd_hal.runtime.node import Node
from vfd_hal.runtime.recorder import Recorder
from vfd_hal.runtime.safety import ArmSafety
from vfd_hal.runtime.scheduler import Scheduler
from vfd_hal.runtime.summary import (  # noqa: F401 - write_outputs, without_wall_times: API
    assemble,
    without_wall_times,
    write_json_atomic,
    write_outputs,
)
from vfd_hal.transport import Bus

# Order of the nodes within one lockstep tick: sensors, then their consumers, then the arm.
NODE_ORDER = ("ft", "camera", "laser", "detector", "controller", "arm")
DEVICE_NODES = ("ft", "camera", "laser", "arm")
SIMULATED = ("mock", "pybullet")
BARRIER_TIMEOUT_S = 5.0
# a hosted device node watches the node it takes orders from, when that one is elsewhere
WATCHES = {"arm": "controller", "laser": "detector"}


class Progress:
    """One status line on a terminal (rewritten in place), else a line every 10 %."""

    def __init__(self, stream=None, enabled: bool = True) -> None:
        # sys.stderr of the moment, not of the import (a test's capture may have replaced it
        # and closed the one of then: isatty() on it raised, even with progress off)
        stream = sys.stderr if stream is None else stream
        self.stream, self.enabled = stream, enabled
        self.tty = enabled and stream.isatty()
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


def run_duration(loaded: LoadedConfig, scenario, duration_s: float | None) -> float:
    """--duration, else the config's duration_s, else the task's (or scenario's) path plus
    0.5 s."""
    if duration_s is None:
        duration_s = loaded.model.duration_s
    if duration_s is None:
        task = loaded.model.task
        if task is None and scenario is None:
            raise ConfigError("no duration: give --duration or `duration_s:`, a scenario "
                              "or a task", file=str(loaded.path))
        duration_s = round((task.task().duration_s if task is not None
                            else scenario.path_duration_s) + 0.5, 3)
    return float(duration_s)


def load_run_scenario(loaded: LoadedConfig):
    if loaded.scenario_path is None:
        return None
    from vfd_hal.scenario import load_scenario

    return load_scenario(loaded.scenario_path)


class CellRun:
    """The nodes of a cell hosted in this process: devices, nodes, bus, scheduler."""

    def __init__(self, loaded: LoadedConfig, *, duration_s: float | None = None,
                 only_node: str | None = None, remote: tuple[str, ...] = (),
                 hosted: tuple[str, ...] | None = None,
                 progress: bool = True, listen: list[str] | None = None,
                 connect: list[str] | None = None, record: Path | None = None,
                 clock: SimClock | WallClock | None = None,
                 secure: dict[str, Any] | None = None, bus: Bus | None = None,
                 worker: bool = False, out_dir: Path | None = None) -> None:
        self.loaded = loaded
        cfg = self.cfg = loaded.model
        self.scenario = load_run_scenario(loaded)
        self.duration_s = run_duration(loaded, self.scenario, duration_s)
        if clock is None:
            clock = SimClock() if cfg.clock == "sim" else WallClock()
        self.clock = clock
        for name in (only_node,) + tuple(remote) + tuple(hosted or ()):
            if name is not None and name not in NODE_ORDER:
                raise ConfigError(f"unknown node {name!r}; nodes: {', '.join(NODE_ORDER)}")
        self.only_node, self.remote = only_node, tuple(remote)
        if hosted is None:
            hosted = (only_node,) if only_node else tuple(n for n in NODE_ORDER
                                                          if n not in self.remote)
        self.hosted = tuple(n for n in NODE_ORDER if n in hosted)
        self._check_split()
        self.transport = self._transport(listen, connect)
        self.secure = secure or {}
        self.record_path = record
        # with out_dir, wrench.csv and a partial summary.json are written during the run
        # (a run that dies keeps them); write_outputs then completes them
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.stop_signal: str | None = None
        self.bag = None
        self.recorder = Recorder()
        self.progress = Progress(enabled=progress)
        self.bus: Bus | None = bus
        self.worker = worker  # a supervised node process: no recorder, no summary
        self.nodes: dict[str, Node] = {}
        self.scheduler: Scheduler | None = None
        self.lost: list[str] = []
        self.shutdown_errors: list[str] = []
        self.remote_nodes = None
        # called with this run once it is built, before the first step (e.g. a live view);
        # each may return an object whose close() is called once the run has stopped
        self.on_built: list = []
        self._attached: list = []

    @property
    def split(self) -> bool:
        """Some nodes of the cell run in other processes."""
        return len(self.hosted) < len(NODE_ORDER)

    def _check_split(self) -> None:
        if not self.split:
            return
        backends = {n: getattr(self.cfg.devices, n).backend for n in DEVICE_NODES}
        world = [n for n in DEVICE_NODES if backends[n] in SIMULATED]
        if backends["arm"] in SIMULATED:
            here = [n for n in world if n in self.hosted]
            if here and len(here) != len(world):
                raise ConfigError(
                    f"nodes {', '.join(world)} use simulated backends that share one "
                    f"simulated world (the simulated arm's): they must run in one process "
                    f"(split the detector or the controller instead)")
        if "pybullet" in backends.values() and backends["arm"] != "pybullet":
            raise ConfigError("pybullet devices need the pybullet arm in the same process")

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
            option = {"listen": "--listen", "connect": "--connect"}.get(
                str(err["loc"][0]) if err["loc"] else "", "transport")
            raise ConfigError(f"{option}: {err['msg'].removeprefix('Value error, ')}",
                              file=str(self.loaded.path)) from None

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

    def _rate(self, name: str) -> float:
        if name == "detector":
            return self.cfg.detector.rate_hz
        if name == "controller":
            return self.cfg.controller.rate_hz
        return getattr(self.cfg.devices, name).rate_hz

    def build(self) -> None:
        cfg = self.cfg
        self.context = DeviceContext(clock=self.clock.now, scenario=self.scenario,
                                     base_dir=self.loaded.base_dir, seed=cfg.seed)
        if self.bus is None:
            self.bus = Bus(self.transport, cell=cfg.cell, **self.secure,
                           accounting=isinstance(self.clock, SimClock))  # lockstep barrier
        if self.split:
            self._remote_state()
        if (self.scenario is not None and any(n in DEVICE_NODES for n in self.hosted)
                and any(emulates(p) for p in self.loaded.device_params.values())):
            # the emulators of the real drivers are fed by the scenario's models; a process
            # hosting only the (mock) camera needs the plant too: it wires the mock world to
            # the arm's joints and the laser's state from the bus (else it renders a frozen
            # scene without rings)
            registry.load_plant("hil")(self.context, self.loaded.device_params)
        c = cfg.cell
        devs = cfg.devices
        made: dict[str, Node] = {}
        for name in DEVICE_NODES:
            if name not in self.hosted:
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
        if "detector" in self.hosted:
            made["detector"] = DetectorNode(c, cfg.detector, self._task(), devs.camera.rate_hz,
                                            cfg.controller.feature_threshold,
                                            self.loaded.geometry, cfg.health)
        if "controller" in self.hosted:
            made["controller"] = ControllerNode(c, cfg.controller, self._task(),
                                                self.loaded.geometry, cfg.health)
        self.nodes = {n: made[n] for n in NODE_ORDER if n in made}
        for node in self.nodes.values():
            node.setup(self.bus, self.clock)
        if self.split:
            for name, node in self.nodes.items():
                boss = WATCHES.get(name)
                if boss is not None and boss not in self.hosted:
                    node.watch(boss)
        if self.record_path is not None:
            from vfd_hal.recording import BagRecorder

            self.bag = BagRecorder(self.bus.session, c, self.record_path, config=self.loaded)
        if self.only_node is None and not self.worker:
            if self.out_dir is not None:
                from vfd_hal.recording import CsvStream

                self.recorder.csv = CsvStream(self.out_dir / "wrench.csv", WRENCH_COLUMNS)
            self.recorder.on_fatal = lambda m: self.request_stop()
            self.recorder.attach(self.bus, c)
        if self.remote and isinstance(self.clock, SimClock):
            from vfd_hal.runtime.distributed import RemoteNodes

            self.remote_nodes = RemoteNodes(self.bus, c, self.remote)

    def _remote_state(self) -> None:
        """What the hosted simulated devices' world needs from devices hosted elsewhere:
        the arm's joints (`arm/state`) and whether the laser emits (`laser/state`). A
        simulated camera in its own process renders the scene the arm's process moves."""
        from vfd_hal.transport import key
        from vfd_hal.types import JointState, LaserState

        latest: dict[str, Any] = {}
        if "arm" not in self.hosted:
            self.bus.subscribe(key(self.cfg.cell, "arm", "state"), JointState,
                               lambda m: latest.__setitem__("arm", m))

            def joints():
                m = latest.get("arm")
                return None if m is None else (m.position.copy(), m.velocity.copy())

            self.context.shared["pa10.joints"] = joints
        if "laser" not in self.hosted:
            self.bus.subscribe(key(self.cfg.cell, "laser", "state"), LaserState,
                               lambda m: latest.__setitem__("laser", m))
            self.context.shared["laser.on"] = lambda: bool(
                latest["laser"].on) if "laser" in latest else False

    def start_devices(self) -> None:
        """Configure and activate the hosted devices, then declare the hosted nodes alive
        (a liveliness token means: up and ready)."""
        for node in self.nodes.values():
            start = getattr(node, "start_device", None)
            if start is not None:
                start()
        if self.only_node is None:
            for node in self.nodes.values():
                self.bus.declare_alive(node.name)

    def request_stop(self) -> None:
        if self.scheduler is not None:
            self.scheduler.request_stop()
        else:
            self._stop_early = True

    # -- running ---------------------------------------------------------------------------
    def _barrier(self) -> None:
        if not self.bus.wait_delivered(BARRIER_TIMEOUT_S):
            raise PeerLost(f"lockstep: {self.bus.pending()} message(s) not delivered "
                           f"within {BARRIER_TIMEOUT_S} s")

    def make_scheduler(self) -> Scheduler:
        remote = self.remote_nodes
        sched = Scheduler(list(self.nodes.values()), self.clock, barrier=self._barrier,
                          remote={n: self._rate(n) for n in self.remote} if remote else None,
                          remote_step=remote.step if remote else None,
                          progress=self.progress if self.only_node is None else None)
        if getattr(self, "_stop_early", False):
            sched.request_stop()
        for node in self.nodes.values():
            node.run_end_s = self.duration_s
        self.scheduler = sched
        return sched

    def run(self) -> dict[str, Any]:
        """Run to the end (or a stop) and return the summary."""
        try:
            self.build()
            for hook in self.on_built:
                if (attached := hook(self)) is not None:
                    self._attached.append(attached)
        except BaseException:
            self._close_attached()
            if self.bus is not None:
                self.bus.close()
            raise
        sched = self.make_scheduler()
        interrupted = False
        wall0 = time.perf_counter()

        def on_signal(signum, frame) -> None:
            nonlocal interrupted
            interrupted = True
            self.stop_signal = signal.Signals(signum).name
            sched.request_stop()

        previous = _install_signals(on_signal)
        remote = self.remote_nodes
        checkpoints = None
        if self.out_dir is not None and self.only_node is None:
            from vfd_hal.recording import Checkpoints

            checkpoints = Checkpoints([lambda: self._write_partial(wall0)]
                                      + ([self.recorder.csv.flush] if self.recorder.csv
                                         else []))
        try:
            self.start_devices()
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
        except PeerLost as exc:  # a lost peer: stop safely, then report
            self.lost.append(str(exc))
        finally:
            if checkpoints is not None:
                checkpoints.stop()
            self.shutdown()
            _restore_signals(previous)
            self.progress.done()
        wall = time.perf_counter() - wall0
        if self.bag is not None:
            self.bag.close()
        self._close_attached()
        summary = self.summary(wall, interrupted)
        self.bus.close()
        return summary

    def _write_partial(self, wall0: float) -> None:
        """summary.json as the run stands, status `running` (what a killed run leaves)."""
        s = self.summary(time.perf_counter() - wall0, False)
        s.update(status="running", reason=None, fault=None, exit_code=None)
        write_json_atomic(self.out_dir / "summary.json", s)

    def _close_attached(self) -> None:
        for a in self._attached:
            a.close()
        self._attached = []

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
    def node_figures(self) -> dict[str, dict]:
        out = {n: node.stats.summary() for n, node in self.nodes.items()}
        for n in self.remote:
            out[n] = {"rate_hz": self._rate(n), "remote": True,
                      "cycles": self.remote_nodes.cycles[n] if self.remote_nodes else None}
        return out

    def shutdown_report(self) -> dict:
        return {
            "arm_stopped": bool(getattr(self.nodes.get("arm"), "stopped", False)),
            "laser_off": bool(getattr(self.nodes.get("laser"), "switched_off", False)),
            "errors": self.shutdown_errors,
        }

    def dropped(self) -> dict[str, Any]:
        return self.bus.dropped() if self.bus is not None else {}

    def summary(self, wall_s: float, interrupted: bool) -> dict[str, Any]:
        failure = self.scheduler.failure if self.scheduler is not None else None
        arm = self.nodes.get("arm")
        return assemble(
            config=str(self.loaded.path), cfg=self.cfg, scenario=self.scenario,
            rec=self.recorder, duration_s=self.clock.now(), wall_s=wall_s,
            nodes=self.node_figures(),
            safety=[e.as_dict() for e in arm.safety.events] if arm is not None else [],
            dropped=self.dropped(),
            recording=({"path": str(self.bag.path), "messages": self.bag.count}
                       if self.bag is not None else None),
            shutdown=self.shutdown_report(),
            failure=str(failure) if failure else None, lost=self.lost,
            interrupted=interrupted,
            controller_ran="controller" in self.nodes or "controller" in self.remote,
            extra={"signal": self.stop_signal})


WRENCH_COLUMNS = ("t", "fx", "fy", "fz", "tx", "ty", "tz")
STOP_SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None),
                                 getattr(signal, "SIGQUIT", None)) if s is not None)


def _install_signals(handler) -> dict:
    """Every signal that can be caught → the same orderly stop (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for sig in STOP_SIGNALS:
        previous[sig] = signal.getsignal(sig)
        signal.signal(sig, handler)
    return previous


def _restore_signals(previous: dict) -> None:
    for sig, h in previous.items():
        signal.signal(sig, h)
