"""`vfd` entry point: builds the argument parser from the sub-command modules.

Each sub-command module in this package exposes `add_parser(subparsers)` (which registers
its parser and sets `func`) so that adding a command touches one file. Exit codes: 0 ok,
1 runtime failure, 2 bad input (config, file, arguments).
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from vfd_hal.errors import BackendError, ConfigError, InputError, VfdError
from vfd_hal.keys import KeysError

# Sub-command modules, in the order `vfd --help` lists them.
COMMANDS = ("run", "node", "check", "backends", "probe", "calibrate", "echo", "analyze", "bench",
            "replay", "bag", "view", "bridge", "keys")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vfd", description="vfd-hal: visual-force surface tracking and discontinuity "
        "detection (force + structured light)")
    from vfd_hal import __version__

    parser.add_argument("--version", action="version", version=f"vfd-hal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"vfd_hal.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"vfd_hal.cli.{name}":
                raise
            continue  # optional command not present in this build
        module.add_parser(sub)
    return parser


def _interruptible() -> None:
    """SIGINT (Ctrl-C) stops every command in order, however it was started. A job that a
    non-interactive shell starts in the background inherits SIGINT ignored, and Python then
    installs no KeyboardInterrupt handler: such a `vfd bridge` or `vfd view` ignored Ctrl-C
    and hung until killed (the ROS 2 bridge test's rare hang, in suites run in the
    background). `vfd run` installs its own handlers on top (runtime.runner)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _interruptible()
    try:
        rc = args.func(args)
    except (ConfigError, InputError, BackendError, KeysError) as exc:
        print(f"vfd: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vfd: interrupted", file=sys.stderr)
        return 130
    except VfdError as exc:
        print(f"vfd: error: {exc}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
