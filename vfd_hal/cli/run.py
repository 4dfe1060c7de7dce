"""`vfd run CONFIG [--duration S] [--out DIR] [--node NAME | --remote NAME ...]`."""

from __future__ import annotations

import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run a cell config (mock, sim, hil or the real cell)")
    p.add_argument("config", help="cell config YAML (e.g. configs/mock.yaml)")
    p.add_argument("--duration", type=_duration, default=None, metavar="S",
                   help="seconds to run (default: the config's duration_s or the scenario's path)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write DIR/summary.json and plots (default: runs/<config name>)")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--record", action="store_true",
                   help="record every message as a ROS 2 bag (MCAP) in DIR/bag")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--view", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="serve a live view (Foxglove WebSocket) on 127.0.0.1:PORT (default "
                        "8765) while the run runs")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--node", default=None, metavar="NAME",
                   help="run only this node here; the others run in another process")
    g.add_argument("--remote", action="append", default=[], metavar="NAME",
                   help="run every node but NAME here; NAME runs elsewhere (repeatable)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (loopback; default with --remote: "
                        "tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to connect to (default with --node: tcp/127.0.0.1:7447)")
    p.set_defaults(func=run)


def _duration(text: str) -> float:
    """--duration: seconds, finite, in (0, MAX_DURATION_S] like the config's duration_s."""
    import argparse
    import math

    from vfd_hal.config import MAX_DURATION_S

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and 0 < value <= MAX_DURATION_S):
        raise argparse.ArgumentTypeError(f"{text} is not in (0, {MAX_DURATION_S:g}] s")
    return value


def _check_endpoints(args, allow_remote: bool) -> None:
    """--listen/--connect as the config's own endpoints are checked; errors name the option."""
    from vfd_hal.errors import ConfigError
    from vfd_hal.transport import MAX_ENDPOINTS, check_endpoint

    for option, endpoints in (("--listen", args.listen), ("--connect", args.connect)):
        if len(endpoints or ()) > MAX_ENDPOINTS:
            raise ConfigError(f"{option}: at most {MAX_ENDPOINTS} endpoints")
        for endpoint in endpoints or ():
            try:
                check_endpoint(endpoint, allow_remote)
            except ValueError as exc:
                raise ConfigError(f"{option}: {exc}") from None


def run(args) -> int:
    from vfd_hal.config import load_config
    from vfd_hal.runtime.report import print_report
    from vfd_hal.runtime.runner import CellRun, write_outputs
    from vfd_hal.runtime.status import exit_code
    from vfd_hal.runtime.supervisor import Supervisor, use_supervisor

    loaded = load_config(args.config)
    _check_endpoints(args, loaded.model.transport.allow_remote)
    out = Path(args.out) if args.out else Path("runs") / Path(args.config).stem
    if args.record:
        out.mkdir(parents=True, exist_ok=True)
    record = out / "bag" if args.record else None
    if use_supervisor(loaded, args.node, tuple(args.remote)):
        cell = Supervisor(loaded, duration_s=args.duration, progress=not args.quiet,
                          record=record, out_dir=out)
        how = "one process per node (supervised)"
    else:
        cell = CellRun(loaded, duration_s=args.duration, only_node=args.node,
                       remote=tuple(args.remote), progress=not args.quiet,
                       listen=args.listen, connect=args.connect, record=record,
                       out_dir=out if args.node is None else None)
        how = "one process" if not cell.split else "split"
    if args.view is not None:
        from vfd_hal.viz.live import view_on_build

        view_on_build(cell, args.view)
    print(f"vfd run {args.config}: cell {loaded.model.cell}, clock {loaded.model.clock}, "
          f"{cell.duration_s:g} s, {how}", file=sys.stderr)
    summary = cell.run()
    if args.node is not None:
        print(f"node {args.node}: {summary['status']}", file=sys.stderr)
        return exit_code(summary["status"])
    files = write_outputs(cell, summary, out, plots=not args.no_plots)
    print_report(summary, files)
    if summary["status"] != "ok":
        print(f"vfd: run ended {summary['status']}: {summary['reason']}", file=sys.stderr)
    return exit_code(summary["status"])
