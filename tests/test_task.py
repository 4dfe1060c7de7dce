"""The task (vfd_hal/task.py): the ready pose, s_d(t) and the view check follow from the layout
and the cell geometry, checked against pinhole projections written out by hand."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from tests.paths import CONFIGS
from vfd_hal.calibration import NOMINAL
from vfd_hal.config import load_config
from vfd_hal.control.trajectory import project
from vfd_hal.errors import ConfigError
from vfd_hal.runtime.runner import run_duration
from vfd_hal.scenario import Scenario
from vfd_hal.task import Task, TaskConfig, task_of

F, CX, CY, W, H = 400.0, 159.5, 119.5, 320, 240
K = np.array([[F, 0.0, CX], [0.0, F, CY], [0.0, 0.0, 1.0]])
T_TOOL_CAM = NOMINAL.T_tool_camera()
OFFSET = 0.03    # the nominal camera: 30 mm off the tool axis (flange +x) ...
STANDOFF = 0.20  # ... 0.20 m above the surface the tool touches


def flat_task(start, end, marks, size=0.012) -> Task:
    return Task(marks_world=np.asarray(marks, float), mark_size_m=size,
                start_m=np.asarray(start, float), end_m=np.asarray(end, float),
                speed_mps=0.01, settle_s=0.5, contact_force_n=10.0)


SQUARE = [[0.0, -0.02, 0.0], [0.04, -0.02, 0.0], [0.04, 0.02, 0.0], [0.0, 0.02, 0.0]]


@pytest.mark.parametrize("heading_deg", [0.0, 90.0, -135.0])
def test_the_tool_points_down_and_the_camera_looks_ahead_along_the_path(heading_deg):
    a = math.radians(heading_deg)
    d = np.array([math.cos(a), math.sin(a), 0.0])
    task = flat_task([0.0, 0.0, 0.0], 0.05 * d, SQUARE)
    T = task.ready_pose(T_TOOL_CAM, 0.002)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 0.002], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)   # tool z into it
    cam = (T @ T_TOOL_CAM)[:3, 3]
    np.testing.assert_allclose(cam[:2], OFFSET * d[:2], atol=1e-12)     # ahead, on the path
    assert cam[2] == pytest.approx(0.002 + STANDOFF, abs=1e-12)
    # half way along the path the tool is half way along it, still pointing down
    Tm = task.tool_pose(0.5 + 2.5, T_TOOL_CAM)
    np.testing.assert_allclose(Tm[:3, 3], 0.025 * d, atol=1e-12)


def test_s_d_is_the_pinhole_projection_from_the_planned_camera():
    task = flat_task([-0.05, 0.0, 0.0], [0.0, 0.0, 0.0], SQUARE)
    traj = task.trajectory(K, T_TOOL_CAM)
    for t in (0.0, 0.5, 3.0, 5.5, 9.0):
        x_tool = -0.05 + 0.01 * min(max(t - 0.5, 0.0), 5.0)
        cam = np.array([x_tool + OFFSET, 0.0, STANDOFF])
        m = np.asarray(SQUARE)
        # looking straight down, image u along world +x, image v along world −y
        u = CX + F * (m[:, 0] - cam[0]) / cam[2]
        v = CY - F * (m[:, 1] - cam[1]) / cam[2]
        np.testing.assert_allclose(traj.s_d(t), np.column_stack([u, v]), atol=1e-9)
        np.testing.assert_allclose(traj.depths(t), STANDOFF, atol=1e-12)


def test_view_check_names_the_mark_that_leaves_the_image():
    # the mark square 0.06 m wide sits ahead of a 5 cm path: in view all along
    ok = flat_task([-0.05, 0.0, 0.0], [0.0, 0.0, 0.0], SQUARE)
    assert ok.view_problems(K, W, H, T_TOOL_CAM) == []
    # a 15 cm path: at its end the camera is at x = 0.13, mark 0 (x = 0) at
    # u = 159.5 + 400·(0 − 0.13)/0.2 = −100.5 px, well outside
    long = flat_task([-0.05, 0.0, 0.0], [0.10, 0.0, 0.0], SQUARE)
    problems = long.view_problems(K, W, H, T_TOOL_CAM)
    assert problems and "mark 0" in problems[0] and "outside the 320×240 image" in problems[0]
    assert "at the ready pose" not in problems[0]   # it fits at the start
    last = long.view_problems(K, W, H, T_TOOL_CAM, samples=2)[-1]
    u = float(re.search(r"would be at \((-?\d+), ", last).group(1))
    assert abs(u - (CX + F * (0.0 - 0.13) / STANDOFF)) <= 1.0, last
    # marks out of view already at the ready pose: said once, at the ready pose
    far = flat_task([-0.05, 0.0, 0.0], [0.0, 0.0, 0.0], np.asarray(SQUARE) + [0.2, 0, 0])
    assert far.view_problems(K, W, H, T_TOOL_CAM)[0].startswith("mark 0 at the ready pose")
    # the mark's own radius counts: 12 mm across at 0.2 m and f 400 px is 12 px of radius, plus
    # the 2 px margin: a centre must stay 14 px from the border. At the ready pose (camera at
    # x = −0.02) u = 319 − 14 = 305 px is x = −0.02 + (305 − 159.5)·0.2/400 = 0.05275 m
    for x, fits in ((0.05275 - 1e-4, True), (0.05275 + 1e-4, False)):
        one = flat_task([-0.05, 0, 0], [-0.0499, 0, 0], [[x, 0.0, 0.0]] * 4)
        assert (one.view_problems(K, W, H, T_TOOL_CAM, samples=2) == []) is fits, x


def _step_up_scenario(height_mm: float, line_x: float = 0.0) -> Scenario:
    return Scenario.model_validate({
        "surface": {"discontinuity": {"kind": "step", "height_mm": height_mm,
                                      "point_m": [line_x, 0.0], "direction_deg": 270}},
        "marks": {"center_m": [-0.005, 0.0], "spacing_m": 0.06},
        "path": {"start_m": [-0.045, 0.0], "end_m": [0.01, 0.0], "speed_mps": 0.01},
        "robot_base_m": [0.0, 0.0, 0.0]})


def test_a_scenario_plans_its_path_level_at_the_touch_down_height():
    # the plan does not know the discontinuity: a step up 8 mm ahead leaves it level
    sc = _step_up_scenario(8.0)
    surf = sc.surface_model()
    z0, z1 = float(surf.height(-0.045, 0.0)), float(surf.height(0.01, 0.0))
    assert z1 - z0 == pytest.approx(0.008, abs=1e-9)          # the surface does step up
    task = Task.from_scenario(sc)
    assert task.start_m[2] == pytest.approx(z0) and task.end_m[2] == pytest.approx(z0)
    for t in (0.0, 3.0, task.duration_s):
        assert task.tip(t)[2] == pytest.approx(z0, abs=1e-12)


def test_the_view_check_puts_the_tool_on_the_surface_it_will_touch():
    # configs/scenarios/suite/crease_45deg's layout: the far side rises at 45°. The force loop
    # carries the tool up it, and the camera with it (21 mm at the path's end), away from mark 0
    # left on the low side: seen from there it fits. Seen from the level plan it would leave
    # the image (the check used the plan, and refused this layout, when the plan went level).
    sc = Scenario.model_validate({
        "surface": {"discontinuity": {"kind": "crease", "angle_deg": 45.0, "point_m": [0.0, 0.0],
                                      "direction_deg": 270}},
        "marks": {"center_m": [-0.005, 0.0], "spacing_m": 0.06},
        "path": {"start_m": [-0.045, 0.0], "end_m": [0.01, 0.0], "speed_mps": 0.01},
        "robot_base_m": [0.0, 0.0, 0.0]})
    task = Task.from_scenario(sc)
    assert task.end_m[2] == pytest.approx(0.0) and task.surface_height(0.01, 0.0) > 0.009
    assert task.view_problems(K, W, H, T_TOOL_CAM) == []
    level = Task(marks_world=task.marks_world, mark_size_m=task.mark_size_m,
                 start_m=task.start_m, end_m=task.end_m, speed_mps=task.speed_mps,
                 settle_s=task.settle_s, contact_force_n=task.contact_force_n)
    problems = level.view_problems(K, W, H, T_TOOL_CAM)
    assert problems and problems[0].startswith("mark 0 at t = "), problems
    t = float(re.search(r"at t = ([0-9.]+) s", problems[0]).group(1))
    assert task.tip(t)[0] > 0.0        # past the line, where the surface has risen


def test_a_task_section_is_the_same_task_as_the_scenario():
    sc = Scenario.model_validate({
        "surface": {"discontinuity": {"kind": "flat"}},
        "marks": {"center_m": [0.03, 0.0], "spacing_m": 0.06},
        "path": {"start_m": [-0.05, 0.0], "end_m": [0.0, 0.0], "speed_mps": 0.01},
        "robot_base_m": [0.0, 0.0, 0.0], "contact_force_n": 12.0})
    marks = [[0.0, -0.03, 0.0], [0.06, -0.03, 0.0], [0.06, 0.03, 0.0], [0.0, 0.03, 0.0]]
    cfg = TaskConfig.model_validate({
        "marks_m": marks, "path": {"start_m": [-0.05, 0.0, 0.0], "end_m": [0.0, 0.0, 0.0]},
        "contact_force_n": 12.0})
    a, b = Task.from_scenario(sc).trajectory(K, T_TOOL_CAM), cfg.task().trajectory(K, T_TOOL_CAM)
    for t in (0.0, 2.0, 5.4):
        # the scenario orders its marks counter-clockwise from (−, −), as `marks` does
        np.testing.assert_allclose(a.s_d(t), b.s_d(t), atol=1e-9)
    assert cfg.task().contact_force_n == 12.0 and cfg.task().duration_s == pytest.approx(5.5)


def test_a_cell_config_with_a_task_and_no_scenario(tmp_path):
    text = (CONFIGS / "cell.yaml").read_text().replace(
        "scenario: scenarios/step_3mm.yaml", "")
    text += ("task:\n  marks_m: [[0.58, -0.03, 0], [0.64, -0.03, 0], [0.64, 0.03, 0], "
             "[0.58, 0.03, 0]]\n  path: {start_m: [0.55, 0, 0], end_m: [0.615, 0, 0], "
             "speed_mps: 0.01}\n  contact_force_n: 8\n")
    path = tmp_path / "cell.yaml"
    path.write_text(text)
    loaded = load_config(path, load_backends=False)
    task = task_of(loaded)
    assert task.contact_force_n == 8.0
    np.testing.assert_allclose(task.start_m, [0.55, 0.0, 0.0])
    assert run_duration(loaded, None, None) == pytest.approx(0.5 + 6.5 + 0.5)
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("[0.58, 0.03, 0]]", "[0.58, 0.03]]"))
    with pytest.raises(ConfigError, match="task.marks_m"):
        load_config(bad, load_backends=False)


def _crease_layout(angle_deg: float, marks_y: float = 0.015) -> Scenario:
    # seed 8181's layout 21: a +44° crease 13° off perpendicular, two marks on the tilted side
    disc = ({"kind": "crease", "angle_deg": angle_deg, "point_m": [0.0, 0.0079],
             "direction_deg": 282.64} if angle_deg else {"kind": "flat"})
    return Scenario.model_validate({
        "surface": {"discontinuity": disc},
        "marks": {"center_m": [-0.0001, marks_y], "spacing_m": 0.0669, "size_m": 0.012},
        "path": {"start_m": [-0.0514, 0.0079], "end_m": [0.0126, 0.0079],
                 "speed_mps": 0.01127},
        "robot_base_m": [0.0, 0.0, 0.0]})


@pytest.mark.parametrize("seed", range(6))
def test_the_view_check_predicts_each_rendered_marks_extent(seed):
    # the check bounds each mark by its rim lifted onto the surface, as the marks are painted:
    # the rendered mark's pixels lie within its predicted box (to 1 px of the raster's
    # rounding), and fill it to within 1.5 px
    from vfd_sim.analytic_render import AnalyticRenderer
    from vfd_sim.render import Mark, mock_cell_intrinsics

    rng = np.random.default_rng(seed)
    sc = _crease_layout(float(rng.choice([-1, 1]) * rng.uniform(20, 45)),
                        float(rng.uniform(-0.01, 0.015)))
    task = Task.from_scenario(sc)
    intr = mock_cell_intrinsics()
    K_cell = intr.matrix()
    T_cam = task._contact_pose(float(rng.uniform(0, task.duration_s)), T_TOOL_CAM) @ T_TOOL_CAM
    rims = task.mark_rims()
    for i, c in enumerate(task.marks_world):
        one = AnalyticRenderer(intr, sc.surface_model(), [Mark(tuple(c), size_m=0.012, grey=5)],
                               background=60).render(T_cam, laser_on=False)
        v, u = np.nonzero(one < 30)
        uv = project(K_cell, T_cam, rims[i])
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        if lo.min() < 0 or hi[0] > intr.width - 1 or hi[1] > intr.height - 1:
            continue   # partly outside: the check would refuse it anyway
        got_lo, got_hi = np.array([u.min(), v.min()]), np.array([u.max(), v.max()])
        box = (i, lo, hi, got_lo, got_hi)
        assert np.all(got_lo >= lo - 1.0) and np.all(got_hi <= hi + 1.0), box
        assert np.all(got_lo <= lo + 1.5) and np.all(got_hi >= hi - 1.5), box


def test_the_view_check_refuses_a_tilted_mark_a_level_disc_would_let_through():
    # seed 8181's layout 21 was admitted by a check that bounded each mark by a level disc of
    # its size (15 px of radius: 3 px inside the 2 px margin); painted on the 44° side, 40 mm
    # up, it images 40×33 px near the image's top-right corner and the run lost it at the top
    # border (`features_lost` at 1.16 s). Its rim says so before the arm moves.
    task = Task.from_scenario(_crease_layout(44.32))
    problems = task.view_problems(K, W, H, T_TOOL_CAM)
    assert problems and problems[0].startswith("mark 2 at the ready pose"), problems
    assert "mark 40×33 px" in problems[0], problems
    # a level disc of the mark's size, at its centre's depth, would have passed the margin
    T_cam = task.ready_pose(T_TOOL_CAM, 0.0) @ T_TOOL_CAM
    c = task.marks_world[2]
    (u, v), = project(K, T_cam, c[None])
    r = F * task.mark_size_m / 2 / float((c - T_cam[:3, 3]) @ T_cam[:3, 2])
    assert min(u - r, W - 1 - u - r, v - r, H - 1 - v - r) > 2.0 + 0.5, (u, v, r)
