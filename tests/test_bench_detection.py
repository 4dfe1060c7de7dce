"""`vfd bench detection`: the suite's files are valid and in view, the bench's JSON is shaped
as documented and its numbers follow from the runs' own summaries."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vfd_drivers.pa10 import model as pa10_model
from vfd_hal.bench import detection
from vfd_hal.calibration import NOMINAL
from vfd_hal.cli.main import main as vfd_main
from vfd_hal.config import load_config
from vfd_hal.control.features import extract_marks
from vfd_hal.control.trajectory import project, tool_pose_on_plane
from vfd_hal.device import DeviceContext
from vfd_hal.registry import open_device
from vfd_hal.scenario import load_scenario
from vfd_hal.types import LaserCommand
from vfd_sim.world import TIP_RADIUS_M, shared_world

SUITE = sorted(detection.DEFAULT_SUITE.glob("*.yaml"))
MOCK = detection.BACKEND_CONFIGS["mock"]
K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])  # configs/mock.yaml
W, H = 320, 240


def test_suite_covers_the_issue():
    scs = [load_scenario(f) for f in SUITE]
    assert len(scs) >= 20
    assert len({s.name for s in scs}) == len(scs) and len({s.seed for s in scs}) == len(scs)
    discs = [s.surface.discontinuity for s in scs]
    creases = {abs(d.angle_deg) for d in discs if d.kind == "crease"}
    steps = {abs(d.height_mm) for d in discs if d.kind == "step"}
    assert {5, 10, 20, 30, 45} <= creases
    assert {1, 2, 3, 5, 8, 10} <= steps
    assert {60, 75, 90, 105, 120} <= {d.direction_deg for d in discs if d.kind == "step"}
    assert {0.1, 0.5} <= {s.noise.std_n for s in scs}
    assert {0.005, 0.02} <= {s.path.speed_mps for s in scs}
    assert sum(bool(s.surface.patches) for s in scs) >= 4
    assert any(d.kind == "flat" for d in discs)


@pytest.mark.parametrize("path", SUITE, ids=lambda p: p.stem)
def test_suite_file_is_valid_and_stays_in_view(path):
    sc = load_scenario(path)
    assert path.read_text().startswith("# "), "first line: the scenario's intent"
    truth = sc.ground_truth()
    if sc.surface.discontinuity.kind == "flat":
        assert truth == []
    else:
        assert len(truth) == 1
        # the rings (radius ~19 mm around the camera axis, 30 mm ahead) see the line before
        # the tool reaches it; the tool ends a little past it
        s = math.dist(truth[0]["position_m"][:2], sc.path.start_m)
        assert s >= 0.045 and sc.path_length_m - s >= 0.01
    for p in sc.surface.patches:  # patches lie on the path, before the discontinuity
        x = p.center_m[0]
        assert sc.path.start_m[0] < x < (truth[0]["position_m"][0] if truth else
                                         sc.path.end_m[0])
    # the four marks stay fully inside the image all along the path, with the camera
    # riding on the tool at the surface's height under the tip
    surf = sc.surface_model()
    marks = sc.marks_world()
    for t in np.linspace(0.0, sc.path_duration_s, 40):
        xy = sc.tool_xy(t)
        T = tool_pose_on_plane(xy, float(surf.height(xy[0], xy[1]))) @ NOMINAL.T_tool_camera()
        uv = project(K, T, marks)
        r = K[0, 0] * sc.marks.size_m / 2 / ((marks - T[:3, 3]) @ T[:3, 2])
        assert np.all(uv[:, 0] - r > 2) and np.all(uv[:, 0] + r < W - 2), (t, uv)
        assert np.all(uv[:, 1] - r > 2) and np.all(uv[:, 1] + r < H - 2), (t, uv)


@pytest.mark.parametrize("path", SUITE, ids=lambda p: p.stem)
def test_suite_marks_are_found_with_the_laser_on(path):
    """The controller needs all four marks: render the mock camera (rings on) with the tool
    on its planned path and extract them. A ring may split a raised mark now and then (the
    controller coasts on its last features): at most one of 12 poses may miss."""
    sc = load_scenario(path)
    ctx = DeviceContext(clock=lambda: 0.0, scenario=sc, seed=1)
    cam = open_device("camera", "mock", context=ctx, width=W, height=H, fx=400, fy=400)
    laser = open_device("laser", "mock", context=ctx)
    for d in (cam, laser):
        d.configure()
        d.activate()
    laser.write(LaserCommand(True))
    world, surf = shared_world(ctx), sc.surface_model()
    q, missed = world.q, []
    for t in np.linspace(0.0, sc.path_duration_s, 12):
        xy = sc.tool_xy(t)
        T = tool_pose_on_plane(xy, float(surf.height(xy[0], xy[1])) + TIP_RADIUS_M)
        q = pa10_model.PA10.solve_ik(np.linalg.inv(sc.base_transform()) @ T, q)
        with world.lock:
            world.q = q
        if extract_marks(cam.read().data, 32) is None:
            missed.append(round(float(t), 2))
    for d in (cam, laser):
        d.close()
    assert len(missed) <= 1, f"marks not found at t = {missed} s"


def test_with_scenario_swaps_only_the_scenario():
    loaded = load_config(MOCK)
    target = SUITE[0]
    swapped = detection.with_scenario(loaded, target, cell="bench7")
    assert swapped.scenario_path == target.resolve()
    assert swapped.model.cell == "bench7" and loaded.model.cell == "cell1"
    assert swapped.model.devices == loaded.model.devices
    assert loaded.scenario_path.name == "step_3mm.yaml"  # the original is untouched


def test_metrics_and_pooling_follow_the_counts():
    a = {"tp": 1, "fp": 2, "fn": 0, "localization_error_mm": [1.5], "delay_ms": [40.0]}
    b = {"tp": 1, "fp": 0, "fn": 1, "localization_error_mm": [4.5], "delay_ms": [80.0]}
    m = detection.metrics(a)
    assert m["precision"] == pytest.approx(1 / 3, abs=1e-4) and m["recall"] == 1.0
    flat = detection.metrics({"tp": 0, "fp": 0, "fn": 0, "localization_error_mm": [],
                              "delay_ms": []})
    assert flat["precision"] is None and flat["recall"] is None
    entries = [{"name": n, "status": st, "fused": detection.metrics(e),
                "force_only": detection.metrics(e)}
               for n, st, e in (("a", "ok", a), ("b", "fault", b))]
    entries.append({"name": "c", "status": "error", "fused": None, "force_only": None})
    o = detection.overall(entries)
    assert (o["scenarios"], o["ok"], o["pooled"], o["failed"]) == (3, 1, 2, ["b", "c"])
    f = o["fused"]
    assert (f["tp"], f["fp"], f["fn"]) == (2, 2, 1)
    assert f["precision"] == 0.5 and f["recall"] == pytest.approx(2 / 3, abs=1e-4)
    assert f["localization_error_mm"]["median"] == 3.0
    assert f["localization_error_mm"]["max"] == 4.5 and f["delay_ms"]["median"] == 60.0


def _short(src: Path, dst: Path) -> None:
    """A copy of a suite file on a 20 mm path at 20 mm/s (about 2 s simulated)."""
    sc = load_scenario(src)
    text = src.read_text()
    p = sc.path
    old = (f"path: {{start_m: [{p.start_m[0]}, {p.start_m[1]}], end_m: [{p.end_m[0]}, "
           f"{p.end_m[1]}], speed_mps: {p.speed_mps}, settle_s: {p.settle_s}}}")
    assert old in text
    text = text.replace(old, "path: {start_m: [-0.01, 0.0], end_m: [0.01, 0.0], "
                             "speed_mps: 0.02, settle_s: 0.1}")
    text = text.replace(f"center_m: [{sc.marks.center_m[0]}, {sc.marks.center_m[1]}]",
                        "center_m: [0.03, 0.0]", 1)
    dst.write_text(text)


def test_bench_runs_a_short_suite_and_scores_it_from_the_summaries(tmp_path, capsys):
    suite = tmp_path / "suite"
    suite.mkdir()
    _short(detection.DEFAULT_SUITE / "step_down_03mm.yaml", suite / "a_step.yaml")
    (suite / "b_broken.yaml").write_text("name: broken\nsurface: {discontinuity: {kind: step}}\n")
    sums = tmp_path / "summaries"
    rc = vfd_main(["bench", "detection", "--suite", str(suite), "--json",
                   "--summaries", str(sums), "--out", str(tmp_path / "out.json")])
    doc = json.loads(capsys.readouterr().out)  # --json: stdout is only the document
    assert rc == 1  # one scenario could not run
    assert doc == json.loads((tmp_path / "out.json").read_text())
    assert doc["bench"] == "detection" and doc["backend"] == "mock" and doc["wall_time_s"] > 0
    ok, broken = doc["scenarios"]
    assert broken["status"] == "error" and "height_mm" in broken["fault"]
    assert broken["fused"] is None and broken["name"] == "b_broken"
    assert ok["status"] == "ok" and ok["name"] == "step_down_03mm"
    assert ok["kind"] == "step -3mm" and ok["ground_truth"] == 1
    summary = json.loads((sums / "a_step.json").read_text())
    assert not (sums / "b_broken.json").exists()
    assert ok["sim_time_s"] == summary["duration_s"] == pytest.approx(1.6)
    for path in detection.PATHS:
        ev, m = summary["evaluation"][path], ok[path]
        assert (m["tp"], m["fp"], m["fn"]) == (ev["tp"], ev["fp"], ev["fn"])
        found = summary["detections" if path == "fused" else "force_only_alarms"]
        assert m["tp"] + m["fp"] == len(found) and m["tp"] + m["fn"] == 1
        assert m["precision"] == (round(m["tp"] / len(found), 4) if found else None)
        assert m["recall"] == m["tp"]
        errs = ev["localization_error_mm"]
        assert m["localization_error_mm"]["values"] == errs
        assert m["localization_error_mm"]["max"] == (max(errs) if errs else None)
        assert m["delay_ms"]["values"] == ev["delay_ms"]
    o = doc["overall"]
    assert (o["scenarios"], o["ok"], o["pooled"], o["failed"]) == (2, 1, 1, ["b_broken"])
    assert {k: o["fused"][k] for k in ("tp", "fp", "fn")} == \
           {k: ok["fused"][k] for k in ("tp", "fp", "fn")}
    # the short step is found by force (the mock's f_z jumps by k·h = 15 N)
    assert ok["force_only"]["tp"] == 1
    assert ok["force_only"]["localization_error_mm"]["max"] <= 10.0


def test_bad_suite_folder_is_a_usage_error(tmp_path, capsys):
    rc = vfd_main(["bench", "detection", "--suite", str(tmp_path / "nope")])
    assert rc == 2
    assert "suite folder not found" in capsys.readouterr().err


# -- randomised suites -------------------------------------------------------------------------
def test_random_scenarios_are_within_the_documented_ranges_and_in_view():
    from vfd_hal.bench import random_suite as rs
    from vfd_hal.scenario import Scenario
    from vfd_hal.task import Task

    R = rs.RANGES
    kinds = set()
    for i in range(30):
        doc = rs.draw_scenario(3, i, K, W, H, NOMINAL.T_tool_camera())
        sc = Scenario.model_validate({k: v for k, v in doc.items() if not k.startswith("_")})
        d = sc.surface.discontinuity
        kinds.add(d.kind)
        assert R.speed_mps[0] <= sc.path.speed_mps <= R.speed_mps[1]
        assert R.noise_n[0] <= sc.noise.std_n <= R.noise_n[1]
        assert R.stiffness_n_per_m[0] <= sc.surface.stiffness_n_per_m <= R.stiffness_n_per_m[1]
        assert R.contact_force_n[0] <= sc.contact_force_n <= R.contact_force_n[1]
        assert R.mark_square_m[0] <= sc.marks.spacing_m <= R.mark_square_m[1]
        assert len(sc.surface.patches) <= R.patches[1]
        assert abs(sc.path.start_m[1]) <= R.path_offset_m and sc.path.end_m[0] > sc.path.start_m[0]
        # the marks fit the view, whole, from the ready pose and all along the path
        assert Task.from_scenario(sc).view_problems(K, W, H, NOMINAL.T_tool_camera()) == []
        if d.kind == "flat":
            assert sc.ground_truth() == []
            continue
        if d.kind == "step":
            assert R.step_mm[0] <= abs(d.height_mm) <= R.step_mm[1]
        else:
            assert R.crease_deg[0] <= abs(d.angle_deg) <= R.crease_deg[1]
        # the line ±30° from perpendicular to the path (world +x)
        off = (d.direction_deg - 90.0) % 180.0
        assert min(off, 180.0 - off) <= R.line_off_perpendicular_deg + 1e-9
        (g,) = sc.ground_truth()
        before = math.dist(g["position_m"][:2], sc.path.start_m)
        assert R.before_line_m[0] - 1e-4 <= before <= R.before_line_m[1] + 1e-4
        assert before >= sc.path_length_m / 2 - 1e-4                   # the path's second half
        assert sc.path_length_m - before >= R.after_line_min_m - 1e-4  # the tool crosses it
        # no mark lies across the line
        gap = np.abs(sc.surface_model().signed_distance_to_line(*sc.mark_centers().T))
        assert np.all(gap >= sc.marks.size_m / 2)
    assert kinds == {"step", "crease", "flat"}


def test_random_suites_are_reproducible_and_independent_of_n(tmp_path):
    from vfd_hal.bench import random_suite as rs

    a = rs.write_suite(tmp_path / "a", 2, 9, K, W, H, NOMINAL.T_tool_camera())
    b = rs.write_suite(tmp_path / "b", 4, 9, K, W, H, NOMINAL.T_tool_camera())
    assert [p.read_text() for p in a] == [p.read_text() for p in b[:2]]
    other = rs.write_suite(tmp_path / "c", 2, 10, K, W, H, NOMINAL.T_tool_camera())
    assert [p.read_text() for p in a] != [p.read_text() for p in other]
    for p in b:  # each file is a valid scenario with its intent on the first line
        assert p.read_text().startswith("# Random scenario ")
        load_scenario(p)


def test_bench_random_runs_the_drawn_scenarios_and_keeps_them(tmp_path, capsys):
    out = tmp_path / "drawn"
    rc = vfd_main(["bench", "detection", "--random", "1", "--seed", "4", "--write", str(out),
                   "--json"])
    doc = json.loads(capsys.readouterr().out)
    files = sorted(out.glob("*.yaml"))
    assert [f.name for f in files] == ["random4_000.yaml"]
    assert doc["random"] == {"n": 1, "seed": 4, "written": str(out)}
    (entry,) = doc["scenarios"]
    assert entry["file"] == str(files[0])
    assert rc == (0 if entry["status"] == "ok" else 1)
    assert entry["fused"] is not None and entry["ground_truth"] in (0, 1)
    assert vfd_main(["bench", "detection", "--write", str(out)]) == 2   # --write needs --random
    assert "--write needs --random" in capsys.readouterr().err
