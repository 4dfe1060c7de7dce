"""Synthetic calibration views with a known truth: chessboard images, distorted ring
images, and a camera backend that shows a chessboard from the simulated arm.

`BoardRenderer` renders a chessboard through a camera given explicitly (intrinsics and
plumb-bob distortion, `vfd_hal.calibration.CameraCalibration`) at a pose T_cam_board: for
every sub-pixel sample (`supersample`² per pixel, averaged, so edges are anti-aliased to a
fraction of a pixel), the measured pixel is undistorted to its ray once
(cv2.undistortPoints, iterated), the ray meets the board plane (through the plane's
homography), and the board point's square gives the grey. The board's layout is
`vfd_hal.calibrate.chessboard.Chessboard` (first interior square black, a white margin of
one square around the squares).

`LensWarp` / `distort_image` turn a pinhole rendering (e.g. the rings of
`vfd_sim.render.SceneRenderer`) into what a camera with the same K and a given distortion
sees.

`BoardCamera` is a `Camera` for the mock world (vfd_sim.world): the board lies on the base
plane at a given world pose and is seen from the flange pose of the simulated arm through
a true T_flange_camera that may differ from the nominal mount — the hand–eye collection
is tested with it.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from vfd_drivers.pa10 import model as pa10_model
from vfd_hal.calibrate.chessboard import Chessboard
from vfd_hal.calibration import CameraCalibration
from vfd_hal.device import Camera
from vfd_hal.kinematics import rot_axis
from vfd_hal.types import Header, Image


def pixel_rays(camera: CameraCalibration, supersample: int = 1) -> np.ndarray:
    """Unit-z rays (H·s·W·s, 3) in the camera frame of the sub-pixel sample centres."""
    s = int(supersample)
    u = (np.arange(camera.width * s) + 0.5) / s - 0.5
    v = (np.arange(camera.height * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    px = np.column_stack([uu.ravel(), vv.ravel()])
    ideal = camera.undistort_points(px)
    return np.column_stack([(ideal[:, 0] - camera.cx) / camera.fx,
                            (ideal[:, 1] - camera.cy) / camera.fy, np.ones(len(ideal))])


class BoardRenderer:
    """Chessboard images through a known camera (see the module docstring)."""

    def __init__(self, board: Chessboard, camera: CameraCalibration, *, supersample: int = 3,
                 white: float = 215.0, black: float = 25.0, background: float = 70.0,
                 margin_squares: float = 1.0) -> None:
        self.board, self.camera, self.ss = board, camera, int(supersample)
        self.white, self.black, self.background = white, black, background
        self.margin = margin_squares * board.square_m
        self._rays = pixel_rays(camera, self.ss).astype(np.float32)

    def render(self, T_cam_board: np.ndarray, *, noise_sigma: float = 0.0,
               rng: np.random.Generator | None = None, blur_sigma_px: float = 0.0
               ) -> np.ndarray:
        """One mono8 frame of the board at T_cam_board (board frame → camera frame)."""
        T = np.asarray(T_cam_board, dtype=np.float64)
        # the board plane's homography: ray m ∝ [r1 r2 t]·(x, y, 1), so (x, y, 1) ∝ H⁻¹·m,
        # the ray meeting the plane in front of the camera where the third component is > 0
        H = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])
        Hi = np.linalg.inv(H).astype(np.float32)
        d = self._rays
        w = d @ Hi.T
        hit = w[:, 2] > 1e-9
        inv = np.where(hit, 1.0 / np.where(hit, w[:, 2], 1.0), 0.0).astype(np.float32)
        x, y = w[:, 0] * inv, w[:, 1] * inv
        sq = np.float32(self.board.square_m)
        m = np.float32(self.margin)
        hi_x, hi_y = self.board.cols * sq, self.board.rows * sq
        on_board = hit & (x >= -sq - m) & (x <= hi_x + m) & (y >= -sq - m) & (y <= hi_y + m)
        checkered = hit & (x >= -sq) & (x <= hi_x) & (y >= -sq) & (y <= hi_y)
        black = checkered & ((np.floor(x / sq) + np.floor(y / sq)) % 2 == 0)
        val = np.where(on_board, np.float32(self.white), np.float32(self.background))
        val[black] = self.black
        ss, wd, h = self.ss, self.camera.width, self.camera.height
        img = val.reshape(h, ss, wd, ss).mean(axis=(1, 3)) if ss > 1 else val.reshape(h, wd)
        if blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
        if noise_sigma > 0:
            rng = rng if rng is not None else np.random.default_rng(0)
            img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise_sigma)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0, -1, 0)
            ) -> np.ndarray:
    """T_ref_cam of a camera at `eye` looking at `target` (OpenCV frame: z forward, y down;
    `up` is roughly the image's −y direction), all in one reference frame."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, -np.asarray(up, float))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


def random_board_views(board: Chessboard, camera: CameraCalibration, n: int,
                       rng: np.random.Generator, distance_m: tuple[float, float] = (0.3, 0.6),
                       tilt_deg: float = 40.0, roll_deg: float = 30.0, margin_px: float = 8.0,
                       max_tries: int = 20000) -> list[np.ndarray]:
    """`n` board poses T_cam_board that keep every corner `margin_px` inside the image:
    the board at a random distance, tilted up to `tilt_deg` about a random in-plane axis,
    rolled, and shifted across the view (so the corners cover the image)."""
    out: list[np.ndarray] = []
    obj = board.object_points()
    centre = board.centre_m()
    for _ in range(max_tries):
        if len(out) == n:
            break
        dist = rng.uniform(*distance_m)
        # a point in view at that distance
        u = rng.uniform(0.15, 0.85) * camera.width
        v = rng.uniform(0.15, 0.85) * camera.height
        p = np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0]) * dist
        ax = rng.standard_normal(2)
        ax = np.array([ax[0], ax[1], 0.0]) / np.linalg.norm(ax)
        R = rot_axis(ax, np.deg2rad(rng.uniform(-tilt_deg, tilt_deg))) @ \
            rot_axis((0, 0, 1), np.deg2rad(rng.uniform(-roll_deg, roll_deg)))
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p - R @ centre
        pc = obj @ R.T + T[:3, 3]
        if (pc[:, 2] <= 0.05).any():
            continue
        uv = camera.project(T, obj)
        if (uv.min(axis=0) < margin_px).any() or (uv[:, 0] > camera.width - 1 - margin_px).any() \
                or (uv[:, 1] > camera.height - 1 - margin_px).any():
            continue
        out.append(T)
    if len(out) < n:
        raise ValueError(f"only {len(out)} of {n} board poses fit the view")
    return out


