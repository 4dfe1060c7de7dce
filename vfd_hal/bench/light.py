"""`vfd bench light --random N --seed S`: the structured-light detector on a randomised image
family (vfd_hal/bench/light_family.py: other intrinsics, standoffs, laser baselines, steps,
creases, flat surfaces with patches; two independent renderers).

Each image goes through `StructuredLightDetector` configured from that image's geometry
only (`LightConfig.for_geometry`: K, laser apex and axis, ring half-angles), as a new cell's
calibration file would give it. A step or crease image is a hit when the detector's first
line lies within `--tol-px` (both end points) and `--tol-deg` of the truth line; a flat
image is a hit when no line is returned.

`--perturb NAME` first changes every image as another camera or renderer might
(`light_family.PERTURBATIONS`: gamma, JPEG, dimmed stripes, vignetting, per-pixel speckle).

JSON: {"seed", "n_per_kind", "perturbation", "tolerance": {"px", "deg"}, "ranges": {...},
       "by_kind": {kind: {"cases", "hits", "hit_rate", "no_line", "wrong_line",
                          "offset_px": {"p50", "p90", "p99", "max"},
                          "angle_deg": {...}}},            (errors of the lines returned)
       "by_renderer": {renderer: {kind: {...}}}, "hit_rate": float, "meets_target": bool,
       "target_hit_rate": 0.95,
       "steps_by": {"shift_px": [{"range": [lo, hi], "cases", "hits", "hit_rate"}, ...],
                    "shift_over_ring_spacing": [...]},   (with steps: where they are missed)
       "misses": [{case description}, ...]}

`shift_px`: how far the step moves the rings in the image at its line (the laser ray through
the line met at the raised side's height); `ring_spacing_px`: the rings' mean radial spacing
in the image. Steps are missed most where the shift is under ~2 px (the far side's
crossings sit within noise of the near plane) and where it is more than ~1.5 ring spacings
(the rings of one side continue into other rings of the other: which ring a crossing is
becomes ambiguous); see docs/light.md, "Limits".
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from vfd_hal.errors import InputError

HELP = "structured-light hit rate on a seeded randomised image family (two renderers)"
TARGET = 0.95
SHIFT_BINS_PX = (0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, float("inf"))
SHIFT_OVER_SPACING_BINS = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, float("inf"))


def _binned(rows: list[dict], value, edges: tuple[float, ...]) -> list[dict]:
    """Hit rate of `rows` per bin [lo, hi) of value(row); empty bins left out."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = [r for r in rows if lo <= value(r) < hi]
        if sel:
            hits = sum(r["hit"] for r in sel)
            out.append({"range": [lo, hi if np.isfinite(hi) else None], "cases": len(sel),
                        "hits": hits, "hit_rate": round(hits / len(sel), 3)})
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--random", type=int, default=20, metavar="N",
                   help="images per kind (step, crease, flat) and renderer")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--renderer", choices=("synth", "scene", "both"), default="both")
    p.add_argument("--kind", choices=("step", "crease", "flat", "all"), default="all")
    p.add_argument("--tol-px", type=float, default=2.0)
    p.add_argument("--tol-deg", type=float, default=2.0)
    p.add_argument("--perturb", default="none", metavar="NAME",
                   help="change every image as another camera or renderer might first: "
                        "none, gamma0.6, gamma1.8, jpeg60, dim0.5, vignette0.35, speckle0.15, "
                        "speckle0.25 (vfd_hal/bench/light_family.py: PERTURBATIONS)")


