"""One time base for every process of a cell.

Every process stamps with the supervisor's clock: CLOCK_MONOTONIC (host-wide on Linux, also
across network namespaces of one kernel) plus an offset measured at connect, so that a node
on another host agrees too. The supervisor answers time queries on
`vfd/<cell>/supervisor/time` with its `time.monotonic_ns()`; a node asks `SAMPLES` times and
keeps the answer with the shortest round trip (Cristian's algorithm): offset =
t_supervisor − (t_sent + t_received) / 2, uncertainty = round trip / 2; an offset within its
uncertainty of zero is taken as zero, and a node on the same kernel as the supervisor (the
same boot id: one machine, network namespaces included) uses zero without measuring: it
shares CLOCK_MONOTONIC. A node refuses to start
when the uncertainty exceeds the configured bound (`supervisor.max_clock_skew_ms`): its
stamps could not be compared with the others'.

The run's time is seconds since the start instant the supervisor announces (`t0_ns`, in the
supervisor's clock), so a stamp means the same in every process.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

from vfd_hal.errors import VfdError

SAMPLES = 16
_NS = struct.Struct("<q")


class ClockSyncError(VfdError):
    """The clock offset to the supervisor cannot be measured well enough."""


def time_key(cell: str) -> str:
    return f"vfd/{cell}/supervisor/time"


@dataclass(frozen=True)
class ClockOffset:
    offset_ns: int  # supervisor clock − this process's CLOCK_MONOTONIC
    uncertainty_ns: int  # half the best round trip

    def as_dict(self) -> dict:
        return {"offset_us": round(self.offset_ns * 1e-3, 1),
                "uncertainty_us": round(self.uncertainty_ns * 1e-3, 1)}


def boot_id() -> bytes:
    """This kernel's boot id: two processes with the same one share CLOCK_MONOTONIC
    (network namespaces of one machine included)."""
    try:
        with open("/proc/sys/kernel/random/boot_id", "rb") as f:
            return f.read().strip()
    except OSError:
        return b""


def serve_time(session, cell: str):
    """Declare the supervisor's time queryable (keep the returned object alive)."""
    me = boot_id()

    def on_query(query) -> None:
        query.reply(query.key_expr, _NS.pack(time.monotonic_ns()) + me)

    return session.declare_queryable(time_key(cell), on_query)


def measure_offset(session, cell: str, *, samples: int = SAMPLES, timeout_s: float = 2.0,
                   max_uncertainty_ms: float = 1.0) -> ClockOffset:
    """The offset of the supervisor's clock; ClockSyncError if it cannot be bounded."""
    best: ClockOffset | None = None
    me = boot_id()
    deadline = time.monotonic() + timeout_s * samples
    got = 0
    while got < samples and time.monotonic() < deadline:
        t_sent = time.monotonic_ns()
        replies = list(session.get(time_key(cell), timeout=timeout_s))
        t_recv = time.monotonic_ns()
        ok = [r.ok for r in replies if r.ok is not None]
        if not ok:
            continue
        got += 1
        raw = ok[0].payload.to_bytes()
        t_sup = _NS.unpack(raw[:_NS.size])[0]
        if me and raw[_NS.size:] == me:  # the same kernel: the same clock, exactly
            return ClockOffset(0, 0)
        cand = ClockOffset(t_sup - (t_sent + t_recv) // 2, (t_recv - t_sent) // 2)
        if best is None or cand.uncertainty_ns < best.uncertainty_ns:
            best = cand
    if best is None:
        raise ClockSyncError(f"no answer from the supervisor's clock on {time_key(cell)}")
    if abs(best.offset_ns) <= best.uncertainty_ns:
        # consistent with one clock (CLOCK_MONOTONIC is host-wide, also across network
        # namespaces of one kernel): zero is exact, a measured value only adds noise
        best = ClockOffset(0, best.uncertainty_ns)
    if best.uncertainty_ns > max_uncertainty_ms * 1e6:
        raise ClockSyncError(
            f"clock offset to the supervisor only known to ±{best.uncertainty_ns / 1e6:.2f} ms "
            f"(bound {max_uncertainty_ms:g} ms): the link is too slow or too loaded to "
            "compare stamps across processes")
    return best
