"""`vfd analyze laser IMAGE.png [--json] [--overlay OUT.png]`: the structured-light detector
(paper §IV) on one image.

JSON shape (stdout holds only this document with --json):
    {"image": str, "width": int, "height": int,
     "lines": [{"p1": [x, y], "p2": [x, y], "point": [x, y], "direction": [dx, dy],
                "angle_deg": float, "residual_px": float, "n_points": int}, ...],
     "interest_points": [[x, y], ...], "clusters": int, "polylines": int}
Pixels: x to the right, y down, origin at the top-left pixel's centre.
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
    p.add_argument("--threshold", type=int, default=None, help="binarisation level (default 70)")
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


def run(args) -> int:
    from vfd_hal.fusion.light import LightConfig

    gray = load_gray(args.image)
    cfg = LightConfig() if args.threshold is None else LightConfig(threshold=args.threshold)
    result = StructuredLightDetector(cfg).detect(gray)
    if args.overlay:
        if not cv2.imwrite(args.overlay, overlay(gray, result)):
            raise InputError(f"{args.overlay}: cannot write the overlay image")
    if args.json:
        doc = {"image": args.image, "width": int(gray.shape[1]), "height": int(gray.shape[0]),
               "lines": [ln.to_dict() for ln in result.lines],
               "interest_points": result.interest_points.round(2).tolist(),
               "clusters": len(result.clusters), "polylines": len(result.polylines)}
        print(json.dumps(doc))
        return 0
    print(f"{args.image}: {gray.shape[1]}×{gray.shape[0]} px, "
          f"{len(result.interest_points)} interest points, {len(result.lines)} line(s)")
    for i, ln in enumerate(result.lines):
        print(f"  line {i}: p1=({ln.p1[0]:.1f}, {ln.p1[1]:.1f}) p2=({ln.p2[0]:.1f}, "
              f"{ln.p2[1]:.1f}) angle={ln.angle_deg:.1f}° residual={ln.residual_px:.2f} px "
              f"points={ln.n_points}")
    if args.overlay:
        print(f"overlay written to {args.overlay}")
    return 0
