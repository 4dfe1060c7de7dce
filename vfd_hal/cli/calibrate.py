"""`vfd calibrate camera|hand-eye|laser|truth`: measure the cell's geometry and write it as
calibration files (docs: calibration, bring-up) that a cell config names in
`calibration: [...]`.

    vfd calibrate camera IMAGES... --board 9x6 --square-mm 25 [--distortion k1k2] [--out F]
    vfd calibrate hand-eye --views VIEWS.yaml --camera CAMERA.yaml --board 9x6 --square-mm 12
    vfd calibrate hand-eye CONFIG --collect --board 9x6 --square-mm 12 [--views-dir DIR] --yes
    vfd calibrate laser --camera CAMERA.yaml --board 9x6 --square-mm 12 \\
        --pair RINGS.png BOARD.png [--pair ...] | --views LASER_VIEWS.yaml
    vfd calibrate truth CONFIG [--out F]

Without --out the calibration file is printed on stdout (and nothing is written); with
--json stdout holds only {"calibration": {...}, "report": {...}, "out": path | null}. A
result worse than its limit (--max-rms, --max-residual-px) is not written and exits 1;
bad input exits 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def _board_args(p, required: bool = True) -> None:
    p.add_argument("--board", required=required, metavar="COLSxROWS",
                   help="inner corners of the chessboard, e.g. 9x6 (10 × 7 squares)")
    p.add_argument("--square-mm", type=float, required=required, help="square side (mm)")


def _out_args(p) -> None:
    p.add_argument("--out", metavar="FILE", help="calibration file to write (default: print)")
    p.add_argument("--json", action="store_true", help="print only a JSON document")


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="measure the cell's geometry into calibration files")
    inner = p.add_subparsers(dest="what", metavar="WHAT", required=True)

    c = inner.add_parser("camera", help="intrinsics and distortion from chessboard images")
    c.add_argument("images", nargs="+", help="images of the board at several poses")
    _board_args(c)
    c.add_argument("--distortion", choices=("none", "k1k2", "k1k2k3"), default="k1k2",
                   help="distortion model (default k1k2: k1 k2 p1 p2, k3 = 0)")
    c.add_argument("--max-rms", type=float, default=1.0, metavar="PX",
                   help="refuse a result whose reprojection RMS is above this (default 1 px)")
    _out_args(c)
    c.set_defaults(func=run_camera)

    h = inner.add_parser("hand-eye", help="the camera's pose on the flange (T_flange_camera)")
    h.add_argument("config", nargs="?", help="cell config (needed with --collect)")
    h.add_argument("--views", metavar="FILE", help="views file: images and arm poses")
    h.add_argument("--camera", metavar="FILE", help="calibration file with the camera section "
                   "(default: the config's calibration)")
    _board_args(h)
    h.add_argument("--method", default="park", choices=("park", "tsai", "horaud", "andreff",
                                                        "daniilidis"),
                   help="cv2.calibrateHandEye method of the closed form (default park)")
    h.add_argument("--no-refine", action="store_true",
                   help="skip the joint reprojection refinement")
    h.add_argument("--max-rms", type=float, default=1.0, metavar="PX",
                   help="refuse a result whose reprojection RMS is above this (default 1 px)")
    h.add_argument("--collect", action="store_true",
                   help="drive the arm through safe poses and take the views (needs CONFIG)")
    h.add_argument("--views-dir", default="hand_eye_views", metavar="DIR",
                   help="--collect: where the images and views.yaml go")
    h.add_argument("--lift-mm", type=float, default=30.0, help="--collect: lift first (mm)")
    h.add_argument("--tilt-deg", type=float, default=12.0, help="--collect: tilts (deg)")
    h.add_argument("--yaw-deg", type=float, default=20.0, help="--collect: turns (deg)")
    h.add_argument("--speed-mps", type=float, default=0.02,
                   help="--collect: linear speed cap (the config's safety limit caps it too)")
    h.add_argument("--yes", action="store_true", help="--collect: do not ask before moving")
    _out_args(h)
    h.set_defaults(func=run_hand_eye)

    las = inner.add_parser("laser", help="ring laser apex, axis and cone angles")
    las.add_argument("--camera", required=True, metavar="FILE",
                     help="calibration file with the camera section")
    las.add_argument("--pair", nargs=2, action="append", metavar=("RINGS", "BOARD"),
                     default=[], help="a ring image and a board image taken at the same pose")
    las.add_argument("--views", metavar="FILE", help="laser views file (docs: calibration)")
    _board_args(las, required=False)
    las.add_argument("--rings", type=int, default=7, help="number of rings (default 7)")
    las.add_argument("--threshold", type=int, default=70,
                     help="binarisation level of the ring images (default 70)")
    las.add_argument("--max-residual-px", type=float, default=1.0, metavar="PX",
                     help="refuse a result with a ring residual above this (default 1 px)")
    _out_args(las)
    las.set_defaults(func=run_laser)

    t = inner.add_parser("truth", help="a simulated cell's true calibration")
    t.add_argument("config", help="cell config with a simulated camera (mock, pybullet)")
    _out_args(t)
    t.set_defaults(func=run_truth)


# -- shared ---------------------------------------------------------------------------------
def _emit(args, cal, report: dict, command: str, *, refused: str | None = None) -> int:
    from vfd_hal.calibration import save_calibration

    src = dict(cal.source or {})
    src.update({"command": command, "report": report})
    cal = cal.model_copy(update={"source": src})
    out = None
    if refused is None and args.out:
        out = str(save_calibration(cal, args.out, command=command))
    if args.json:
        print(json.dumps({"calibration": cal.model_dump(mode="json", exclude_none=True),
                          "report": report, "out": out, "refused": refused}))
    else:
        if refused is None and out is None:
            sys.stdout.write(cal.to_yaml())
        for line in _summary(report):
            print(line, file=sys.stderr if out is None and refused is None else sys.stdout)
        if out is not None:
            print(f"wrote {out}")
    if refused is not None:
        print(f"vfd calibrate: {refused}; nothing written", file=sys.stderr)
        return 1
    return 0


def _summary(report: dict) -> list[str]:
    keep = {k: v for k, v in report.items() if k not in ("per_view_px",)}
    return [f"  {k}: {json.dumps(v, ensure_ascii=False)}" for k, v in keep.items()]


def _command(argv_hint: str) -> str:
    return "vfd calibrate " + argv_hint


def _camera_calibration(args, loaded=None):
    from vfd_hal.calibration import load_calibration
    from vfd_hal.errors import InputError

    if args.camera:
        cam = load_calibration(args.camera).camera
        if cam is None:
            raise InputError(f"{args.camera}: has no camera section (vfd calibrate camera)")
        return cam
    if loaded is not None and loaded.geometry.camera is not None:
        return loaded.geometry.camera
    raise InputError("the camera's intrinsics are needed: run `vfd calibrate camera` first and "
                     "pass --camera FILE (or name the file in the config's calibration:)")


def _board(args):
    from vfd_hal.calibrate.chessboard import Chessboard
    from vfd_hal.errors import InputError

    if args.board is None or args.square_mm is None:
        raise InputError("--board COLSxROWS and --square-mm are needed")
    return Chessboard.parse(args.board, args.square_mm)


def _gray(path: str) -> np.ndarray:
    from vfd_hal.cli.analyze_laser import load_gray

    return load_gray(path)


# -- camera ---------------------------------------------------------------------------------
def run_camera(args) -> int:
    from vfd_hal.calibrate.camera import calibrate_camera
    from vfd_hal.calibration import Calibration

    board = _board(args)
    images = [(Path(p).name, _gray(p)) for p in args.images]
    res = calibrate_camera(images, board, distortion=args.distortion)
    rep = {"board": board.describe(), "images": len(images), **res.report()}
    refused = None
    if res.rms_px > args.max_rms:
        refused = f"reprojection RMS {res.rms_px:.3f} px > --max-rms {args.max_rms:g} px"
    return _emit(args, Calibration(camera=res.calibration), rep,
                 _command(f"camera ({len(images)} images, {board.describe()})"),
                 refused=refused)


# -- hand-eye -------------------------------------------------------------------------------
def run_hand_eye(args) -> int:
    from vfd_hal.calibrate.hand_eye import read_views, solve_hand_eye, views_from_files
    from vfd_hal.calibration import Calibration, RigidTransform
    from vfd_hal.config import load_config
    from vfd_hal.errors import InputError

    board = _board(args)
    loaded = load_config(args.config) if args.config else None
    camera = _camera_calibration(args, loaded)
    if args.collect:
        if loaded is None:
            raise InputError("--collect needs the cell config (the arm, camera and safety)")
        views_file = _collect(args, loaded, board)
    elif args.views:
        views_file = Path(args.views)
    else:
        raise InputError("give --views FILE (images and arm poses) or CONFIG --collect")
    views = views_from_files(read_views(views_file), board, _gray)
    res = solve_hand_eye(views, board, camera, method=args.method, refine=not args.no_refine)
    rep = {"board": board.describe(), "views": str(views_file), **res.report()}
    refused = None
    if res.rms_px > args.max_rms:
        refused = f"reprojection RMS {res.rms_px:.3f} px > --max-rms {args.max_rms:g} px"
    cal = Calibration(hand_eye=RigidTransform.from_matrix(res.T_flange_camera))
    return _emit(args, cal, rep, _command(f"hand-eye ({len(res.used)} views, {res.method})"),
                 refused=refused)


def _collect(args, loaded, board) -> Path:
    """Drive the arm, take the views, write them to --views-dir; the views file."""
    import time

    import cv2

    from vfd_hal import registry
    from vfd_hal.calibrate.collect import Collector, CollectSettings
    from vfd_hal.calibrate.hand_eye import write_views
    from vfd_hal.calibration import NOMINAL, RigidTransform
    from vfd_hal.errors import InputError
    from vfd_hal.probe import cell_context
    from vfd_hal.runtime.clock import SimClock
    from vfd_hal.runtime.safety import ArmSafety

    m = loaded.model
    for name, value, lo, hi in (("--lift-mm", args.lift_mm, 10.0, 200.0),
                                ("--tilt-deg", args.tilt_deg, 1.0, 30.0),
                                ("--yaw-deg", args.yaw_deg, 1.0, 60.0),
                                ("--speed-mps", args.speed_mps, 1e-3, 0.1)):
        if not lo <= value <= hi:  # the tool must go up, and the poses stay gentle
            raise InputError(f"{name} {value:g} outside [{lo:g}, {hi:g}]")
    if not args.yes:
        if not sys.stdin.isatty():
            raise InputError("--collect moves the arm: confirm with --yes (no terminal to ask)")
        answer = input(f"The arm will lift the tool {args.lift_mm:g} mm and turn it up to "
                       f"{max(args.tilt_deg, args.yaw_deg):g}° about its tip at up to "
                       f"{args.speed_mps:g} m/s. Board in view, tool a few cm above it, "
                       f"e-stop at hand? [y/N] ")
        if answer.strip().lower() not in ("y", "yes"):
            raise InputError("collection cancelled")
    sim = m.clock == "sim"
    if sim:
        clock = SimClock()
        now = clock.now

        def sleep(dt: float) -> None:
            clock.set_ns(clock.now_ns() + max(int(dt * 1e9), 1))
    else:
        t0 = time.monotonic()

        def now() -> float:
            return time.monotonic() - t0

        sleep = time.sleep
    ctx = cell_context(loaded, now)
    devs = {}
    for name in ("arm", "camera", "ft"):
        dc = getattr(m.devices, name)
        devs[name] = registry.load(name, dc.backend)(loaded.device_params[name], ctx)
    estop_flag = {"set": False}
    bus = None
    try:
        from vfd_hal.transport import Bus
        from vfd_hal.types import LaserCommand

        bus = Bus(m.transport, cell=m.cell)
        bus.subscribe(f"vfd/{m.cell}/{m.safety.estop_key}", LaserCommand,
                      lambda _msg: estop_flag.__setitem__("set", True))
    except Exception as exc:  # noqa: BLE001 - the hardware e-stop still works
        print(f"vfd calibrate: warning: no e-stop on the bus ({exc})", file=sys.stderr)
    settings = CollectSettings(lift_m=args.lift_mm * 1e-3, tilt_deg=args.tilt_deg,
                               yaw_deg=args.yaw_deg,
                               linear_mps=min(args.speed_mps, m.safety.max_linear_mps),
                               angular_rps=min(0.2, m.safety.max_angular_rps))
    try:
        for d in devs.values():
            d.configure()
            d.activate()
        tool = devs["arm"].identity().get("tool_frame")
        T_tool = RigidTransform(**{k: v for k, v in tool.items() if k != "parent"}).matrix() \
            if tool else NOMINAL.T_flange_tool()
        collector = Collector(devs["arm"], devs["camera"], ArmSafety.from_config(m.safety),
                              settings=settings, ft=devs["ft"], clock=now, sleep=sleep,
                              estop=lambda: estop_flag["set"],
                              log=lambda s: print(f"  {s}", file=sys.stderr))
        got = collector.run()
    finally:
        for name in ("arm", "camera", "ft"):
            try:
                devs[name].deactivate()
            finally:
                devs[name].close()
        if bus is not None:
            bus.close()
    out_dir = Path(args.views_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, v in enumerate(got.views):
        name = f"view_{i:03d}.png"
        if not cv2.imwrite(str(out_dir / name), v.image):
            raise InputError(f"cannot write {out_dir / name}")
        entries.append((name, v.T_base_tool))
    path = write_views(out_dir / "views.yaml", entries, frame="tool", tool_frame=T_tool)
    print(f"  {len(entries)} views written to {out_dir}", file=sys.stderr)
    return path


# -- laser ----------------------------------------------------------------------------------
def _laser_views(args) -> list[tuple[str, Path, Path | None, tuple | None]]:
    """(name, rings image, board image or None, (normal, distance) or None) per view."""
    from pydantic import BaseModel, ConfigDict, Field

    from vfd_hal.errors import InputError
    from vfd_hal.yamlio import load_yaml, validate

    out = [(Path(r).name, Path(r), Path(b), None) for r, b in args.pair]
    if args.views:
        class _Plane(BaseModel):
            model_config = ConfigDict(extra="forbid")
            normal: tuple[float, float, float]
            distance_m: float = Field(gt=0)

        class _View(BaseModel):
            model_config = ConfigDict(extra="forbid")
            rings: str
            board: str | None = None
            plane: _Plane | None = None

        class _Doc(BaseModel):
            model_config = ConfigDict(extra="forbid")
            format: str = "vfd-laser-views/1"
            views: list[_View]

        path = Path(args.views)
        data, loc = load_yaml(path)
        doc = validate(_Doc, data, loc, path)
        for i, v in enumerate(doc.views):
            if (v.board is None) == (v.plane is None):
                raise InputError(f"{path}: views.{i}: give either board (an image) or plane")
            rings = path.parent / v.rings
            board = path.parent / v.board if v.board else None
            plane = (np.asarray(v.plane.normal) / np.linalg.norm(v.plane.normal),
                     v.plane.distance_m) if v.plane else None
            out.append((rings.name, rings, board, plane))
    if not out:
        raise InputError("give --pair RINGS BOARD (one per pose) or --views FILE")
    return out


def run_laser(args) -> int:
    from vfd_hal.calibrate.chessboard import board_pose, find_corners
    from vfd_hal.calibrate.laser import (
        RingView,
        calibrate_laser,
        plane_from_board,
        ring_crossings_of,
    )
    from vfd_hal.calibration import Calibration
    from vfd_hal.errors import InputError

    camera = _camera_calibration(args)
    entries = _laser_views(args)
    board = _board(args) if any(b is not None for _, _, b, _ in entries) else None
    views = []
    for name, rings, bpath, plane in entries:
        if plane is None:
            corners = find_corners(_gray(str(bpath)), board)
            if corners is None:
                raise InputError(f"{bpath}: no {board.cols}x{board.rows} chessboard found")
            plane = plane_from_board(board_pose(corners, board, camera)[0])
        try:
            uv, ring = ring_crossings_of(_gray(str(rings)), args.rings, threshold=args.threshold)
        except InputError as exc:
            raise InputError(f"{rings}: {exc}") from None
        views.append(RingView(name, uv, ring, plane[0], float(plane[1])))
    res = calibrate_laser(views, camera, args.rings)
    worst = float(np.nanmax(res.residual_px))
    refused = None
    if worst > args.max_residual_px:
        refused = (f"ring residual {worst:.3f} px > --max-residual-px "
                   f"{args.max_residual_px:g} px")
    rep = {"rings": args.rings, "plane_distances_m": [round(v.distance_m, 5) for v in views],
           **res.report()}
    return _emit(args, Calibration(laser=res.calibration), rep,
                 _command(f"laser ({len(views)} views)"), refused=refused)


# -- truth ----------------------------------------------------------------------------------
def run_truth(args) -> int:
    from vfd_hal.calibrate.truth import true_calibration
    from vfd_hal.config import load_config

    loaded = load_config(args.config)
    cal = true_calibration(loaded)
    return _emit(args, cal, {"config": str(args.config),
                             "camera_backend": loaded.model.devices.camera.backend},
                 _command(f"truth {args.config}"))
