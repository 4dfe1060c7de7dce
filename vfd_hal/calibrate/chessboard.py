"""The calibration target: a chessboard, its corners in images, and its pose.

A board is named by its inner corners, columns × rows, as OpenCV counts them (`9x6` is a
board of 10 × 7 squares), and its square side. Board frame: origin at the first inner
corner, x along a row (the `cols` direction), y along a column, z = x × y into the board
(the camera sees the board from its −z side); the first interior square (between the
corners (0, 0) and (1, 1)) is black. With one odd and one even count (9x6, 7x4) the
colours fix the corner order; with a symmetric board (8x6, 7x5) the order is ambiguous
by 180°, which is fine for intrinsics but not for a pose (hand–eye, laser planes).

Corner finding: cv2.findChessboardCorners (adaptive threshold, normalised image), then
cv2.cornerSubPix with a window of about a third of the corner spacing (OpenCV docs,
"Camera Calibration", tutorial_py_calibration).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from vfd_hal.calibration import CameraCalibration
from vfd_hal.errors import InputError


@dataclass(frozen=True)
class Chessboard:
    """Inner corners `cols` × `rows` and the square side (m)."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise InputError(f"a chessboard needs at least 3x3 inner corners, got "
                             f"{self.cols}x{self.rows}")
        if not self.square_m > 0:
            raise InputError(f"the square side must be > 0, got {self.square_m} m")

    @classmethod
    def parse(cls, spec: str, square_mm: float) -> Chessboard:
        """`9x6` (inner corners, columns x rows) and the square side in mm."""
        m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", spec or "")
        if m is None:
            raise InputError(f"--board {spec!r}: expected inner corners as COLSxROWS, e.g. 9x6")
        return cls(int(m.group(1)), int(m.group(2)), float(square_mm) * 1e-3)

    @property
    def n(self) -> int:
        return self.cols * self.rows

    @property
    def oriented(self) -> bool:
        """Whether the colours fix the corner order (one odd and one even count)."""
        return (self.cols + self.rows) % 2 == 1

    def object_points(self) -> np.ndarray:
        """Corners (N, 3) in the board frame, in OpenCV's order (row by row)."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.column_stack([i.ravel() * self.square_m, j.ravel() * self.square_m,
                                np.zeros(self.n)])

    def centre_m(self) -> np.ndarray:
        """The centre of the inner-corner grid in the board frame."""
        return np.array([(self.cols - 1) / 2, (self.rows - 1) / 2, 0.0]) * self.square_m

    def describe(self) -> str:
        return f"{self.cols}x{self.rows} inner corners, {self.square_m * 1e3:g} mm squares"


def _grey_at(gray: np.ndarray, p: np.ndarray) -> float:
    """Mean grey of a 3×3 neighbourhood around p (clamped to the image)."""
    h, w = gray.shape
    x, y = int(round(p[0])), int(round(p[1]))
    x0, x1 = max(x - 1, 0), min(x + 2, w)
    y0, y1 = max(y - 1, 0), min(y + 2, h)
    return float(gray[y0:y1, x0:x1].mean()) if x1 > x0 and y1 > y0 else 0.0


def orient_corners(corners: np.ndarray, gray: np.ndarray, board: Chessboard) -> np.ndarray:
    """Corners (N, 2) in the board frame's order: a right-handed grid (x along a row,
    y along a column, as the camera sees a board from the front) starting at the corner
    whose first interior square is black (only decidable for an `oriented` board)."""
    g = np.asarray(corners, dtype=np.float64).reshape(board.rows, board.cols, 2)
    ex, ey = g[0, -1] - g[0, 0], g[-1, 0] - g[0, 0]
    if ex[0] * ey[1] - ex[1] * ey[0] < 0:      # image y is down: right-handed means > 0
        g = g[:, ::-1]
    if board.oriented:
        first = _grey_at(gray, g[:2, :2].reshape(-1, 2).mean(axis=0))
        beside = _grey_at(gray, g[:2, 1:3].reshape(-1, 2).mean(axis=0))
        if first > beside:                      # the first square is white: 180° off
            g = g[::-1, ::-1]
    return g.reshape(-1, 2)


def find_corners(gray: np.ndarray, board: Chessboard) -> np.ndarray | None:
    """The board's inner corners (N, 2, sub-pixel, in the board frame's order) or None."""
    import cv2

    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
    if not found or corners is None or len(corners) != board.n:
        return None
    c = corners.reshape(board.rows, board.cols, 2)
    spacing = min(float(np.linalg.norm(np.diff(c, axis=1), axis=2).min()),
                  float(np.linalg.norm(np.diff(c, axis=0), axis=2).min()))
    win = int(np.clip(spacing / 3.0, 2, 11))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32), (win, win), (-1, -1), crit)
    return orient_corners(refined.reshape(-1, 2), gray, board)


def board_pose(corners: np.ndarray, board: Chessboard, camera: CameraCalibration
               ) -> tuple[np.ndarray, float]:
    """T_cam_board (4×4) by PnP (iterative, Levenberg–Marquardt on the reprojection
    error) from oriented corners, and the RMS reprojection error (px)."""
    import cv2

    obj = board.object_points()
    img = np.asarray(corners, dtype=np.float64).reshape(-1, 1, 2)
    K, d = camera.matrix(), camera.dist_coeffs()
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, d, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise InputError("solvePnP found no board pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, d, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    proj = camera.project(T, obj)
    rms = float(np.sqrt(np.mean(np.sum((proj - img.reshape(-1, 2)) ** 2, axis=1))))
    return T, rms
