"""The environment of the node processes the supervisor starts: one thread per numerical
library and one OpenCV thread (docs/realtime.md, "Per-node real-time settings")."""

from __future__ import annotations

import subprocess
import sys

from vfd_hal.runtime.supervisor import node_env


def test_node_processes_get_one_thread_per_library():
    env = node_env({"PATH": "/usr/bin", "OMP_NUM_THREADS": "8"})
    assert env["PATH"] == "/usr/bin"
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                "OPENCV_FOR_THREADS_NUM"):
        assert env[var] == "1", var


def test_the_users_opencv_thread_count_is_kept():
    assert node_env({"OPENCV_FOR_THREADS_NUM": "3"})["OPENCV_FOR_THREADS_NUM"] == "3"


def test_the_installed_opencv_honours_the_variable():
    """The mechanism itself: the OpenCV this project installs reads OPENCV_FOR_THREADS_NUM
    (one thread with it, more without it on a machine of several cores)."""
    code = "import cv2; print(cv2.getNumThreads())"
    run = [sys.executable, "-c", code]
    got = subprocess.run(run, capture_output=True, text=True, check=True, timeout=60,
                         env=node_env({"PATH": "/usr/bin:/bin"}))
    assert got.stdout.strip() == "1"
