"""The supervisor of a wall-clock cell: one process per real-time node, one summary.

`vfd run` with `clock: wall` (and `supervisor.processes: auto | per-node`) runs this in the
main process. It

* owns the bus: a zenoh router on loopback, mutual TLS with the cell's certificates
  (vfd_hal.keys) and access control (vfd_hal.runtime.acl): only the controller can command
  the arm, only the device nodes publish their streams;
* owns the time base: node processes measure their clock offset to it at connect
  (vfd_hal.runtime.timebase) and all stamp with one clock;
* starts the node processes in dependency order — devices first (a simulated world's devices
  share one process), then the detector, then the controller — and waits for each node's
  liveliness token (= configured, activated, ready) before the next; a node that does not
  come up within `supervisor.start_timeout_s` fails the start with its own error;
* announces one start instant; every node runs from it to the end of the run;
* watches: every node's liveliness token, the processes themselves, fatal run events
  (protective stop, e-stop, pre-flight failures, lost features or contact), Ctrl-C/SIGTERM;
* on a lost node: e-stop and laser off at once (the arm's node also stops by itself when its
  controller goes, and the PA-10's own 10 ms watchdog brakes if the arm's process itself
  dies), then stops everything; status `node_lost`;
* tears down (stop message, then SIGTERM, then SIGKILL after `stop_timeout_s`) and writes
  one summary.json from what it recorded on the bus and the nodes' reports.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from vfd_hal import keys
from vfd_hal.config import LoadedConfig
from vfd_hal.errors import ConfigError
from vfd_hal.runtime.acl import SIM_GROUP, access_control
from vfd_hal.runtime.recorder import Recorder
from vfd_hal.runtime.runner import (
    DEVICE_NODES,
    NODE_ORDER,
    SIMULATED,
    Progress,
    _install_signals,
    _restore_signals,
    load_run_scenario,
    run_duration,
)
from vfd_hal.runtime.summary import assemble
from vfd_hal.runtime.timebase import serve_time
from vfd_hal.runtime.worker import START, silence_ns, start_key, stop_key
from vfd_hal.transport import Bus, TransportConfig
from vfd_hal.types import Header, LaserCommand

START_MARGIN_S = 0.2  # the start instant lies this far ahead, so every node hears it first
FAILSAFE_WAIT_S = 1.0  # at most this long for the arm's node to report the e-stop
END_SLACK_NS = 100_000_000  # tokens that go this close to the end: the nodes ending on time


@dataclass
class Proc:
    """One node process."""

    identity: str
    nodes: tuple[str, ...]
    spec_path: Path
    report_path: Path
    log_path: Path
    popen: subprocess.Popen | None = None
    report: dict = field(default_factory=dict)

    def read_report(self) -> dict:
        try:
            self.report = json.loads(self.report_path.read_text())
        except (OSError, ValueError):
            pass
        return self.report

    def log_tail(self, lines: int = 12) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


def plan(loaded: LoadedConfig) -> list[tuple[str, tuple[str, ...]]]:
    """The node processes in start order: (identity, nodes)."""
    devs = loaded.model.devices
    backends = {n: getattr(devs, n).backend for n in DEVICE_NODES}
    out: list[tuple[str, tuple[str, ...]]] = []
    if backends["arm"] in SIMULATED:  # one simulated world: its devices in one process
        world = tuple(n for n in DEVICE_NODES if backends[n] in SIMULATED)
        out.append((SIM_GROUP, world))
        out += [(n, (n,)) for n in DEVICE_NODES if n not in world]
    else:
        if "pybullet" in backends.values():
            raise ConfigError("pybullet devices need the pybullet arm (one physics world)",
                              file=str(loaded.path), key="devices")
        out += [(n, (n,)) for n in DEVICE_NODES]
    # the arm before the controller that commands it; sensors first
    out.sort(key=lambda p: (p[1][-1] == "arm", p[0]))
    out += [("detector", ("detector",)), ("controller", ("controller",))]
    return out


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def node_env(base: Mapping[str, str]) -> dict[str, str]:
    """The environment of a node process: `base` with one thread per numerical library.
    One BLAS thread: a node's small matrices gain nothing from a thread pool, and pool
    threads at normal priority would make a real-time thread wait on them while it holds
    the interpreter lock (measured: an 86 ms stall of the PA-10's sender). One OpenCV thread
    unless `base` sets OPENCV_FOR_THREADS_NUM: its pool splits a 320×240 blur or remap
    across the cores, which gains a node nothing and costs the other nodes' processes CPU
    (measured: the cell light path at 100 frames/s used 1.6× the CPU time with the pool,
    the same wall time per frame)."""
    return {**base, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "OPENCV_FOR_THREADS_NUM": base.get("OPENCV_FOR_THREADS_NUM", "1")}


class Supervisor:
    """Runs a wall-clock cell as one process per real-time node (see the module docstring).

    Exposes what the plots need from a run: `recorder`, `cfg`, `scenario`, `nodes` (empty:
    the nodes live in other processes) and `_base_to_world()`.
    """

    def __init__(self, loaded: LoadedConfig, *, duration_s: float | None = None,
                 progress: bool = True, record: Path | None = None,
                 work_dir: Path | None = None, out_dir: Path | None = None) -> None:
        self.loaded = loaded
        self.cfg = loaded.model
        self.scenario = load_run_scenario(loaded)
        self.duration_s = run_duration(loaded, self.scenario, duration_s)
        self.progress = Progress(enabled=progress)
        self.record_path = record
        # with out_dir, wrench.csv and a partial summary.json are written during the run
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.recorder = Recorder()
        self.nodes: dict = {}
        self.on_built: list = []  # as CellRun.on_built: called once the bus is up
        self._attached: list = []
        self.procs: list[Proc] = []
        self.lost: list[str] = []
        self.failure: str | None = None
        self._stop = threading.Event()
        self._alive: dict[str, str] = {}
        self._alive_lock = threading.Lock()
        self._fatal_seen = threading.Event()
        self._exited: set[str] = set()
        self.work_dir = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="vfd-run-"))
        self.work_dir.mkdir(parents=True, exist_ok=True)
        sup = self.cfg.supervisor
        self.keys_dir = (Path(sup.keys_dir).expanduser() if sup.keys_dir
                         else keys.default_dir(self.cfg.cell))

    def _base_to_world(self) -> np.ndarray:
        T = np.eye(4)
        if self.scenario is not None:
            T[:3, 3] = self.scenario.robot_base_m
        return T

    # -- bus -------------------------------------------------------------------------------
    def _open_bus(self) -> None:
        cell = self.cfg.cell
        if keys.ensure_keys(self.keys_dir, cell):
            print(f"vfd: created the cell's credentials in {self.keys_dir} "
                  "(vfd keys init)", file=sys.stderr)
        sup = self.cfg.supervisor
        listen = sup.listen
        proto, _, rest = listen.partition("/")
        host, _, port = rest.rpartition(":")
        host = host.strip("[]")
        if port == "0":
            listen = f"{proto}/{rest.rpartition(':')[0]}:{free_port()}"
        self.endpoint = listen  # for nodes on other hosts (`vfd node`)
        # the node processes started here connect over loopback, whatever the listen
        # address: a link to another host going down must not cut them off too
        self.local_endpoint = listen if _is_loopback(host) else f"tls/127.0.0.1:{free_port()}"
        if keys.ensure_server_name(self.keys_dir, cell, host):
            print(f"vfd: the supervisor's certificate now also names {host}", file=sys.stderr)
        endpoints = sorted({listen, self.local_endpoint})
        self.bus = Bus(TransportConfig(listen=endpoints, allow_remote=sup.allow_remote),
                       cell=cell, mode="router", accounting=False, lease_ms=sup.link_lease_ms,
                       credential=keys.credential(self.keys_dir, "supervisor"),
                       access_control=access_control(cell, self.cfg.safety.estop_key))
        self._time = serve_time(self.bus.session, cell)
        self.bus.declare_alive("supervisor")
        self.recorder.on_fatal = lambda m: self._fatal_seen.set()
        if self.out_dir is not None:
            from vfd_hal.recording import CsvStream
            from vfd_hal.runtime.runner import WRENCH_COLUMNS

            self.recorder.csv = CsvStream(self.out_dir / "wrench.csv", WRENCH_COLUMNS)
        self.recorder.attach(self.bus, cell)
        self._reports: dict[str, dict] = {}

        def on_report(sample) -> None:
            try:
                rep = json.loads(bytes(sample.payload.to_bytes()))
                self._reports[rep["identity"]] = rep
            except (ValueError, KeyError, TypeError):
                pass

        self.bus.subscribe(f"vfd/{cell}/*/report", None, on_report)
        self._beats: dict[str, int] = {}  # node → monotonic ns of its process's last heartbeat

        def on_beat(sample) -> None:
            self._beats[str(sample.key_expr).split("/")[-2]] = time.monotonic_ns()

        self.bus.subscribe(f"vfd/{cell}/*/heartbeat", None, on_beat)
        beat_pub = self.bus.session.declare_publisher(
            f"vfd/{cell}/supervisor/heartbeat",
            congestion_control=zenoh.CongestionControl.DROP)

        self._quit_beat = threading.Event()

        def heartbeat() -> None:  # the node processes' proof that the supervisor lives
            while not self._quit_beat.wait(0.1):
                try:
                    beat_pub.put(b"\x00")
                except Exception:  # noqa: BLE001 - a closing session
                    return

        self._beating = threading.Thread(target=heartbeat, daemon=True, name="heartbeat")
        self._beating.start()
        self._alive_sub = self.bus.session.liveliness().declare_subscriber(
            f"vfd/{cell}/alive/*", self._on_token, history=True)
        self._start_pub = self.bus.session.declare_publisher(start_key(cell))
        self._stop_pub = self.bus.session.declare_publisher(stop_key(cell))
        self._estop_pub = self.bus.session.declare_publisher(
            f"vfd/{cell}/{self.cfg.safety.estop_key}")
        self._laser_pub = self.bus.publisher(f"vfd/{cell}/laser/cmd", LaserCommand)
        self.bag = None
        if self.record_path is not None:
            from vfd_hal.recording import BagRecorder

            self.bag = BagRecorder(self.bus.session, cell, self.record_path, config=self.loaded)

    def _on_token(self, sample) -> None:
        import zenoh

        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._alive_lock:
            if sample.kind != zenoh.SampleKind.DELETE:
                self._alive[node] = "alive"
                return
            if self._alive.get(node) != "alive" or self._ending():
                return
            self._alive[node] = "checking"
        threading.Thread(target=self._confirm_lost, args=(node, str(sample.key_expr)),
                         daemon=True).start()

    def _confirm_lost(self, node: str, key: str) -> None:
        """A token's DELETE, confirmed by a liveliness query (routers may flap tokens)."""
        gone = not self.bus.token_alive(key, timeout_s=0.5)
        with self._alive_lock:
            if self._alive.get(node) != "checking":
                return
            self._alive[node] = "lost" if gone else "alive"
        if gone and not self._ending():
            fault = self._fault_of(node)
            if fault is not None:  # its process failed and said why: that is the run's end
                self.failure = fault
            else:
                self.lost.append(f"node {node}: its liveliness token went away")
            self._fail_safe(f"node {node} lost")

    def _fault_of(self, node: str) -> str | None:
        """The fault a node's process reported, if it did (its report is written before its
        session closes, so it is there when its token goes)."""
        return next((f for p in self.procs if node in p.nodes
                     if (f := self._proc_fault(p)) is not None), None)

    def _proc_fault(self, p: Proc) -> str | None:
        """`node process NAME: reason` if the process reported a fault (file, or over the
        bus for an external one), else None."""
        rep = p.read_report() or self._reports.get(p.identity, {})
        return f"node process {p.identity}: {rep.get('reason')}" \
            if rep.get("status") == "fault" else None

    def _ending(self) -> bool:
        """The run is over (stopped, a node's fatal event, or at its end: the nodes stop by
        themselves). Tokens that go then are the teardown's, not lost nodes (counted as
        lost, they masked a fatal event's status with `node_lost`)."""
        end = getattr(self, "_end_ns", None)
        return (self._stop.is_set() or self._fatal_seen.is_set()
                or (end is not None and time.monotonic_ns() >= end - END_SLACK_NS))

    def _fail_safe(self, why: str) -> None:
        """E-stop and laser off now; the run stops right after."""
        self._failsafe = True
        try:
            self._estop_pub.put(why.encode())
            self._laser_pub.put(LaserCommand(False, Header(self._now(), 0, "supervisor")))
        except Exception:  # noqa: BLE001 - the stop below happens anyway
            pass
        self._stop.set()

    def _now(self) -> float:
        return (time.monotonic_ns() - getattr(self, "_t0_ns", time.monotonic_ns())) * 1e-9

    # -- processes -------------------------------------------------------------------------
    def _spawn(self, identity: str, nodes: tuple[str, ...]) -> Proc:
        d = self.work_dir
        proc = Proc(identity, nodes, d / f"{identity}.spec.json", d / f"{identity}.report.json",
                    d / f"{identity}.log")
        spec = {"config": str(self.loaded.path), "nodes": list(nodes), "identity": identity,
                "connect": self.local_endpoint, "keys_dir": str(self.keys_dir),
                "report": str(proc.report_path), "duration_s": self.duration_s}
        proc.spec_path.write_text(json.dumps(spec))
        log = proc.log_path.open("wb")
        proc.popen = subprocess.Popen(
            [sys.executable, "-m", "vfd_hal.runtime.worker", str(proc.spec_path)],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=node_env(os.environ),
            start_new_session=True)  # Ctrl-C reaches the supervisor, which stops them
        log.close()
        self.procs.append(proc)
        return proc

    def _external(self, identity: str, nodes: tuple[str, ...]) -> Proc:
        """A node process started elsewhere (`vfd node`, another host): only waited for."""
        d = self.work_dir
        proc = Proc(identity, nodes, d / f"{identity}.spec.json", d / f"{identity}.report.json",
                    d / f"{identity}.log")
        print(f"vfd: waiting for node(s) {', '.join(nodes)}: start them with `vfd node "
              f"{self.loaded.path} {' '.join(nodes)} --connect {self.endpoint}`",
              file=sys.stderr)
        self.procs.append(proc)
        return proc

    def _wait_ready(self, proc: Proc) -> None:
        deadline = time.monotonic() + self.cfg.supervisor.start_timeout_s
        while True:
            with self._alive_lock:
                ready = all(self._alive.get(n) == "alive" for n in proc.nodes)
            if ready:
                return
            code = proc.popen.poll() if proc.popen is not None else None
            if code is not None or time.monotonic() > deadline or self._stop.is_set():
                rep = proc.read_report()
                why = rep.get("reason") or (
                    f"exited with code {code}" if code is not None else
                    f"not up within {self.cfg.supervisor.start_timeout_s:g} s")
                status = rep.get("status") if rep.get("status") not in (None, "starting",
                                                                        "ready") else None
                tail = proc.log_tail()
                raise _StartFailed(status or "fault",
                                   f"node process {proc.identity} ({', '.join(proc.nodes)}): "
                                   f"{why}" + (f"\n{tail}" if tail and not rep else ""))
            time.sleep(0.02)

    def _await_arm_stop(self) -> None:
        """After a fail-safe e-stop, give the arm's node the time to act on it (it reports
        the latched stop as a run event) before the processes are told to end."""
        if not getattr(self, "_failsafe", False) or not hasattr(self, "_t0_ns"):
            return
        deadline = time.monotonic() + FAILSAFE_WAIT_S
        while time.monotonic() < deadline:
            with self.recorder.lock:
                if any(e["source"] == "arm" and e["kind"] in ("estop", "node_lost")
                       for e in self.recorder.run_events):
                    return
            if all(p.popen is not None and p.popen.poll() is not None
                   for p in self.procs if "arm" in p.nodes):
                return  # the arm's process is gone: its controller's own watchdog brakes
            time.sleep(0.005)

    def _stop_all(self) -> None:
        self._await_arm_stop()
        try:
            self._stop_pub.put(b"stop")
        except Exception:  # noqa: BLE001
            pass
        deadline = time.monotonic() + self.cfg.supervisor.stop_timeout_s
        # the controller first (no more commands), the arm and the laser last safe... all
        # nodes stop on the message; escalate for any that does not exit
        for sig_wait in (deadline, deadline + 2.0):
            for p in self.procs:
                if p.popen is None or p.popen.poll() is not None:
                    continue
                try:
                    p.popen.wait(max(0.0, sig_wait - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.popen.terminate() if sig_wait == deadline else p.popen.kill()
        for p in self.procs:
            if p.popen is not None and p.popen.poll() is None:
                p.popen.kill()
                p.popen.wait(5.0)

    # -- the run ---------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        wall0 = time.perf_counter()
        interrupted = False
        previous = {}

        def on_signal(signum, frame) -> None:
            nonlocal interrupted
            interrupted = True
            self._stop.set()

        self._open_bus()
        checkpoints = None
        if self.out_dir is not None:
            from vfd_hal.recording import Checkpoints

            checkpoints = Checkpoints([lambda: self._write_partial(wall0)]
                                      + ([self.recorder.csv.flush] if self.recorder.csv
                                         else []))
        for hook in self.on_built:
            if (attached := hook(self)) is not None:
                self._attached.append(attached)
        try:
            previous = _install_signals(on_signal)
            try:
                external = set(self.cfg.supervisor.external)
                for identity, nodes in plan(self.loaded):
                    if external & set(nodes):
                        if not external >= set(nodes):
                            raise _StartFailed("config", f"nodes {', '.join(nodes)} share one "
                                               "process: make all of them external or none")
                        self._wait_ready(self._external(identity, nodes))
                    else:
                        self._wait_ready(self._spawn(identity, nodes))
            except _StartFailed as exc:
                self.failure = exc.reason
                self._start_status = exc.status
            else:
                self._t0_ns = time.monotonic_ns() + int(START_MARGIN_S * 1e9)
                self._end_ns = self._t0_ns + int(self.duration_s * 1e9)
                self._start_pub.put(START.pack(self._t0_ns, int(self.duration_s * 1e9)))
                self._watch()
        finally:
            if checkpoints is not None:
                checkpoints.stop()
            self._stop_all()
            _restore_signals(previous)
            self.progress.done()
        time.sleep(0.2 if any(p.popen is None for p in self.procs) else 0.0)
        for p in self.procs:
            if not p.read_report() and p.identity in self._reports:
                p.report = self._reports[p.identity]  # an external node's, over the bus
        wall = time.perf_counter() - wall0
        if self.bag is not None:
            self.bag.close()
        for a in self._attached:
            a.close()
        summary = self.summary(wall, interrupted)
        self._quit_beat.set()  # no thread may use the session once it closes (pyo3 aborts)
        self._beating.join(2.0)
        self.bus.close()
        return summary

    def _check_heartbeats(self, now: int) -> None:
        """A node process whose heartbeat stopped (a cut link, a frozen process) is lost,
        even while its liveliness token has not gone yet (zenoh keeps a link with traffic
        queued on it open until its lease, and longer)."""
        limit = int(self.cfg.supervisor.heartbeat_timeout_s * 1e9)
        heard = list(self._beats.values())  # our own heartbeat among them: see silence_ns
        for p in self.procs:
            beat = self._beats.get(p.nodes[0])
            if beat is None or p.identity in self._exited:
                continue
            silent = silence_ns(beat, heard, now)
            if silent > limit:
                self._exited.add(p.identity)
                self.lost.append(f"node {', '.join(p.nodes)}: no heartbeat from its process "
                                 f"for {silent / 1e9:.1f} s (link down or process "
                                 "frozen)")
                self._fail_safe(f"{p.identity} silent")

    def _write_partial(self, wall0: float) -> None:
        """summary.json as the run stands, status `running` (what a killed run leaves)."""
        from vfd_hal.recording import write_json_atomic

        s = self.summary(time.perf_counter() - wall0, False)
        s.update(status="running", reason=None, fault=None, exit_code=None)
        write_json_atomic(self.out_dir / "summary.json", s)

    def _watch(self) -> None:
        end = self._end_ns
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now >= end + int(self.cfg.supervisor.stop_timeout_s * 1e9):
                break  # every node should have ended by itself at `end`
            if now >= end and all(p.popen is None or p.popen.poll() is not None
                                  for p in self.procs):
                break
            if self._fatal_seen.is_set():
                break
            self._check_heartbeats(now)
            for p in self.procs:
                code = p.popen.poll() if p.popen is not None else None
                # the clock read after the poll: an exit seen late is never judged early
                if (code is not None and time.monotonic_ns() < end
                        and p.identity not in self._exited):
                    self._exited.add(p.identity)
                    fault = self._proc_fault(p)
                    if fault is not None:
                        self.failure = fault
                        self._fail_safe(fault)
                    elif not any(f"node {n}:" in x for n in p.nodes for x in self.lost):
                        self.lost.append(f"node process {p.identity} exited (code {code})")
                        self._fail_safe(f"{p.identity} exited")
            self.progress(max(0.0, (now - self._t0_ns) * 1e-9), self.duration_s)
            self._stop.wait(0.02)

    def summary(self, wall_s: float, interrupted: bool) -> dict[str, Any]:
        nodes: dict[str, dict] = {}
        processes: dict[str, dict] = {}
        safety: list[dict] = []
        dropped: dict[str, Any] = {}
        shutdown = {"arm_stopped": False, "laser_off": False, "errors": []}
        for p in self.procs:
            rep = p.report
            nodes.update(rep.get("nodes_figures", {}))
            processes[p.identity] = {
                "nodes": list(p.nodes), "pid": p.popen.pid if p.popen else None,
                "exit_code": p.popen.returncode if p.popen else None,
                "status": rep.get("status"), "reason": rep.get("reason"),
                "clock": rep.get("clock"), "realtime": rep.get("realtime")}
            safety += rep.get("safety", [])
            for k, v in rep.get("dropped", {}).items():
                dropped[f"{p.identity}:{k}"] = v
            sd = rep.get("shutdown", {})
            shutdown["arm_stopped"] |= bool(sd.get("arm_stopped"))
            shutdown["laser_off"] |= bool(sd.get("laser_off"))
            shutdown["errors"] += [f"{p.identity}: {e}" for e in sd.get("errors", [])]
        for k, v in self.bus.dropped().items():
            dropped[f"supervisor:{k}"] = v
        t_end = self._now() if hasattr(self, "_t0_ns") else 0.0
        status_failure = self.failure
        summary = assemble(
            config=str(self.loaded.path), cfg=self.cfg, scenario=self.scenario,
            rec=self.recorder, duration_s=max(0.0, min(t_end, self.duration_s)),
            wall_s=wall_s, nodes=nodes, safety=safety, dropped=dropped,
            recording=({"path": str(self.bag.path), "messages": self.bag.count}
                       if self.bag is not None else None),
            shutdown=shutdown, failure=status_failure, lost=self.lost,
            interrupted=interrupted, controller_ran=hasattr(self, "_t0_ns"),
            extra={"processes": processes})
        start_status = getattr(self, "_start_status", None)
        if start_status not in (None, "fault") and summary["status"] == "fault":
            from vfd_hal.runtime.status import exit_code

            summary["status"], summary["exit_code"] = start_status, exit_code(start_status)
        return summary


class _StartFailed(Exception):
    def __init__(self, status: str, reason: str) -> None:
        super().__init__(reason)
        self.status, self.reason = status, reason


def use_supervisor(loaded: LoadedConfig, node: str | None, remote: tuple[str, ...]) -> bool:
    """Whether `vfd run` should supervise node processes for this config."""
    if node is not None or remote:
        return False
    mode = loaded.model.supervisor.processes
    if mode == "one":
        return False
    if mode == "per-node" and loaded.model.clock == "sim":
        raise ConfigError("supervisor.processes: per-node needs clock: wall (the sim clock "
                          "runs lockstep in one process; split it with --node/--remote)",
                          file=str(loaded.path), key="supervisor.processes")
    return loaded.model.clock == "wall"


__all__ = ["NODE_ORDER", "Supervisor", "plan", "use_supervisor"]
