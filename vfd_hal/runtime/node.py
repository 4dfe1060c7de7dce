"""Node base class and per-node timing statistics.

A node runs `step(t)` at its rate. It talks to other nodes only through the bus (zenoh),
in one process too. Subscriptions put messages into an `Inbox`; a step at time t takes the
messages stamped before t (`drain(t)`, `latest(t)`) and leaves the rest for its next step.
In lockstep the scheduler waits, at the end of every tick, until everything published in
that tick has been delivered, so a step sees exactly the messages of all earlier ticks:
deterministic whatever order zenoh's threads deliver them in, at the price of one tick of
latency between nodes.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class NodeStats:
    """Timing of one node: cycles, overruns, wake-up lateness and execution time."""

    rate_hz: float
    cycles: int = 0
    overruns: int = 0
    _lateness_ns: list[int] = field(default_factory=list, repr=False)
    _exec_ns: list[int] = field(default_factory=list, repr=False)

    def record(self, lateness_ns: int, exec_ns: int, overrun: bool) -> None:
        self.cycles += 1
        self.overruns += int(overrun)
        self._lateness_ns.append(lateness_ns)
        self._exec_ns.append(exec_ns)

    def summary(self) -> dict[str, Any]:
        late = np.asarray(self._lateness_ns, dtype=np.float64) * 1e-3
        exe = np.asarray(self._exec_ns, dtype=np.float64) * 1e-3

        def pct(a: np.ndarray, q: float) -> float:
            return round(float(np.percentile(a, q)), 1) if a.size else 0.0

        return {
            "rate_hz": self.rate_hz,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "lateness_p50_us": pct(late, 50),
            "lateness_p99_us": pct(late, 99),
            "exec_p50_us": pct(exe, 50),
            "exec_p99_us": pct(exe, 99),
        }


STAMP_MARGIN_S = 1e-7  # far below any node period, far above float rounding of a stamp


class Inbox:
    """Thread-safe message queue filled by subscription callbacks (zenoh threads).

    Messages are taken in stamp order up to (not including) a time, so what a step sees does
    not depend on when within a tick a message arrived.
    """

    def __init__(self) -> None:
        self._q: list = []
        self._lock = threading.Lock()

    def put(self, msg: Any) -> None:
        with self._lock:
            self._q.append(msg)

    def drain(self, before: float = float("inf")) -> list[Any]:
        """All messages stamped before `before`, oldest first."""
        # Stamps cross the wire as integer nanoseconds, so a message of this very tick may
        # come back a rounding error below `before`: the margin keeps it for the next step.
        before -= STAMP_MARGIN_S
        with self._lock:
            ready = [m for m in self._q if m.header.stamp < before]
            if ready:
                self._q = [m for m in self._q if m.header.stamp >= before]
        ready.sort(key=lambda m: (m.header.stamp, m.header.seq))
        return ready

    def latest(self, before: float = float("inf")) -> Any | None:
        """The newest message stamped before `before` (older ones are dropped)."""
        ready = self.drain(before)
        return ready[-1] if ready else None


class Node:
    """Base of every node. Subclasses set `name`, declare I/O in `setup`, work in `step`."""

    name: str = "node"

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.stats = NodeStats(rate_hz)
        self.bus = None
        self.clock = None

    def setup(self, bus, clock) -> None:
        """Declare publishers and subscriptions. Called once before the first step."""
        self.bus, self.clock = bus, clock
        self._events_pub = None
        self._watched: dict[str, str] = {}  # node → "unseen" | "alive" | "lost"
        self._watch_lock = threading.Lock()

    def emit(self, t: float, kind: str, detail: str = "", severity: str = "info") -> None:
        """Publish a RunEvent on `vfd/<cell>/<node>/events`."""
        from vfd_hal.messages import RunEvent
        from vfd_hal.transport import key
        from vfd_hal.types import Header

        if self._events_pub is None:
            self._events_pub = self.bus.publisher(key(self.bus.cell, self.name, "events"),
                                                  RunEvent)
        self._events_pub.put(RunEvent(self.name, kind, detail, severity, Header(t, 0, "")))

    def watch(self, node: str) -> None:
        """Follow the liveliness token of `node` (in another process): `lost_nodes()` names
        it once its token, seen before, goes away."""
        from vfd_hal.transport import alive_key

        self._watched[node] = "unseen"
        k = alive_key(self.bus.cell, node)

        def on_token(sample) -> None:
            import zenoh

            with self._watch_lock:
                if sample.kind != zenoh.SampleKind.DELETE:
                    self._watched[node] = "alive"
                    return
                if self._watched[node] != "alive":
                    return
                self._watched[node] = "checking"
            threading.Thread(target=confirm, daemon=True).start()

        def confirm() -> None:
            # a router may flap the tokens it forwards: ask whether the node is really gone
            gone = not self.bus.token_alive(k, timeout_s=0.5)
            with self._watch_lock:
                if self._watched[node] == "checking":
                    self._watched[node] = "lost" if gone else "alive"

        self._watch_sub = self.bus.session.liveliness().declare_subscriber(
            k, on_token, history=True)

    run_end_s: float = float("inf")  # set by the runner: tokens that go at the end are fine
    END_SLACK_S = 0.1

    def lost_nodes(self) -> list[str]:
        """Watched nodes whose token went away before the end of the run."""
        if self.clock is not None and self.clock.now() >= self.run_end_s - self.END_SLACK_S:
            return []
        with self._watch_lock:
            return [n for n, st in self._watched.items() if st == "lost"]

    def step(self, t: float) -> None:
        """One cycle at time t (seconds since the start of the run)."""

    def shutdown(self) -> None:
        """Leave things safe. Called once, also after a fault or Ctrl-C."""
