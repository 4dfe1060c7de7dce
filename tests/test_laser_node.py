"""The laser node: off commands act on arrival on the wall clock, at the step in lockstep.

At its usual 10 Hz a laser node's next step can be 100 ms away; measured before this rule,
the laser went off 52–92 ms after a kill -9 of the detector's process (the supervisor's
off command waited for the step), after the arm's e-stop. The safe direction must not wait.
"""

from __future__ import annotations

import itertools

import pytest

from vfd_drivers.lasiris import emulator
from vfd_hal import open_device
from vfd_hal.runtime.clock import SimClock, WallClock
from vfd_hal.runtime.device_nodes import LaserNode
from vfd_hal.transport import Bus, TransportConfig, key
from vfd_hal.types import Header, LaserCommand, LaserState

_names = itertools.count()


@pytest.fixture
def cell():
    """A laser node on an emulated TTL line, its bus, a command publisher, its states."""
    made = []

    def make(clock):
        name = f"laser-node-{next(_names)}"
        bus = Bus(TransportConfig(), cell="lz")
        made.append(bus)
        node = LaserNode("lz", "laser", open_device("laser", "lasiris", line=f"emulated:{name}"),
                         rate_hz=10.0, timeout_ms=5000)
        node.setup(bus, clock)
        node.start_device()
        made.append(node)
        states: list[LaserState] = []
        bus.subscribe(key("lz", "laser", "state"), LaserState, states.append)
        pub = bus.publisher(key("lz", "laser", "cmd"), LaserCommand)

        def send(on: bool, t: float) -> None:
            pub.put(LaserCommand(on, Header(t, 0, "operator")))
            assert bus.wait_delivered(5.0)

        return node, emulator.get_line(name), send, states

    yield make
    for m in reversed(made):
        m.shutdown() if isinstance(m, LaserNode) else m.close()


def test_on_the_wall_clock_an_off_command_acts_before_any_step(cell):
    clock = WallClock()
    node, line, send, states = cell(clock)
    assert line.level is True  # on from the start (initial_on)
    send(False, clock.now())
    assert line.level is False  # no step has run
    assert states and states[-1].on is False  # and the state says so at once
    send(True, clock.now())
    assert line.level is False  # switching on waits for the step
    node.step(clock.now() + 1e-3)
    assert line.level is True


def test_in_lockstep_every_command_waits_for_the_step(cell):
    clock = SimClock()
    clock.set_ns(1_000_000)
    node, line, send, states = cell(clock)
    send(False, clock.now())
    assert line.level is True and not states  # deterministic: nothing before the step
    clock.set_ns(2_000_000)
    node.step(clock.now())
    assert line.level is False and states[-1].on is False
