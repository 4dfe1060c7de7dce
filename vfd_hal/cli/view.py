"""`vfd view TARGET [--port PORT]`: serve a running cell's bus to Foxglove (live view).

TARGET is the cell's config (connect to its endpoints; the view then also knows its light
config, scenario and contact point) or a zenoh endpoint (e.g. tcp/127.0.0.1:7447). The
view serves the Foxglove WebSocket protocol on 127.0.0.1:PORT; open it in Foxglove with
"Open connection → Foxglove WebSocket" and the layout configs/foxglove/vfd.json. See
docs/live-view.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("view", help="serve a running cell to Foxglove (live view)",
                       description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("target", metavar="CONFIG|ENDPOINT",
                   help="the cell's config YAML, or a zenoh endpoint to connect to")
    p.add_argument("--cell", default=None, help="cell name (default: the config's, or cell1)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (loopback)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback --host or endpoint (an explicit choice)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C)")
    p.set_defaults(func=run)


def run(args) -> int:
    from vfd_hal.errors import InputError
    from vfd_hal.transport import TransportConfig, open_session
    from vfd_hal.viz.live import LiveView, ViewContext, check_host

    check_host(args.host, args.allow_remote)
    target = args.target
    if Path(target).suffix in (".yaml", ".yml") or Path(target).is_file():
        from vfd_hal.config import load_config

        loaded = load_config(target, load_backends=False)
        t = loaded.model.transport
        endpoints = t.endpoints
        if not endpoints:
            raise InputError(f"{target}: the config has no transport endpoint to connect to "
                             "(a one-process run has no listener: use `vfd run --view`, or "
                             "give the run --listen and `vfd view` that endpoint)")
        cell = args.cell or loaded.model.cell
        ctx = ViewContext.from_config(loaded)
        allow_remote = args.allow_remote or t.allow_remote
    else:
        endpoints, cell, ctx, allow_remote = [target], args.cell or "cell1", None, \
            args.allow_remote
    cfg = TransportConfig.attaching(endpoints, allow_remote, "endpoint")
    session = open_session(cfg)
    view = None
    try:
        view = LiveView(session, cell, ctx, host=args.host, port=args.port,
                        allow_remote=args.allow_remote)
        print(f"live view of cell {cell} via {', '.join(endpoints)}: {view.url} (Ctrl-C to "
              "stop)", file=sys.stderr)
        t0 = time.monotonic()
        try:
            while args.duration is None or time.monotonic() - t0 < args.duration:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
    finally:
        if view is not None:
            view.close()
        session.close()
    n = sum(view.forwarded.values()) if view is not None else 0
    print(f"live view: served {n} messages from cell {cell}", file=sys.stderr)
    if n == 0:
        print(f"vfd view: no message from cell {cell} arrived via {', '.join(endpoints)}",
              file=sys.stderr)
        return 1
    return 0
