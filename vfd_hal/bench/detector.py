"""`vfd bench detector`: per-sample cost of the force path, per-frame cost of the light path.

Force: :class:`ForceJumpDetector.update` on a seeded 1 kHz f_z stream (noise plus steps),
timed one call at a time with perf_counter_ns. Budget 1000 µs per sample (the sensor's 1 kHz
period); target ratio ≤ 0.05. Light: ``vfd_hal.fusion.light.StructuredLightDetector`` on ring
images rendered by ``sim.render.demo_ring_image`` at 320×240 and 752×582; budget 10 ms per
frame, target ratio ≤ 0.1 at 320×240. Either part is reported as missing when its module is
not there. Output: one JSON document; every duration key names its unit.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from vfd_hal.fusion.force import ForceDetectorConfig, ForceJumpDetector

HELP = "force (Kalman+GLR) per-sample and structured-light per-frame timings"
FORCE_BUDGET_US = 1000.0
FORCE_TARGET_RATIO = 0.05
FRAME_BUDGET_US = 10000.0
FRAME_TARGET_RATIO = {"320x240": 0.1}
FRAME_SIZES = ((320, 240), (752, 582))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--samples", type=int, default=20000, help="force samples to time")
    p.add_argument("--frames", type=int, default=50, help="frames to time per image size")
    p.add_argument("--window", type=int, default=100, help="GLR window, samples")
    p.add_argument("--seed", type=int, default=0)


def _stats(ns: np.ndarray, budget_us: float, target: float | None) -> dict:
    us = ns / 1e3
    med = float(np.median(us))
    out = {"median_us": med, "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
           "budget_us": budget_us, "ratio_to_budget": med / budget_us}
    if target is not None:
        out["target_ratio"] = target
        out["meets_target"] = med / budget_us <= target
    return out


def bench_force(samples: int, window: int, axes: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    cfg = ForceDetectorConfig(rate_hz=1000.0, window=window, axes=axes, measurement_noise=0.2)
    det = ForceJumpDetector(cfg)
    f = 10.0 + rng.normal(0.0, 0.2, (samples, 3))
    f[samples // 2:, 2] += 4.0  # one step: the alarm path runs too
    if axes == "z":
        data = [float(v) for v in f[:, 2]]
    else:
        data = list(f)
    for k in range(min(samples, 2 * window)):  # warm caches and the ring buffer
        det.update(k * 1e-3, data[k])
    det.reset()
    ns = np.empty(samples)
    clock = time.perf_counter_ns
    for k in range(samples):
        a = clock()
        det.update(k * 1e-3, data[k])
        ns[k] = clock() - a
    out = {"axes": axes, "window": window, "samples": samples}
    out.update(_stats(ns, FORCE_BUDGET_US, FORCE_TARGET_RATIO))
    return out


def _time_frames(fn, imgs: list, frames: int) -> np.ndarray:
    fn(imgs[0])  # warm-up (lazy allocations)
    ns = np.empty(frames)
    clock = time.perf_counter_ns
    for k in range(frames):
        img = imgs[k % len(imgs)]
        a = clock()
        fn(img)
        ns[k] = clock() - a
    return ns


def bench_light(frames: int, seed: int) -> dict:
    """The paper's pipeline (default config) on the demo ring images (step, crease, flat)."""
    from vfd_hal.fusion.light import StructuredLightDetector
    from vfd_sim.render import demo_ring_image

    det = StructuredLightDetector()
    out: dict = {"images": "vfd_sim.render.demo_ring_image: step, crease, flat"}
    for w, h in FRAME_SIZES:
        key = f"{w}x{h}"
        imgs = [demo_ring_image(w, h, kind=kind, seed=seed + i)[0]
                for i, kind in enumerate(("step", "crease", "flat"))]
        ns = _time_frames(det.detect, imgs, frames)
        out[key] = {"frames": frames, **_stats(ns, FRAME_BUDGET_US, FRAME_TARGET_RATIO.get(key))}
    return out


def bench_light_cell(frames: int, seed: int) -> dict:
    """The light path as the cell runs it: the cell's geometry and config, with the crease
    stage (triangulation) on, on step, crease and flat frames of the mock cell (320×240)."""
    from vfd_hal.calibration import NOMINAL
    from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
    from vfd_hal.runtime.app_nodes import cell_light_config
    from vfd_sim.render import mock_cell_intrinsics, mock_ring_image

    cfg = cell_light_config(LightConfig(laser_side=(0.0, 1.0), crease_check_breaks=True), NOMINAL)
    det = StructuredLightDetector(cfg)
    det.set_camera(mock_cell_intrinsics().matrix())
    out: dict = {"images": "vfd_sim.render.mock_ring_image 320x240, crease stage on"}
    for kind in ("step", "crease", "flat"):
        imgs = [mock_ring_image(kind=kind, seed=seed + i, edge_deg=60.0 + 15 * i)[0]
                for i in range(3)]
        ns = _time_frames(det.detect, imgs, frames)
        out[kind] = {"frames": frames, **_stats(ns, FRAME_BUDGET_US, FRAME_TARGET_RATIO["320x240"])}
    return out


def run(args: argparse.Namespace) -> int:
    doc = {
        "force": bench_force(args.samples, args.window, "z", args.seed),
        "force_xyz": bench_force(args.samples, args.window, "xyz", args.seed),
        "light": bench_light(args.frames, args.seed),
        "light_cell": bench_light_cell(args.frames, args.seed),
    }
    print(json.dumps(doc, indent=2))
    return 0
