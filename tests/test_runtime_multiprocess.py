"""A run split over two processes (over loopback zenoh) gives the same results as one."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from tests.paths import CONFIGS, ROOT
from tests.runcell import mock_cell
from vfd_hal.errors import ConfigError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_detector_in_another_process_gives_the_same_run():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    worker = subprocess.Popen(
        [sys.executable, "-m", "vfd_hal.cli.main", "run", str(CONFIGS / "mock.yaml"),
         "--node", "detector", "--duration", "1.5", "--connect", endpoint, "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        split = mock_cell(duration_s=1.5, remote=("detector",), listen=[endpoint])
        two = split.run()
        out, _ = worker.communicate(timeout=60)
    finally:
        if worker.poll() is None:
            worker.kill()
    assert worker.returncode == 0, out
    assert "node detector: ok" in out
    one_cell = mock_cell(duration_s=1.5)
    one = one_cell.run()
    assert two["status"] == "ok" and one["status"] == "ok"
    assert two["nodes"]["detector"] == {"rate_hz": 1000.0, "remote": True, "cycles": 1501}
    # the detector's outputs, every GLR sample and every line, are the same
    assert split.recorder.glr == one_cell.recorder.glr
    assert len(one_cell.recorder.glr) == 1500
    assert [(m.kind, m.p1.tolist(), m.p2.tolist()) for m in split.recorder.lines] == \
        [(m.kind, m.p1.tolist(), m.p2.tolist()) for m in one_cell.recorder.lines]
    assert two["detections"] == one["detections"]
    assert two["force_only_alarms"] == one["force_only_alarms"]


def test_simulated_devices_cannot_be_split():
    with pytest.raises(ConfigError, match="share one simulated world"):
        mock_cell(duration_s=1.0, remote=("camera",))


def _worker(endpoint: str, duration: str = "20") -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "vfd_hal.cli.main", "run", str(CONFIGS / "mock.yaml"),
         "--node", "detector", "--duration", duration, "--connect", endpoint, "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_a_killed_worker_ends_the_lockstep_run_with_node_lost_and_a_summary():
    import os
    import signal
    import threading
    import time

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    worker = _worker(endpoint)
    split = mock_cell(duration_s=20.0, small_camera=True, remote=("detector",),
                      listen=[endpoint])

    def kill_when_running() -> None:
        while split.remote_nodes is None or split.remote_nodes.cycles["detector"] < 300:
            time.sleep(0.05)
        os.kill(worker.pid, signal.SIGKILL)

    threading.Thread(target=kill_when_running, daemon=True).start()
    t0 = time.monotonic()
    try:
        s = split.run()
    finally:
        if worker.poll() is None:
            worker.kill()
    assert s["status"] == "node_lost" and "'detector'" in s["reason"], s["reason"]
    assert s["exit_code"] == 3 and s["duration_s"] < 5.0
    assert time.monotonic() - t0 < 60  # at once, not after a 10 s acknowledgement timeout
    assert s["shutdown"]["arm_stopped"] and s["shutdown"]["laser_off"]


def test_a_worker_whose_coordinator_dies_stops_with_node_lost():
    import time

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    coord = subprocess.Popen(
        [sys.executable, "-m", "vfd_hal.cli.main", "run", str(CONFIGS / "mock.yaml"),
         "--remote", "detector", "--duration", "20", "--listen", endpoint, "--no-plots",
         "--out", "/tmp/vfd-test-coordinator"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    worker = _worker(endpoint)
    try:
        deadline = time.monotonic() + 120
        line = ""
        while "t =" not in line and time.monotonic() < deadline:
            line = coord.stdout.readline()  # the coordinator's progress: the run is on
        coord.kill()
        out, _ = worker.communicate(timeout=60)  # not 60 s of waiting, then a traceback
    finally:
        for p in (coord, worker):
            if p.poll() is None:
                p.kill()
    assert worker.returncode == 3, out
    assert "node detector: node_lost" in out and "Traceback" not in out
