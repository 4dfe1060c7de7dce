"""Desired image trajectory s_d(t) of the four marks (paper §II: γ(t) → s_d(t)).

The planned 3-D trajectory is the tool tip sliding along a path on the surface with the
tool perpendicular to it (`vfd_hal.task.Task.tool_pose` plans it from the task); the camera
rides on the tool (`T_tool_cam`), so the desired features are the marks projected from the
planned camera pose at time t. ∂s_d/∂t is a central difference over `dt_s`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# Tool frame pointing straight down at the base plane: z_tool = −z_world, x_tool = x_world.
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def tool_pose_on_plane(xy: np.ndarray, z: float = 0.0) -> np.ndarray:
    """4×4 world pose of a tool touching the base plane at (x, y, z), pointing down."""
    T = np.eye(4)
    T[:3, :3] = R_DOWN
    T[:3, 3] = (float(xy[0]), float(xy[1]), z)
    return T


def project(K: np.ndarray, T_world_cam: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N×2) of world points seen from a camera at T_world_cam."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    pc = (np.asarray(points_world) - t) @ R  # R^T (p - t), row-wise
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:3]


class ImageTrajectory:
    """s_d(t) and ∂s_d/∂t for marks at `marks_world` (4×3) seen along a planned path.

    `tool_pose(t)` gives the planned 4×4 world pose of the tool, or a 2-vector: the tip on
    the base plane, the tool pointing down (`tool_pose_on_plane`)."""

    def __init__(self, K: np.ndarray, marks_world: np.ndarray,
                 tool_pose: Callable[[float], np.ndarray], T_tool_cam: np.ndarray,
                 dt_s: float = 1e-3) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        self.marks_world = np.asarray(marks_world, dtype=np.float64)
        self._tool_pose = tool_pose
        self.T_tool_cam = np.asarray(T_tool_cam, dtype=np.float64)
        self.dt_s = dt_s

    def tool_pose(self, t: float) -> np.ndarray:
        """The planned 4×4 world pose of the tool at time t."""
        T = np.asarray(self._tool_pose(t), dtype=np.float64)
        return tool_pose_on_plane(T) if T.shape == (2,) else T

    def camera_pose(self, t: float) -> np.ndarray:
        return self.tool_pose(t) @ self.T_tool_cam

    def s_d(self, t: float) -> np.ndarray:
        return project(self.K, self.camera_pose(t), self.marks_world)

    def depths(self, t: float) -> np.ndarray:
        """Depth (m, along the optical axis) of each mark from the planned camera pose."""
        T = self.camera_pose(t)
        return (self.marks_world - T[:3, 3]) @ T[:3, 2]

    def ds_d(self, t: float) -> np.ndarray:
        h = self.dt_s
        return (self.s_d(t + h) - self.s_d(t - h)) / (2 * h)

    def contact_point_px(self, tip_in_tool: np.ndarray | None = None) -> np.ndarray:
        """p_c: the tool tip (origin of the tool frame by default) in the image."""
        tip = np.zeros(3) if tip_in_tool is None else np.asarray(tip_in_tool)
        T_cam_tool = np.linalg.inv(self.T_tool_cam)
        p = T_cam_tool[:3, :3] @ tip + T_cam_tool[:3, 3]
        uv = self.K @ p
        return uv[:2] / uv[2]
