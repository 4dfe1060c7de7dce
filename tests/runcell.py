"""Helpers to build and run mock cells in tests."""

from __future__ import annotations

from tests.paths import CONFIGS
from vfd_hal.config import load_config
from vfd_hal.runtime.runner import CellRun


def mock_cell(duration_s: float | None = None, small_camera: bool = False,
              remote: tuple[str, ...] = (), listen: list[str] | None = None,
              **safety) -> CellRun:
    """configs/mock.yaml, optionally with a 160×120 camera (same field of view, faster),
    other safety limits, or some nodes in another process."""
    loaded = load_config(CONFIGS / "mock.yaml")
    if small_camera:
        from vfd_sim.mock_backends import MockCameraParams

        p = loaded.device_params["camera"]
        loaded.device_params["camera"] = MockCameraParams(
            **{**p.model_dump(), "width": 160, "height": 120, "fx": p.fx / 2, "fy": p.fy / 2})
    if safety:
        loaded.model.safety = loaded.model.safety.model_copy(update=safety)
    return CellRun(loaded, duration_s=duration_s, progress=False, remote=remote, listen=listen)


def world(cell: CellRun):
    return cell.context.shared["mock_world"]
