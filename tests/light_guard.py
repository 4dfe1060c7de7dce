"""The light path's guard set: seeded ring images and what the detector returns on them,
stored once in tests/data/light_guard.json so that an optimisation can be checked to leave
the outputs unchanged (tests/test_fusion_light_guard.py).

Images: the independent `synth` renderer of vfd_hal/bench/light_family.py (not vfd_sim's,
which changes on its own schedule), in the mock cell's geometry (`cell_case`) and drawn from
the randomised family (`cases`), each with the configuration a user would run on it: the
cell's (surface stage first), the family's `LightConfig.for_geometry`, the paper's default
`LightConfig()` (contour pipeline only) and the older `surface_stage: fallback` order.

Regenerate (only when a change of behaviour is intended, and say so in the commit):
    .venv/bin/python -m tests.light_guard --write
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

from tests.light_images import CELL_LIGHT
from vfd_hal.bench.light_family import LightCase, cases, cell_case
from vfd_hal.calibration import NOMINAL
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
from vfd_hal.runtime.app_nodes import cell_light_config

PATH = Path(__file__).parent / "data" / "light_guard.json"


def guard_cases() -> list[tuple[str, LightCase]]:
    """(name, case) of the guard set, in a fixed order."""
    out: list[tuple[str, LightCase]] = []
    for i, (h, e, o) in enumerate([(0.003, 80, 0.004), (-0.002, 100, -0.006), (0.005, 90, 0.0),
                                   (0.010, 120, 0.003)]):
        out.append((f"cell-step-{i}", cell_case("step", 100 + i, e, o, height_m=h)))
    for i, (a, e, o) in enumerate([(20, 90, 0.004), (-30, 70, -0.003), (45, 110, 0.0),
                                   (-10, 95, 0.006)]):
        out.append((f"cell-crease-{i}", cell_case("crease", 200 + i, e, o, crease_deg=a)))
    for i in range(2):
        out.append((f"cell-flat-{i}", cell_case("flat", 300 + i, noise=4.0)))
    for kind in ("step", "crease", "flat"):
        for i, c in enumerate(cases(3, 4242, (kind,), ("synth",))):
            out.append((f"family-{kind}-{i}", c))
    return out


def _cell_config() -> LightConfig:
    return cell_light_config(CELL_LIGHT, NOMINAL)


def _configs(name: str, case: LightCase) -> dict[str, LightConfig]:
    """The configurations run on a case."""
    if name.startswith("cell"):
        cell = _cell_config()
        return {"cell": cell, "default": LightConfig(),
                "fallback": cell.model_copy(update={"surface_stage": "fallback"})}
    fam = LightConfig.for_geometry(case.K, case.laser_offset_m, case.laser_axis,
                                   case.half_angles_deg)
    return {"family": fam, "default": LightConfig()}


def _f(x) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=np.float64).ravel()]


def outputs(cfg: LightConfig, case: LightCase) -> dict:
    """What the detector returns on a case: lines, interest points, poly-lines and, with a
    laser calibration, the surface stage's points, trace and fit."""
    det = StructuredLightDetector(cfg)
    if cfg.laser_offset_m is not None:
        det.set_camera(case.K)
    res = det.detect(case.image)
    out: dict = {
        "lines": [{"ends": sorted([_f(ln.p1), _f(ln.p2)]), "kind": ln.kind,
                   "n_points": int(ln.n_points), "residual_px": float(ln.residual_px)}
                  for ln in res.lines],
        "interest_points": [_f(p) for p in res.interest_points],
        "polylines": [len(res.polylines), int(sum(pl.closed for pl in res.polylines))],
        "threshold": det.last_threshold,
    }
    if det.crease_finder is not None:
        smooth, binary = det._smooth_binary(case.image)
        got = det.crease_finder.points(smooth, binary, case.K)
        if got is not None:
            X, g, cr = got
            out["points"] = {"n": len(X), "sum_X": _f(X.sum(axis=0)), "sum_g": float(g.sum()),
                             "rings": np.bincount(cr.ring).tolist()}
        trace: list[str] = []
        fit = det.crease_finder.find(smooth, binary, case.K, trace=trace)
        out["trace"] = trace
        if fit is not None:
            out["fit"] = {"kind": fit.kind, "labels": np.bincount(fit.labels + 1).tolist(),
                          "ends": sorted([_f(fit.p1), _f(fit.p2)]),
                          "angle_deg": float(fit.angle_deg), "step_m": float(fit.step_m)}
    return out


def image_digest(img: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest()[:16]


def build() -> dict:
    doc = {}
    for name, case in guard_cases():
        doc[name] = {"image_sha256_16": image_digest(case.image), "shape": list(case.image.shape),
                     "outputs": {k: outputs(cfg, case) for k, cfg in _configs(name, case).items()}}
    return doc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help=f"write {PATH}")
    args = ap.parse_args()
    doc = build()
    text = json.dumps(doc, indent=1, sort_keys=True)
    if args.write:
        PATH.parent.mkdir(parents=True, exist_ok=True)
        PATH.write_text(text + "\n")
        print(f"wrote {PATH} ({len(doc)} cases, {len(text)} bytes)")
    else:
        print(text)


if __name__ == "__main__":
    main()
