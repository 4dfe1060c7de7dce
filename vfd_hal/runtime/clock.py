"""Clocks: `sim` (lockstep: time advances only when the scheduler says so) and `wall`.

Time is kept as integer nanoseconds so that lockstep runs are bit-for-bit repeatable; `now()`
returns seconds from the start of the run.
"""

from __future__ import annotations

import time


class SimClock:
    """Lockstep simulated time, advanced explicitly by the scheduler."""

    kind = "sim"

    def __init__(self) -> None:
        self._ns = 0

    def now(self) -> float:
        return self._ns * 1e-9

    def now_ns(self) -> int:
        return self._ns

    def set_ns(self, ns: int) -> None:
        if ns < self._ns:
            raise ValueError("simulated time cannot go backwards")
        self._ns = ns


class WallClock:
    """CLOCK_MONOTONIC from the start of the run, with precise wake-ups.

    `epoch_ns` is the run's start in the cell's time base and `offset_ns` this process's
    offset to it (vfd_hal.runtime.timebase): every process of a cell then stamps with the
    same clock. One process alone starts its epoch when the clock is made.

    `sleep_until` sleeps (coarse, cheap) until `spin_s` before the deadline, then spins
    (precise): the OS timer alone wakes up 50–100 µs late, spinning the last stretch keeps
    the 1 kHz loop's lateness in the tens of microseconds. With `yield_gil` the spin gives
    the interpreter lock away on every turn (time.sleep(0)), so that several node threads
    in one process do not starve each other while one of them spins.
    """

    kind = "wall"

    def __init__(self, spin_s: float = 0.0, yield_gil: bool = True, *,
                 epoch_ns: int | None = None, offset_ns: int = 0) -> None:
        self.offset_ns = int(offset_ns)
        self._t0 = (time.monotonic_ns() + self.offset_ns) if epoch_ns is None else int(epoch_ns)
        self.spin_s = spin_s
        self.yield_gil = yield_gil

    @property
    def epoch_ns(self) -> int:
        return self._t0

    def set_epoch(self, epoch_ns: int) -> None:
        """Start the run's time at `epoch_ns` (the cell's time base, e.g. the supervisor's
        announced start)."""
        self._t0 = int(epoch_ns)

    def now(self) -> float:
        return (time.monotonic_ns() + self.offset_ns - self._t0) * 1e-9

    def now_ns(self) -> int:
        return time.monotonic_ns() + self.offset_ns - self._t0

    def sleep_until_ns(self, deadline_ns: int) -> int:
        """Block until the deadline; returns the lateness in ns (>= 0)."""
        remaining = (deadline_ns - self.now_ns()) * 1e-9
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while True:
            now = self.now_ns()
            if now >= deadline_ns:
                return now - deadline_ns
            if self.yield_gil:
                time.sleep(0)
