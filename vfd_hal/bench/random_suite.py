"""Randomised scenario suites for `vfd bench detection --random N --seed S`.

Each scenario is drawn from the ranges below (`RANGES`, documented in docs/benchmarks.md)
with its own generator (`numpy.random.default_rng([seed, index])`), so scenario i of a seed
is the same whatever N is, and written as an ordinary scenario file (`--write DIR`) that
`vfd run` or `--suite DIR` re-runs by hand.

The tool path runs along world +x (the arm stands at x = −0.6 m) and starts on the base
side of the line; the sign of a step's height or a crease's angle says what the tool meets
(up or down, concave or convex). Where the path crosses the line, its start and length
follow from two draws: the distance from the start to the line, and where along the path
the line lies. The four marks are then placed at random where they fit the camera's view,
whole, from the ready pose and all along the path (`Task.view_problems` with the cell's
camera and mounts): the camera rides on the tool, so a long path and a large mark square
cannot both fit, and a draw whose marks fit nowhere is drawn again (`MAX_TRIES`). No mark
lies across the discontinuity line (its edge at least `MARK_LINE_CLEARANCE_M` from it): a
step's face would split it into two blobs, which no cell would use as a visual feature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from vfd_hal.scenario import Scenario
from vfd_hal.task import Task

MAX_TRIES = 200        # whole re-draws of one scenario before giving up
MARK_CANDIDATES = 60   # random mark centres tried per draw
MARK_LINE_CLEARANCE_M = 0.002  # a mark's edge stays this far from the discontinuity line


@dataclass(frozen=True)
class Ranges:
    """What `--random` draws from (uniform unless said otherwise). Lengths in m."""

    kinds: tuple[tuple[str, float], ...] = (("step", 0.45), ("crease", 0.45), ("flat", 0.10))
    step_mm: tuple[float, float] = (1.0, 10.0)          # |height|, either sign
    crease_deg: tuple[float, float] = (10.0, 45.0)      # |angle|, concave (+) or convex (−)
    line_off_perpendicular_deg: float = 30.0            # line direction vs ⟂ to the path
    before_line_m: tuple[float, float] = (0.04, 0.07)   # path start → line
    line_fraction: tuple[float, float] = (0.5, 1.0)     # where the line lies along the path
    after_line_min_m: float = 0.01                      # the tool goes at least this past it
    path_offset_m: float = 0.01                         # lateral offset of the path, ±
    mark_square_m: tuple[float, float] = (0.04, 0.08)   # side of the marks' square
    mark_size_m: float = 0.012                          # diameter of a mark
    speed_mps: tuple[float, float] = (0.005, 0.02)
    noise_n: tuple[float, float] = (0.1, 0.5)           # F/T white noise σ per axis
    stiffness_n_per_m: tuple[float, float] = (2000.0, 20000.0)
    contact_force_n: tuple[float, float] = (5.0, 20.0)
    patches: tuple[int, int] = (0, 3)                   # friction patches on the path
    patch_radius_m: tuple[float, float] = (0.003, 0.006)
    patch_friction: tuple[float, float] = (0.5, 0.9)    # the surface's own: 0.2
    flat_path_m: tuple[float, float] = (0.05, 0.10)     # path length on flat surfaces


RANGES = Ranges()


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd)


def draw_scenario(seed: int, index: int, K: np.ndarray, width: int, height: int,
                  T_tool_cam: np.ndarray, ranges: Ranges = RANGES) -> dict:
    """Scenario `index` of suite `seed` as the mapping of a scenario file."""
    rng = np.random.default_rng([seed, index])
    kinds, weights = zip(*ranges.kinds, strict=True)
    for _ in range(MAX_TRIES):
        doc = _draw_once(rng, seed, index, str(rng.choice(kinds, p=np.asarray(weights))),
                         ranges)
        marks = _place_marks(rng, doc, K, width, height, T_tool_cam, ranges)
        if marks is not None:
            doc["marks"] = marks
            # what the file will hold is a valid scenario
            Scenario.model_validate({k: v for k, v in doc.items() if not k.startswith("_")})
            return doc
    raise RuntimeError(f"random suite {seed}, scenario {index}: no draw in {MAX_TRIES} "
                       f"tries had its marks in view all along the path (camera "
                       f"{width}×{height}, fx {K[0, 0]:g} px)")


def _draw_once(rng: np.random.Generator, seed: int, index: int, kind: str,
               ranges: Ranges) -> dict:
    y0 = _u(rng, (-ranges.path_offset_m, ranges.path_offset_m))
    if kind == "flat":
        length = _u(rng, ranges.flat_path_m)
        x_line, disc = 0.0, {"kind": "flat"}
        start = -length / 2
    else:
        before = _u(rng, ranges.before_line_m)
        lo = before / ranges.line_fraction[1]      # the line at the fraction's top …
        hi = before / ranges.line_fraction[0]      # … and at its bottom (half way)
        length = max(_u(rng, (lo, hi)), before + ranges.after_line_min_m)
        start, x_line = -before, 0.0
        # direction −90° ± δ: the line's left side (the one that changes) is +x, ahead
        delta = _u(rng, (-ranges.line_off_perpendicular_deg, ranges.line_off_perpendicular_deg))
        disc = {"kind": kind, "point_m": [_r(x_line), _r(y0)], "direction_deg": _r(270 + delta, 2)}
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if kind == "step":
            disc["height_mm"] = _r(sign * _u(rng, ranges.step_mm), 2)
        else:
            disc["angle_deg"] = _r(sign * _u(rng, ranges.crease_deg), 2)
    end = start + length
    patches = []
    for _ in range(int(rng.integers(ranges.patches[0], ranges.patches[1] + 1))):
        patches.append({"center_m": [_r(_u(rng, (start, end))), _r(y0)],
                        "radius_m": _r(_u(rng, ranges.patch_radius_m)),
                        "friction": _r(_u(rng, ranges.patch_friction), 3)})
    label = (f"step {disc['height_mm']:+.1f} mm" if kind == "step" else
             f"crease {disc['angle_deg']:+.1f} deg" if kind == "crease" else "flat")
    return {
        "name": f"random{seed}_{index:03d}",
        "seed": int(rng.integers(0, 2**31 - 1)),
        "surface": {"discontinuity": disc,
                    "stiffness_n_per_m": _r(_u(rng, ranges.stiffness_n_per_m), 0),
                    "friction": 0.2, "patches": patches},
        "path": {"start_m": [_r(start), _r(y0)], "end_m": [_r(end), _r(y0)],
                 "speed_mps": _r(_u(rng, ranges.speed_mps), 5), "settle_s": 0.5},
        "noise": {"std_n": _r(_u(rng, ranges.noise_n), 3)},
        "contact_force_n": _r(_u(rng, ranges.contact_force_n), 2),
        "_label": label,
    }


def _place_marks(rng: np.random.Generator, doc: dict, K, width: int, height: int,
                 T_tool_cam, ranges: Ranges) -> dict | None:
    """Marks of a random square side at a random place where they fit, or None."""
    side = _u(rng, ranges.mark_square_m)
    (x0, y0), (x1, _) = doc["path"]["start_m"], doc["path"]["end_m"]
    offset = float(np.asarray(T_tool_cam)[0, 3])  # the camera looks this far ahead
    body = {k: v for k, v in doc.items() if not k.startswith("_")}
    for _ in range(MARK_CANDIDATES):
        c = (_r(_u(rng, (x0 + offset - 0.04, x1 + offset + 0.04))),
             _r(y0 + _u(rng, (-0.02, 0.02))))
        marks = {"center_m": list(c), "spacing_m": _r(side), "size_m": ranges.mark_size_m}
        sc = Scenario.model_validate({**body, "marks": marks})
        if sc.surface.discontinuity.kind != "flat":
            # a mark across the line is two blobs (a step's face splits it), not a mark
            gap = np.abs(sc.surface_model().signed_distance_to_line(*sc.mark_centers().T))
            if np.any(gap < ranges.mark_size_m / 2 + MARK_LINE_CLEARANCE_M):
                continue
        task = Task.from_scenario(sc)
        if task.marks_fit(K, width, height, T_tool_cam):
            return marks
    return None


def scenario_text(doc: dict, seed: int, index: int) -> str:
    """The scenario as a file: a comment line with its intent, then the YAML."""
    body = {k: v for k, v in doc.items() if not k.startswith("_")}
    head = (f"# Random scenario {index} of suite seed {seed} (vfd bench detection --random): "
            f"{doc.get('_label', '')}, {1e3 * body['path']['speed_mps']:.1f} mm/s, "
            f"k {body['surface']['stiffness_n_per_m'] / 1e3:.1f} kN/m, "
            f"F_d {body['contact_force_n']:g} N, {len(body['surface']['patches'])} patch(es).\n")
    return head + yaml.safe_dump(body, sort_keys=False, default_flow_style=None, width=100)


def write_suite(folder: Path, n: int, seed: int, K: np.ndarray, width: int, height: int,
                T_tool_cam: np.ndarray, ranges: Ranges = RANGES) -> list[Path]:
    """Draw scenarios 0 … n−1 of `seed` and write them as FOLDER/random<seed>_<i>.yaml."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for i in range(n):
        doc = draw_scenario(seed, i, K, width, height, T_tool_cam, ranges)
        path = folder / f"{doc['name']}.yaml"
        path.write_text(scenario_text(doc, seed, i))
        files.append(path)
    return files


