"""Scenario files (configs/scenarios/*.yaml): the surface, its discontinuity, friction, noise,
the four grey marks, the tool path, and the ground truth derived from them.

Pure numpy + pydantic; the mock and the PyBullet backends are both built from a `Scenario`.
World frame: the surface's base plane is z = 0, z up; lengths in metres, angles in degrees
in the file (radians in code).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from vfd_hal.surface import Surface as SurfaceGeometry
from vfd_hal.validation import FINITE, SEED_MAX, FieldError
from vfd_hal.yamlio import load_yaml, validate

# Bounds (docs/config-limits.md): the PA-10 reaches about 1 m, so everything on the
# surface lies within ±2 m of the world origin; every number is also finite.
_Place = Annotated[float, Field(ge=-2.0, le=2.0)]       # m, on the base plane
_Force = Annotated[float, Field(ge=-500.0, le=500.0)]   # N, as the cell's force limit
MAX_PATH_S = 3600.0                                     # as a run's longest duration


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, **FINITE)


class Discontinuity(_Model):
    """The discontinuity lies along a line on the base plane through `point_m` with
    direction `direction_deg` (from world x towards y). The side to the left of the
    direction is the one that changes: raised by `height_mm` (step) or tilted up by
    `angle_deg` about the line (crease)."""

    kind: Literal["step", "crease", "flat"]
    point_m: tuple[_Place, _Place] = (0.0, 0.0)
    direction_deg: float = Field(90.0, ge=-360.0, le=360.0)
    height_mm: float | None = Field(None, ge=-50.0, le=50.0,
                                    description="step height; negative steps down")
    angle_deg: float | None = Field(None, description="crease angle; negative bends down")

    @model_validator(mode="after")
    def _check_kind(self) -> Discontinuity:
        if self.kind == "step" and (self.height_mm is None or self.height_mm == 0):
            raise ValueError("a step needs a non-zero height_mm")
        if self.kind == "crease" and (self.angle_deg is None or not 0 < abs(self.angle_deg) < 80):
            raise ValueError("a crease needs angle_deg with 0 < |angle_deg| < 80")
        return self


class FrictionPatch(_Model):
    """A disc of higher friction (e.g. a rough or sticky spot) on the surface."""

    center_m: tuple[_Place, _Place]
    radius_m: float = Field(gt=0, le=1.0)
    friction: float = Field(ge=0, le=3.0, description="Coulomb μ (rubber on steel ≈ 1)")


class Marks(_Model):
    """Four grey marks at the corners of a square on the surface (visual features)."""

    center_m: tuple[_Place, _Place]
    spacing_m: float = Field(0.1, gt=0, le=1.0, description="side of the square")
    size_m: float = Field(0.012, gt=0, le=0.1, description="diameter of each mark")
    grey: int = Field(15, ge=0, le=255, description="grey level, darker than the surface")

    @model_validator(mode="after")
    def _apart(self) -> Marks:
        if self.size_m >= self.spacing_m:
            raise FieldError(("size_m",), f"must be smaller than spacing_m ({self.spacing_m:g}):"
                             " the marks would overlap")
        return self


class Surface(_Model):
    discontinuity: Discontinuity
    stiffness_n_per_m: float = Field(20000.0, gt=0, le=1e8)
    damping_n_s_per_m: float = Field(0.0, ge=0, le=1e6)
    friction: float = Field(0.2, ge=0, le=3.0)
    patches: list[FrictionPatch] = Field([], max_length=100)
    shade: int = Field(50, ge=0, le=255, description="grey level of the bare surface (< 70)")


class ForceNoise(_Model):
    std_n: float = Field(0.2, ge=0, le=100.0, description="white noise per force axis")
    torque_std_nm: float = Field(0.005, ge=0, le=10.0)
    bias_n: tuple[_Force, _Force, _Force] = (0.0, 0.0, 0.0)
    stick_slip_n: float = Field(
        1.5, ge=0, le=100.0,
        description="peak f_z disturbance of stick-slip per unit friction excess")
    stick_slip_hz: float = Field(25.0, gt=0, le=5000.0, description="below the F/T Nyquist")


class ToolPath(_Model):
    """The planned tool-tip path on the base plane, travelled at `speed_mps`."""

    start_m: tuple[_Place, _Place]
    end_m: tuple[_Place, _Place]
    speed_mps: float = Field(0.01, ge=1e-4, le=1.0)
    settle_s: float = Field(0.5, ge=0, le=60.0, description="time in contact before moving")

    @model_validator(mode="after")
    def _distinct(self) -> ToolPath:
        length = math.dist(self.start_m, self.end_m)
        if length < 1e-6:
            raise ValueError("start_m and end_m must differ")
        if self.settle_s + length / self.speed_mps > MAX_PATH_S:
            raise FieldError(("speed_mps",), f"the path of {length:g} m would take more than "
                             f"{MAX_PATH_S:g} s")
        return self


class Scenario(_Model):
    name: str = Field("scenario", max_length=128)
    seed: int = Field(0, ge=0, le=SEED_MAX)
    surface: Surface
    marks: Marks
    path: ToolPath
    noise: ForceNoise = ForceNoise()
    robot_base_m: tuple[_Place, _Place, _Place] = Field(
        (-0.6, 0.0, 0.0), description="world position of the robot base (level)")
    contact_force_n: float = Field(10.0, gt=0, le=500.0, description="desired contact force F_d")
    image_noise_std: float = Field(2.0, ge=0, le=255.0,
                                   description="camera pixel noise (grey levels)")
    match_distance_mm: float = Field(
        10.0, gt=0, le=1000.0, description="a detection within this distance of the truth is a TP")

    # -- derived ---------------------------------------------------------------------------
    @property
    def path_length_m(self) -> float:
        return math.dist(self.path.start_m, self.path.end_m)

    @property
    def path_duration_s(self) -> float:
        return self.path.settle_s + self.path_length_m / self.path.speed_mps

    def path_direction(self) -> np.ndarray:
        d = np.subtract(self.path.end_m, self.path.start_m)
        return d / np.linalg.norm(d)

    def tool_xy(self, t: float) -> np.ndarray:
        """Planned tool-tip position on the base plane at time t (s from the start)."""
        s = min(max(t - self.path.settle_s, 0.0) * self.path.speed_mps, self.path_length_m)
        return np.asarray(self.path.start_m) + s * self.path_direction()

    def ground_truth(self) -> list[dict]:
        """Where (and when, at the planned speed) the tool path crosses the discontinuity."""
        disc = self.surface.discontinuity
        if disc.kind == "flat":
            return []
        a = math.radians(disc.direction_deg)
        u = np.array([math.cos(a), math.sin(a)])
        n = np.array([-u[1], u[0]])  # left normal of the line
        p0 = np.asarray(self.path.start_m)
        d = self.path_direction()
        denom = float(n @ d)
        if abs(denom) < 1e-9:
            return []
        s = float(n @ (np.asarray(disc.point_m) - p0)) / denom
        if not 0.0 <= s <= self.path_length_m:
            return []
        xy = p0 + s * d
        return [{"position_m": [float(xy[0]), float(xy[1]), 0.0],
                 "t_s": self.path.settle_s + s / self.path.speed_mps}]

    def friction_at(self, xy: np.ndarray) -> float:
        mu = self.surface.friction
        for p in self.surface.patches:
            if math.dist(xy[:2], p.center_m) <= p.radius_m:
                mu = max(mu, p.friction)
        return mu

    def surface_model(self) -> SurfaceGeometry:
        """The surface geometry (heights, normals, ray casting) of this scenario."""
        d = self.surface.discontinuity
        kw: dict = {}
        if d.kind == "step":
            kw["height_m"] = d.height_mm * 1e-3
        elif d.kind == "crease":
            kw["angle_rad"] = math.radians(d.angle_deg)
        return SurfaceGeometry(kind=d.kind, point=tuple(d.point_m),
                       direction_rad=math.radians(d.direction_deg), **kw)

    def base_transform(self) -> np.ndarray:
        """World pose of the robot base (a translation: the base stands level)."""
        T = np.eye(4)
        T[:3, 3] = self.robot_base_m
        return T

    def marks_world(self) -> np.ndarray:
        """4×3 world positions of the mark centres, on the surface."""
        xy = self.mark_centers()
        return np.column_stack([xy, self.surface_model().height(xy[:, 0], xy[:, 1])])

    def mark_centers(self) -> np.ndarray:
        """4×2 mark centres on the base plane, ordered counter-clockwise from (-,-)."""
        c = np.asarray(self.marks.center_m)
        h = self.marks.spacing_m / 2
        return c + np.array([[-h, -h], [h, -h], [h, h], [-h, h]])


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; errors name the file, line and key."""
    data, loc = load_yaml(path)
    return validate(Scenario, data, loc, path)
