"""Pre-flight and run-time health (vfd_hal/health.py): the timing of the watches on a
hand-driven clock, and whole mock runs that could not work ending with their named status
(issue 8: such runs used to print `status: ok`)."""

from __future__ import annotations

import numpy as np

from tests.paths import CONFIGS
from vfd_hal.config import HealthConfig, load_config
from vfd_hal.health import HealthMonitor, Watch
from vfd_hal.runtime.runner import CellRun
from vfd_hal.runtime.status import exit_code


def feed(monitor: HealthMonitor, name: str, samples) -> list[tuple[float, str, str]]:
    out = []
    for t, ok in samples:
        ev = monitor.update(name, t, ok, {})
        if ev is not None:
            out.append((round(float(t), 3), ev.kind, ev.severity))
    return out


def ticks(t0: float, t1: float, ok: bool, dt: float = 0.01):
    return [(t, ok) for t in np.arange(t0, t1 - 1e-9, dt)]


def test_a_watch_acquires_warns_regains_and_gives_up():
    # limits off the 10 ms grid of the samples, so that no comparison is a float tie
    m = HealthMonitor("controller", HealthConfig(features_lost_warn_s=0.195,
                                                 features_lost_fatal_s=0.995))
    got = feed(m, "features", ticks(0.0, 0.3, False) + ticks(0.3, 1.0, True)
               + ticks(1.0, 1.15, False) + ticks(1.15, 1.5, True)   # 0.15 s: below the warning
               + ticks(1.5, 1.8, False) + ticks(1.8, 2.0, True)     # 0.3 s: a warning
               + ticks(2.0, 3.5, False))                            # lost for good
    assert got == [(0.3, "features", "info"),
                   (1.7, "features_lost", "warning"), (1.8, "features", "info"),
                   (2.2, "features_lost", "warning"), (3.0, "features_lost", "fatal")]
    assert m.failed and m.fatal.kind == "features_lost"
    assert "lost for 1.00 s (limit 0.995 s)" in m.fatal.detail
    assert feed(m, "features", ticks(3.5, 4.0, True)) == []   # nothing after the end


def test_never_acquired_is_fatal_after_the_timeout_from_the_first_update():
    m = HealthMonitor("controller", HealthConfig(contact_timeout_s=1.995))
    got = feed(m, "contact", ticks(5.0, 8.0, False))
    assert got == [(7.0, "no_contact", "fatal")]
    assert m.fatal.detail.startswith("contact not within 1.995 s")


def test_the_path_watch_needs_the_error_to_last():
    m = HealthMonitor("controller", HealthConfig(path_error_m=0.01, path_error_s=1.0))
    for t in np.arange(0.0, 0.9, 0.01):
        assert m.path_error(t, 0.02, "far") is None          # too far, not yet for long
    assert m.path_error(0.95, 0.005, "back") is None          # back on the path: reset
    for t in np.arange(1.0, 2.0, 0.01):
        assert m.path_error(t, 0.02, "far") is None
    ev = m.path_error(2.02, 0.02, "the arm cannot follow")
    assert ev.kind == "unreachable" and ev.severity == "fatal"


def test_watch_rejects_nothing_before_its_first_update():
    w = Watch("rings", timeout_s=1.0, warn_s=0.2)
    assert w.update(10.0, False) is None and w.armed_at == 10.0   # armed by its first update
    assert w.update(11.0, False) is None
    assert w.update(11.02, False)[0] == "no_rings"


# -- whole runs ------------------------------------------------------------------------------
def mock_run(tmp_path, scenario_edit=None, duration_s=None, **model) -> dict:
    """configs/mock.yaml, optionally with its scenario's text edited and config sections
    replaced; returns the summary and the controller's tool positions (world)."""
    loaded = load_config(CONFIGS / "mock.yaml")
    if scenario_edit is not None:
        text = loaded.scenario_path.read_text()
        for old, new in scenario_edit:
            assert old in text
            text = text.replace(old, new)
        path = tmp_path / "scenario.yaml"
        path.write_text(text)
        loaded.scenario_path = path
    for section, update in model.items():
        setattr(loaded.model, section, getattr(loaded.model, section).model_copy(update=update))
    cell = CellRun(loaded, duration_s=duration_s, progress=False)
    s = cell.run()
    return s, cell


def test_marks_out_of_view_end_no_features_before_the_arm_moves(tmp_path):
    # the mark square 0.15 m wide does not fit a 0.16 m wide view with the path's 6.5 cm
    s, cell = mock_run(tmp_path, [("spacing_m: 0.06", "spacing_m: 0.15")], duration_s=1.0)
    assert s["status"] == "no_features" and s["exit_code"] == exit_code("no_features") != 0
    assert "pre-flight: the marks do not fit the camera's view" in s["reason"]
    assert "outside the 320×240 image" in s["reason"]
    path = np.array(cell.recorder.path)[:, 1:]
    assert np.ptp(path, axis=0).max() < 1e-6          # the arm never moved
    assert s["shutdown"]["arm_stopped"] and s["shutdown"]["laser_off"]


