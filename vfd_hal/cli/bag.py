"""`vfd bag info BAG` and `vfd bag repair BAG [--out DIR]`: inspect or fix a recorded bag.

A bag cut short (the recording process was killed) has no summary section and no
metadata.yaml, so `ros2 bag`, rosbags and Foxglove's indexed reader refuse it; its complete
chunks are intact (`vfd_hal.recording`). `repair` rewrites them as a complete bag.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("bag", help="inspect or repair a recorded bag (vfd run --record)")
    verbs = p.add_subparsers(dest="bag_command", metavar="VERB", required=True)
    i = verbs.add_parser("info", help="topics, counts, span; whether the bag is complete")
    i.add_argument("bag", metavar="BAG", help="bag folder (or its .mcap file)")
    i.add_argument("--json", action="store_true", help="JSON on stdout")
    i.set_defaults(func=info)
    r = verbs.add_parser("repair", help="rewrite a truncated bag as a complete one")
    r.add_argument("bag", metavar="BAG", help="bag folder (or its .mcap file)")
    r.add_argument("--out", metavar="DIR", default=None,
                   help="the repaired bag (a new folder; default: BAG.repaired)")
    r.set_defaults(func=repair)


def info(args) -> int:
    from vfd_hal.recording import scan_bag

    i = scan_bag(args.bag)
    if args.json:
        print(json.dumps({"path": str(i.path), "messages": i.messages, "chunks": i.chunks,
                          "start_ns": i.start_ns, "end_ns": i.end_ns, "complete": i.complete,
                          "truncated": i.truncated, "has_config": i.config is not None,
                          "topics": {t: {"type": ty, "count": n}
                                     for t, (ty, n) in sorted(i.topics.items())}}, indent=2))
    else:
        print(i.describe())
        for t, (ty, n) in sorted(i.topics.items()):
            print(f"  {t:36s} {ty:36s} {n}")
    return 0


def repair(args) -> int:
    from vfd_hal.errors import InputError
    from vfd_hal.recording import repair_bag

    src = Path(args.bag)
    dst = Path(args.out) if args.out else Path(str(src).rstrip("/") + ".repaired")
    if dst.exists():
        raise InputError(f"--out {dst} exists already (the repaired bag is a new folder)")
    i = repair_bag(src, dst)
    if i.messages == 0:
        print(f"vfd bag repair: {src}: no complete chunk, nothing to recover "
              f"({i.truncated or 'empty'})", file=sys.stderr)
        return 1
    print(i.describe(), file=sys.stderr)
    print(f"wrote {dst} ({i.messages} messages)")
    return 0
