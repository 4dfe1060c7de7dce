"""Supervised wall-clock runs: a process per real-time node, one summary, fail-safe on loss.

These run real processes on the wall clock (a few seconds each); bounds are generous so a
busy 2-core machine passes them, and what they check is behaviour (which processes ran,
which status, that the arm stopped and the laser went off), not timing figures (those are
`vfd bench` figures).
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS
from vfd_hal.config import load_config
from vfd_hal.runtime.supervisor import Supervisor, plan, use_supervisor
from vfd_hal.runtime.worker import silence_ns

pytestmark = pytest.mark.slow


def wall_mock_config(tmp_path, health: dict | None = None, **supervisor) -> object:
    cfg = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    if health:
        cfg.setdefault("health", {}).update(health)
    cfg["clock"] = "wall"
    cfg["scenario"] = str(CONFIGS / "scenarios" / "step_3mm.yaml")
    # a small camera keeps the simulated world's process light on a shared 2-core machine
    cfg["devices"]["camera"]["params"] = {"width": 160, "height": 120, "fx": 200, "fy": 200}
    # heartbeats: beside CPU hogs a live node process was once heard 1 s late; these tests
    # are not about them (but test_a_frozen_node_process_… sets its own)
    cfg["supervisor"] = {"keys_dir": str(tmp_path / "keys"), "start_timeout_s": 120,
                         "heartbeat_timeout_s": 5.0, **supervisor}
    path = tmp_path / "mock_wall.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return load_config(path)


def test_wall_clock_configs_are_supervised_and_planned_by_world(tmp_path):
    loaded = wall_mock_config(tmp_path)
    assert use_supervisor(loaded, None, ())
    assert plan(loaded) == [("sim", ("ft", "camera", "laser", "arm")),
                            ("detector", ("detector",)), ("controller", ("controller",))]
    hil = load_config(CONFIGS / "hil.yaml")
    assert [p[0] for p in plan(hil)] == ["camera", "ft", "laser", "arm", "detector",
                                         "controller"]
    assert not use_supervisor(load_config(CONFIGS / "mock.yaml"), None, ())  # lockstep


def test_a_supervised_run_has_a_process_per_node_and_one_summary(tmp_path):
    sup = Supervisor(wall_mock_config(tmp_path), duration_s=3.0, progress=False,
                     work_dir=tmp_path / "work")
    s = sup.run()
    assert s["status"] == "ok", (s["reason"], s["processes"])
    procs = s["processes"]
    assert set(procs) == {"sim", "detector", "controller"}
    pids = {p["pid"] for p in procs.values()}
    assert len(pids) == 3 and os.getpid() not in pids
    for p in procs.values():
        assert p["exit_code"] == 0 and p["status"] == "ok", p
        assert p["clock"]["uncertainty_us"] <= 5000
    assert set(s["nodes"]) == {"ft", "camera", "laser", "arm", "detector", "controller"}
    assert all(n["cycles"] > 0 for n in s["nodes"].values())
    kinds = {(e["source"], e["kind"]) for e in s["events"]}
    assert {("controller", "features"), ("controller", "contact")} <= kinds
    assert s["shutdown"]["arm_stopped"] and s["shutdown"]["laser_off"]
    assert len(sup.recorder.wrench) > 500  # the supervisor recorded the run over the bus


def test_a_nodes_fatal_event_names_the_run_and_the_teardown_loses_no_node(tmp_path):
    """A fatal event (here: no contact within 50 ms) ends the run with its own status; the
    tokens that go while the processes stop are not lost nodes (they once masked the
    event's status with `node_lost`)."""
    sup = Supervisor(wall_mock_config(tmp_path, health={"contact_timeout_s": 0.05}),
                     duration_s=20.0, progress=False, work_dir=tmp_path / "work")
    s = sup.run()
    assert s["status"] == "no_contact", (s["reason"], s["processes"])
    assert "node" not in (s["reason"] or "").split(":")[0]
    assert s["duration_s"] < 10.0  # ended by the event, not by the run's end
    for p in s["processes"].values():
        assert p["exit_code"] == 0, p
    assert s["shutdown"]["arm_stopped"] and s["shutdown"]["laser_off"]


def test_a_node_whose_process_faulted_ends_the_run_fault_with_its_reason(tmp_path):
    """A node process that faults writes its report, then closes its session: its token
    goes before the supervisor sees the process exit. The run's status is the fault, with
    the device's own words (a HIL run said `node_lost` for a PA-10 controller alarm)."""
    import json

    from vfd_hal.runtime.supervisor import Proc

    sup = Supervisor(wall_mock_config(tmp_path), duration_s=5.0, progress=False,
                     work_dir=tmp_path / "work")
    reason = "node 'arm' failed: DeviceFault: arm:pa10: controller alarm 0x0050"
    proc = Proc("arm", ("arm",), tmp_path / "arm.spec.json", tmp_path / "arm.report.json",
                tmp_path / "arm.log")
    proc.report_path.write_text(json.dumps({"identity": "arm", "status": "fault",
                                            "reason": reason}))
    sup.procs.append(proc)
    sent = []

    class Pub:
        def put(self, m) -> None:
            sent.append(m)

    class NoTokens:  # the liveliness query finds no token: the node is really gone
        def token_alive(self, key, timeout_s=1.0) -> bool:
            return False

    sup.bus, sup._estop_pub, sup._laser_pub = NoTokens(), Pub(), Pub()
    sup._t0_ns = time.monotonic_ns()
    sup._end_ns = sup._t0_ns + int(5e9)
    sup._alive["arm"] = "checking"
    sup._confirm_lost("arm", "vfd/cell1/alive/arm")
    assert sup.failure == f"node process arm: {reason}"
    assert sup.lost == []
    assert len(sent) == 2 and sup._stop.is_set()  # e-stop and laser off all the same


def _signal_detector_at_2_s(sup: Supervisor, sig: int) -> dict:
    """Send `sig` to the detector's process 2 s into the run (a thread); the dict gets the
    run time it was sent at, `t` (s)."""
    sent: dict = {}

    def send() -> None:
        while getattr(sup, "_t0_ns", None) is None or time.monotonic_ns() < sup._t0_ns + 2e9:
            time.sleep(0.05)
        det = next(p for p in sup.procs if p.identity == "detector")
        sent["t"] = (time.monotonic_ns() - sup._t0_ns) * 1e-9
        os.kill(det.popen.pid, sig)

    threading.Thread(target=send, daemon=True).start()
    return sent


def test_killing_a_node_process_stops_the_arm_and_the_laser_and_names_it(tmp_path):
    sup = Supervisor(wall_mock_config(tmp_path), duration_s=30.0, progress=False,
                     work_dir=tmp_path / "work")
    killed = _signal_detector_at_2_s(sup, signal.SIGKILL)
    s = sup.run()
    assert s["status"] == "node_lost" and "detector" in s["reason"], s["reason"]
    assert s["exit_code"] == 3
    assert s["duration_s"] < killed["t"] + 5.0  # the run ended right after
    # the arm stopped at once (the supervisor's e-stop, latched; the DESIGN figure is one
    # watchdog period, the bound here is loose for a loaded machine) and held still
    t_kill = killed["t"]
    estop = next(e for e in s["safety"] if e["kind"] == "estop")
    assert t_kill < estop["t_s"] < t_kill + 1.0, (t_kill, estop)
    path = np.array(sup.recorder.path)
    after = path[path[:, 0] > estop["t_s"] + 0.003]
    assert np.ptp(after[:, 1:], axis=0).max() < 1e-9 if len(after) > 1 else True
    # the laser went off: its node saw the detector go (and it is off after shutdown)
    lost = [e for e in s["events"] if e["source"] == "laser" and e["kind"] == "node_lost"]
    assert lost and "detector" in lost[0]["detail"]
    assert not any(on for t, on in sup.recorder.laser if t >= lost[0]["t_s"])
    assert s["shutdown"]["arm_stopped"] and s["shutdown"]["laser_off"]


def test_silence_is_judged_by_what_the_process_hears():
    """A peer is silent from its last heartbeat to the latest heartbeat this process heard
    (its own included), not to now: a process starved of CPU beside hogs once took every
    peer for lost (`node camera: no heartbeat from its process for 2.0 s` in a loaded HIL
    test), though it was itself that heard nothing."""
    s = 1_000_000_000
    # healthy: our own heartbeat came 0.1 s ago, the peer's 2.5 s before it → 2.5 s silent
    assert silence_ns(0, [0, int(2.5 * s)], int(2.6 * s)) == int(2.5 * s)
    # starved: for 3 s this process heard nobody, itself included → the peer is not judged
    assert silence_ns(int(0.05 * s), [int(0.05 * s), int(0.1 * s)], 3 * s) == int(0.05 * s)
    # nothing heard at all yet: judged against now
    assert silence_ns(0, [], 3 * s) == 3 * s


def test_a_frozen_node_process_is_lost_by_its_heartbeat_and_the_arm_and_laser_stop(tmp_path):
    """SIGSTOP: the process lives, its liveliness token stays (zenoh's lease is 10 s), only
    its heartbeat stops. The supervisor names it after heartbeat_timeout_s and fails safe.
    3 s: beside CPU hogs a live controller was once heard 1.6 s late (and taken for lost
    at a 1.5 s timeout before the frozen detector)."""
    sup = Supervisor(wall_mock_config(tmp_path, heartbeat_timeout_s=3.0, stop_timeout_s=2.0),
                     duration_s=30.0, progress=False, work_dir=tmp_path / "work")
    frozen = _signal_detector_at_2_s(sup, signal.SIGSTOP)
    s = sup.run()
    assert s["status"] == "node_lost", (s["reason"], s["processes"])
    assert s["reason"].startswith("node detector: no heartbeat from its process"), s["reason"]
    assert s["exit_code"] == 3
    estop = next(e for e in s["safety"] if e["kind"] == "estop")
    # after the freeze, within the timeout and a few beats (beside CPU hogs the detector's
    # last beat before the freeze may itself have come late: the timeout counts from it)
    assert frozen["t"] < estop["t_s"] < frozen["t"] + 8.0, (frozen, estop)
    path = np.array(sup.recorder.path)
    after = path[path[:, 0] > estop["t_s"] + 0.003]
    assert np.ptp(after[:, 1:], axis=0).max() < 1e-9 if len(after) > 1 else True
    assert not any(on for t, on in sup.recorder.laser if t >= estop["t_s"] + 0.5)
    assert s["shutdown"]["arm_stopped"] and s["shutdown"]["laser_off"]
