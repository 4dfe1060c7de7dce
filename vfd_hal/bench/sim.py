"""`vfd bench sim`: real-time factor of the PyBullet cell in lockstep.

Runs the `pybullet` backends on a scenario with a sim clock that advances 1 ms per
iteration: every iteration reads the F/T sensor (which steps the physics at 1 kHz), every
10th writes an arm twist (a P loop on f_z pressing with F_d, then sliding along the path at
the scenario's speed) — that is "physics". "physics_camera_laser" adds the laser on and a
camera frame every 10th iteration (100 Hz). real_time_factor = simulated s / wall s (≥ 1:
faster than real time). Also timed: one camera frame with `laser_occlusion: raycast`, and
PyBullet's own getCameraImage (TinyRenderer) at the same size, the alternative we rejected.
Output: one JSON document; duration keys name their unit.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

HELP = "PyBullet cell: real-time factor of physics, and of physics + camera + laser"
_REPO = Path(__file__).resolve().parents[2]
DEFAULT_SCENARIO = _REPO / "configs" / "scenarios" / "step_3mm.yaml"
PHYSICS_HZ = 1000
CAMERA_EVERY = 10  # physics steps per frame: 100 Hz
LAMBDA_F = 0.002
F_D = 10.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO, help="scenario YAML")
    p.add_argument("--seconds", type=float, default=4.0, help="simulated seconds per phase")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--tiny-frames", type=int, default=5,
                   help="frames of PyBullet's TinyRenderer to time (0: skip)")
    p.add_argument("--seed", type=int, default=0)


def _cell(scenario, seed: int, width: int, height: int, occlusion: str = "analytic"):
    from vfd_hal.device import DeviceContext
    from vfd_hal.registry import open_device

    clock = [0.0]
    ctx = DeviceContext(clock=lambda: clock[0], scenario=scenario, seed=seed)
    cam_params = {"width": width, "height": height, "fx": 1.25 * width, "fy": 1.25 * width,
                  "laser_occlusion": occlusion}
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


def _phase(scenario, seed: int, seconds: float, camera: bool, width: int, height: int) -> dict:
    from vfd_hal.types import LaserCommand, Twist

    clock, devs = _cell(scenario, seed, width, height)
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
    from vfd_sim.pybullet_world import PyBulletWorld, p

    world = PyBulletWorld(scenario, seed)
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


def run(args: argparse.Namespace) -> int:
    from vfd_hal.scenario import load_scenario

    sc = load_scenario(args.scenario)
    size = f"{args.width}x{args.height}"
    physics = _phase(sc, args.seed, args.seconds, False, args.width, args.height)
    full = _phase(sc, args.seed, args.seconds, True, args.width, args.height)
    out = {
        "scenario": str(args.scenario), "physics_hz": PHYSICS_HZ,
        "camera_hz": PHYSICS_HZ // CAMERA_EVERY, "image": size,
        "physics": physics, "physics_camera_laser": full,
        "real_time_factor": {"physics": physics["real_time_factor"],
                             "physics_camera_laser": full["real_time_factor"]},
        "meets_target": full["real_time_factor"] >= 1.0,
        "camera_raycast_occlusion": _raycast_frame_us(sc, args.seed, args.width, args.height),
    }
    if args.tiny_frames > 0:
        out["pybullet_tiny_renderer"] = _tiny_renderer_us(sc, args.seed, args.width,
                                                          args.height, args.tiny_frames)
    print(json.dumps(out, indent=2))
    return 0
