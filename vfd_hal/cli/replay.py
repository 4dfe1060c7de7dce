"""`vfd replay BAG [--config CELL.yaml] [--realtime] [--controller]`: re-run the detector
(and the controller, open loop) on a recorded bag; see `vfd_hal.replay`."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="feed a recorded bag back through the detector",
                       description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("bag", metavar="BAG", help="bag folder from `vfd run --record` (or its "
                   ".mcap file); a bag cut by a crash replays up to its last complete chunk")
    p.add_argument("--config", metavar="CELL.yaml", default=None,
                   help="cell config to replay with (its detector section is the point: "
                        "tune on recorded data); default: the config stored in the bag")
    p.add_argument("--realtime", action="store_true",
                   help="replay at 1x on the wall clock (default: lockstep, as fast as "
                        "possible, deterministic)")
    p.add_argument("--controller", action="store_true",
                   help="run the controller too, open loop (its twists are compared with "
                        "the recorded ones)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write DIR/summary.json and plots (default: runs/replay-<bag name>)")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--view", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="serve a live view (Foxglove WebSocket) on 127.0.0.1:PORT "
                        "(default 8765)")
    p.add_argument("--allow-remote", action="store_true",
                   help="let --view bind to a non-loopback address (an explicit choice)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint the replay listens on, for `vfd view` or a bridge "
                        "(loopback; default: none, the replay is a cell of its own)")
    p.set_defaults(func=run)


def run(args) -> int:
    from vfd_hal.replay import run_replay

    return run_replay(args)
