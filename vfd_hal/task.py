"""The task of a cell and what follows from it: the ready pose, s_d(t), whether it can be seen.

A task is what the paper's experiment needs to know about the work piece (Pomares et al.
§II): the four grey marks (3-D centres, their size), the planned tool path on the surface
(start, end, speed, the time spent in contact before moving) and the contact force F_d.
A simulated cell takes it from its scenario (`Task.from_scenario`); a real cell states it
in its config's `task:` section (`TaskConfig`, positions in the robot base frame).

With the cell's geometry (`vfd_hal.calibration`: the camera on the tool, T_tool_camera)
the task gives

* the tool's planned pose at time t (`tool_pose`): the tip on the path, the tool
  perpendicular to the surface (tool z into the surface), turned about its axis so that
  the camera's offset from the tool axis points along the path: the camera looks ahead of
  the tool, at the discontinuity before the tool reaches it;
* the ready pose (`ready_pose`): the planned pose at t = 0 lifted by a clearance, from
  which the force loop brings the tool into contact;
* the desired image trajectory s_d(t) of the marks (`trajectory`);
* whether the marks are in the camera's view, with their size, all along the path
  (`view_problems`): the pre-flight check that a layout can work at all.

The plan is a straight segment: it does not know the discontinuity the run is there to
find (the paper's premise). Where the surface is known (a simulated cell's scenario), the
pre-flight view check places the tool where the force loop will hold it, on the surface
under the planned tip, rather than on the plan.

Pure numpy; frames as in `vfd_hal.calibration` (`T_a_b` maps b coordinates to a).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from vfd_hal.control.trajectory import R_DOWN, ImageTrajectory, project

Vec3 = tuple[float, float, float]
READY_CLEARANCE_M = 0.002  # tip above the path's start at the ready pose (sim arms start there)
_UP = np.array([0.0, 0.0, 1.0])


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TaskPathConfig(_Model):
    """The planned tool-tip path: a straight segment on the surface."""

    start_m: Vec3 = Field(description="where the tool tip touches down (base frame, m)")
    end_m: Vec3 = Field(description="where it stops (base frame, m)")
    speed_mps: float = Field(0.01, gt=0, description="speed along the path (m/s)")
    settle_s: float = Field(0.5, ge=0, description="time in contact before moving (s)")

    @model_validator(mode="after")
    def _distinct(self) -> TaskPathConfig:
        if math.dist(self.start_m, self.end_m) < 1e-6:
            raise ValueError("start_m and end_m must differ")
        return self


class TaskConfig(_Model):
    """The `task:` section of a cell config (a real cell, or a simulated one without a
    scenario): positions in the robot base frame, z up, the surface under the marks."""

    marks_m: tuple[Vec3, Vec3, Vec3, Vec3] = Field(
        description="the centres of the four grey marks (m), any order")
    mark_size_m: float = Field(0.012, gt=0, description="diameter of a mark (m)")
    path: TaskPathConfig
    contact_force_n: float = Field(10.0, gt=0, description="desired contact force F_d (N)")

    def task(self) -> Task:
        return Task(marks_world=np.asarray(self.marks_m, dtype=np.float64),
                    mark_size_m=self.mark_size_m,
                    start_m=np.asarray(self.path.start_m, dtype=np.float64),
                    end_m=np.asarray(self.path.end_m, dtype=np.float64),
                    speed_mps=self.path.speed_mps, settle_s=self.path.settle_s,
                    contact_force_n=self.contact_force_n)


def _yaw(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Task:
    """A task in the world frame (`T_world_base` places the robot's base in it)."""

    marks_world: np.ndarray          # (4, 3) mark centres
    mark_size_m: float
    start_m: np.ndarray              # (3,) tip on the surface where the path starts
    end_m: np.ndarray                # (3,)
    speed_mps: float
    settle_s: float
    contact_force_n: float
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    # the surface's height z(x, y) (world, m) where it is known (simulation): where the
    # tool will really be in contact, for the view check; None: the plan's height
    surface_height: Callable[[float, float], float] | None = None

    def __post_init__(self) -> None:
        m = np.asarray(self.marks_world, dtype=np.float64)
        if m.shape != (4, 3) or not np.all(np.isfinite(m)):
            raise ValueError(f"task: expected four finite 3-D mark centres, got {m.tolist()}")

    @classmethod
    def from_scenario(cls, sc) -> Task:
        """The task of a simulated cell: its scenario's marks, path and force. The path is
        planned level at the height where the tool touches down, as a plan made without
        knowing the discontinuity would be (one that climbed to the far side's height over
        the whole path had the visual loop lift the tool off before a big step up); the
        force loop keeps the tool on the surface."""
        surf = sc.surface_model()

        def height(x: float, y: float) -> float:
            return float(surf.height(x, y))

        (x0, y0), (x1, y1) = sc.path.start_m, sc.path.end_m
        z0 = height(x0, y0)
        return cls(marks_world=sc.marks_world(), mark_size_m=sc.marks.size_m,
                   start_m=np.array([x0, y0, z0]), end_m=np.array([x1, y1, z0]),
                   speed_mps=sc.path.speed_mps, settle_s=sc.path.settle_s,
                   contact_force_n=sc.contact_force_n, T_world_base=sc.base_transform(),
                   surface_height=height)

    # -- the path ------------------------------------------------------------------------
    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end_m - self.start_m))

    @property
    def duration_s(self) -> float:
        """Settling plus travel (s)."""
        return self.settle_s + self.length_m / self.speed_mps

    def direction(self) -> np.ndarray:
        d = self.end_m - self.start_m
        return d / np.linalg.norm(d)

    def tip(self, t: float) -> np.ndarray:
        """Planned tool-tip position (world, m) at time t (s from the start)."""
        s = min(max(t - self.settle_s, 0.0) * self.speed_mps, self.length_m)
        return self.start_m + s * self.direction()

    def tool_rotation(self, T_tool_cam: np.ndarray) -> np.ndarray:
        """R_world_tool: tool z down, turned so that the camera's offset from the tool axis
        points along the path (the tool x axis along it if the camera is on the axis)."""
        d = self.direction()
        heading = math.atan2(d[1], d[0])
        c = np.asarray(T_tool_cam, dtype=np.float64)[:3, 3]
        off = R_DOWN @ np.array([c[0], c[1], 0.0])       # the offset at yaw 0, world frame
        offset_angle = math.atan2(off[1], off[0]) if math.hypot(off[0], off[1]) > 1e-6 else 0.0
        return _yaw(heading - offset_angle) @ R_DOWN

    def tool_pose(self, t: float, T_tool_cam: np.ndarray, clearance_m: float = 0.0
                  ) -> np.ndarray:
        """4×4 world pose of the tool at time t, `clearance_m` above the planned path."""
        T = np.eye(4)
        T[:3, :3] = self.tool_rotation(T_tool_cam)
        T[:3, 3] = self.tip(t) + clearance_m * _UP
        return T

    def _contact_pose(self, t: float, T_tool_cam: np.ndarray) -> np.ndarray:
        """The tool's pose at time t as the force loop will hold it: on the surface under
        the planned tip where the surface is known, else on the plan."""
        T = self.tool_pose(t, T_tool_cam)
        if self.surface_height is not None:
            T[2, 3] = self.surface_height(T[0, 3], T[1, 3])
        return T

    def ready_pose(self, T_tool_cam: np.ndarray, clearance_m: float) -> np.ndarray:
        """World pose of the tool where the run starts: above the path's start."""
        return self.tool_pose(0.0, T_tool_cam, clearance_m)

    def ready_pose_base(self, T_tool_cam: np.ndarray, clearance_m: float) -> np.ndarray:
        """The ready pose in the robot base frame (what an arm's IK takes)."""
        return np.linalg.inv(self.T_world_base) @ self.ready_pose(T_tool_cam, clearance_m)

    # -- the image -----------------------------------------------------------------------
    def trajectory(self, K: np.ndarray, T_tool_cam: np.ndarray) -> ImageTrajectory:
        """s_d(t): the marks seen from the planned camera pose (the tool on the path)."""
        T_tool_cam = np.asarray(T_tool_cam, dtype=np.float64)
        return ImageTrajectory(K, self.marks_world, lambda t: self.tool_pose(t, T_tool_cam),
                               T_tool_cam)

    def mark_rims(self, samples: int = 32) -> np.ndarray:
        """(4, samples, 3) world points on each mark's rim: a circle of the mark's diameter
        in world x, y, lifted onto the surface where its height is known (as the marks are
        painted). On a tilted part the rim's high side is nearer the camera, so it images
        farther out than a level disc of the same size would: by 3–4 px for a 12 mm mark
        16 cm away on a 44° crease near the image's corner."""
        a = np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False)
        ring = 0.5 * self.mark_size_m * np.stack([np.cos(a), np.sin(a)], axis=1)
        rims = np.repeat(self.marks_world[:, None, :], samples, axis=1).copy()
        rims[:, :, :2] += ring
        if self.surface_height is not None:
            for i in range(len(rims)):
                dz = self.marks_world[i, 2] - self.surface_height(*self.marks_world[i, :2])
                rims[i, :, 2] = [self.surface_height(x, y) + dz for x, y in rims[i, :, :2]]
        return rims

    def view_problems(self, K: np.ndarray, width: int, height: int, T_tool_cam: np.ndarray,
                      clearance_m: float = 0.0, margin_px: float = 2.0,
                      samples: int = 41) -> list[str]:
        """Why the marks cannot be seen whole from the ready pose and all along the path
        (empty: they can). A mark is seen whole when its rim (`mark_rims`) lies `margin_px`
        inside the image. Each entry names the mark, the time, where it would be and by
        how much it leaves the image (px), for a person to move the marks or the path."""
        K = np.asarray(K, dtype=np.float64)
        T_tool_cam = np.asarray(T_tool_cam, dtype=np.float64)
        times = [(-1.0, self.ready_pose(T_tool_cam, clearance_m))] + [
            (float(t), self._contact_pose(float(t), T_tool_cam))
            for t in np.linspace(0.0, self.duration_s, max(samples, 2))]
        rims = self.mark_rims()
        n, k = rims.shape[:2]
        problems: list[str] = []
        for t, T_tool in times:
            T_cam = T_tool @ T_tool_cam
            depth = (rims.reshape(-1, 3) - T_cam[:3, 3]) @ T_cam[:3, 2]
            where = "at the ready pose" if t < 0 else f"at t = {t:.2f} s"
            if np.any(depth <= 1e-6):
                i = int(np.argmin(depth)) // k
                problems.append(f"mark {i} {where} is behind the camera (depth "
                                f"{depth.min():.3f} m)")
                continue
            uv = project(K, T_cam, rims.reshape(-1, 3)).reshape(n, k, 2)
            lo, hi = uv.min(axis=1), uv.max(axis=1)
            out = np.maximum.reduce([margin_px - lo[:, 0], hi[:, 0] + margin_px - (width - 1),
                                     margin_px - lo[:, 1], hi[:, 1] + margin_px - (height - 1)])
            centre = project(K, T_cam, self.marks_world)
            for i in np.flatnonzero(out > 0):
                problems.append(
                    f"mark {int(i)} {where} would be at ({centre[i, 0]:.0f}, "
                    f"{centre[i, 1]:.0f}) px, {out[i]:.1f} px outside the {width}×{height} "
                    f"image (mark {hi[i, 0] - lo[i, 0]:.0f}×{hi[i, 1] - lo[i, 1]:.0f} px, "
                    f"margin {margin_px:g} px)")
            if problems and t < 0:
                break  # the ready pose alone says it: the rest repeats it
        if len(problems) > 4:
            problems = problems[:4] + [f"... and {len(problems) - 4} more"]
        return problems

    def marks_fit(self, K: np.ndarray, width: int, height: int, T_tool_cam: np.ndarray,
                  clearance_m: float = 0.0, margin_px: float = 2.0) -> bool:
        return not self.view_problems(K, width, height, T_tool_cam, clearance_m, margin_px)

    def describe(self) -> str:
        """One line for messages: the path and the marks' centre."""
        c = self.marks_world.mean(axis=0)
        s, e = self.start_m, self.end_m
        return (f"path ({s[0]:.3f}, {s[1]:.3f}, {s[2]:.3f}) → ({e[0]:.3f}, {e[1]:.3f}, "
                f"{e[2]:.3f}) m at {1e3 * self.speed_mps:g} mm/s, marks around "
                f"({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m")


def task_of(loaded) -> Task | None:
    """The task of a loaded cell config: its `task:` section, else its scenario's (None
    if it has neither)."""
    if loaded.model.task is not None:
        return loaded.model.task.task()
    if loaded.scenario_path is not None:
        from vfd_hal.scenario import load_scenario

        return Task.from_scenario(load_scenario(loaded.scenario_path))
    return None
