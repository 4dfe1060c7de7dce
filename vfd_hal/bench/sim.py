"""`vfd bench sim`: real-time factor of the simulated cell, and where a whole run's time goes.

Phases (PyBullet backends, lockstep, a sim clock that advances 1 ms per iteration): every
iteration reads the F/T sensor (which steps the physics at 1 kHz), every 10th writes an arm
twist (a P loop on f_z pressing with F_d, then sliding along the path at the scenario's
speed) — "physics". "physics_camera_laser" adds the laser on and a camera frame every 10th
iteration (100 Hz) with the analytic renderer (the default); the same with the per-pixel
reference renderer is the baseline measured in the same run. real_time_factor = simulated
s / wall s (≥ 1: faster than real time).

"camera_frame" times both renderers on the same poses, interleaved (median µs per
320×240 frame and their ratio). Also timed: one camera frame with `laser_occlusion:
raycast`, and PyBullet's own getCameraImage (TinyRenderer) at the same size, the
alternative we rejected.

`--run CONFIG` (repeatable) runs a whole lockstep cell (`vfd run` without its outputs)
and breaks its wall time down: per node the step time (exec), and inside the device nodes
the device calls, the renderer and the physics; the publishes (encode + zenoh put); the
deliveries (decode + subscriber callbacks, on zenoh's threads); the lockstep barrier (waiting
for deliveries); and the rest. Output: one JSON document; duration keys name their unit.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

HELP = "simulated cell: real-time factors (physics, + camera + laser) and run breakdowns"
_REPO = Path(__file__).resolve().parents[2]
DEFAULT_SCENARIO = _REPO / "configs" / "scenarios" / "step_3mm.yaml"
PHYSICS_HZ = 1000
CAMERA_EVERY = 10  # physics steps per frame: 100 Hz
LAMBDA_F = 0.002
F_D = 10.0
TARGET_RTF = 4.0          # DESIGN.md budget: physics + camera + laser
TARGET_FRAME_US = 1000.0  # issue #9: the analytic renderer, per 320×240 frame


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO, help="scenario YAML")
    p.add_argument("--seconds", type=float, default=4.0, help="simulated seconds per phase")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--frames", type=int, default=200,
                   help="frames per renderer for camera_frame (0: skip)")
    p.add_argument("--tiny-frames", type=int, default=5,
                   help="frames of PyBullet's TinyRenderer to time (0: skip)")
    p.add_argument("--run", type=Path, action="append", default=[], metavar="CONFIG",
                   help="also break down a whole lockstep run of this cell config")
    p.add_argument("--run-duration", type=float, default=None,
                   help="simulated seconds of each --run (default: the config's)")
    p.add_argument("--seed", type=int, default=0)


def _cell(scenario, seed: int, width: int, height: int, occlusion: str = "analytic",
          renderer: str = "analytic"):
    from vfd_hal.device import DeviceContext
    from vfd_hal.registry import open_device

    clock = [0.0]
    ctx = DeviceContext(clock=lambda: clock[0], scenario=scenario, seed=seed)
    cam_params = {"width": width, "height": height, "fx": 1.25 * width, "fy": 1.25 * width,
                  "laser_occlusion": occlusion, "renderer": renderer}
    devs = {"arm": open_device("arm", "pybullet", context=ctx),
            "ft": open_device("ft", "pybullet", context=ctx),
            "camera": open_device("camera", "pybullet", context=ctx, **cam_params),
            "laser": open_device("laser", "pybullet", context=ctx)}
    for d in devs.values():
        d.configure()
        d.activate()
    return clock, devs


def _close(devs) -> None:
    for d in devs.values():
        d.close()


def _phase(scenario, seed: int, seconds: float, camera: bool, width: int, height: int,
           renderer: str = "analytic") -> dict:
    from vfd_hal.types import LaserCommand, Twist

    clock, devs = _cell(scenario, seed, width, height, renderer=renderer)
    arm, ft, cam = devs["arm"], devs["ft"], devs["camera"]
    devs["laser"].write(LaserCommand(camera))
    direction = scenario.path_direction()
    n = int(round(seconds * PHYSICS_HZ))
    step_ns = np.empty(n, dtype=np.int64)
    frame_ns: list[int] = []
    fz = np.empty(n)
    t_start = time.perf_counter_ns()
    for k in range(n):
        a = time.perf_counter_ns()
        clock[0] = (k + 1) / PHYSICS_HZ
        w = ft.read()
        fz[k] = w.force[2]
        if k % CAMERA_EVERY == 0:
            # f_z < 0 when pressing; push along the tool (base −z) while |f_z| < F_d
            vz = -LAMBDA_F * (F_D + w.force[2])
            v = scenario.path.speed_mps if clock[0] > scenario.path.settle_s else 0.0
            arm.write(Twist([v * direction[0], v * direction[1], vz], [0.0, 0.0, 0.0]))
            if camera:
                b = time.perf_counter_ns()
                cam.read()
                frame_ns.append(time.perf_counter_ns() - b)
        step_ns[k] = time.perf_counter_ns() - a
    wall_s = (time.perf_counter_ns() - t_start) / 1e9
    _close(devs)
    out = {"simulated_s": seconds, "wall_s": wall_s, "real_time_factor": seconds / wall_s,
           "median_step_us": float(np.median(step_ns) / 1e3),
           "p99_step_us": float(np.percentile(step_ns, 99) / 1e3),
           "final_fz_n": float(np.mean(fz[-100:]))}
    if frame_ns:
        out["median_frame_us"] = float(np.median(frame_ns) / 1e3)
    return out


def _camera_frames(scenario, seed: int, width: int, height: int, frames: int) -> dict:
    """Both renderers on the same camera poses (the tool swept along the path), one frame
    each in turn so that both see the same machine load."""
    from vfd_hal.types import LaserCommand, Twist

    clock, devs = _cell(scenario, seed, width, height)
    devs["laser"].write(LaserCommand(True))
    scene = devs["camera"].scene
    reference = _reference_renderer(scene.renderer)
    # sweep the tool along the path so that the frames see the step
    direction = scenario.path_direction()
    poses = []
    for _ in range(frames):
        clock[0] += 0.02
        devs["arm"].write(Twist([0.02 * direction[0], 0.02 * direction[1], 0.0], [0, 0, 0]))
        devs["ft"].read()
        poses.append(scene.pose().copy())
    _close(devs)
    rng = np.random.default_rng(seed)
    fast_ns, ref_ns, lit = [], [], []
    for T in poses:
        a = time.perf_counter_ns()
        img = scene.renderer.render(T, True, rng)
        fast_ns.append(time.perf_counter_ns() - a)
        a = time.perf_counter_ns()
        ref = reference.render(T, True, rng)
        ref_ns.append(time.perf_counter_ns() - a)
        lit.append(int(np.count_nonzero((img > 200) ^ (ref > 200))))
    fast, slow = float(np.median(fast_ns) / 1e3), float(np.median(ref_ns) / 1e3)
    return {"frames": len(poses), "renderer": type(scene.renderer).__name__,
            "median_frame_us": fast, "p90_frame_us": float(np.percentile(fast_ns, 90) / 1e3),
            "reference_median_frame_us": slow, "speedup_vs_reference": slow / fast,
            "median_lit_pixels_differing": float(np.median(lit))}


def _reference_renderer(fast):
    """The per-pixel renderer with the same scene as `fast` (vfd_sim is imported lazily:
    the core does not import it)."""
    import importlib

    render = importlib.import_module("vfd_sim.render")
    return render.SceneRenderer(fast.intrinsics, fast.surface, fast.marks, fast.laser,
                                background=fast.background, noise_sigma=fast.noise_sigma)


def _raycast_frame_us(scenario, seed: int, width: int, height: int, frames: int = 20) -> dict:
    from vfd_hal.types import LaserCommand

    _, devs = _cell(scenario, seed, width, height, occlusion="raycast")
    devs["laser"].write(LaserCommand(True))
    cam = devs["camera"]
    ns = []
    for _ in range(frames):
        a = time.perf_counter_ns()
        cam.read()
        ns.append(time.perf_counter_ns() - a)
    r = cam.scene.renderer.shadow
    out = {"median_frame_us": float(np.median(ns) / 1e3), "rays_per_frame": r.rays_cast,
           "pixels_shadowed_by_tool": r.lit_blocked}
    _close(devs)
    return out


def _tiny_renderer_us(scenario, seed: int, width: int, height: int, frames: int) -> dict:
    """PyBullet's getCameraImage (ER_TINY_RENDERER) from the camera link, same intrinsics."""
    import importlib

    pw = importlib.import_module("vfd_sim.pybullet_world")
    p = pw.p
    world = pw.PyBulletWorld(scenario, seed)
    T = world.world_pose("camera")
    eye, fwd, down = T[:3, 3], T[:3, 2], T[:3, 1]
    view = p.computeViewMatrix(eye.tolist(), (eye + 0.3 * fwd).tolist(), (-down).tolist(),
                               physicsClientId=world.cid)
    fov = float(np.degrees(2 * np.arctan(height / 2 / (1.25 * width))))
    proj = p.computeProjectionMatrixFOV(fov, width / height, 0.01, 2.0,
                                        physicsClientId=world.cid)
    ns = []
    for _ in range(frames):
        a = time.perf_counter_ns()
        p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                         physicsClientId=world.cid)
        ns.append(time.perf_counter_ns() - a)
    world.close()
    return {"median_frame_us": float(np.median(ns) / 1e3), "frames": frames}


