"""Run nodes at their rates on the `sim` (lockstep) or the `wall` clock.

Lockstep: one thread; time advances in ticks (the gcd of the node periods); at each tick the
nodes that are due step in a fixed order, and at the end of the tick the scheduler waits
until everything published in it has been delivered to the local subscribers (and, for nodes
in other processes, until they acknowledged the tick). Nodes read only messages stamped
before their step (see `Inbox`), so same config + seed → the same results, bit for bit.

Wall: one thread per node, each waking at its own deadlines (sleep, then spin). A step that
ends after its next deadline is an overrun; missed cycles are skipped, not bunched up.
"""

from __future__ import annotations

import math
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence

from vfd_hal.runtime.clock import SimClock, WallClock
from vfd_hal.runtime.node import Node


class NodeFailure(Exception):
    """A node's step raised; carries the node's name."""

    def __init__(self, node: str, exc: BaseException) -> None:
        self.node, self.exc = node, exc
        super().__init__(f"node {node!r} failed: {type(exc).__name__}: {exc}")


def period_ns(rate_hz: float) -> int:
    return int(round(1e9 / rate_hz))


class Scheduler:
    """Runs `nodes` (in this order within a tick) for `duration_s`.

    `barrier()` is called at the end of every lockstep tick (the bus's wait-for-delivery);
    `remote_step(node_name, t_ns)` runs a step of a node hosted in another process;
    `progress(t, duration)` is called about 10 times per simulated second.
    """

    def __init__(self, nodes: Sequence[Node], clock: SimClock | WallClock, *,
                 barrier: Callable[[], None] | None = None,
                 remote: dict[str, float] | None = None,
                 remote_step: Callable[[str, int], None] | None = None,
                 progress: Callable[[float, float], None] | None = None) -> None:
        self.nodes = list(nodes)
        self.clock = clock
        self.barrier = barrier or (lambda: None)
        self.remote = remote or {}
        self.remote_step = remote_step
        self.progress = progress
        self.stop_event = threading.Event()
        self.failure: NodeFailure | None = None

    def request_stop(self) -> None:
        self.stop_event.set()

    # -- lockstep --------------------------------------------------------------------------
    def run_lockstep(self, duration_s: float) -> None:
        assert isinstance(self.clock, SimClock)
        entries: list[tuple[str, int, Node | None]] = [
            (n.name, period_ns(n.rate_hz), n) for n in self.nodes]
        entries += [(name, period_ns(rate), None) for name, rate in self.remote.items()]
        tick = 0
        for _, p, _ in entries:
            tick = math.gcd(tick, p)
        end_ns = int(round(duration_s * 1e9))
        report_every = max(1, int(1e8 // tick))
        k = 0
        while not self.stop_event.is_set():
            t_ns = k * tick
            if t_ns > end_ns:
                break
            self.clock.set_ns(t_ns)
            for name, p, node in entries:
                if t_ns % p:
                    continue
                if node is None:
                    self.remote_step(name, t_ns)
                    continue
                t0 = time.perf_counter_ns()
                try:
                    node.step(t_ns * 1e-9)
                except Exception as exc:  # noqa: BLE001 - a failing node stops the run safely
                    self.failure = NodeFailure(node.name, exc)
                    self.failure.__traceback__ = exc.__traceback__
                    self.stop_event.set()
                    return
                node.stats.record(0, time.perf_counter_ns() - t0, False)
            self.barrier()
            if self.progress is not None and k % report_every == 0:
                self.progress(t_ns * 1e-9, duration_s)
            k += 1

    # -- wall ------------------------------------------------------------------------------
    def run_wall(self, duration_s: float, switch_interval_s: float = 5e-4) -> None:
        assert isinstance(self.clock, WallClock)
        # Node threads share one interpreter lock: hand it over every 0.5 ms instead of the
        # default 5 ms, or a 1 kHz node can wait a whole 5 ms behind a 100 Hz image step.
        # A node process's driver talks to its device through threads (request, reply):
        # each hand-over can wait one interval, so a node process uses a shorter one.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(switch_interval_s)
        try:
            self._run_threads(duration_s)
        finally:
            sys.setswitchinterval(switch)

    def _run_threads(self, duration_s: float) -> None:
        end_ns = self.clock.now_ns() + int(round(duration_s * 1e9))
        threads = [threading.Thread(target=self._node_loop, args=(n, end_ns), name=n.name,
                                    daemon=True) for n in self.nodes]
        for th in threads:
            th.start()
        try:
            while any(th.is_alive() for th in threads):
                for th in threads:
                    th.join(timeout=0.1)
                if self.progress is not None:
                    self.progress(min(self.clock.now(), duration_s), duration_s)
            # a slow node's last cycle falls up to one period before the end (a 10 Hz laser:
            # 100 ms): the run, and a node process, lasts until the end all the same, or a
            # supervisor would take the early exit for a lost node
            left = end_ns - self.clock.now_ns()
            if left > 0 and self.failure is None:  # a failure or a stop sets stop_event
                self.stop_event.wait(left * 1e-9)
        finally:
            self.stop_event.set()
            for th in threads:
                th.join(timeout=2.0)

    def _node_loop(self, node: Node, end_ns: int) -> None:
        p = period_ns(node.rate_hz)
        deadline = self.clock.now_ns()
        while not self.stop_event.is_set() and deadline <= end_ns:
            lateness = self.clock.sleep_until_ns(deadline)
            t0 = self.clock.now_ns()
            try:
                node.step(t0 * 1e-9)
            except Exception as exc:  # noqa: BLE001
                self.failure = NodeFailure(node.name, exc)
                self.failure.__traceback__ = exc.__traceback__
                self.stop_event.set()
                return
            t1 = self.clock.now_ns()
            overrun = t1 > deadline + p
            node.stats.record(lateness, t1 - t0, overrun)
            deadline += p
            if t1 > deadline:  # skip the cycles we missed instead of running them back to back
                deadline += ((t1 - deadline) // p + 1) * p

    def format_failure(self) -> str:
        if self.failure is None:
            return ""
        return "".join(traceback.format_exception(self.failure.exc))
