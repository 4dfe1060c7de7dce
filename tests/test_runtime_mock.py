"""The paper's experiment end to end on mocks, lockstep determinism, and safe stops."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.runcell import mock_cell, world
from vfd_hal.runtime.runner import without_wall_times, write_outputs
from vfd_hal.transport import key
from vfd_hal.types import LaserCommand


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    cell = mock_cell()
    summary = cell.run()
    out = tmp_path_factory.mktemp("run")
    files = write_outputs(cell, summary, out)
    return cell, summary, out, files


def test_mock_experiment_detects_the_discontinuity_within_5_mm(experiment):
    _, s, _, _ = experiment
    assert s["status"] == "ok", s["fault"]
    assert len(s["ground_truth"]) == 1
    fused = s["evaluation"]["fused"]
    assert fused["tp"] == 1 and fused["fp"] == 0 and fused["fn"] == 0, s["detections"]
    assert fused["localization_error_mm"][0] < 5.0
    # every fused detection is also a force-only alarm (fusion only removes alarms), and the
    # sticky patch fools the force path alone
    assert s["evaluation"]["force_only"]["tp"] >= 1
    assert s["evaluation"]["force_only"]["fp"] >= 1
    assert len(s["force_only_alarms"]) >= len(s["detections"])


def test_summary_schema_and_plots(experiment):
    cell, s, out, files = experiment
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(s))
    for k in ("config", "clock", "duration_s", "ground_truth", "detections",
              "force_only_alarms", "evaluation", "nodes"):
        assert k in on_disk
    for d in on_disk["detections"] + on_disk["force_only_alarms"]:
        assert set(d) >= {"t_s", "position_m", "glr"}
    for e in (on_disk["evaluation"]["fused"], on_disk["evaluation"]["force_only"]):
        assert set(e) >= {"tp", "fp", "fn", "localization_error_mm"}
    assert set(on_disk["nodes"]) == {"ft", "camera", "laser", "detector", "controller", "arm"}
    for n in on_disk["nodes"].values():
        assert set(n) >= {"rate_hz", "cycles", "overruns", "lateness_p99_us", "exec_p50_us"}
    assert on_disk["nodes"]["ft"]["cycles"] == round(on_disk["duration_s"] * 1000) + 1
    names = {f.name for f in files}
    assert {"summary.json", "wrench.csv", "force_glr.png", "camera_lines.png",
            "tool_path.png"} <= names
    assert s["shutdown"] == {"arm_stopped": True, "laser_off": True, "errors": []}
    assert world(cell).laser_on is False and not np.any(world(cell).qdot)


def test_the_force_record_replays_offline(experiment, capsys):
    """DIR/wrench.csv is what `vfd analyze force` reads; offline it finds the step too."""
    from vfd_hal.cli.main import main

    cell, s, out, _ = experiment
    force = cell.cfg.detector.force  # analyse with the run's own model
    assert main(["analyze", "force", str(out / "wrench.csv"), "--json", "--model", force.model,
                 "--window", str(force.window)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["samples"] == len(cell.recorder.wrench)
    # offline the noise level comes from the whole record (online: the first 200 samples), so
    # the alarms differ a little; one of them is the step, within 2 mm (0.2 s) of the truth
    t_true = s["ground_truth"][0]["t_s"]
    assert any(abs(a["jump_time"] - t_true) < 0.2 for a in doc["alarms"])


def test_the_arm_tracked_the_surface_under_force_control(experiment):
    cell, s, _, _ = experiment
    rec = cell.recorder
    t = np.array([p[0] for p in rec.fz])
    f = -np.array([p[1] for p in rec.fz])
    steady = (t > 1.0) & (t < 2.0)  # in contact, before the patch and the step
    assert abs(np.mean(f[steady]) - 10.0) < 0.5
    path = np.array(rec.path)
    x_world = path[:, 1] + cell.scenario.robot_base_m[0]
    assert x_world[-1] == pytest.approx(cell.scenario.path.end_m[0], abs=0.003)


def test_lockstep_runs_are_identical():
    a = mock_cell(duration_s=2.0, small_camera=True).run()
    b = mock_cell(duration_s=2.0, small_camera=True).run()
    assert a["nodes"]["ft"]["cycles"] == 2001
    assert without_wall_times(a) == without_wall_times(b)


def test_watchdog_holds_the_arm_when_commands_stop():
    cell = mock_cell(duration_s=1.5, small_camera=True)
    cell.build = _wrap_build(cell, lambda c: _silence_controller_after(c, 1.0))
    s = cell.run()
    wd = [e for e in s["safety"] if e["kind"] == "watchdog"]
    assert wd and 1.0 < wd[0]["t_s"] <= 1.0 + 0.05 + 0.003, s["safety"]
    path = np.array(cell.recorder.path)
    after = path[path[:, 0] > wd[0]["t_s"] + 0.003]
    assert np.ptp(after[:, 1:], axis=0).max() < 1e-9  # not a micrometre of motion


def test_force_limit_stops_the_arm():
    cell = mock_cell(duration_s=1.5, small_camera=True, force_warn_n=5.0, force_stop_n=8.0)
    s = cell.run()
    kinds = [e["kind"] for e in s["safety"]]
    assert "force_warning" in kinds and "protective_stop" in kinds
    t_stop = next(e["t_s"] for e in s["safety"] if e["kind"] == "protective_stop")
    # a latched stop ends the run with its name, at once, and the arm holds
    assert s["status"] == "protective_stop" and s["exit_code"] == 11
    assert "> 8.0 N" in s["reason"]
    assert s["duration_s"] < t_stop + 0.01
    path = np.array(cell.recorder.path)
    after = path[path[:, 0] > t_stop + 0.001]
    assert np.ptp(after[:, 1:], axis=0).max() < 1e-9 if len(after) else True
    assert not np.any(world(cell).qdot) and s["shutdown"]["arm_stopped"]


def test_estop_key_stops_the_arm():
    cell = mock_cell(duration_s=1.2, small_camera=True)

    def hook(c):
        pub = c.bus.publisher(f"vfd/{c.cfg.cell}/estop", LaserCommand)
        ctl = c.nodes["controller"]
        step = ctl.step

        def step_and_estop(t):
            step(t)
            if abs(t - 0.8) < 1e-9:
                pub.put(LaserCommand(True))
        ctl.step = step_and_estop

    cell.build = _wrap_build(cell, hook)
    s = cell.run()
    es = [e for e in s["safety"] if e["kind"] == "estop"]
    assert es and 0.8 <= es[0]["t_s"] <= 0.802  # this tick or the arm's next one
    assert s["status"] == "estop" and not np.any(world(cell).qdot)


def test_a_device_that_stops_answering_faults_the_run_and_stops_the_arm():
    cell = mock_cell(duration_s=1.5, small_camera=True)

    def hook(c):
        cam = c.nodes["camera"].device
        read = cam._read
        cam._read = lambda: None if c.clock.now() > 0.7 else read()
    cell.build = _wrap_build(cell, hook)
    s = cell.run()
    assert s["status"] == "fault"
    assert "camera: no sample for" in s["fault"]
    assert s["duration_s"] < 0.9
    assert s["shutdown"]["arm_stopped"] and s["shutdown"]["laser_off"]
    assert world(cell).laser_on is False and not np.any(world(cell).qdot)


def test_bad_payloads_are_counted_and_dropped_and_the_run_goes_on():
    import zenoh

    cell = mock_cell(duration_s=0.6, small_camera=True)

    def hook(c):
        k = key(c.cfg.cell, "ft", "wrench")
        typed = c.bus.session.declare_publisher(
            k, encoding=zenoh.Encoding.APPLICATION_CDR.with_schema(
                "geometry_msgs/msg/WrenchStamped"))
        untyped = c.bus.session.declare_publisher(k)
        ft = c.nodes["ft"]
        step = ft.step

        def step_and_garbage(t):
            step(t)
            if int(round(t * 1000)) % 100 == 50:
                typed.put(b"\x00\x01\x00\x00garbage")
                untyped.put(b"\x00\x01\x00\x00garbage")
        ft.step = step_and_garbage

    cell.build = _wrap_build(cell, hook)
    s = cell.run()
    assert s["status"] == "ok", s["reason"]
    drops = s["dropped_payloads"][key("cell1", "ft", "wrench")]
    assert drops["malformed"] >= 4 * 6 and drops["wrong_type"] >= 4 * 6  # 4 subscribers


# -- helpers --------------------------------------------------------------------------------
def _wrap_build(cell, hook):
    build = cell.build

    def wrapped():
        build()
        hook(cell)
    return wrapped


def _silence_controller_after(cell, t_off: float) -> None:
    ctl = cell.nodes["controller"]
    step = ctl.step
    ctl.step = lambda t: step(t) if t < t_off else None
