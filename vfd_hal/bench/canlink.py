"""`vfd bench canlink`: one F/T request/reply through the real ATI Net CAN driver, against
its emulator in this process (python-can `virtual` bus, an emulator thread) and in a process
of its own (python-can `socketcand` over loopback TCP, vfd_hal/socketcand.py).

One exchange is one `read()` of the `ati-netcan` driver: one "read SG data" request frame
and the two reply frames, decoded to a wrench. The two modes alternate in blocks of
`--block` reads (both see the same machine load); each reports median, p99 and max in µs,
and `ratio_process_to_virtual` compares the medians. `--load` adds a Python thread that
spins in the driver's process, as the rest of a node does: the in-process emulator must then
win this interpreter's lock (switch interval 5 ms) for every frame, the emulator process
need not. The budget is the sensor's 1 kHz period (1000 µs). Output: one JSON document.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
import uuid

import numpy as np

HELP = "ATI F/T request/reply: in-process virtual bus vs emulator process over socketcand"
BUDGET_US = 1000.0  # the sensor's 1 kHz period
WRENCH = (12.5, -4.0, 30.0, 0.8, -0.3, 0.05)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reads", type=int, default=3000, help="reads per mode and load")
    p.add_argument("--block", type=int, default=100, help="reads per mode before switching")
    p.add_argument("--load", choices=("none", "spin", "both"), default="both",
                   help="a spinning Python thread in the driver's process: without, with, "
                   "or each in turn")


def _spin(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(1000):
            x += 1


def _measure(devices: dict, reads: int, block: int) -> dict:
    times = {name: [] for name in devices}
    clock = time.perf_counter_ns
    while any(len(t) < reads for t in times.values()):
        for name, dev in devices.items():
            out = times[name]
            for _ in range(min(block, reads - len(out))):
                a = clock()
                dev.read()
                out.append(clock() - a)
    stats = {}
    for name, ns in times.items():
        us = np.asarray(ns) / 1e3
        stats[name] = {"reads": len(us), "median_us": float(np.median(us)),
                       "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
                       "over_budget": int(np.sum(us > BUDGET_US))}
    stats["ratio_process_to_virtual"] = (stats["process_socketcand"]["median_us"]
                                         / stats["in_process_virtual"]["median_us"])
    return stats


def run(args) -> int:
    from vfd_hal import open_device

    devices = {
        "in_process_virtual": open_device(
            "ft", "ati-netcan", interface="virtual", channel=f"bench-{uuid.uuid4().hex[:8]}",
            emulator={"wrench": WRENCH}, timeout_s=2.0),
        "process_socketcand": open_device(
            "ft", "ati-netcan", interface="socketcand", channel="bench",
            emulator={"wrench": WRENCH, "process": True}, timeout_s=2.0),
    }
    loads = ("none", "spin") if args.load == "both" else (args.load,)
    out: dict = {"bench": "canlink", "budget_us": BUDGET_US, "reads": args.reads,
                 "block": args.block}
    try:
        for dev in devices.values():
            dev.configure()
            dev.activate()
            for _ in range(50):  # warm up both paths
                dev.read()
        for load in loads:
            stop = threading.Event()
            spinner = threading.Thread(target=_spin, args=(stop,), daemon=True)
            if load == "spin":
                spinner.start()
            try:
                out[f"load_{load}"] = _measure(devices, args.reads, args.block)
            finally:
                stop.set()
                if spinner.is_alive():
                    spinner.join()
    finally:
        for dev in devices.values():
            dev.close()
    print(json.dumps(out, indent=2))
    return 0
