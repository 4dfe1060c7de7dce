"""The default experiment (configs/sim.yaml) in PyBullet: the paper's Fig. 8/9 result."""

from __future__ import annotations

import numpy as np
import pytest

from tests.paths import CONFIGS
from vfd_hal.config import load_config
from vfd_hal.runtime.runner import CellRun


def test_default_sim_experiment_fuses_away_the_friction_alarms():
    cell = CellRun(load_config(CONFIGS / "sim.yaml"), progress=False)
    s = cell.run()
    assert s["status"] == "ok", s["fault"]
    fused, force_only = s["evaluation"]["fused"], s["evaluation"]["force_only"]
    assert fused["tp"] == 1 and fused["fp"] == 0 and fused["fn"] == 0, s["detections"]
    assert fused["localization_error_mm"][0] < 5.0
    # friction on the sticky patch fools the force path alone (paper Fig. 1 and 8) ...
    assert force_only["fp"] >= 1, s["force_only_alarms"]
    # ... at least one of them on the patch, far from the discontinuity
    patch = cell.scenario.surface.patches[0]
    assert any(abs(a["position_m"][0] - patch.center_m[0]) < patch.radius_m + 0.005
               for a in s["force_only_alarms"]), s["force_only_alarms"]
    assert s["lines"]["detected"] > 50 and s["lines"]["tracked"] > 20
    assert s["shutdown"] == {"arm_stopped": True, "laser_off": True, "errors": []}


@pytest.mark.parametrize("disc", [
    {"kind": "step", "height_mm": 4.0, "point_m": [0.0, 0.003], "direction_deg": 241.0},
    {"kind": "step", "height_mm": -3.0, "point_m": [0.0, 0.0], "direction_deg": 60.0},
    {"kind": "crease", "angle_deg": 30.0, "point_m": [0.0, 0.0], "direction_deg": 270.0},
    {"kind": "crease", "angle_deg": -25.0, "point_m": [0.002, 0.0], "direction_deg": 295.0},
], ids=["step_up_oblique", "step_down_60", "crease_30", "crease_convex_oblique"])
def test_pybullet_surface_is_the_scenarios_surface(disc):
    """The collision boxes PyBullet builds carry the scenario's heights: vertical rays hit
    them where `Surface.height` says, for oblique lines and creases too (the boxes were once
    built from an improper rotation, which left every line along world y and every crease a
    box in mid-air)."""
    pb = pytest.importorskip("pybullet")
    from vfd_hal.scenario import Scenario
    from vfd_sim.pybullet_world import PyBulletWorld

    sc = Scenario.model_validate({
        "surface": {"discontinuity": disc}, "marks": {"center_m": [0.0, 0.0]},
        "path": {"start_m": [-0.05, 0.0], "end_m": [0.03, 0.0]}})
    world = PyBulletWorld(sc, 1)
    try:
        pb.resetBasePositionAndOrientation(world.robot, [5, 5, 5], [0, 0, 0, 1],
                                           physicsClientId=world.cid)  # out of the rays' way
        xy = np.random.default_rng(0).uniform(-0.06, 0.06, (300, 2))
        surf = sc.surface_model()
        # Bullet rounds box edges (its collision margin): leave the line's neighbourhood out
        far = np.abs(surf.signed_distance_to_line(xy[:, 0], xy[:, 1])) > 0.004
        hits = pb.rayTestBatch([(x, y, 0.3) for x, y in xy], [(x, y, -0.3) for x, y in xy],
                               physicsClientId=world.cid)
        assert all(h[0] in world.surface_ids for h in hits)
        z = np.array([h[3][2] for h in hits])
        np.testing.assert_allclose(z[far], surf.height(xy[far, 0], xy[far, 1]), atol=2e-5)
    finally:
        world.close()
