"""`vfd backends`: every backend per device kind, whether it loads here, what it needs;
`vfd backends --params KIND NAME`: every param of one backend."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("backends", help="list the backends per device kind")
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    p.add_argument("--params", nargs=2, metavar=("KIND", "NAME"),
                   help="print every param of one backend (type, default, range, description)")
    p.set_defaults(func=run)


def run(args) -> int:
    from vfd_hal import registry

    if args.params:
        return _params(*args.params, as_json=args.json)
    from vfd_hal.device import KINDS
    from vfd_hal.errors import BackendError

    rows = []
    for kind in KINDS:
        for s in registry.backends(kind):
            cls = None
            try:
                cls = registry.load(kind, s.name)
                ok, why = True, ""
            except BackendError as exc:
                ok, why = False, str(exc)
            rows.append({"kind": kind, "backend": s.name, "loads": ok, "origin": s.origin,
                         "target": s.target, "needs": list(s.requires),
                         "summary": registry.summary_of(s, cls), "error": why})
    rejected = [{"entry_point": e, "reason": why} for e, why in registry.rejected_plugins()]
    if args.json:
        print(json.dumps({"backends": rows, "rejected_plugins": rejected}, indent=2))
        return 0
    width = max([22] + [len(r["origin"]) for r in rows])
    for kind in KINDS:
        print(f"{kind}:")
        for r in (r for r in rows if r["kind"] == kind):
            status = "ok " if r["loads"] else "n/a"
            needs = f" needs {', '.join(r['needs'])}" if r["needs"] else ""
            print(f"  {r['backend']:14s} {status} {r['origin']:{width}s} {r['summary']}{needs}")
            if not r["loads"]:
                print(f"  {'':14s}     {r['error']}")
    if rejected:
        print("rejected plugin entry points (group vfd_hal.backends):")
        for r in rejected:
            print(f"  {r['entry_point']}: {r['reason']}")
    return 0


def _params(kind: str, name: str, as_json: bool) -> int:
    from vfd_hal import registry

    cls = registry.load(kind, name)  # BackendError → exit 2 with the reason
    rows = registry.params_reference(cls)
    if as_json:
        print(json.dumps({"kind": kind, "backend": name, "params": rows}, indent=2,
                         default=str))
        return 0
    print(f"{kind} backend {name!r} ({cls.__module__}.{cls.__name__}) params:")
    if not rows:
        print("  (none)")
    for r in rows:
        parts = [r["type"], "required" if r["required"] else f"default {r['default']!r}"]
        if r["range"]:
            parts.append(r["range"])
        print(f"  {r['name']} ({'; '.join(parts)})")
        if r["description"]:
            print(f"      {r['description']}")
    return 0