def test_no_contact_within_the_configured_time(tmp_path):
    s, _ = mock_run(tmp_path, duration_s=0.6, health={"contact_timeout_s": 0.05})
    assert s["status"] == "no_contact", s["reason"]
    assert "the force stayed below 5.0 N" in s["reason"] and "F_d = 10 N" in s["reason"]
    assert s["exit_code"] == exit_code("no_contact")


def test_laser_rings_not_in_view_end_no_rings(tmp_path):
    # a binarisation level no stripe can pass: the laser is on, its rings cannot be seen
    loaded = load_config(CONFIGS / "mock.yaml")
    det = loaded.model.detector
    loaded.model.detector = det.model_copy(update={
        "light": det.light.model_copy(update={"threshold": 254})})
    s = CellRun(loaded, duration_s=1.5, progress=False).run()
    assert s["status"] == "no_rings", s["reason"]
    assert "the laser is on but fewer than" in s["reason"]


def test_an_arm_that_cannot_keep_up_ends_unreachable(tmp_path):
    # 0.2 m/s asked of a cell whose safety limit is 0.05 m/s: the tool falls behind its plan
    s, _ = mock_run(tmp_path, [("speed_mps: 0.01", "speed_mps: 0.2")], duration_s=2.0,
                    health={"path_error_s": 0.2})
    assert s["status"] == "unreachable", s["reason"]
    assert "the arm cannot follow the path" in s["reason"]


def test_the_issue_8_mark_square_layout_now_works(tmp_path):
    """Marks 0.05 m apart used to end `ok` with the tool in the air: a laser ring cut a mark in
    two, the controller never saw four marks and never commanded. It works now."""
    s, _ = mock_run(tmp_path, [("spacing_m: 0.06", "spacing_m: 0.05")])
    assert s["status"] == "ok", s["reason"]
    kinds = [(e["source"], e["kind"]) for e in s["events"]]
    assert ("controller", "features") in kinds and ("controller", "contact") in kinds
    assert ("detector", "rings") in kinds
    fused = s["evaluation"]["fused"]
    assert (fused["tp"], fused["fp"], fused["fn"]) == (1, 0, 0), s["detections"]
    assert fused["localization_error_mm"][0] < 3.0


def test_the_issue_8_early_start_layout_is_refused_before_moving(tmp_path):
    """The path 1 cm earlier with the marks moved along: at the path's end the camera has
    passed the marks so far that two of them touch the image's border (their centres 12 px
    in, their radius 12 px): the pre-flight says so, by mark, time and pixel, and the arm
    stays where it is (it used to end `ok` without touching the surface)."""
    s, cell = mock_run(tmp_path, [("start_m: [-0.05, 0.0]", "start_m: [-0.06, 0.0]"),
                                  ("center_m: [0.0125, 0.0], spacing",
                                   "center_m: [0.0025, 0.0], spacing")], duration_s=1.0)
    assert s["status"] == "no_features"
    assert "mark 0 at t = 8.00 s would be at (12, 180) px" in s["reason"]
    assert np.ptp(np.array(cell.recorder.path)[:, 1:], axis=0).max() < 1e-6


def test_a_stale_force_holds_the_arm_until_fresh_data_comes(tmp_path, monkeypatch):
    """F/T samples stamped 2.0–2.5 s never reach the controller (a stalled sensor, or its
    process starved beside CPU hogs, where a wall-clock run reached the 60 N protective stop
    pushing on a stale force): after controller.max_force_age_ms (50 ms) the arm
    is held still, a warning says why, and the run goes on when data is fresh again."""
    from vfd_hal.runtime.app_nodes import ControllerNode

    subscribe = ControllerNode._subscribe_inputs

    def lossy(self, bus, cell):
        put = self.wrench_inbox.put
        self.wrench_inbox.put = lambda w: None if 2.0 <= w.header.stamp < 2.5 else put(w)
        subscribe(self, bus, cell)

    monkeypatch.setattr(ControllerNode, "_subscribe_inputs", lossy)
    s, cell = mock_run(tmp_path)
    assert s["status"] == "ok", s["reason"]
    ev = [e for e in s["events"] if e["source"] == "controller" and e["kind"] in
          ("force_stale", "force")]
    assert [(e["kind"], e["severity"]) for e in ev] == [("force_stale", "warning"),
                                                         ("force", "info")], ev
    assert 2.05 <= ev[0]["t_s"] <= 2.07 and "ms old" in ev[0]["detail"]
    assert 2.5 <= ev[1]["t_s"] <= 2.52
    path = np.array(cell.recorder.path)
    held = path[(path[:, 0] > 2.08) & (path[:, 0] < 2.49), 1:]
    moving = path[(path[:, 0] > 3.0) & (path[:, 0] < 3.4), 1:]
    assert np.ptp(held, axis=0).max() < 1e-6                   # still while the force is stale
    assert np.ptp(moving[:, 0]) > 0.003                          # and on its way after
    fused = s["evaluation"]["fused"]
    assert (fused["tp"], fused["fp"], fused["fn"]) == (1, 0, 0), s["detections"]
