"""python-can glue shared by the ATI Net CAN driver and its emulator."""

from __future__ import annotations

from typing import Any

import can

from vfd_drivers.ati_netcan.protocol import Frame

# udp_multicast leaves the loopback interface: it is never used by vfd-hal.
FORBIDDEN_INTERFACES = frozenset({"udp_multicast"})


def open_bus(interface: str, channel: str, bitrate: int | None = None,
             can_filters: list[dict[str, Any]] | None = None) -> can.BusABC:
    """Open a python-can bus; raises ValueError for a forbidden interface, can.CanError else.

    Own frames are never received back (`receive_own_messages=False`), so on the `virtual`
    interface a driver and an emulator in one process see only each other's frames.
    """
    if interface in FORBIDDEN_INTERFACES:
        raise ValueError(f"CAN interface {interface!r} is not allowed (it is not loopback-only)")
    kwargs: dict[str, Any] = {"receive_own_messages": False}
    if bitrate is not None:
        kwargs["bitrate"] = bitrate
    if can_filters is not None:
        kwargs["can_filters"] = can_filters
    return can.Bus(interface=interface, channel=channel, **kwargs)


def to_message(frame: Frame) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                       is_extended_id=False)


def to_frame(msg: can.Message) -> Frame:
    return Frame(msg.arbitration_id, bytes(msg.data[: msg.dlc]))