# -- whole runs ------------------------------------------------------------------------------

class _Timers:
    """Wall time per label, from any thread (deliveries run on zenoh's threads)."""

    def __init__(self) -> None:
        self.ns: dict[str, int] = defaultdict(int)
        self.calls: dict[str, int] = defaultdict(int)
        self.lock = threading.Lock()

    def add(self, label: str, ns: int) -> None:
        with self.lock:
            self.ns[label] += ns
            self.calls[label] += 1

    def wrap(self, label: str, fn):
        def timed(*a, **kw):
            t0 = time.perf_counter_ns()
            try:
                return fn(*a, **kw)
            finally:
                self.add(label, time.perf_counter_ns() - t0)
        return timed


def _whole_run(config: Path, duration_s: float | None) -> dict:
    """One lockstep run with timers around the node steps, device calls, renderer, physics,
    publishes, deliveries and the barrier (see the module docstring)."""
    from vfd_hal.config import load_config
    from vfd_hal.runtime.runner import CellRun
    from vfd_hal.transport import Publisher, _Fanout

    timers = _Timers()
    main = threading.get_ident()

    class TimedRun(CellRun):
        def build(self) -> None:
            super().build()
            for name, node in self.nodes.items():
                dev = getattr(node, "device", None)
                if dev is None:
                    continue
                for op in ("read", "write"):
                    if hasattr(dev, op):
                        setattr(dev, op, timers.wrap(f"device:{name}.{op}", getattr(dev, op)))
                node.start_device = self._then_instrument(node.start_device, dev)
            self._barrier = timers.wrap("barrier (wait for deliveries)", self._barrier)

        def _then_instrument(self, start, dev):
            """Devices build their scene and world when started: wrap those then."""
            def started():
                start()
                scene = getattr(dev, "scene", None)
                if scene is not None and not hasattr(scene.renderer, "_timed"):
                    scene.renderer.render = timers.wrap("renderer", scene.renderer.render)
                    scene.renderer._timed = True
                world = getattr(dev, "world", None)
                if world is not None and not hasattr(world, "_timed"):
                    world.advance = timers.wrap(f"world advance ({type(world).__name__}: "
                                                "physics or kinematics)", world.advance)
                    world._timed = True
            return started

    put, on_sample = Publisher.put, _Fanout._on_sample

    def timed_put(self, msg):
        t0 = time.perf_counter_ns()
        try:
            return put(self, msg)
        finally:
            timers.add("publish (encode + zenoh put)", time.perf_counter_ns() - t0)

    def timed_sample(self, sample):
        t0 = time.perf_counter_ns()
        try:
            return on_sample(self, sample)
        finally:
            where = "main thread" if threading.get_ident() == main else "zenoh threads"
            timers.add(f"delivery (decode + callback, {where})", time.perf_counter_ns() - t0)

    Publisher.put, _Fanout._on_sample = timed_put, timed_sample
    try:
        run = TimedRun(load_config(config), duration_s=duration_s, progress=False)
        summary = run.run()
    finally:
        Publisher.put, _Fanout._on_sample = put, on_sample
    wall = float(summary["wall_time_s"])
    nodes = {n: float(np.sum(node.stats._exec_ns)) / 1e9 for n, node in run.nodes.items()}
    parts = {k: v / 1e9 for k, v in sorted(timers.ns.items())}
    accounted = sum(nodes.values()) + parts.get("barrier (wait for deliveries)", 0.0)
    return {
        "config": str(config), "status": summary["status"],
        "simulated_s": summary["duration_s"], "wall_s": wall,
        "real_time_factor": summary["real_time_factor"],
        "fused": summary["evaluation"]["fused"],
        "node_exec_s": nodes,
        "node_exec_p50_us": {n: v["exec_p50_us"] for n, v in summary["nodes"].items()
                             if "exec_p50_us" in v},
        "inside_s": parts, "calls": dict(sorted(timers.calls.items())),
        "rest_s (start-up, shutdown, scheduler)": wall - accounted,
        "note": "node exec includes its device calls and publishes; the renderer and the "
                "physics run inside device calls; zenoh-thread deliveries overlap the main "
                "thread (2 cores) and are what the barrier waits for",
    }


