"""Ctrl-C stops a `vfd` command however it was started.

A job that a non-interactive shell starts in the background inherits SIGINT ignored;
Python then installs no KeyboardInterrupt handler, and a `vfd bridge` / `vfd echo` so
started ignored Ctrl-C until killed (seen as the ROS 2 bridge test's rare hang when the
suite itself ran in the background). The child here is started exactly so.
"""

from __future__ import annotations

import select
import signal
import socket
import subprocess
import sys
import time

from tests.paths import ROOT


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ignore_sigint() -> None:  # what `cmd &` in a script does to its child
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_ctrl_c_stops_a_command_that_inherited_sigint_ignored():
    port = _free_port()
    listener = subprocess.Popen(  # a peer to connect to: a second echo listening
        [sys.executable, "-c", "import zenoh,time,json;c=zenoh.Config();"
         "c.insert_json5('scouting/multicast/enabled','false');"
         "c.insert_json5('scouting/gossip/enabled','false');"
         f"c.insert_json5('listen/endpoints',json.dumps(['tcp/127.0.0.1:{port}']));"
         "s=zenoh.open(c);print('up',flush=True);time.sleep(120)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert listener.stdout.readline().strip() == "up"
        echo = subprocess.Popen(
            [sys.executable, "-m", "vfd_hal.cli.main", "echo", "vfd/sig/**",
             "--connect", f"tcp/127.0.0.1:{port}"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            preexec_fn=_ignore_sigint)
        try:
            # wait until it listens (its SIGINT handler is installed by then): beside CPU
            # hogs start-up took longer than a fixed 3 s sleep, and a SIGINT that comes
            # while the inherited SIG_IGN still holds is lost, whatever the code does
            deadline, seen = time.monotonic() + 60.0, ""
            while "listening" not in seen and time.monotonic() < deadline:
                if select.select([echo.stderr], [], [], 1.0)[0]:
                    line = echo.stderr.readline()
                    if not line:
                        break
                    seen += line
            assert "listening" in seen and echo.poll() is None, (seen, echo.poll())
            echo.send_signal(signal.SIGINT)
            out, err = echo.communicate(timeout=60)
        finally:
            if echo.poll() is None:
                echo.kill()
        assert echo.returncode in (0, 130), err
    finally:
        listener.kill()
        listener.wait()
