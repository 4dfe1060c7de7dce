"""`vfd analyze laser IMAGE [geometry options] [--json] [--overlay OUT.png]`: the
structured-light detector (paper §IV) on one image.

Geometry (all optional; with a camera matrix and a laser the surface stage runs — steps and
creases by triangulation — else only the paper's contour pipeline):
    --config CELL.yaml      a cell config: its `detector.light` section and its geometry
                            (nominal mounts merged with its calibration files; camera
                            intrinsics from a calibration `camera` section or the camera
                            device's params)
    --calibration FILE      a vfd-calibration/1 file (repeatable; merged in order over
                            --config's geometry): `camera`, `laser` sections
    --fx --fy --cx --cy     intrinsics (px); cx, cy default to the image centre
    --laser-offset X Y Z    laser apex in the camera frame (m)
    --laser-axis X Y Z      beam axis in the camera frame (any length)
    --ring-angles A,B,...   cone half-angles (deg), innermost first (default k·0.77°)
    --threshold N|auto      binarisation level (default: the config's; with a geometry: auto)
Explicit options override the files. A calibration for another resolution is scaled to the
image when the aspect ratio agrees, else it is an error.

JSON shape (stdout holds only this document with --json):
    {"image": str, "width": int, "height": int,
     "lines": [{"kind": "step"|"crease"|"break", "p1": [x, y], "p2": [x, y],
                "point": [x, y], "direction": [dx, dy], "angle_deg": float,
                "residual_px": float, "n_points": int}, ...],
     "interest_points": [[x, y], ...], "clusters": int, "polylines": int,
     "threshold": int | null,
     "geometry": null | {"K": [[...]×3], "laser_offset_m": [x, y, z],
                         "laser_axis": [x, y, z], "ring_half_angles_deg": [...],
                         "ring_spacing_px": float, "outer_ring_radius_px": float,
                         "parallax_px_per_mm": float}}
Pixels: x to the right, y down, origin at the top-left pixel's centre. `kind`: "step" and
"crease" come from the surface stage, "break" from the contour pipeline.
"""

from __future__ import annotations

import json

import cv2
import numpy as np

from vfd_hal.errors import InputError
from vfd_hal.fusion.light import StructuredLightDetector, overlay
from vfd_hal.validation import read_regular_file


def add_parser(sub) -> None:
    p = sub.add_parser("laser", help="find discontinuity lines in an image of the laser rings")
    p.add_argument("image", help="image file (PNG, any format OpenCV reads; colour → grey)")
    p.add_argument("--json", action="store_true", help="print only a JSON document")
    p.add_argument("--overlay", metavar="OUT.png", help="write a picture of what was found")
    p.add_argument("--threshold", default=None, help="binarisation level 0..254 or 'auto'")
    p.add_argument("--config", metavar="CELL.yaml", help="take the light config and geometry "
                                                         "from a cell config")
    p.add_argument("--calibration", metavar="FILE", action="append", default=[],
                   help="calibration file (camera, laser sections); repeatable")
    for k in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{k}", type=float, default=None, help=f"intrinsic {k} (px)")
    p.add_argument("--laser-offset", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="laser apex in the camera frame (m)")
    p.add_argument("--laser-axis", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="laser beam axis in the camera frame")
    p.add_argument("--ring-angles", metavar="A,B,...",
                   help="ring cone half-angles (deg), innermost first")
    p.set_defaults(func=run)


MAX_IMAGE_BYTES = 64 << 20  # 64 MiB; only a regular file is read (not a FIFO, /dev/zero, …)


def load_gray(path: str) -> np.ndarray:
    """Read an image as mono8, or raise InputError naming the file and the problem."""
    data = read_regular_file(path, MAX_IMAGE_BYTES, lambda msg: InputError(f"{path}: {msg}"))
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) \
        if data else None
    if img is None:
        raise InputError(f"{path}: not a readable image (unknown format or corrupt data)")
    if img.dtype != np.uint8:
        # 16-bit or float images: scale to 8 bit so that the threshold keeps its meaning
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise InputError(f"{path}: image of {img.shape[1]}×{img.shape[0]} px is too small")
    return img


def _camera_from_config(loaded):
    """Intrinsics of a cell config: its calibration's camera section, or the camera
    device's params (fx, fy, cx, cy, width, height) where the backend has them."""
    from vfd_hal.calibration import CameraCalibration

    if loaded.geometry.camera is not None:
        return loaded.geometry.camera
    p = loaded.device_params.get("camera")
    if p is None or not hasattr(p, "fx"):
        return None
    w, h = int(p.width), int(p.height)
    cx = getattr(p, "cx", None)
    cy = getattr(p, "cy", None)
    return CameraCalibration(width=w, height=h, fx=float(p.fx), fy=float(getattr(p, "fy", p.fx)),
                             cx=(w - 1) / 2 if cx is None else float(cx),
                             cy=(h - 1) / 2 if cy is None else float(cy))


