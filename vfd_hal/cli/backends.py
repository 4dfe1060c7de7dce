"""`vfd backends`: every backend per device kind, whether it loads here, what it needs."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("backends", help="list the backends per device kind")
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    p.set_defaults(func=run)


def describe(spec, cls) -> str:
    """A backend's one-line description: the registry's, else the class's `summary`
    attribute (how a plugin declares one), else the first line of the class docstring."""
    if spec.summary:
        return spec.summary
    declared = getattr(cls, "summary", None) if cls is not None else None
    if isinstance(declared, str) and declared.strip():
        return declared.strip()
    doc = (cls.__doc__ or "").strip() if cls is not None else ""
    return doc.splitlines()[0].strip() if doc else ""


def run(args) -> int:
    from vfd_hal import registry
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
                         "summary": describe(s, cls), "error": why})
    if args.json:
        print(json.dumps(rows, indent=2))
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
    return 0
