"""`vfd bench detector`: per-sample cost of the force path, per-frame cost of the light path.

Force: :class:`ForceJumpDetector.update` on a seeded 1 kHz f_z stream (noise plus steps),
timed one call at a time with perf_counter_ns. Budget 1000 µs per sample (the sensor's 1 kHz
period); target ratio ≤ 0.05.

Light: ``vfd_hal.fusion.light.StructuredLightDetector`` per frame, the default config on
``demo_ring_image`` frames (320×240 and 752×582) and the cell's configuration (surface stage
on, the geometry's K and laser) on mock-cell frames (step, crease, flat, 320×240). Target
(issue #9): median ≤ 500 µs per 320×240 frame, each kind. The machine is shared, so every
light figure comes with a **bare baseline measured in the same loop**: Gaussian 3×3 +
threshold + findContours (RETR_CCOMP, CHAIN_APPROX_NONE) of the same frame, alternating with
the detector frame by frame (both see the same load); `ratio_to_bare` = detector median /
bare median, and `cpu_median_us` (process CPU time, less sensitive to other jobs than the
wall clock) beside the wall-clock `median_us`. Output: one JSON document; every duration key
names its unit.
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
FRAME_TARGET_US = 500.0          # issue #9: ≤ 0.5 ms median per 320×240 frame
FRAME_TARGET_RATIO = {"320x240": FRAME_TARGET_US / FRAME_BUDGET_US}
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


def _bare(img: np.ndarray) -> None:
    """The baseline: what any contour-based detector does to a frame at least."""
    import cv2
    g = cv2.GaussianBlur(img, (3, 3), 0)
    _, b = cv2.threshold(g, 70, 255, cv2.THRESH_BINARY)
    cv2.findContours(b, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)


def _time_frames(fn, imgs: list, frames: int, target: float | None) -> dict:
    """Detector and bare baseline on the same frames, alternating, wall and CPU time."""
    fn(imgs[0])  # warm-up (lazy allocations)
    _bare(imgs[0])
    ns, cpu, bare, bare_cpu = (np.empty(frames) for _ in range(4))
    clock, cpu_clock = time.perf_counter_ns, time.process_time_ns
    for k in range(frames):
        img = imgs[k % len(imgs)]
        a, c = clock(), cpu_clock()
        fn(img)
        ns[k], cpu[k] = clock() - a, cpu_clock() - c
        a, c = clock(), cpu_clock()
        _bare(img)
        bare[k], bare_cpu[k] = clock() - a, cpu_clock() - c
    out = {"frames": frames, **_stats(ns, FRAME_BUDGET_US, target)}
    out["target_us"] = FRAME_TARGET_US
    out["meets_target_us"] = out["median_us"] <= FRAME_TARGET_US
    out["cpu_median_us"] = float(np.median(cpu)) / 1e3
    out["bare_median_us"] = float(np.median(bare)) / 1e3
    out["bare_cpu_median_us"] = float(np.median(bare_cpu)) / 1e3
    out["ratio_to_bare"] = float(np.median(ns) / max(np.median(bare), 1.0))
    out["cpu_ratio_to_bare"] = float(np.median(cpu) / max(np.median(bare_cpu), 1.0))
    return out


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
        out[key] = _time_frames(det.detect, imgs, frames, FRAME_TARGET_RATIO.get(key))
        if key == "320x240":
            for i, kind in enumerate(("step", "crease", "flat")):
                out[key][kind] = _time_frames(det.detect, [imgs[i]], frames,
                                              FRAME_TARGET_RATIO[key])
    return out


def bench_light_cell(frames: int, seed: int) -> dict:
    """The light path as the cell runs it: the cell's geometry and config (configs/mock.yaml's
    detector.light), the surface stage (triangulation) on, on step, crease and flat frames
    of the mock cell (320×240)."""
    from vfd_hal.calibration import NOMINAL
    from vfd_hal.fusion.light import LightConfig, StructuredLightDetector
    from vfd_hal.runtime.app_nodes import cell_light_config
    from vfd_sim.render import mock_cell_intrinsics, mock_ring_image

    cfg = cell_light_config(LightConfig(laser_side=(0.0, 1.0), crease_check_breaks=True,
                                        min_ring_extent_px=30), NOMINAL)
    det = StructuredLightDetector(cfg)
    det.set_camera(mock_cell_intrinsics().matrix())
    out: dict = {"images": "vfd_sim.render.mock_ring_image 320x240, surface stage on"}
    for kind in ("step", "crease", "flat"):
        imgs = [mock_ring_image(kind=kind, seed=seed + i, edge_deg=60.0 + 15 * i)[0]
                for i in range(3)]
        out[kind] = _time_frames(det.detect, imgs, frames, FRAME_TARGET_RATIO["320x240"])
    return out


def run(args: argparse.Namespace) -> int:
    import os
    doc = {
        "machine": {"cpus": os.cpu_count(), "load_avg_1min_start": os.getloadavg()[0]},
        "force": bench_force(args.samples, args.window, "z", args.seed),
        "force_xyz": bench_force(args.samples, args.window, "xyz", args.seed),
        "light": bench_light(args.frames, args.seed),
        "light_cell": bench_light_cell(args.frames, args.seed),
    }
    doc["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(doc, indent=2))
    return 0
