"""Ctrl-C during `vfd run`: the run stops, the arm stops, the laser goes off, it is recorded."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

from tests.paths import CONFIGS, ROOT


def test_ctrl_c_stops_the_arm_and_switches_the_laser_off(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vfd_hal.cli.main", "run", str(CONFIGS / "mock.yaml"),
         "--duration", "60", "--out", str(out), "--no-plots"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # wait until the run is under way (its progress line), then press Ctrl-C
        deadline = time.monotonic() + 60
        seen = ""
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            seen += line
            if "t =" in line:
                break
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, seen + rest
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert 0 < summary["duration_s"] < 60
    assert summary["shutdown"] == {"arm_stopped": True, "laser_off": True, "errors": []}


def test_ctrl_c_in_process_really_stops_the_arm_and_the_laser():
    """The same, reading the devices themselves (the mock world), not the summary's flags."""
    import os
    import threading

    import numpy as np

    from tests.runcell import mock_cell, world

    cell = mock_cell(duration_s=60.0, small_camera=True)
    seen: dict = {}

    def press_ctrl_c() -> None:
        while cell.scheduler is None or cell.clock.now() < 1.0:
            time.sleep(0.01)
        w = world(cell)
        seen["moving"], seen["laser"] = bool(np.any(w.qdot)), w.laser_on
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=press_ctrl_c, daemon=True).start()
    s = cell.run()
    assert seen == {"moving": True, "laser": True}  # it was running, laser on, arm moving
    assert s["status"] == "interrupted" and s["exit_code"] == 130
    assert s["duration_s"] < 10.0
    w = world(cell)
    assert not np.any(w.qdot) and w.laser_on is False