def _pct(x: list[float]) -> dict:
    if not x:
        return {}
    a = np.asarray(x)
    return {"p50": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def evaluate(n: int, seed: int, renderers=("synth", "scene"), kinds=("step", "crease", "flat"),
             tol_px: float = 2.0, tol_deg: float = 2.0, perturbation: str = "none",
             progress=None) -> dict:
    """Hit rates on the family; `progress` (a `bench.detection.ProgressBar` of n ×
    kinds × renderers items) is told of each image."""
    from vfd_hal.bench.light_family import RANGES, cases, line_error, perturb
    from vfd_hal.fusion.light import LightConfig, StructuredLightDetector

    rows = []
    for i, c in enumerate(cases(n, seed, kinds, renderers)):
        t0 = time.perf_counter()
        cfg = LightConfig.for_geometry(c.K, c.laser_offset_m, c.laser_axis, c.half_angles_deg,
                                       (c.image.shape[1], c.image.shape[0]))
        det = StructuredLightDetector(cfg)
        det.set_camera(c.K)
        img = c.image if perturbation == "none" else \
            perturb(c.image, perturbation, np.random.default_rng([seed, i, 7]))
        lines = det.detect(img).lines
        row = {"kind": c.kind, "renderer": c.renderer, "lines": len(lines),
               **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in c.params.items()}}
        if c.truth is None:
            row["hit"] = not lines
        elif lines:
            off, ang = line_error(lines[0].p1, lines[0].p2, c.truth)
            row.update(offset_px=off, angle_deg=ang, hit=off <= tol_px and ang <= tol_deg,
                       line_kind=lines[0].kind)
        else:
            row["hit"] = False
        rows.append(row)
        if progress is not None:
            progress.finished({"name": f"{c.kind} {c.renderer} #{i}",
                               "status": "hit" if row["hit"] else "miss",
                               "wall_time_s": time.perf_counter() - t0})

    def summary(sel: list[dict]) -> dict:
        hits = sum(r["hit"] for r in sel)
        out = {"cases": len(sel), "hits": hits, "hit_rate": hits / max(len(sel), 1),
               "no_line": sum(r["lines"] == 0 for r in sel),
               "wrong_line": sum(r["lines"] > 0 and not r["hit"] for r in sel)}
        off = [r["offset_px"] for r in sel if "offset_px" in r]
        if off:
            out["offset_px"] = _pct(off)
            out["angle_deg"] = _pct([r["angle_deg"] for r in sel if "angle_deg" in r])
        return out

    by_kind = {k: summary([r for r in rows if r["kind"] == k]) for k in kinds}
    by_r = {rd: {k: summary([r for r in rows if r["kind"] == k and r["renderer"] == rd])
                 for k in kinds} for rd in renderers}
    total = sum(r["hit"] for r in rows) / max(len(rows), 1)
    doc = {"seed": seed, "n_per_kind": n, "renderers": list(renderers),
           "perturbation": perturbation, "tolerance": {"px": tol_px, "deg": tol_deg},
           "ranges": {k: v for k, v in RANGES.items()}, "by_kind": by_kind,
           "by_renderer": by_r, "hit_rate": total, "target_hit_rate": TARGET,
           "meets_target": all(s["hit_rate"] >= TARGET for s in by_kind.values())}
    steps = [r for r in rows if r["kind"] == "step"]
    if steps:
        doc["steps_by"] = {
            "shift_px": _binned(steps, lambda r: r["shift_px"], SHIFT_BINS_PX),
            "shift_over_ring_spacing": _binned(
                steps, lambda r: r["shift_px"] / r["ring_spacing_px"], SHIFT_OVER_SPACING_BINS)}
    doc["misses"] = [r for r in rows if not r["hit"]]
    return doc


def run(args: argparse.Namespace) -> int:
    if args.random < 1:
        raise InputError(f"--random must be ≥ 1, got {args.random}")
    renderers = ("synth", "scene") if args.renderer == "both" else (args.renderer,)
    kinds = ("step", "crease", "flat") if args.kind == "all" else (args.kind,)
    from vfd_hal.bench.light_family import check_perturbation

    try:  # before any image is drawn
        check_perturbation(args.perturb)
    except ValueError as exc:
        raise InputError(f"--perturb: {exc}") from None
    from vfd_hal.bench.detection import ProgressBar

    total = args.random * len(renderers) * len(kinds)
    doc = evaluate(args.random, args.seed, renderers, kinds, args.tol_px, args.tol_deg,
                   args.perturb, ProgressBar(total, every=max(total // 10, 1)))
    print(json.dumps(doc, indent=2, default=float))
    return 0
