"""A supervised node process: `python -m vfd_hal.runtime.worker SPEC.json`.

Started by the supervisor (vfd_hal.runtime.supervisor) for one real-time node (or for the
devices of one simulated world). In order:

1. the node's real-time settings (affinity, SCHED_FIFO, memory lock), first of all, so that
   every thread made afterwards inherits them;
2. connect to the supervisor's router over mutual TLS with this process's identity;
3. measure the clock offset to the supervisor (vfd_hal.runtime.timebase): refuse to start
   (status `clock`) if it cannot be bounded;
4. build the node(s), configure and activate the devices, declare the liveliness tokens
   (= ready);
5. wait for the supervisor's start instant, run on the wall clock until the end of the run,
   a stop from the supervisor, SIGTERM/SIGINT, or the loss of the supervisor itself
   (a cell never runs unsupervised);
6. stop safely (arm first, laser off) and write the report (JSON) the supervisor merges
   into summary.json.

The spec (JSON): config, nodes, identity, connect, keys_dir, report, duration_s.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

HEARTBEAT_S = 0.1
SWITCH_INTERVAL_S = 5e-5  # see Scheduler.run_wall: few threads, request/reply drivers
START = struct.Struct("<qq")  # the start instant (supervisor clock, ns), the duration (ns)


def silence_ns(last_ns: int, heard_ns, now_ns: int) -> int:
    """How long a peer has been silent, as this process can judge it: from the peer's last
    heartbeat to the latest heartbeat this process heard from anyone, its own included (a
    local put, delivered through the same subscription), not to `now_ns`. A process starved
    of CPU, beside hogs on a shared core, hears nobody for a while, itself included, and so
    judges nobody lost until it runs again; a cut link or a frozen peer still shows, as the
    others (or this process itself) go on being heard."""
    return min(now_ns, max(heard_ns, default=now_ns)) - last_ns


def start_key(cell: str) -> str:
    return f"vfd/{cell}/supervisor/start"


def stop_key(cell: str) -> str:
    return f"vfd/{cell}/supervisor/stop"


def _report(path: Path, data: dict) -> None:
    from vfd_hal.runtime.summary import write_json_atomic

    write_json_atomic(path, data)


def run(spec: dict[str, Any]) -> int:
    import zenoh

    from vfd_hal import keys
    from vfd_hal.config import load_config
    from vfd_hal.runtime import realtime
    from vfd_hal.runtime.clock import WallClock
    from vfd_hal.runtime.runner import CellRun, _install_signals, _restore_signals
    from vfd_hal.runtime.status import exit_code
    from vfd_hal.runtime.timebase import ClockSyncError, measure_offset
    from vfd_hal.transport import Bus, TransportConfig, alive_key

    report_path = Path(spec["report"])
    nodes = tuple(spec["nodes"])
    report: dict[str, Any] = {"nodes": list(nodes), "identity": spec["identity"],
                              "status": "starting", "reason": None}
    loaded = load_config(spec["config"])
    cfg = loaded.model
    cell = cfg.cell
    cred = keys.credential(Path(spec["keys_dir"]), spec["identity"])
    # real-time settings first: every thread made from here on (zenoh's own, the drivers',
    # the nodes') inherits them, so none of them can hold the interpreter lock at a lower
    # priority than the others wait with (priority inversion)
    rt = _realtime_of(cfg, nodes)
    report["realtime"] = realtime.apply(rt)
    sup = cfg.supervisor
    bus = Bus(TransportConfig(mode="client", connect=[spec["connect"]],
                              allow_remote=sup.allow_remote), cell=cell,
              credential=cred, accounting=False,  # wall clock: no lockstep barrier
              lease_ms=sup.link_lease_ms)
    stop = threading.Event()
    sup_alive = {"seen": False, "lost": False}

    def on_supervisor(sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.DELETE:
            if sup_alive["seen"] and not stop.is_set():
                threading.Thread(target=confirm_lost, daemon=True).start()
        else:
            sup_alive["seen"] = True

    def confirm_lost() -> None:
        time.sleep(0.2)  # a router may flap its tokens: ask whether it is really gone
        if stop.is_set() or bus.token_alive(alive_key(cell, "supervisor")):
            return
        sup_alive["lost"] = True
        print(f"vfd node {spec['identity']}: the supervisor went away", file=sys.stderr,
              flush=True)
        stop.set()

    liveliness = bus.session.liveliness().declare_subscriber(  # noqa: F841 - kept alive
        alive_key(cell, "supervisor"), on_supervisor, history=True)
    start_ns: list[int] = []
    started = threading.Event()

    def on_start(sample) -> None:
        start_ns.extend(START.unpack(sample.payload.to_bytes()[:START.size]))
        started.set()

    bus.subscribe(start_key(cell), None, on_start)
    def on_stop(sample) -> None:
        print(f"vfd node {spec['identity']}: stop from the supervisor", file=sys.stderr,
              flush=True)
        stop.set()

    bus.subscribe(stop_key(cell), None, on_stop)
    beat_pub = bus.session.declare_publisher(
        f"vfd/{cell}/{nodes[0]}/heartbeat", congestion_control=zenoh.CongestionControl.DROP)

    beats = {"supervisor": time.monotonic_ns()}  # sender → when its last heartbeat came

    def on_beat(sample) -> None:
        beats[str(sample.key_expr).split("/")[-2]] = time.monotonic_ns()

    bus.subscribe(f"vfd/{cell}/*/heartbeat", None, on_beat)  # ours too: see silence_ns

    quit_beat = threading.Event()

    def heartbeat() -> None:
        """Ours, the supervisor's proof that this process and its link are alive; and
        theirs: a supervisor silent for longer than its timeout (a cut link) is gone."""
        while not quit_beat.wait(HEARTBEAT_S):
            try:
                beat_pub.put(START.pack(time.monotonic_ns(), 0)[:8])
            except Exception:  # noqa: BLE001 - a closing session
                return
            silent = silence_ns(beats["supervisor"], list(beats.values()),
                                time.monotonic_ns())
            if silent > sup.heartbeat_timeout_s * 1e9:
                sup_alive["lost"] = True
                print(f"vfd node {spec['identity']}: no heartbeat from the supervisor for "
                      f"{sup.heartbeat_timeout_s:g} s", file=sys.stderr, flush=True)
                stop.set()
                return

    beating = threading.Thread(target=heartbeat, daemon=True, name="heartbeat")
    cellrun = None
    try:
        try:
            offset = measure_offset(bus.session, cell,
                                    max_uncertainty_ms=cfg.supervisor.max_clock_skew_ms)
        except ClockSyncError as exc:
            report.update(status="clock", reason=str(exc))
            return exit_code("clock")
        report["clock"] = offset.as_dict()
        clock = WallClock(offset_ns=offset.offset_ns)
        cellrun = CellRun(loaded, duration_s=spec.get("duration_s"), hosted=nodes,
                          progress=False, clock=clock, bus=bus, worker=True)
        cellrun.build()
        cellrun.start_devices()  # configured, activated, tokens declared: ready
        beating.start()
        report["status"] = "ready"
        _report(report_path, report)
        while not started.wait(0.05):
            if stop.is_set():
                report.update(status="interrupted", reason="stopped before the start")
                return exit_code("interrupted")
        clock.set_epoch(start_ns[0])
        cellrun.duration_s = start_ns[1] * 1e-9  # the supervisor's (it may be elsewhere)
        sched = cellrun.make_scheduler()
        threading.Thread(target=lambda: (stop.wait(), sched.request_stop()),
                         daemon=True, name="stop-watch").start()

        def on_signal(signum, frame) -> None:
            report["signal"] = signum
            sched.request_stop()

        previous = _install_signals(on_signal)
        try:
            delay = (start_ns[0] - (time.monotonic_ns() + offset.offset_ns)) * 1e-9
            if delay > 0:
                time.sleep(delay)
            realtime.enter_hot_loop(rt)
            sched.run_wall(cellrun.duration_s, switch_interval_s=SWITCH_INTERVAL_S)
        finally:
            _restore_signals(previous)
        failure = sched.failure
        if failure is not None:
            report.update(status="fault", reason=str(failure),
                          traceback=sched.format_failure())
        elif sup_alive["lost"]:
            report.update(status="node_lost", reason="the supervisor went away")
        elif "signal" in report or stop.is_set():
            report.update(status="stopped", reason="stopped by the supervisor")
        else:
            report.update(status="ok")
        return 0 if report["status"] in ("ok", "stopped") else exit_code(report["status"])
    except Exception as exc:  # noqa: BLE001 - report why, stop safely, exit non-zero
        report.update(status="fault", reason=f"{type(exc).__name__}: {exc}",
                      traceback=traceback.format_exc())
        return exit_code("fault")
    finally:
        if cellrun is not None:
            cellrun.shutdown()
            report["nodes_figures"] = cellrun.node_figures()
            report["shutdown"] = cellrun.shutdown_report()
            arm = cellrun.nodes.get("arm")
            report["safety"] = [e.as_dict() for e in arm.safety.events] if arm else []
        report["dropped"] = bus.dropped()
        _report(report_path, report)
        quit_beat.set()  # no thread may use the session once it closes (pyo3 aborts)
        if beating.is_alive():
            beating.join(2.0)
        try:  # the supervisor may be on another host: the report goes over the bus too
            bus.session.put(f"vfd/{cell}/{nodes[0]}/report", json.dumps(report).encode(),
                            encoding="application/json")
        except Exception:  # noqa: BLE001 - the file is written; the bus may be gone
            pass
        bus.close()


def _realtime_of(cfg, nodes: tuple[str, ...]):
    """The real-time settings of a process: its node's (the first one's for a group)."""
    from vfd_hal.runtime.realtime import RealtimeConfig

    for n in nodes:
        if n in ("ft", "camera", "laser", "arm"):
            return getattr(cfg.devices, n).realtime
        if n == "detector":
            return cfg.detector.realtime
        if n == "controller":
            return cfg.controller.realtime
    return RealtimeConfig()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m vfd_hal.runtime.worker SPEC.json", file=sys.stderr)
        return 2
    spec = json.loads(Path(argv[0]).read_text())
    return run(spec)


def exit_now(code: int) -> None:
    """Leave the process without the interpreter's finalization, once the report is written
    and every device closed: there, a daemon thread still waking for the interpreter lock
    (a zenoh callback, a device's reader) is ended by pthread_exit, and its unwinding
    through C++ frames aborted a node process after a clean run ("FATAL: exception not
    rethrown", exit −6, seen once in CI). What exit would do for safety is done first: any
    actuator still open stops (arm holds, laser off) and any bus still open closes."""
    from vfd_hal.device import stop_open_actuators
    from vfd_hal.transport import close_open_buses

    stop_open_actuators()
    close_open_buses()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or gone: nothing left to flush
            pass
    os._exit(code)


if __name__ == "__main__":
    exit_now(main())
