"""Hand–eye calibration: the camera's pose on the flange, T_flange_camera, from views of a
fixed chessboard taken at several arm poses (AX = XB, Tsai & Lenz 1989).

1. Each view's board pose T_cam_board by PnP (`chessboard.board_pose`) with the calibrated
   intrinsics; views without the board are left out.
2. Closed form: cv2.calibrateHandEye, by default with Park & Martin's method ("Robot
   sensor calibration: solving AX = XB on the Euclidean group", IEEE T-RA 10(5), 1994):
   the rotation is the least-squares solution on SO(3) over all motions at once (a proper
   rotation by construction, no small-angle approximation), then the translation by
   linear least squares. On noisy synthetic views around the cell's ready pose (11 poses,
   ±10° tilts, ±15° turns) Park, Tsai–Lenz, Horaud and Daniilidis agree within 0.03 mm and
   0.01° (0.09–0.11 mm, 0.04–0.05° from the truth) and all refine to the same answer;
   Andreff fails in OpenCV 5.1 on these pose sets ("Rotation normalization issue"). The
   closed form is only the start of step 3, so the choice is about robustness, where a
   method that solves the rotation over all motions without approximations is the safe one.
3. Refinement (default): Levenberg–Marquardt over X = T_flange_camera and Z =
   T_base_board together, minimising the reprojection error of every board corner in
   every view (robust soft-L1 loss, 1 px scale). This weighs each view by what its image
   really says (a board seen at an angle pins some directions better than others), which
   the closed form, working on the PnP poses, cannot.

Residuals reported: the reprojection RMS (px) per view and overall, and the board's pose in
the base frame, F_i · X · T_cam_board_i, which must be the same for every view: its spread
(mm, degrees) is what the calibration's errors do to a point the camera sees.

Views file (`vfd calibrate hand-eye --views FILE`, written by `--collect`):

    format: vfd-hand-eye-views/1
    frame: flange            # poses are T_base_flange; or `tool` (the arm's reported
    tool_frame: {translation_m: [0, 0, 0.235]}   # tool pose) with T_flange_tool
    views:
      - {image: view_000.png, translation_m: [x, y, z], rotation_xyzw: [x, y, z, w]}
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vfd_hal.calibrate.chessboard import Chessboard, board_pose, find_corners
from vfd_hal.calibration import CameraCalibration, RigidTransform
from vfd_hal.errors import InputError

VIEWS_FORMAT = "vfd-hand-eye-views/1"
MIN_VIEWS = 4
METHODS = ("park", "tsai", "horaud", "andreff", "daniilidis")


def _cv_method(name: str) -> int:
    import cv2

    try:
        return {"park": cv2.CALIB_HAND_EYE_PARK, "tsai": cv2.CALIB_HAND_EYE_TSAI,
                "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}[name]
    except KeyError:
        raise InputError(f"unknown hand-eye method {name!r}; methods: "
                         f"{', '.join(METHODS)}") from None


@dataclass
class HandEyeView:
    """One arm pose (T_base_flange) and what the camera saw there."""

    name: str
    T_base_flange: np.ndarray
    corners: np.ndarray | None = None


@dataclass
class HandEyeResult:
    T_flange_camera: np.ndarray
    T_base_board: np.ndarray
    method: str
    refined: bool
    rms_px: float
    per_view_px: dict[str, float]
    board_spread_mm: float
    board_spread_deg: float
    closed_form: np.ndarray  # T_flange_camera before the refinement
    used: list[str]
    rejected: dict[str, str] = field(default_factory=dict)

    def report(self) -> dict:
        d = self.closed_form[:3, 3] - self.T_flange_camera[:3, 3]
        return {"method": self.method, "refined": self.refined,
                "rms_px": round(self.rms_px, 4), "views_used": len(self.used),
                "views_rejected": self.rejected,
                "board_spread_mm": round(self.board_spread_mm, 4),
                "board_spread_deg": round(self.board_spread_deg, 4),
                "closed_form_minus_refined_mm": round(float(np.linalg.norm(d)) * 1e3, 4),
                "closed_form_minus_refined_deg": round(rotation_angle_deg(
                    self.closed_form[:3, :3].T @ self.T_flange_camera[:3, :3]), 4),
                "per_view_px": {k: round(v, 4) for k, v in self.per_view_px.items()}}


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix (degrees)."""
    c = (np.trace(np.asarray(R)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _rt(T: np.ndarray) -> np.ndarray:
    import cv2

    return np.r_[cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]]


def _T(x: np.ndarray) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(x[:3], dtype=np.float64))[0]
    T[:3, 3] = x[3:6]
    return T


def board_spread(Ts: Sequence[np.ndarray]) -> tuple[np.ndarray, float, float]:
    """Mean pose of several estimates of one pose, their RMS translation spread (mm) and
    RMS rotation spread (degrees) about it."""
    t = np.array([T[:3, 3] for T in Ts])
    tm = t.mean(axis=0)
    Rs = np.array([T[:3, :3] for T in Ts])
    U, _, Vt = np.linalg.svd(Rs.sum(axis=0))     # chordal mean on SO(3)
    Rm = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    ang = np.array([rotation_angle_deg(Rm.T @ R) for R in Rs])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = Rm, tm
    return (M, float(np.sqrt(np.mean(np.sum((t - tm) ** 2, axis=1)))) * 1e3,
            float(np.sqrt(np.mean(ang ** 2))))


