"""`vfd probe CONFIG [DEVICE] [--duration S] [--json] [--out DIR]`: does each device answer?

Opens the configured backend(s), configures and activates them without commanding
anything, reads for `--duration` seconds and prints identity, rate, jitter, the last
sample, status and fault bits (see `vfd_hal.probe`). The camera's last frame is saved as
DIR/camera.png (with --laser-on the laser is on while the camera is read, and off after).
Exit code: 0 when every probed device is ok, 1 when one is not (timeout, fault or error;
its one-line verdict says why), 2 for a bad config or arguments.

JSON (stdout holds only this document with --json):
    {"config": str, "ok": bool, "devices": [ProbeResult.as_dict(), ...]}
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from vfd_hal.probe import DEVICES


def add_parser(sub) -> None:
    p = sub.add_parser("probe", help="check that each device answers (reads only, moves "
                       "nothing)")
    p.add_argument("config", help="cell config YAML")
    p.add_argument("device", nargs="?", choices=DEVICES, help="one device (default: all)")
    p.add_argument("--duration", type=float, default=3.0, metavar="S",
                   help="seconds of reading per device (default 3)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="read rate (default: the device's rate_hz in the config)")
    p.add_argument("--timeout-ms", type=float, default=None,
                   help="no new sample for this long is a timeout (default: the device's "
                   "timeout_ms, at least three periods)")
    p.add_argument("--out", default="probe", metavar="DIR",
                   help="where the camera frame goes (default ./probe)")
    p.add_argument("--laser-on", action="store_true",
                   help="switch the laser on while the camera is probed (ring images for "
                   "`vfd calibrate laser`); off again afterwards")
    p.add_argument("--json", action="store_true", help="print only a JSON document")
    p.set_defaults(func=run)


def _detail(r) -> list[str]:
    lines = [f"{r.device} ({r.backend}): {r.verdict}" + (f" — {r.reason}" if r.reason else "")]
    for k, v in r.identity.items():
        lines.append(f"  {k}: {json.dumps(v, ensure_ascii=False) if not isinstance(v, str) else v}")
    if r.reads:
        lines.append(f"  reads: {r.reads} in {r.duration_s:g} s at {r.requested_rate_hz:g} Hz "
                     f"requested, {r.samples} distinct samples")
    if r.rate_hz is not None:
        lines.append(f"  rate: {r.rate_hz:.2f} Hz; interval {r.interval_ms['median']:.3f} ms "
                     f"median, {r.interval_ms['p99']:.3f} ms p99, {r.interval_ms['max']:.3f} "
                     f"ms max; jitter (std) {r.jitter_ms:.3f} ms")
    if r.device_rate_hz is not None:
        lines.append(f"  device counter rate: {r.device_rate_hz:.2f} Hz")
    if r.read_ms is not None:
        lines.append(f"  read() takes {r.read_ms['median']:.3f} ms median, "
                     f"{r.read_ms['p99']:.3f} ms p99")
    if r.last_sample is not None:
        lines.append(f"  last sample: {json.dumps(r.last_sample, ensure_ascii=False)}")
    if r.frame_path:
        lines.append(f"  frame saved: {r.frame_path}")
    for w in r.warnings:
        lines.append(f"  warning: {w}")
    lines.append(f"  state when reading ended: {r.state}")
    return lines


def run(args) -> int:
    from vfd_hal.config import load_config
    from vfd_hal.errors import InputError
    from vfd_hal.probe import probe_config

    if args.duration <= 0:
        raise InputError(f"--duration must be > 0, got {args.duration}")
    if args.rate is not None and args.rate <= 0:
        raise InputError(f"--rate must be > 0, got {args.rate}")
    loaded = load_config(args.config)
    devices = (args.device,) if args.device else DEVICES
    results = probe_config(loaded, devices, duration_s=args.duration, rate_hz=args.rate,
                           timeout_ms=args.timeout_ms, frame_dir=Path(args.out),
                           laser_on=args.laser_on)
    ok = all(r.ok for r in results)
    if args.json:
        print(json.dumps({"config": str(args.config), "ok": ok,
                          "devices": [r.as_dict() for r in results]}, ensure_ascii=False))
    else:
        for r in results:
            print("\n".join(_detail(r)))
        print()
        for r in results:
            print(r.line())
    if not ok:
        bad = ", ".join(f"{r.device} {r.verdict}" for r in results if not r.ok)
        print(f"vfd probe: {bad}", file=sys.stderr)
    return 0 if ok else 1