def _ring_angles(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InputError(f"--ring-angles: {text!r} is not a comma-separated list of numbers") \
            from None
    if not vals or vals[0] <= 0 or any(b <= a for a, b in zip(vals, vals[1:], strict=False)) \
            or vals[-1] >= 90:
        raise InputError(f"--ring-angles: {text!r} must increase within (0, 90) degrees")
    return vals


def build_detector(args, shape: tuple[int, int]):
    """The detector for this image from the options (module docstring); returns it and the
    geometry it uses (None: contour pipeline only)."""
    from vfd_hal.calibration import Calibration, load_calibration
    from vfd_hal.fusion.light import LightConfig

    h, w = shape
    cfg = LightConfig()
    cal = Calibration()
    if args.config:
        from vfd_hal.config import load_config
        loaded = load_config(args.config)
        cfg = loaded.model.detector.light
        cal = loaded.geometry
        cam = _camera_from_config(loaded)
        if cam is not None:
            cal = cal.model_copy(update={"camera": cam})
    for f in args.calibration:
        cal = cal.merged(load_calibration(f))
    K = None
    if cal.camera is not None:
        cam = cal.camera
        if (cam.width, cam.height) != (w, h):
            if abs(cam.width / cam.height - w / h) > 1e-3:
                raise InputError(f"{args.image}: image is {w}×{h} px but the calibration's "
                                 f"camera is {cam.width}×{cam.height} (another aspect ratio)")
            cam = cam.scaled_to(w, h)
        K = cam.matrix()
    if args.fx is not None or args.fy is not None:
        if (args.fx is None) != (args.fy is None) and K is None:
            raise InputError("give both --fx and --fy (or a calibration with a camera section)")
        K = np.array([[0, 0, (w - 1) / 2], [0, 0, (h - 1) / 2], [0, 0, 1.0]]) if K is None else K
        if args.fx is not None:
            K[0, 0] = args.fx
        if args.fy is not None:
            K[1, 1] = args.fy
    if (args.cx is not None or args.cy is not None) and K is None:
        raise InputError("--cx/--cy need --fx and --fy (or a calibration with a camera section)")
    if K is not None:
        if args.cx is not None:
            K[0, 2] = args.cx
        if args.cy is not None:
            K[1, 2] = args.cy
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    las = cal.laser
    offset = tuple(args.laser_offset) if args.laser_offset else (las.apex_m if las else None)
    axis = tuple(args.laser_axis) if args.laser_axis else \
        (tuple(las.unit_axis()) if las else None)
    angles = _ring_angles(args.ring_angles) if args.ring_angles else \
        (las.half_angles_deg if las else None)
    if (offset is None) != (axis is None):
        raise InputError("the laser needs both --laser-offset and --laser-axis (or a "
                         "calibration with a laser section)")
    if axis is not None and float(np.linalg.norm(axis)) < 1e-9:
        raise InputError("--laser-axis must not be zero")
    if offset is not None and K is None:
        raise InputError("a laser geometry needs the camera intrinsics too (--fx/--fy, or a "
                         "calibration/config with a camera section)")
    thr = args.threshold
    if thr is not None and thr != "auto":
        try:
            thr = int(thr)
        except ValueError:
            raise InputError(f"--threshold: {thr!r} is neither an integer nor 'auto'") from None
        if not 0 <= thr <= 254:
            raise InputError(f"--threshold must be within 0..254 or 'auto', got {thr}")
    if offset is not None:
        # the config's other settings stay (a cell config's light section), the geometry's
        # quantities come from the geometry
        over = {} if args.config is None else {
            k: v for k, v in cfg.model_dump().items()
            if k not in ("laser_offset_m", "laser_axis", "ring_half_angles_deg", "laser_side")}
        cfg = LightConfig.for_geometry(K, offset, axis, angles, **over)
    if thr is not None:
        cfg = cfg.model_copy(update={"threshold": thr})
    det = StructuredLightDetector(cfg)
    if offset is not None:
        det.set_camera(K)
    return det


def run(args) -> int:
    gray = load_gray(args.image)
    det = build_detector(args, gray.shape)
    result = det.detect(gray)
    if args.overlay:
        if not cv2.imwrite(args.overlay, overlay(gray, result)):
            raise InputError(f"{args.overlay}: cannot write the overlay image")
    geo = None
    if det.geometry is not None:
        las = det.crease_finder.laser
        geo = {"K": det.K.tolist(), "laser_offset_m": las.offset_m.tolist(),
               "laser_axis": las.axis.tolist(),
               "ring_half_angles_deg": np.degrees(las.half_angles_rad).round(6).tolist(),
               "ring_spacing_px": det.geometry.spacing_px,
               "outer_ring_radius_px": det.geometry.outer_radius_px,
               "parallax_px_per_mm": det.geometry.parallax_px_per_mm}
    if args.json:
        doc = {"image": args.image, "width": int(gray.shape[1]), "height": int(gray.shape[0]),
               "lines": [ln.to_dict() for ln in result.lines],
               "interest_points": result.interest_points.round(2).tolist(),
               "clusters": len(result.clusters), "polylines": len(result.polylines),
               "threshold": det.last_threshold, "geometry": geo}
        print(json.dumps(doc))
        return 0
    where = "surface stage + contour pipeline" if geo else "contour pipeline (no geometry)"
    print(f"{args.image}: {gray.shape[1]}×{gray.shape[0]} px, {where}, threshold "
          f"{det.last_threshold}, {len(result.interest_points)} interest points, "
          f"{len(result.lines)} line(s)")
    for i, ln in enumerate(result.lines):
        print(f"  line {i} ({ln.kind}): p1=({ln.p1[0]:.1f}, {ln.p1[1]:.1f}) "
              f"p2=({ln.p2[0]:.1f}, {ln.p2[1]:.1f}) angle={ln.angle_deg:.1f}° "
              f"residual={ln.residual_px:.2f} px points={ln.n_points}")
    if args.overlay:
        print(f"overlay written to {args.overlay}")
    return 0
