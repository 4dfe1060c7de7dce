"""`vfd node CONFIG NODE… --connect EP`: run node(s) of a supervised cell in this process,
e.g. on another host. The supervisor (`vfd run CONFIG` with `supervisor.external: [NODE…]`)
waits for them; they connect with the cell's certificate for their identity."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("node", help="run node(s) of a supervised cell here (another host)")
    p.add_argument("config", help="the cell config (the same file as the supervisor's)")
    p.add_argument("nodes", nargs="+", metavar="NODE",
                   help="ft, camera, laser, arm, detector, controller (a simulated world's "
                        "devices together)")
    p.add_argument("--connect", required=True, metavar="ENDPOINT",
                   help="the supervisor's router, e.g. tls/192.0.2.1:7450")
    p.add_argument("--keys", default=None, metavar="DIR",
                   help="the cell's credentials (default: supervisor.keys_dir or "
                        "$VFD_KEYS_DIR/<cell>)")
    p.add_argument("--report", default=None, metavar="FILE", help="write the report here")
    p.set_defaults(func=run)


def run(args) -> int:
    from vfd_hal import keys
    from vfd_hal.config import load_config
    from vfd_hal.errors import ConfigError
    from vfd_hal.runtime import worker
    from vfd_hal.runtime.supervisor import plan

    loaded = load_config(args.config)
    wanted = tuple(args.nodes)
    groups = {nodes: ident for ident, nodes in plan(loaded)}
    match = next((ident for nodes, ident in groups.items() if set(nodes) == set(wanted)), None)
    if match is None:
        raise ConfigError(f"nodes {', '.join(wanted)} are not one node process of this cell; "
                          f"its processes: "
                          + "; ".join(" ".join(n) for n in groups), file=str(loaded.path))
    sup = loaded.model.supervisor
    keys_dir = (Path(args.keys) if args.keys else Path(sup.keys_dir).expanduser()
                if sup.keys_dir else keys.default_dir(loaded.model.cell))
    report = args.report or str(Path(tempfile.mkdtemp(prefix="vfd-node-")) / "report.json")
    nodes = next(n for n, ident in groups.items() if ident == match)
    spec = {"config": str(loaded.path), "nodes": list(nodes), "identity": match,
            "connect": args.connect, "keys_dir": str(keys_dir), "report": report,
            "duration_s": None}
    print(f"vfd node {match} ({', '.join(spec['nodes'])}): connecting to {args.connect}",
          file=sys.stderr)
    code = worker.run(spec)
    print(f"vfd node {match}: exit {code} (report {report})", file=sys.stderr)
    return code
