"""Fast numpy renderer of the eye-in-hand camera view: surface, grey marks, laser rings.

Camera convention (OpenCV): the camera looks along its +z, x right, y down; a pose
`T_world_cam` (4×4) maps camera coordinates to world coordinates (p_w = R p_c + t).

Each pixel's ray (precomputed once in the camera frame) is cast onto the `Surface`; the hit
point is shaded a dark grey (below the detector's threshold of 70), the marks are painted on
the surface, and the laser lights the hit point P with ring k when the angle between
P − L (L the laser origin) and the laser axis is within half the line thickness of the
ring's half-angle α_k, and P is visible from L (the step face casts a shadow). Because L is
beside the camera, rings break at a step (parallax, shadow) and kink at a crease.

Laser model: the LASIRIS SNF "concentric circles" head of the paper (Pomares et al., §IV:
660 nm, 7 concentric circles, 0.77° between beams, fan angle about 15°). We did not find the
data sheet in the stored reference material, so the default half-angles are
α_k = k · 0.77°, k = 1..7 (outer full angle 10.8°, inside the quoted 15° fan); both the
angles and the line thickness are parameters.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from vfd_hal.calibration import NOMINAL, Calibration, paper_half_angles
from vfd_hal.surface import Surface
from vfd_hal.types import CameraIntrinsics


def _as_pose(T_world_cam) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(T_world_cam, tuple):
        R, t = T_world_cam
    else:
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"camera pose must be 4x4 or (R, t), got shape {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
    return np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)


def pose_matrix(R: np.ndarray, t) -> np.ndarray:
    """4×4 homogeneous transform from a rotation matrix and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def look_down_pose(x: float, y: float, height_m: float, yaw_rad: float = 0.0) -> np.ndarray:
    """T_world_cam of a camera at (x, y, height) looking straight down (−z of the world);
    at yaw 0 the image x axis is world +x and the image y axis is world −y."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    x_c = np.array([c, s, 0.0])
    y_c = np.array([s, -c, 0.0])
    z_c = np.array([0.0, 0.0, -1.0])
    return pose_matrix(np.column_stack([x_c, y_c, z_c]), [x, y, height_m])


def project_points(K: np.ndarray, T_cam_world: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pinhole projection of world points (N, 3) to pixels (N, 2); T_cam_world maps world
    to camera coordinates (the inverse of the camera pose)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_cam_world, dtype=np.float64)
    pc = P @ T[:3, :3].T + T[:3, 3]
    uvw = pc @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


@dataclass(frozen=True)
class Mark:
    """A grey mark painted on the surface: a disc (diameter) or square (side) of `size_m`,
    centred on the world point `center` (its x, y; the mark follows the surface height)."""

    center: tuple[float, float, float]
    size_m: float = 0.02
    grey: int = 12
    shape: Literal["disc", "square"] = "disc"


@dataclass(frozen=True)
class RingLaser:
    """Concentric-circle laser rigidly mounted beside the camera.

    offset_m: laser origin in the camera frame (m). axis: beam axis in the camera frame (any
    length); the default converges on the optical axis 0.25 m ahead of a 40 mm offset.
    half_angles_deg: cone half-angle of each ring; thickness_deg: angular line width.
    """

    offset_m: tuple[float, float, float] = (0.04, 0.0, 0.0)
    axis: tuple[float, float, float] = (-0.16, 0.0, 1.0)
    half_angles_deg: tuple[float, ...] = field(default_factory=paper_half_angles)
    thickness_deg: float = 0.25
    intensity: int = 230

    def __post_init__(self) -> None:
        if not self.half_angles_deg or min(self.half_angles_deg) <= 0.0:
            raise ValueError("RingLaser.half_angles_deg must be a non-empty list of angles > 0")
        if self.thickness_deg <= 0.0:
            raise ValueError("RingLaser.thickness_deg must be > 0")
        if not 0 <= self.intensity <= 255:
            raise ValueError("RingLaser.intensity must be within 0..255")

    @classmethod
    def converging(cls, offset_m: Sequence[float], converge_m: float, **kw) -> RingLaser:
        """A laser at `offset_m` whose axis crosses the optical axis `converge_m` ahead."""
        o = np.asarray(offset_m, dtype=np.float64)
        axis = np.array([0.0, 0.0, converge_m]) - o
        return cls(offset_m=tuple(o), axis=tuple(axis / np.linalg.norm(axis)), **kw)


class SceneRenderer:
    """Renders mono8 images of the scene from the eye-in-hand camera."""

    def __init__(self, intrinsics: CameraIntrinsics, surface: Surface,
                 marks: Sequence[Mark] = (), laser: RingLaser | None = None, *,
                 background: int = 45, noise_sigma: float = 0.0) -> None:
        if not 0 <= background < 256:
            raise ValueError("background must be within 0..255")
        self.intrinsics, self.surface = intrinsics, surface
        self.marks, self.laser = tuple(marks), laser or RingLaser()
        self.background, self.noise_sigma = background, float(noise_sigma)
        w, h = intrinsics.width, intrinsics.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        # pixel-centre rays in the camera frame (z = 1), precomputed so that a frame costs a
        # few fused array operations; float32 halves the memory traffic
        self._xn = ((u - intrinsics.cx) / intrinsics.fx).ravel()
        self._yn = ((v - intrinsics.cy) / intrinsics.fy).ravel()
        self._inv_len = (1.0 / np.sqrt(self._xn**2 + self._yn**2 + 1.0)).astype(np.float32)
        la = self.laser
        half = np.deg2rad(np.asarray(la.half_angles_deg, dtype=np.float64))
        dth = np.deg2rad(la.thickness_deg) / 2
        self._ring_lo, self._ring_hi = half - dth, half + dth
        self._cos_outer = float(np.cos(self._ring_hi.max()))
        self._cos_inner = float(np.cos(max(self._ring_lo.min(), 0.0)))
        axis = np.asarray(la.axis, dtype=np.float64)
        self._axis_c = axis / np.linalg.norm(axis)
        self._part_normals = surface.part_normals()

    def render(self, T_world_cam, laser_on: bool = True,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """One frame (uint8, H×W). `rng` adds Gaussian noise of `noise_sigma` grey levels."""
        R, t = _as_pose(T_world_cam)
        h, w = self.intrinsics.height, self.intrinsics.width
        f32 = np.float32
        xn, yn = self._xn, self._yn
        dx = f32(R[0, 0]) * xn + f32(R[0, 1]) * yn + f32(R[0, 2])
        dy = f32(R[1, 0]) * xn + f32(R[1, 1]) * yn + f32(R[1, 2])
        dz = f32(R[2, 0]) * xn + f32(R[2, 1]) * yn + f32(R[2, 2])
        ox, oy, oz = (f32(c) for c in t)
        tt, part = self.surface.ray_t_soa(ox, oy, oz, dx, dy, dz)
        hit = np.isfinite(tt)
        tt = np.where(hit, tt, f32(0.0))
        px, py, pz = ox + tt * dx, oy + tt * dy, oz + tt * dz
        # matte shading: brighter where the surface faces the camera, always < threshold.
        # |n·d|/|d| per part: the ray direction in the camera frame is R^T d and its length is
        # rotation invariant, so the precomputed 1/|ray| applies.
        nrm = self._part_normals.astype(np.float32)
        cosv = np.abs(nrm[part, 0] * dx + nrm[part, 1] * dy + nrm[part, 2] * dz) * self._inv_len
        img = np.where(hit, f32(self.background) * (f32(0.55) + f32(0.45) * cosv), f32(0.0))
        for m in self.marks:
            ddx, ddy = px - f32(m.center[0]), py - f32(m.center[1])
            r = f32(m.size_m / 2)
            inside = (ddx * ddx + ddy * ddy <= r * r) if m.shape == "disc" else \
                ((np.abs(ddx) <= r) & (np.abs(ddy) <= r))
            img[inside & hit] = m.grey
        if laser_on:
            self._paint_laser(img, px, py, pz, hit, R, t)
        if rng is not None and self.noise_sigma > 0.0:
            img += rng.standard_normal(img.shape, dtype=np.float32) * f32(self.noise_sigma)
        return np.clip(img + f32(0.5), 0, 255).astype(np.uint8).reshape(h, w)

    def _paint_laser(self, img, px, py, pz, hit, R, t) -> None:
        L = R @ np.asarray(self.laser.offset_m, dtype=np.float64) + t
        a = (R @ self._axis_c).astype(np.float32)
        vx, vy, vz = px - np.float32(L[0]), py - np.float32(L[1]), pz - np.float32(L[2])
        along = vx * a[0] + vy * a[1] + vz * a[2]
        d2 = vx * vx + vy * vy + vz * vz
        # cheap pre-selection without square roots: inside the outer cone, outside the inner
        c_o, c_i = self._cos_outer, self._cos_inner
        cand = np.flatnonzero(hit & (along > 0) & (along * along >= np.float32(c_o * c_o) * d2)
                              & (along * along <= np.float32(c_i * c_i) * d2))
        if cand.size == 0:
            return
        # exact angles in float64 on the few candidates
        v = np.stack([vx[cand], vy[cand], vz[cand]], axis=1).astype(np.float64)
        cosang = (v @ (R @ self._axis_c)) / np.linalg.norm(v, axis=1)
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        on = np.zeros(cand.size, dtype=bool)
        for lo, hi in zip(self._ring_lo, self._ring_hi, strict=True):
            on |= (ang >= lo) & (ang <= hi)
        cand, v = cand[on], v[on]
        if cand.size == 0:
            return
        # shadow test: the first surface hit from the laser towards P must be P itself
        t_l, _ = self.surface.ray_t_soa(L[0], L[1], L[2], v[:, 0], v[:, 1], v[:, 2])
        img[cand[t_l >= 1.0 - 1e-4]] = self.laser.intensity


# --- demo scene (benchmarks, CLI examples, tests) -------------------------------------------

def demo_intrinsics(width: int = 320, height: int = 240) -> CameraIntrinsics:
    """Intrinsics of the demo camera: focal length 1.75·width px (about 32° horizontal FOV)."""
    f = 1.75 * width
    return CameraIntrinsics(width=width, height=height, fx=f, fy=f,
                            cx=(width - 1) / 2, cy=(height - 1) / 2)


DEMO_STANDOFF_M = 0.20
DEMO_LASER = RingLaser.converging((0.06, 0.0, 0.0), DEMO_STANDOFF_M, thickness_deg=0.3)


def demo_surface(kind: Literal["step", "crease", "flat"], edge_deg: float = 30.0,
                 offset_m: float = 0.004, height_m: float = 0.005,
                 crease_deg: float = 30.0) -> Surface:
    """The demo discontinuity: a line at `edge_deg` (image orientation at yaw 0 is −edge_deg
    in the world), passing `offset_m` beside the point under the camera."""
    a = np.deg2rad(-edge_deg)          # image y points to world −y: mirror the angle
    n = np.array([-np.sin(a), np.cos(a)])
    p = tuple(offset_m * n)
    if kind == "step":
        return Surface(kind="step", point=p, direction_rad=a, height_m=height_m)
    if kind == "crease":
        return Surface(kind="crease", point=p, direction_rad=a, angle_rad=np.deg2rad(crease_deg))
    return Surface(kind="flat")


def demo_ring_image(width: int = 320, height: int = 240,
                    kind: Literal["step", "crease", "flat"] = "step", seed: int = 0,
                    edge_deg: float = 30.0, noise_sigma: float = 2.0,
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """A rendered image of the 7 rings over a discontinuity, and the ground-truth line in
    pixels (2×2: two points of the base-plane line projected; None for `flat`)."""
    intr = demo_intrinsics(width, height)
    surf = demo_surface(kind, edge_deg)
    r = SceneRenderer(intr, surf, laser=DEMO_LASER, noise_sigma=noise_sigma)
    T = look_down_pose(0.0, 0.0, DEMO_STANDOFF_M)
    img = r.render(T, laser_on=True, rng=np.random.default_rng(seed))
    if kind == "flat":
        return img, None
    line = project_points(intr.matrix(), np.linalg.inv(T), surf.line_points(0.05))
    return img, line


# --- the mock cell's geometry (configs/mock.yaml, sim/mock_backends.MockCamera) -------------

def mock_cell_intrinsics(width: int = 320, height: int = 240) -> CameraIntrinsics:
    """The mock camera's intrinsics: fx = fy = 400 px at 320×240 (scaled with the width)."""
    f = 400.0 * width / 320.0
    return CameraIntrinsics(width=width, height=height, fx=f, fy=f,
                            cx=(width - 1) / 2, cy=(height - 1) / 2)