class LensWarp:
    """What a camera with `camera`'s K and distortion sees, from a rendering through the
    ideal pinhole with the same K (bilinear resampling; the maps are computed once)."""

    def __init__(self, camera: CameraCalibration) -> None:
        self.camera = camera
        w, h = camera.width, camera.height
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        ideal = camera.undistort_points(np.column_stack([uu.ravel(), vv.ravel()]))
        self._mx = ideal[:, 0].reshape(h, w).astype(np.float32)
        self._my = ideal[:, 1].reshape(h, w).astype(np.float32)

    def __call__(self, pinhole: np.ndarray) -> np.ndarray:
        if not self.camera.distorted:
            return pinhole.copy()
        return cv2.remap(pinhole, self._mx, self._my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)


def distort_image(pinhole: np.ndarray, camera: CameraCalibration) -> np.ndarray:
    """One image through `LensWarp` (build a LensWarp to warp many)."""
    return LensWarp(camera)(pinhole)


def board_on_base_plane(x: float, y: float, board: Chessboard, yaw_rad: float = 0.0
                        ) -> np.ndarray:
    """T_world_board of a board lying face up on the base plane z = 0, its centre at
    (x, y): board z points down (into the table), board x along world x turned by yaw."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([x, y, 0.0]) - R @ board.centre_m()
    return T


class BoardCamera(Camera):
    """The chessboard as the camera on the mock world's arm sees it (module docstring).

    Built directly (not through the registry): `BoardCamera(renderer, T_world_board,
    T_flange_camera, context=ctx)` with the same DeviceContext as the mock arm.
    """

    def __init__(self, renderer: BoardRenderer, T_world_board: np.ndarray,
                 T_flange_camera: np.ndarray, *, noise_sigma: float = 2.0, context=None,
                 seed: int = 0) -> None:
        super().__init__(None, context)
        self.renderer = renderer
        self.T_world_board = np.asarray(T_world_board, dtype=np.float64)
        self.T_flange_camera = np.asarray(T_flange_camera, dtype=np.float64)
        self.noise_sigma = noise_sigma
        self._rng = np.random.default_rng(seed)
        self._seq = 0

    backend_name = "board"

    def _on_configure(self) -> None:
        from vfd_sim.world import shared_world

        self.world = shared_world(self.context)

    def T_world_camera(self) -> np.ndarray:
        w = self.world
        with w.lock:
            w.advance(self.context.now())
            flange = pa10_model.PA10.flange_pose(w.q)
            return w.T_world_base @ flange @ self.T_flange_camera

    def _read(self) -> Image:
        T_cam_board = np.linalg.inv(self.T_world_camera()) @ self.T_world_board
        img = self.renderer.render(T_cam_board, noise_sigma=self.noise_sigma, rng=self._rng)
        self._seq += 1
        return Image(img, "mono8", self.renderer.camera.intrinsics(),
                     Header(self.context.now(), self._seq, "camera"))
