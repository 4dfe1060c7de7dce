"""`vfd bench sim` runs and reports what it measured (no timing assertions: a benchmark)."""

import json

import pytest

from tests.paths import CONFIGS
from vfd_hal.cli.main import main

pytest.importorskip("pybullet")


def test_bench_sim_reports_phases_renderers_and_a_run_breakdown(capsys):
    rc = main(["bench", "sim", "--seconds", "0.05", "--frames", "3", "--tiny-frames", "0",
               "--run", str(CONFIGS / "mock.yaml"), "--run-duration", "0.4"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for phase in ("physics", "physics_camera_laser", "physics_camera_laser_reference_renderer"):
        assert out[phase]["simulated_s"] == 0.05 and out[phase]["wall_s"] > 0
    cam = out["camera_frame"]
    assert cam["renderer"] == "AnalyticRenderer" and cam["frames"] == 3
    assert cam["speedup_vs_reference"] > 0
    run = out["whole_runs"][0]
    assert run["status"] == "ok" and run["simulated_s"] == pytest.approx(0.4)  # in contact
    # every node's steps were timed, and the renderer ran inside the camera's reads
    assert set(run["node_exec_s"]) == {"ft", "camera", "laser", "detector", "controller",
                                       "arm"}
    inside, calls = run["inside_s"], run["calls"]
    assert calls["renderer"] == calls["device:camera.read"] == 41
    assert inside["renderer"] <= inside["device:camera.read"]
    assert calls["barrier (wait for deliveries)"] == 401  # one per 1 ms tick
    assert isinstance(out["meets_target"], bool)