def mock_cell_laser(thickness_deg: float = 0.3, geometry: Calibration = NOMINAL) -> RingLaser:
    """The ring laser as the cell's camera sees it: the geometry's laser (apex, axis and
    ring half-angles in the camera frame; nominally its axis crosses the optical axis at
    the standoff)."""
    las = geometry.laser
    return RingLaser(offset_m=tuple(las.apex_m), axis=tuple(las.unit_axis()),
                     half_angles_deg=tuple(las.half_angles_deg), thickness_deg=thickness_deg)


def mock_ring_image(kind: Literal["step", "crease", "flat"] = "crease", edge_deg: float = 30.0,
                    seed: int = 0, crease_deg: float = 30.0, height_m: float = 0.005,
                    offset_m: float = 0.006, noise_sigma: float = 2.0, width: int = 320,
                    height: int = 240, camera_xy: tuple[float, float] = (0.0, 0.0),
                    yaw_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
    """A ring image in the mock cell's geometry (camera `pa10_model.CAMERA_STANDOFF` above the
    base plane at `camera_xy`, looking straight down, turned by `yaw_deg`) and the truth line
    in pixels (the base-plane line projected; None for flat)."""
    from vfd_drivers.pa10 import model as pa10_model
    intr = mock_cell_intrinsics(width, height)
    surf = demo_surface(kind, edge_deg, offset_m=offset_m, height_m=height_m,
                        crease_deg=crease_deg)
    T = look_down_pose(camera_xy[0], camera_xy[1], pa10_model.CAMERA_STANDOFF,
                       np.deg2rad(yaw_deg))
    r = SceneRenderer(intr, surf, laser=mock_cell_laser(), noise_sigma=noise_sigma)
    img = r.render(T, laser_on=True, rng=np.random.default_rng(seed))
    if kind == "flat":
        return img, None
    return img, project_points(intr.matrix(), np.linalg.inv(T), surf.line_points(0.05))
