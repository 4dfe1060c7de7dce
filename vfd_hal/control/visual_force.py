"""The paper's visual-force control law (Pomares et al., §II, eqs. 1–3).

Visual loop (image-based visual servoing on four point features, eqs. 1–2)::

    e   = Ĵ⁺·(s − s_d(t))
    v_V = −λ_V·e + Ĵ⁺·∂s_d/∂t                       (twist, camera frame)

with Ĵ the stacked point interaction matrix (`vfd_hal.control.interaction`), evaluated in
normalised image coordinates and inverted with numpy.linalg.pinv.

Force loop (eq. 3, first line)::

    v_F = −λ_F·(F − F_d)·n

Out of contact (F < `approach_below_fraction`·F_d) the force term moves the tool towards the
surface at no less than `approach_mps` (0 by default: eq. 3 alone): a guarded approach, so
that a surface falling away faster than λ_F·F_d (a deep step down, a steep convex crease at
speed) is caught up with instead of lost.

Fusion (eq. 3, second line): the paper keeps the two visual translational components
(vx, vy) and lifts them onto the tracked plane p = (p1, p2, −1, p4) with [[1,0],[0,1],[p1,p2]],
i.e. vz = p1·vx + p2·vy: an oblique projection along the optical axis onto the tangent plane.
Here the plane is given by its unit normal n in the camera frame and the visual translation is
projected onto the tangent plane, either orthogonally (default, `tangent_projection=
"orthogonal"`: v − (n·v)·n) or along the optical axis exactly as eq. 3 (`"optical_axis"`:
v − (n·v)/n_z·e_z). The force term is added along n. The paper gives no rotational part for the
fused law; the visual rotational velocity is kept (`rotation="visual"`), or dropped
(`"none"`), and `align_gain` > 0 adds ω = k·(e_z × n) that turns the optical axis onto n.

Sign conventions (camera frame, OpenCV: x right, y down, z along the optical axis):

* the twist is the camera's own velocity [vx, vy, vz, wx, wy, wz] (m/s, rad/s) in its frame;
* `normal_cam` points *into* the surface, the direction in which the tool pushes (for a camera
  looking straight down at the surface, n = (0, 0, 1)); it is normalised internally;
* `force_n` is the measured normal contact force in N, positive when the tool pushes into the
  surface. F < F_d gives a velocity component along +n (toward/into the surface), F > F_d
  moves the tool back.

Velocity limits scale the whole twist by one factor so its direction is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from vfd_hal.control.interaction import (
    as_points,
    check_intrinsics,
    pixels_to_normalised,
    point_interaction_matrix,
    velocities_to_normalised,
)

_EZ = np.array([0.0, 0.0, 1.0])


class ControlConfig(BaseModel):
    """Gains and limits of the visual-force law. Units in the field names."""

    model_config = ConfigDict(extra="forbid")

    lambda_v: float = Field(1.0, gt=0, description="visual gain λ_V (1/s)")
    lambda_f: float = Field(0.002, ge=0, description="force gain λ_F (m/s per N)")
    force_desired_n: float | None = Field(
        None, gt=0, description="desired contact force F_d (N); None: the task's")
    max_linear_mps: float = Field(0.1, gt=0, description="limit on |v| (m/s)")
    max_angular_rps: float = Field(0.5, gt=0, description="limit on |ω| (rad/s)")
    feature_depth_m: float = Field(0.3, gt=0, description="depth estimate Z when none is given")
    interaction: Literal["current", "desired", "mean"] = Field(
        "current", description="where Ĵ is evaluated: at s, at s_d, or their mean")
    feedforward: bool = Field(True, description="add Ĵ⁺·∂s_d/∂t (eq. 2)")
    tangent_projection: Literal["orthogonal", "optical_axis"] = "orthogonal"
    rotation: Literal["visual", "none"] = "visual"
    align_gain: float = Field(0.0, ge=0, description="gain turning the optical axis onto n (1/s)")
    approach_mps: float = Field(
        0.0, ge=0, description="out of contact (F below approach_below_fraction·F_d) the tool "
        "moves towards the surface at least this fast (m/s); 0: eq. 3 alone")
    approach_below_fraction: float = Field(0.2, gt=0, le=1, description="see approach_mps")
    normal: Literal["tool_axis", "force"] = Field(
        "tool_axis", description="the surface normal n of the force loop: the tool axis (a "
        "surface facing the tool, as in the paper's experiment), or the direction in which the "
        "tool pushes, from the measured contact force (`contact_normal`): the tool then "
        "follows a surface that tilts under it, a steep crease")
    normal_min_force_n: float = Field(
        2.0, ge=0, description="normal: force — below this contact force the tool axis")
    normal_max_tilt_deg: float = Field(
        60.0, gt=0, lt=90, description="normal: force — n at most this far from the tool axis")


def contact_force(force_ft: np.ndarray, R_tool_ft: np.ndarray) -> float:
    """Normal contact force (N, > 0 pressing) along the tool axis: the surface pushes the
    tool along −z_tool. `R_tool_ft` turns the sensor's axes into the tool's (the calibration's
    sensor mount: a sensor mounted tilted or upside down reads the push on other axes)."""
    return -float(R_tool_ft[2] @ force_ft)


def contact_normal(force_tool, axis=_EZ, min_force_n: float = 2.0,
                   max_tilt_deg: float = 60.0) -> tuple[np.ndarray, float]:
    """The direction in which the tool pushes on the surface and the contact force (N) along
    it, from the measured force on the tool `force_tool` (3,) (what the surface exerts on it,
    in the tool frame): n = −F/|F| and |F|. Without friction n is the surface normal; sliding
    friction tilts it towards the motion by atan(μ), which the tangential projection turns
    into a slight lift that the force loop takes back. Below `min_force_n` (no contact, or
    too little force for a direction) n is `axis` and the force −F·axis; n is kept within
    `max_tilt_deg` of `axis` (a collision's sideways force must not turn the loop around)."""
    f = np.asarray(force_tool, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64)
    mag = float(np.linalg.norm(f))
    if not np.isfinite(mag) or mag < min_force_n:
        return a.copy(), -float(f @ a)
    n = -f / mag
    cos_t = float(n @ a)
    cap = math.cos(math.radians(max_tilt_deg))
    if cos_t < cap:
        side = n - cos_t * a
        ln = float(np.linalg.norm(side))
        if ln <= 1e-12:                 # a pull straight along the axis: no tilt to keep
            return a.copy(), -float(f @ a)
        n = cap * a + math.sqrt(1.0 - cap * cap) * (side / ln)
        return n, float(-f @ n)         # the push's component along the capped normal
    return n, mag


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One control step: the commanded twist and the terms it was made of (camera frame)."""

    twist: np.ndarray          # (6,) after fusion and limits
    visual: np.ndarray         # (6,) v_V of eq. 2
    force: np.ndarray          # (3,) v_F along n (zeros without contact)
    task_error: np.ndarray     # (6,) e = Ĵ⁺(s − s_d)
    feature_error_px: float    # RMS of s − s_d over the points, px
    scale: float               # factor applied by the velocity limits (≤ 1)


class VisualForceController:
    """Eqs. 1–3 of the paper for N ≥ 4 point features (the paper uses four grey marks)."""

    def __init__(self, config: ControlConfig | None = None, K=None,
                 force_desired_n: float | None = None) -> None:
        if K is None:
            raise ValueError("VisualForceController: camera matrix K is required")
        self.config = config or ControlConfig()
        self.K = check_intrinsics(K)
        # F_d: the config's if it sets one, else the task's (the contact force it asks for)
        self.force_desired_n = (self.config.force_desired_n
                                if self.config.force_desired_n is not None else force_desired_n)

    def compute(self, s_px, s_d_px, ds_d_dt_px=None, Z=None, force_n: float | None = None,
                normal_cam=None) -> np.ndarray:
        """Twist [vx, vy, vz, wx, wy, wz] (m/s, rad/s) in the camera frame.

        s_px, s_d_px: N×2 current and desired feature positions (px); ds_d_dt_px: N×2 desired
        feature velocities (px/s) or None (zero); Z: depth(s) of the features (m, scalar or N),
        None = `feature_depth_m`. With `normal_cam` (3,) and `force_n` (N) the fused law of
        eq. 3 is used; with both None the pure visual law of eq. 2 (no contact).
        """
        return self.compute_detailed(s_px, s_d_px, ds_d_dt_px, Z, force_n, normal_cam).twist

    def compute_detailed(self, s_px, s_d_px, ds_d_dt_px=None, Z=None,
                         force_n: float | None = None, normal_cam=None) -> ControlOutput:
        """As `compute`, returning the individual terms too."""
        cfg = self.config
        s_px = as_points(s_px, "s_px")
        s_d_px = as_points(s_d_px, "s_d_px")
        if s_d_px.shape != s_px.shape or s_px.shape[0] < 4:
            raise ValueError(f"s_px and s_d_px: expected equal N×2 shapes with N ≥ 4, got "
                             f"{s_px.shape} and {s_d_px.shape}")
        s = pixels_to_normalised(s_px, self.K)
        s_d = pixels_to_normalised(s_d_px, self.K)
        if ds_d_dt_px is None:
            ds_d = np.zeros_like(s)
        else:
            ds_d_dt_px = as_points(ds_d_dt_px, "ds_d_dt_px")
            if ds_d_dt_px.shape != s_px.shape:
                raise ValueError(f"ds_d_dt_px: expected shape {s_px.shape}, got {ds_d_dt_px.shape}")
            ds_d = velocities_to_normalised(ds_d_dt_px, self.K)
        depth = cfg.feature_depth_m if Z is None else Z

        if cfg.interaction == "current":
            L = point_interaction_matrix(s, depth)
        elif cfg.interaction == "desired":
            L = point_interaction_matrix(s_d, depth)
        else:
            L = 0.5 * (point_interaction_matrix(s, depth) + point_interaction_matrix(s_d, depth))
        J_pinv = np.linalg.pinv(L)

        e = J_pinv @ (s - s_d).reshape(-1)                     # eq. 1
        v_vis = -cfg.lambda_v * e                              # eq. 2
        if cfg.feedforward:
            v_vis = v_vis + J_pinv @ ds_d.reshape(-1)

        v_force = np.zeros(3)
        if normal_cam is None and force_n is None:
            twist = v_vis.copy()
        elif normal_cam is None or force_n is None:
            raise ValueError("compute: give both normal_cam and force_n (contact) or neither "
                             f"(free motion); got normal_cam={normal_cam}, force_n={force_n}")
        else:
            if self.force_desired_n is None:
                raise ValueError("compute: no desired force F_d (give force_desired_n in the "
                                 "config or to the controller)")
            n = self._unit_normal(normal_cam)
            f = float(force_n)
            if not np.isfinite(f):
                raise ValueError(f"force_n: not finite ({force_n})")
            v_force = -cfg.lambda_f * (f - self.force_desired_n) * n     # eq. 3, v_F
            if cfg.approach_mps > 0 and f < cfg.approach_below_fraction * self.force_desired_n:
                # a guarded approach: where the surface falls away (a step down, a convex
                # crease) the P law alone closes the gap at only λ_F·F_d
                v_force = max(float(v_force @ n), cfg.approach_mps) * n
            lin = self._tangential(v_vis[:3], n) + v_force               # eq. 3, v_I + v_F
            ang = v_vis[3:].copy() if cfg.rotation == "visual" else np.zeros(3)
            if cfg.align_gain > 0:
                ang = ang + cfg.align_gain * np.cross(_EZ, n)
            twist = np.concatenate([lin, ang])

        scale = self._limit_scale(twist)
        err_px = float(np.sqrt(np.mean(np.sum((s_px - s_d_px) ** 2, axis=1))))
        return ControlOutput(twist * scale, v_vis, v_force, e, err_px, scale)

    @staticmethod
    def _unit_normal(normal_cam) -> np.ndarray:
        n = np.asarray(normal_cam, dtype=np.float64)
        if n.shape != (3,) or not np.all(np.isfinite(n)):
            raise ValueError(f"normal_cam: expected a finite 3-vector, got {normal_cam!r}")
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            raise ValueError("normal_cam: zero-length surface normal")
        return n / norm

    def _tangential(self, v: np.ndarray, n: np.ndarray) -> np.ndarray:
        if self.config.tangent_projection == "orthogonal":
            return v - float(n @ v) * n
        # Eq. 3 literally: keep vx, vy and set vz so that the velocity lies on the plane.
        if abs(n[2]) < 0.1:
            raise ValueError("tangent_projection='optical_axis' needs a surface facing the camera "
                             f"(|n_z| ≥ 0.1), got n={n.tolist()}; use 'orthogonal'")
        return v - float(n @ v) / n[2] * _EZ

    def _limit_scale(self, twist: np.ndarray) -> float:
        lin = float(np.linalg.norm(twist[:3]))
        ang = float(np.linalg.norm(twist[3:]))
        scale = 1.0
        if lin > self.config.max_linear_mps:
            scale = self.config.max_linear_mps / lin
        if ang * scale > self.config.max_angular_rps:
            scale = self.config.max_angular_rps / ang
        return scale