def run(args: argparse.Namespace) -> int:
    from vfd_hal.scenario import load_scenario

    sc = load_scenario(args.scenario)
    size = f"{args.width}x{args.height}"
    physics = _phase(sc, args.seed, args.seconds, False, args.width, args.height)
    full = _phase(sc, args.seed, args.seconds, True, args.width, args.height)
    ref = _phase(sc, args.seed, args.seconds, True, args.width, args.height, "reference")
    out = {
        "scenario": str(args.scenario), "physics_hz": PHYSICS_HZ,
        "camera_hz": PHYSICS_HZ // CAMERA_EVERY, "image": size,
        "physics": physics, "physics_camera_laser": full,
        "physics_camera_laser_reference_renderer": ref,
        "real_time_factor": {"physics": physics["real_time_factor"],
                             "physics_camera_laser": full["real_time_factor"],
                             "physics_camera_laser_reference_renderer":
                                 ref["real_time_factor"]},
        "target_real_time_factor": TARGET_RTF,
    }
    if args.frames > 0:
        cam = _camera_frames(sc, args.seed, args.width, args.height, args.frames)
        out["camera_frame"] = cam
        out["target_frame_us"] = TARGET_FRAME_US
    out["camera_raycast_occlusion"] = _raycast_frame_us(sc, args.seed, args.width, args.height)
    if args.tiny_frames > 0:
        out["pybullet_tiny_renderer"] = _tiny_renderer_us(sc, args.seed, args.width,
                                                          args.height, args.tiny_frames)
    if args.run:
        out["whole_runs"] = [_whole_run(c, args.run_duration) for c in args.run]
    met = full["real_time_factor"] >= TARGET_RTF
    if args.frames > 0:
        met = met and out["camera_frame"]["median_frame_us"] <= TARGET_FRAME_US
    out["meets_target"] = met
    print(json.dumps(out, indent=2))
    return 0
