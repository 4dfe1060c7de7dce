"""`vfd bridge ros2 [--config CELL.yaml | --connect ENDPOINT]`: a running cell's streams as
ROS 2 topics (DDS, loopback only), and the e-stop from ROS 2; see `vfd_hal.bridge.ros2` and
docs/ros2.md."""

from __future__ import annotations

import argparse
import faulthandler
import signal
import sys
import threading
import time


def add_parser(sub) -> None:
    p = sub.add_parser("bridge", help="bridge a running cell to other middleware (ROS 2)",
                       description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    kinds = p.add_subparsers(dest="bridge_kind", metavar="KIND", required=True)
    r = kinds.add_parser("ros2", help="publish the cell's streams as ROS 2 topics (DDS)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--config", metavar="CELL.yaml",
                   help="the cell's config: connect to its endpoints, use its cell name and "
                        "e-stop key")
    g.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help="zenoh endpoint of the running cell (default tcp/127.0.0.1:7447)")
    r.add_argument("--cell", default=None, help="cell name (default: the config's, or cell1)")
    r.add_argument("--domain", type=int, default=0, metavar="ID",
                   help="DDS domain (ROS_DOMAIN_ID; default 0)")
    r.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback zenoh endpoint (DDS stays on loopback)")
    r.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C)")
    r.set_defaults(func=run)


def run(args) -> int:
    # before any thread exists (threads inherit the mask): a parent that had these blocked
    # must not leave the bridge deaf to Ctrl-C; `kill -USR1 PID` prints every thread's stack
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.default_int_handler)  # as Ctrl-C: orderly stop
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    from vfd_hal.bridge.ros2 import ESTOP_TOPIC, Ros2Bridge
    from vfd_hal.errors import InputError
    from vfd_hal.transport import DEFAULT_ENDPOINT, TransportConfig, open_session

    estop_key, allow_remote = "estop", args.allow_remote
    if args.config:
        from vfd_hal.config import load_config

        loaded = load_config(args.config, load_backends=False)
        t = loaded.model.transport
        endpoints = t.endpoints or [DEFAULT_ENDPOINT]
        cell = args.cell or loaded.model.cell
        estop_key = loaded.model.safety.estop_key
        allow_remote = allow_remote or t.allow_remote
    else:
        endpoints = args.connect or [DEFAULT_ENDPOINT]
        cell = args.cell or "cell1"
    if not 0 <= args.domain <= 232:
        raise InputError(f"--domain {args.domain}: a DDS domain id is 0..232")
    cfg = TransportConfig.attaching(endpoints, allow_remote, "endpoint")
    session = open_session(cfg)
    bridge = None
    try:
        bridge = Ros2Bridge(session, cell, domain_id=args.domain, estop_key=estop_key)
        print(f"bridge ros2: cell {cell} via {', '.join(endpoints)} → DDS domain "
              f"{args.domain} (loopback, no multicast); e-stop from /vfd/{cell}/{ESTOP_TOPIC} "
              f"(std_msgs/msg/Empty); ready", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            while args.duration is None or time.monotonic() - t0 < args.duration:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
    finally:
        # a shutdown that hangs says where (every thread's stack on stderr after 20 s)
        faulthandler.dump_traceback_later(20.0)
        if bridge is not None:
            bridge.close()
        session.close()
        faulthandler.cancel_dump_traceback_later()
    n = sum(bridge.forwarded.values()) if bridge is not None else 0
    print(f"bridge ros2: {n} messages on {len(bridge.forwarded)} topics, "
          f"{bridge.estops} e-stop(s) forwarded", file=sys.stderr)
    if n == 0:
        print(f"vfd bridge ros2: no message from cell {cell} arrived via "
              f"{', '.join(endpoints)}", file=sys.stderr)
        return 1
    return 0
