"""One time base across processes and hosts (vfd_hal/runtime/timebase.py).

The supervisor's clock answers on `vfd/<cell>/supervisor/time` with 8 bytes (its
`monotonic_ns`, little endian) and its kernel's boot id. The servers below are written in the
test from that wire format: another host's clock, set 5 s ahead, or one that answers late.
"""

from __future__ import annotations

import struct
import time

import pytest

from vfd_hal.runtime import timebase
from vfd_hal.runtime.timebase import ClockSyncError, measure_offset, serve_time, time_key
from vfd_hal.transport import TransportConfig, open_session

AHEAD_NS = 5_000_000_000


@pytest.fixture
def session():
    s = open_session(TransportConfig())
    yield s
    s.close()


def _other_host(session, cell: str, ahead_ns: int, delay_s: float = 0.0):
    """A supervisor on another kernel (boot id `other-host`) whose clock is `ahead_ns` ahead."""

    def on_query(query) -> None:
        if delay_s:
            time.sleep(delay_s)
        query.reply(query.key_expr,
                    struct.pack("<q", time.monotonic_ns() + ahead_ns) + b"other-host")

    return session.declare_queryable(time_key(cell), on_query)


def test_the_same_kernel_shares_the_clock_without_measuring(session):
    q = serve_time(session, "tb1")
    try:
        off = measure_offset(session, "tb1")
    finally:
        q.undeclare()
    assert (off.offset_ns, off.uncertainty_ns) == (0, 0)


def test_another_hosts_offset_is_measured_within_its_uncertainty(session):
    q = _other_host(session, "tb2", AHEAD_NS)
    try:
        off = measure_offset(session, "tb2", max_uncertainty_ms=50.0)
    finally:
        q.undeclare()
    assert 0 < off.uncertainty_ns <= 50_000_000
    # Cristian's bound: the true offset lies within ± half the best round trip
    assert abs(off.offset_ns - AHEAD_NS) <= off.uncertainty_ns
    assert off.as_dict()["offset_us"] == pytest.approx(AHEAD_NS / 1e3, abs=5e4)


def test_a_clock_known_worse_than_the_bound_refuses_to_start(session):
    q = _other_host(session, "tb3", AHEAD_NS, delay_s=0.02)  # every answer ≥ 20 ms late
    try:
        with pytest.raises(ClockSyncError, match=r"only known to ±\d+\.\d\d ms \(bound 1 ms\)"):
            measure_offset(session, "tb3", samples=4, max_uncertainty_ms=1.0)
    finally:
        q.undeclare()


def test_no_supervisor_clock_is_a_clear_error(session, monkeypatch):
    monkeypatch.setattr(timebase, "boot_id", lambda: b"this-host")
    with pytest.raises(ClockSyncError, match="no answer from the supervisor's clock on "
                                             "vfd/tb4/supervisor/time"):
        measure_offset(session, "tb4", samples=2, timeout_s=0.2)