def cell_camera(loaded) -> tuple[np.ndarray, int, int]:
    """K, width and height of a loaded cell config's camera: its calibration if it has one,
    else the camera backend's params (mock, pybullet: width, height, fx, fy, cx, cy)."""
    cam = loaded.geometry.camera
    if cam is not None:
        return cam.matrix(), cam.width, cam.height
    p = loaded.device_params["camera"]
    intr = getattr(p, "intrinsics", None)
    if intr is None:
        raise ValueError("the cell config's camera gives no intrinsics: name a calibration "
                         "file with a camera section (`calibration:`)")
    i = intr()
    return i.matrix(), int(i.width), int(i.height)


def describe_ranges(r: Ranges = RANGES) -> str:
    """One paragraph for the bench's report."""
    return (f"steps ±{r.step_mm[0]:g}–{r.step_mm[1]:g} mm, creases ±{r.crease_deg[0]:g}–"
            f"{r.crease_deg[1]:g}°, line ±{r.line_off_perpendicular_deg:g}° off ⟂, start "
            f"{100 * r.before_line_m[0]:g}–{100 * r.before_line_m[1]:g} cm before the line, "
            f"path offset ±{1e3 * r.path_offset_m:g} mm, mark square {r.mark_square_m[0]:g}–"
            f"{r.mark_square_m[1]:g} m, {1e3 * r.speed_mps[0]:g}–{1e3 * r.speed_mps[1]:g} mm/s, "
            f"noise {r.noise_n[0]:g}–{r.noise_n[1]:g} N, k {r.stiffness_n_per_m[0] / 1e3:g}–"
            f"{r.stiffness_n_per_m[1] / 1e3:g} kN/m, F_d {r.contact_force_n[0]:g}–"
            f"{r.contact_force_n[1]:g} N, {r.patches[0]}–{r.patches[1]} patches, "
            f"{math.floor(100 * dict(r.kinds)['flat'])} % flat")
