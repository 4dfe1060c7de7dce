"""The cell's geometry: one calibration format for the real cell and the simulated ones.

Everything that needs geometry (the light path and its crease triangulation, the line
tracker, the controller's interaction matrix, the contact point p_c) reads it from a
`Calibration`: the camera intrinsics and distortion, the camera's pose on the flange
(hand–eye), the tool tip and the F/T sensor on the flange, and the ring laser's apex,
axis and cone half-angles in the camera frame. `vfd calibrate …` writes these files from
images; the simulated cells write their true values in the same format
(`vfd calibrate truth CONFIG`).

A file holds any subset of the sections; a cell config names one or several
(`calibration: [camera.yaml, hand_eye.yaml]`), merged in order over `NOMINAL` (the
nominal mounts of the project's cell: tool 0.235 m below the flange, camera 30 mm off the
tool axis looking along it, laser 0.10 m beside the camera converging on the optical axis
at the 0.20 m standoff). Frames: `T_a_b` maps b coordinates to a coordinates; the camera
frame is OpenCV's optical frame (z along the optical axis, x right, y down).

    format: vfd-calibration/1
    camera:   {width: 320, height: 240, fx: 400, fy: 400, cx: 159.5, cy: 119.5,
               distortion: [0, 0, 0, 0, 0], reprojection_error_px: 0.11}
    hand_eye: {translation_m: [0.03, 0, 0.035], rotation_xyzw: [0, 0, 0, 1]}  # T_flange_camera
    tool:     {translation_m: [0, 0, 0.235]}                                  # T_flange_tool
    ft_sensor: {translation_m: [0, 0, 0.035]}                                 # T_flange_ft
    laser:    {apex_m: [0, 0.1, 0], axis: [0, -0.447, 0.894],
               half_angles_deg: [0.77, 1.54, 2.31, 3.08, 3.85, 4.62, 5.39]}
    source:   {command: "vfd calibrate laser", date: "…", residuals: {…}}   # free-form
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from vfd_hal.kinematics import matrix_to_quaternion, rot_axis, rpy_matrix, transform
from vfd_hal.types import CameraIntrinsics
from vfd_hal.validation import FINITE, FieldError

FORMAT = "vfd-calibration/1"
PAPER_INTERBEAM_DEG = 0.77  # LASIRIS SNF, 7 concentric circles (Pomares et al., §IV)
PAPER_RING_COUNT = 7

# Bounds (docs/config-limits.md): mounts on the flange and the laser's apex lie
# within 2 m; every number is also finite.
_Mount = Annotated[float, Field(ge=-2.0, le=2.0)]     # m
_Degrees = Annotated[float, Field(ge=-360.0, le=360.0)]
_Unit = Annotated[float, Field(ge=-1.0, le=1.0)]      # a unit quaternion's components
Vec3 = tuple[float, float, float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, **FINITE)


def _finite(values: Iterable[float], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite")


class RigidTransform(_Model):
    """A rigid transform: translation (m) and rotation (a unit quaternion x, y, z, w, or
    roll-pitch-yaw in degrees; identity when neither is given)."""

    translation_m: tuple[_Mount, _Mount, _Mount] = (0.0, 0.0, 0.0)
    rotation_xyzw: tuple[_Unit, _Unit, _Unit, _Unit] | None = None
    rpy_deg: tuple[_Degrees, _Degrees, _Degrees] | None = None

    @model_validator(mode="after")
    def _check(self) -> RigidTransform:
        _finite(self.translation_m, "translation_m")
        if self.rotation_xyzw is not None and self.rpy_deg is not None:
            raise ValueError("give rotation_xyzw or rpy_deg, not both")
        if self.rotation_xyzw is not None:
            _finite(self.rotation_xyzw, "rotation_xyzw")
            n = float(np.linalg.norm(self.rotation_xyzw))
            if abs(n - 1.0) > 1e-3:
                raise FieldError(("rotation_xyzw",),
                                 f"must be a unit quaternion (norm {n:.4f})")
        if self.rpy_deg is not None:
            _finite(self.rpy_deg, "rpy_deg")
        return self

    def matrix(self) -> np.ndarray:
        """The 4×4 homogeneous matrix."""
        if self.rotation_xyzw is not None:
            x, y, z, w = np.asarray(self.rotation_xyzw) / np.linalg.norm(self.rotation_xyzw)
            R = np.array([
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ])
        elif self.rpy_deg is not None:
            R = rpy_matrix(*np.deg2rad(self.rpy_deg))
        else:
            R = np.eye(3)
        return transform(self.translation_m, R)

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> RigidTransform:
        T = np.asarray(T, dtype=np.float64)
        q = matrix_to_quaternion(T[:3, :3])
        return cls(translation_m=tuple(float(v) for v in T[:3, 3]),
                   rotation_xyzw=tuple(float(v) for v in q))


class CameraCalibration(_Model):
    """Pinhole intrinsics (px) and OpenCV plumb-bob distortion (k1, k2, p1, p2, k3)."""

    # strict: pydantic would read `true` as 1 and '12' as 12, and the principal-point check
    # below would then blame cx/cy before the strict-scalar check names the real culprit
    width: int = Field(gt=0, le=65535, strict=True)
    height: int = Field(gt=0, le=65535, strict=True)
    fx: float = Field(gt=0, le=1e6)
    fy: float = Field(gt=0, le=1e6)
    cx: float
    cy: float
    distortion: tuple[Annotated[float, Field(ge=-1e4, le=1e4)], ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    reprojection_error_px: float | None = Field(None, ge=0, le=1000.0)

    @model_validator(mode="after")
    def _check(self) -> CameraCalibration:
        _finite((self.fx, self.fy, self.cx, self.cy, *self.distortion), "intrinsics")
        for name, c, size in (("cx", self.cx, self.width), ("cy", self.cy, self.height)):
            if not -size <= c <= 2 * size:  # the principal point lies near the image
                raise FieldError((name,), f"{c:g} is not within [-{size}, {2 * size}] px "
                                 f"(the image is {self.width}×{self.height})")
        if len(self.distortion) not in (4, 5, 8, 12, 14):
            raise ValueError(f"distortion must have 4, 5, 8, 12 or 14 coefficients "
                             f"(OpenCV), got {len(self.distortion)}")
        return self

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def dist_coeffs(self) -> np.ndarray:
        """The distortion coefficients as OpenCV takes them."""
        return np.asarray(self.distortion, dtype=np.float64)

    @classmethod
    def from_opencv(cls, K: np.ndarray, dist, width: int, height: int,
                    reprojection_error_px: float | None = None) -> CameraCalibration:
        """From cv2.calibrateCamera's camera matrix and distortion (skew is dropped)."""
        K = np.asarray(K, dtype=np.float64)
        d = np.asarray(dist, dtype=np.float64).ravel()
        return cls(width=int(width), height=int(height), fx=float(K[0, 0]), fy=float(K[1, 1]),
                   cx=float(K[0, 2]), cy=float(K[1, 2]), distortion=tuple(map(float, d)),
                   reprojection_error_px=None if reprojection_error_px is None
                   else float(reprojection_error_px))

    def undistort_points(self, px) -> np.ndarray:
        """Measured pixels (N, 2) → the pixels an ideal pinhole camera with the same K would
        have seen (cv2.undistortPoints with P = K, iterated to 1e-9 px). Every geometric
        computation that uses K (rays, the interaction matrix, homographies) wants these.
        Without distortion the points come back unchanged."""
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if not self.distorted or len(pts) == 0:
            return pts.copy()
        import cv2

        K = self.matrix()
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
        out = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, self.dist_coeffs(), None, None, K,
                                  crit)
        return out.reshape(-1, 2)

    def distort_points(self, ideal_px) -> np.ndarray:
        """The inverse of `undistort_points`: ideal pinhole pixels → measured pixels."""
        pts = np.asarray(ideal_px, dtype=np.float64).reshape(-1, 2)
        if not self.distorted or len(pts) == 0:
            return pts.copy()
        import cv2

        K = self.matrix()
        xn = np.column_stack([(pts[:, 0] - self.cx) / self.fx, (pts[:, 1] - self.cy) / self.fy,
                              np.ones(len(pts))])
        out, _ = cv2.projectPoints(xn.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                   self.dist_coeffs())
        return out.reshape(-1, 2)

    def project(self, T_cam_points: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Measured pixels (N, 2) of points (N, 3) given in a frame whose pose in the camera
        frame is `T_cam_points`, distortion included (cv2.projectPoints)."""
        import cv2

        T = np.asarray(T_cam_points, dtype=np.float64)
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        out, _ = cv2.projectPoints(np.asarray(points, dtype=np.float64).reshape(-1, 1, 3),
                                   rvec, T[:3, 3], self.matrix(), self.dist_coeffs())
        return out.reshape(-1, 2)

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    @property
    def distorted(self) -> bool:
        return any(abs(d) > 0.0 for d in self.distortion)

    def scaled_to(self, width: int, height: int) -> CameraCalibration:
        """The same camera at another resolution (binning or ROI-free rescaling)."""
        sx, sy = width / self.width, height / self.height
        return self.model_copy(update={
            "width": width, "height": height, "fx": self.fx * sx, "fy": self.fy * sy,
            "cx": (self.cx + 0.5) * sx - 0.5, "cy": (self.cy + 0.5) * sy - 0.5})


class Undistorter:
    """Measured pixels and images of one camera → what the ideal pinhole camera with the
    same K sees, for code that works with K alone (rays, homographies, the interaction
    matrix). `points` is exact (iterated undistortion); `image` resamples (bilinear,
    cv2.remap with maps from cv2.initUndistortRectifyMap computed once). Without
    distortion both return their input unchanged."""

    def __init__(self, camera: CameraCalibration) -> None:
        self.camera = camera
        self.active = camera.distorted
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    def points(self, px) -> np.ndarray:
        return self.camera.undistort_points(px) if self.active else np.asarray(px, np.float64)

    def image(self, img: np.ndarray) -> np.ndarray:
        if not self.active:
            return img
        import cv2

        cam = self.camera
        if img.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"image is {img.shape[1]}×{img.shape[0]}, the camera calibration "
                             f"is for {cam.width}×{cam.height}")
        if self._maps is None:
            K = cam.matrix()
            self._maps = cv2.initUndistortRectifyMap(K, cam.dist_coeffs(), None, K,
                                                     (cam.width, cam.height), cv2.CV_16SC2)
        return cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)


def paper_half_angles() -> tuple[float, ...]:
    """The LASIRIS head's ring half-angles as far as the paper gives them: k · 0.77°."""
    return tuple(PAPER_INTERBEAM_DEG * k for k in range(1, PAPER_RING_COUNT + 1))


class LaserCalibration(_Model):
    """The ring laser in the camera frame: apex (m), beam axis, cone half-angles (deg),
    innermost ring first. `residual_px`: per ring, the fit residual of the calibration."""

    apex_m: tuple[_Mount, _Mount, _Mount]
    axis: tuple[_Mount, _Mount, _Mount] = Field(description="beam direction (any length)")
    half_angles_deg: tuple[float, ...] = Field(default_factory=paper_half_angles,
                                               max_length=64)
    residual_px: tuple[Annotated[float, Field(ge=0, le=1000.0)], ...] | None = Field(
        None, max_length=64)

    @field_validator("half_angles_deg")
    @classmethod
    def _angles(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        _finite(v, "half_angles_deg")
        increasing = all(b > a for a, b in zip(v[:-1], v[1:], strict=True))
        if not v or v[0] <= 0 or v[-1] >= 90 or not increasing:
            raise ValueError("half_angles_deg must increase within (0, 90)")
        return v

    @model_validator(mode="after")
    def _check(self) -> LaserCalibration:
        _finite((*self.apex_m, *self.axis), "apex_m and axis")
        if float(np.linalg.norm(self.axis)) < 1e-9:
            raise ValueError("axis must not be zero")
        return self

    def unit_axis(self) -> np.ndarray:
        a = np.asarray(self.axis, dtype=np.float64)
        return a / np.linalg.norm(a)


class Calibration(_Model):
    """A calibration file: any subset of the sections (see the module docstring)."""

    format: Literal["vfd-calibration/1"] = FORMAT
    camera: CameraCalibration | None = None
    hand_eye: RigidTransform | None = Field(None, description="T_flange_camera")
    tool: RigidTransform | None = Field(None, description="T_flange_tool (the contact tip)")
    ft_sensor: RigidTransform | None = Field(None, description="T_flange_ft")
    laser: LaserCalibration | None = None
    source: dict[str, Any] | None = Field(None, description="provenance (free-form)")

    SECTIONS: ClassVar[tuple[str, ...]] = ("camera", "hand_eye", "tool", "ft_sensor", "laser")

    def merged(self, other: Calibration) -> Calibration:
        """This calibration with every section that `other` has replaced by its."""
        update = {s: getattr(other, s) for s in self.SECTIONS if getattr(other, s) is not None}
        return self.model_copy(update=update)

    # -- derived quantities ------------------------------------------------------------------
    def T_flange_camera(self) -> np.ndarray:
        return _require(self.hand_eye, "hand_eye").matrix()

    def T_flange_tool(self) -> np.ndarray:
        return _require(self.tool, "tool").matrix()

    def T_tool_camera(self) -> np.ndarray:
        """The camera frame in the tool-tip frame."""
        return np.linalg.inv(self.T_flange_tool()) @ self.T_flange_camera()

    def R_tool_ft(self) -> np.ndarray:
        """The F/T sensor's axes in the tool frame (3×3; the sensor at the flange's axes
        without an `ft_sensor` section)."""
        T_flange_ft = self.ft_sensor.matrix() if self.ft_sensor is not None else np.eye(4)
        return (np.linalg.inv(self.T_flange_tool()) @ T_flange_ft)[:3, :3]

    def T_camera_laser(self) -> np.ndarray:
        """A laser frame in the camera frame: origin at the apex, z along the beam."""
        las = _require(self.laser, "laser")
        z = las.unit_axis()
        x = np.cross([0.0, 1.0, 0.0], z)
        if np.linalg.norm(x) < 1e-6:
            x = np.cross([1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        return transform(las.apex_m, np.column_stack([x, np.cross(z, x), z]))

    def standoff_m(self) -> float:
        """Height of the camera's optical centre above a flat surface the tool touches, with
        the tool perpendicular to it."""
        T = self.T_tool_camera()
        return float(-T[2, 3])

    def to_yaml(self) -> str:
        data = self.model_dump(mode="json", exclude_none=True)
        data = {"format": data.pop("format"), **data}
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)


def _require(value, name: str):
    if value is None:
        raise ValueError(f"the calibration has no `{name}` section")
    return value


def _nominal_laser() -> LaserCalibration:
    """The project's cell: 0.10 m beside the camera (camera +y, across the travel), the axis
    crossing the optical axis at the 0.20 m standoff."""
    baseline, standoff = 0.10, 0.20
    R = rot_axis((1.0, 0.0, 0.0), math.atan2(baseline, standoff))
    return LaserCalibration(apex_m=(0.0, baseline, 0.0), axis=tuple(float(v) for v in R[:, 2]))


NOMINAL = Calibration(
    hand_eye=RigidTransform(translation_m=(0.03, 0.0, 0.035)),
    tool=RigidTransform(translation_m=(0.0, 0.0, 0.235)),
    ft_sensor=RigidTransform(translation_m=(0.0, 0.0, 0.035)),
    laser=_nominal_laser(),
    source={"what": "nominal mounts of the project's cell (drawings, not measured)"},
)
"""The nominal geometry: every section but the camera (intrinsics come from the camera or
a `vfd calibrate camera` file)."""


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate one calibration file; errors name the file, line and key."""
    from vfd_hal.yamlio import load_yaml, validate

    data, loc = load_yaml(path)
    return validate(Calibration, data, loc, path)


def load_geometry(paths: Iterable[str | Path], base: Calibration = NOMINAL) -> Calibration:
    """`base` with the sections of each file merged in order."""
    cal = base
    for p in paths:
        cal = cal.merged(load_calibration(p))
    return cal


def save_calibration(cal: Calibration, path: str | Path, *, command: str | None = None,
                     **provenance: Any) -> Path:
    """Write `cal` as YAML (with a provenance `source` section when given)."""
    if command is not None or provenance:
        src = dict(cal.source or {})
        if command is not None:
            src["command"] = command
        src.setdefault("date", _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat())
        src.update(provenance)
        cal = cal.model_copy(update={"source": src})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# vfd-hal calibration (see docs: calibration)\n" + cal.to_yaml())
    return path