def solve_hand_eye(views: Sequence[HandEyeView], board: Chessboard, camera: CameraCalibration,
                   *, method: str = "park", refine: bool = True) -> HandEyeResult:
    """T_flange_camera from views whose corners were found (see the module docstring)."""
    import cv2

    if not board.oriented:
        raise InputError(f"board {board.cols}x{board.rows} is symmetric: its pose is ambiguous "
                         f"by 180° between views; use one odd and one even count (e.g. 9x6)")
    rejected = {v.name: "no board found" for v in views if v.corners is None}
    good = [v for v in views if v.corners is not None]
    if len(good) < MIN_VIEWS:
        raise InputError(f"the board was found in {len(good)} of {len(views)} views; hand-eye "
                         f"calibration needs at least {MIN_VIEWS} (at different rotations)")
    C = [board_pose(v.corners, board, camera)[0] for v in good]
    F = [np.asarray(v.T_base_flange, dtype=np.float64) for v in good]
    rot = [np.degrees(np.linalg.norm(cv2.Rodrigues(F[0][:3, :3].T @ f[:3, :3])[0]))
           for f in F[1:]]
    if max(rot) < 2.0:
        raise InputError(f"the arm poses differ by at most {max(rot):.2f}° in rotation: "
                         f"hand-eye calibration needs rotations about at least two axes")
    try:
        R_cam2g, t_cam2g = cv2.calibrateHandEye(
            [f[:3, :3] for f in F], [f[:3, 3] for f in F], [c[:3, :3] for c in C],
            [c[:3, 3] for c in C], method=_cv_method(method))
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1]
        raise InputError(f"cv2.calibrateHandEye ({method}) failed: {msg}; try --method park"
                         ) from None
    X0 = np.eye(4)
    X0[:3, :3], X0[:3, 3] = R_cam2g, np.asarray(t_cam2g).ravel()
    Z0, _, _ = board_spread([f @ X0 @ c for f, c in zip(F, C, strict=True)])
    X, Z = X0, Z0
    obj = board.object_points()
    if refine:
        from scipy.optimize import least_squares

        K, dist = camera.matrix(), camera.dist_coeffs()
        obs = [v.corners.reshape(-1, 2) for v in good]
        Finv = [np.linalg.inv(f) for f in F]

        def residuals(x: np.ndarray) -> np.ndarray:
            Xi, Zi = np.linalg.inv(_T(x[:6])), _T(x[6:])
            out = []
            for fi, o in zip(Finv, obs, strict=True):
                Tc = Xi @ fi @ Zi
                rvec = cv2.Rodrigues(Tc[:3, :3])[0]
                p, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, Tc[:3, 3], K, dist)
                out.append((p.reshape(-1, 2) - o).ravel())
            return np.concatenate(out)

        sol = least_squares(residuals, np.r_[_rt(X0), _rt(Z0)], loss="soft_l1", f_scale=1.0,
                            x_scale="jac", method="trf")
        X, Z = _T(sol.x[:6]), _T(sol.x[6:])
    per_view = {}
    for v, f in zip(good, F, strict=True):
        Tc = np.linalg.inv(X) @ np.linalg.inv(f) @ Z
        e = camera.project(Tc, obj) - v.corners.reshape(-1, 2)
        per_view[v.name] = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    all_e = np.array(list(per_view.values()))
    _, spread_mm, spread_deg = board_spread([f @ X @ c for f, c in zip(F, C, strict=True)])
    return HandEyeResult(X, Z, method, refine, float(np.sqrt(np.mean(all_e ** 2))), per_view,
                         spread_mm, spread_deg, X0, [v.name for v in good], rejected)


# -- views files --------------------------------------------------------------------------
def write_views(path: Path, entries: Sequence[tuple[str, np.ndarray]], *,
                frame: str = "flange", tool_frame: np.ndarray | None = None) -> Path:
    """Write a views file: (image file name relative to the file, 4×4 pose) per view."""
    import yaml

    doc = {"format": VIEWS_FORMAT, "frame": frame}
    if frame == "tool":
        doc["tool_frame"] = RigidTransform.from_matrix(tool_frame).model_dump(exclude_none=True)
    doc["views"] = [{"image": name, **RigidTransform.from_matrix(T).model_dump(
        exclude_none=True)} for name, T in entries]
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100))
    return path


def read_views(path: str | Path) -> list[tuple[Path, np.ndarray]]:
    """(image path, T_base_flange) per view of a views file; errors name file, line, key."""
    from pydantic import BaseModel, ConfigDict

    from vfd_hal.yamlio import load_yaml, validate

    class _View(RigidTransform):
        image: str

    class _Views(BaseModel):
        model_config = ConfigDict(extra="forbid")
        format: str = VIEWS_FORMAT
        frame: str = "flange"
        tool_frame: RigidTransform | None = None
        views: list[_View]

    path = Path(path)
    data, loc = load_yaml(path)
    doc = validate(_Views, data, loc, path)
    if doc.format != VIEWS_FORMAT:
        raise InputError(f"{path}: format {doc.format!r}, expected {VIEWS_FORMAT!r}")
    if doc.frame not in ("flange", "tool"):
        raise InputError(f"{path}: frame must be flange or tool, got {doc.frame!r}")
    if doc.frame == "tool" and doc.tool_frame is None:
        raise InputError(f"{path}: frame: tool needs tool_frame (T_flange_tool of the poses)")
    inv_tool = np.linalg.inv(doc.tool_frame.matrix()) if doc.frame == "tool" else np.eye(4)
    out = []
    for v in doc.views:
        img = Path(v.image)
        out.append((img if img.is_absolute() else path.parent / img, v.matrix() @ inv_tool))
    return out


def views_from_files(entries: Sequence[tuple[Path, np.ndarray]], board: Chessboard,
                     load_gray) -> list[HandEyeView]:
    """Find the board in each listed image (`load_gray(path)` reads one)."""
    return [HandEyeView(p.name, T, find_corners(load_gray(str(p)), board)) for p, T in entries]
