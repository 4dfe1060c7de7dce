"""Test image utilities for the light path: the mock cell's detector and truth lines."""

from __future__ import annotations

import numpy as np

from vfd_hal.calibration import NOMINAL
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
from vfd_hal.runtime.app_nodes import cell_light_config
from vfd_sim.render import demo_surface, look_down_pose, mock_cell_intrinsics, project_points

K_CELL = mock_cell_intrinsics().matrix()
# the light section of configs/mock.yaml, sim.yaml and hil.yaml
CELL_LIGHT = LightConfig(laser_side=(0.0, 1.0), crease_check_breaks=True, min_ring_extent_px=30)


def cell_detector() -> StructuredLightDetector:
    """The detector as the mock cell's detector node builds it (geometry: NOMINAL)."""
    det = StructuredLightDetector(cell_light_config(CELL_LIGHT, NOMINAL))
    det.set_camera(K_CELL)
    return det


def top_edge_px(edge_deg: float, height_m: float, offset_m: float) -> np.ndarray:
    """The mock cell's step truth: the upper side's edge projected (2×2 px)."""
    from vfd_drivers.pa10 import model as pa10_model
    surf = demo_surface("step", edge_deg, offset_m=offset_m, height_m=height_m)
    T = look_down_pose(0.0, 0.0, pa10_model.CAMERA_STANDOFF)
    return project_points(K_CELL, np.linalg.inv(T), surf.line_points(0.05, z=max(height_m, 0.0)))
