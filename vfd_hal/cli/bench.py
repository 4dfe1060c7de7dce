"""`vfd bench NAME`: benchmarks that print JSON (medians, p99, ratios to budgets)."""

from __future__ import annotations

import importlib

# Each module vfd_hal.bench.<name> exposes HELP, add_arguments(parser) and run(args) -> int.
BENCHES = ("detector", "loop", "sim", "detection", "light", "canlink")


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON out)")
    inner = p.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name in BENCHES:
        try:
            mod = importlib.import_module(f"vfd_hal.bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"vfd_hal.bench.{name}":
                raise
            continue  # not built yet
        q = inner.add_parser(name, help=mod.HELP)
        mod.add_arguments(q)
        q.set_defaults(func=mod.run)
