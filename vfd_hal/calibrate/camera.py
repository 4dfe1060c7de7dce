"""Camera intrinsics and distortion from chessboard views (Zhang's method, as OpenCV's
cv2.calibrateCamera implements it: closed-form initialisation from the board homographies,
then Levenberg–Marquardt on the reprojection error of every corner).

Distortion models (`distortion`): "none" (pinhole), "k1k2" (radial k1, k2 and tangential
p1, p2; k3 fixed at 0: the default, because a lens of the cell's ~45° field rarely needs
k3 and a free k3 over-fits a few views) and "k1k2k3" (the full plumb-bob model).

A view whose reprojection error is above max(1 px, 3 × the median) is dropped once and the
rest recalibrated; the dropped views are reported. Coverage matters for the principal
point: the result says how much of the image the corners spanned.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from vfd_hal.calibrate.chessboard import Chessboard, find_corners
from vfd_hal.calibration import CameraCalibration
from vfd_hal.errors import InputError

DistortionModel = Literal["none", "k1k2", "k1k2k3"]
MIN_VIEWS = 4


@dataclass
class CameraResult:
    calibration: CameraCalibration
    rms_px: float
    per_view_px: dict[str, float]
    used: list[str]
    rejected: dict[str, str] = field(default_factory=dict)
    std: dict[str, float] = field(default_factory=dict)  # 1-σ of fx, fy, cx, cy, k1, …
    coverage: float = 0.0  # fraction of the image inside the corners' bounding box

    def report(self) -> dict:
        return {"rms_px": round(self.rms_px, 4), "views_used": len(self.used),
                "views_rejected": self.rejected, "coverage": round(self.coverage, 3),
                "std": {k: round(v, 5) for k, v in self.std.items()},
                "per_view_px": {k: round(v, 4) for k, v in self.per_view_px.items()}}


def _flags(model: DistortionModel) -> int:
    import cv2

    if model == "none":
        return (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
                | cv2.CALIB_ZERO_TANGENT_DIST)
    if model == "k1k2":
        return cv2.CALIB_FIX_K3
    if model == "k1k2k3":
        return 0
    raise InputError(f"unknown distortion model {model!r}; choose none, k1k2 or k1k2k3")


def detect_views(images: Sequence[tuple[str, np.ndarray]], board: Chessboard
                 ) -> tuple[dict[str, np.ndarray], dict[str, str], tuple[int, int]]:
    """Corners per image name, the names without a board (and why), the image size."""
    found: dict[str, np.ndarray] = {}
    missing: dict[str, str] = {}
    size: tuple[int, int] | None = None
    for name, gray in images:
        h, w = gray.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise InputError(f"{name}: image is {w}×{h}, the first one was {size[0]}×{size[1]}; "
                             f"calibrate one resolution at a time")
        c = find_corners(gray, board)
        if c is None:
            missing[name] = f"no {board.cols}x{board.rows} chessboard found"
        else:
            found[name] = c
    if size is None:
        raise InputError("no images given")
    return found, missing, size


def _calibrate(corners: dict[str, np.ndarray], board: Chessboard, size: tuple[int, int],
               model: DistortionModel):
    import cv2

    obj = board.object_points().astype(np.float32)
    names = list(corners)
    objs = [obj] * len(names)
    imgs = [corners[n].reshape(-1, 1, 2).astype(np.float32) for n in names]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, _r, _t, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        objs, imgs, size, None, None, flags=_flags(model), criteria=crit)
    return float(rms), K, np.asarray(dist).ravel(), np.asarray(std_in).ravel(), \
        dict(zip(names, np.asarray(per_view).ravel().tolist(), strict=True))


def calibrate_camera(images: Sequence[tuple[str, np.ndarray]], board: Chessboard, *,
                     distortion: DistortionModel = "k1k2") -> CameraResult:
    """Intrinsics and distortion from named mono8 images of `board`."""
    found, missing, size = detect_views(images, board)
    if len(found) < MIN_VIEWS:
        raise InputError(f"the board was found in {len(found)} of {len(images)} images; "
                         f"calibration needs at least {MIN_VIEWS} views (at several tilts)"
                         + (f"; not found in: {', '.join(sorted(missing))}" if missing else ""))
    rms, K, dist, std, per_view = _calibrate(found, board, size, distortion)
    med = float(np.median(list(per_view.values())))
    bad = {n: e for n, e in per_view.items() if e > max(1.0, 3.0 * med)}
    rejected = dict(missing)
    if bad and len(found) - len(bad) >= MIN_VIEWS:
        for n, e in bad.items():
            rejected[n] = f"reprojection error {e:.2f} px (median {med:.2f} px)"
            del found[n]
        rms, K, dist, std, per_view = _calibrate(found, board, size, distortion)
    d5 = np.zeros(5)
    d5[:min(5, dist.size)] = dist[:5]
    cal = CameraCalibration.from_opencv(K, d5, size[0], size[1], rms)
    pts = np.concatenate(list(found.values()))
    span = np.ptp(pts, axis=0)
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    return CameraResult(cal, rms, per_view, list(found), rejected,
                        dict(zip(names, std[:9].tolist(), strict=False)),
                        float(span[0] * span[1] / (size[0] * size[1])))
