"""The wall-clock scheduler runs every node until the end of the run, whatever its rate.

A supervisor takes a node process that exits before the run's end for a lost node (and
stops the cell), so a slow node whose last cycle falls before the end must not end early:
a 10 Hz laser's last step may lie 100 ms before it (the HIL run's `node_lost: laser`).
"""

from __future__ import annotations

import threading

from vfd_hal.runtime.clock import WallClock
from vfd_hal.runtime.node import Node
from vfd_hal.runtime.scheduler import Scheduler


class Ticker(Node):
    name = "ticker"

    def __init__(self, rate_hz: float) -> None:
        super().__init__(rate_hz)
        self.steps: list[float] = []

    def step(self, t: float) -> None:
        self.steps.append(t)


def test_a_slow_node_keeps_the_run_going_to_its_end():
    clock = WallClock()
    node = Ticker(rate_hz=4.0)  # steps at 0, 0.25, 0.5: the last one 0.2 s before the end
    sched = Scheduler([node], clock)
    sched.run_wall(0.7)
    assert 1 <= len(node.steps) <= 3  # deadlines 0, 0.25, 0.5 (a late one is skipped)
    assert clock.now() >= 0.7  # the run lasted its duration, not its last step


def test_a_stop_request_still_ends_the_run_at_once():
    clock = WallClock()
    node = Ticker(rate_hz=2.0)
    sched = Scheduler([node], clock)
    threading.Timer(0.3, sched.request_stop).start()
    sched.run_wall(30.0)
    assert clock.now() < 10.0  # stopped, not run to the end
