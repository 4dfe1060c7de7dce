"""A Robotous RFT sensor on a python-can bus (background thread), for tests and HIL runs.

Built on vfd-hal's `CanEmulator` (the base a third-party plugin may use). Answers the
commands of `vfd_robotous_rft.protocol` with two 8-byte frames on the response IDs, streams
F/T data at `rate_hz` after command 0x0B until 0x0C, and can be told to fail: `silence()`
(no answers, no stream), `set_overload(bits)`, `malform_next(n)` (frames one byte short).
`samples_sent` counts F/T responses (0x0A, 0x0B) whose two frames were both sent.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import can
import numpy as np

from vfd_hal.emulation import CanEmulator
from vfd_robotous_rft import protocol as p

WrenchSource = Callable[[], Sequence[float] | np.ndarray]


class RftEmulator(CanEmulator):
    """One RFT sensor listening on `command_id` and answering on `response_ids`."""

    thread_name = "rft-emulator"

    def __init__(self, bus_or_channel: can.BusABC | str, command_id: int = p.DEFAULT_COMMAND_ID,
                 response_ids: tuple[int, int] = p.DEFAULT_RESPONSE_IDS,
                 wrench_source: WrenchSource | None = None, *, interface: str = "virtual",
                 rate_hz: float = 200.0, product: str = "RFT40-SA01",
                 serial: str = "RFT-EMU-0001", firmware: str = "REV1.2") -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        super().__init__(bus_or_channel, interface=interface)
        self.command_id = command_id
        self.response_ids = response_ids
        self.wrench_source = wrench_source
        self.period = 1.0 / rate_hz
        self.texts = {p.CMD_GET_PRODUCT_NAME: product, p.CMD_GET_SERIAL_NUMBER: serial,
                      p.CMD_GET_FIRMWARE_VER: firmware}
        self.samples_sent = 0
        self._wrench = np.zeros(6)
        self._overload = 0
        self._streaming = False
        self._next_t = time.monotonic()

    @property
    def streaming(self) -> bool:
        return self._streaming

    def set_wrench(self, wrench: Sequence[float]) -> None:
        w = np.asarray(wrench, dtype=np.float64)
        if w.shape != (6,):
            raise ValueError(f"wrench must have 6 values (Fx..Tz), got shape {w.shape}")
        with self._lock:
            self._wrench = w

    def set_overload(self, bits: int) -> None:
        with self._lock:
            self._overload = bits & 0x3F

    # -- thread --------------------------------------------------------------------------
    def _poll_timeout(self) -> float:
        if not self._streaming:
            return 0.02
        return min(max(0.0, self._next_t - time.monotonic()), 0.02)

    def _handle(self, msg: can.Message | None) -> None:
        if msg is not None and self._is_command(msg):
            code = msg.data[0]
            if code == p.CMD_FT_CONT:
                if not self._streaming:
                    self._next_t = time.monotonic()
                self._streaming = True
            elif code == p.CMD_FT_CONT_STOP:
                self._streaming = False  # no response packet
            elif not self.silent:
                self._answer(code)
        if self._streaming and time.monotonic() >= self._next_t:
            if not self.silent and self._send(self._ft_field(p.CMD_FT_CONT)):
                self.samples_sent += 1
            self._next_t += self.period
            if time.monotonic() - self._next_t > 10 * self.period:
                self._next_t = time.monotonic()  # fell far behind (loaded machine): skip ahead

    def _is_command(self, msg: can.Message) -> bool:
        return (not msg.is_error_frame and not msg.is_extended_id and not msg.is_remote_frame
                and msg.arbitration_id == self.command_id and msg.dlc >= 1)

    def _answer(self, code: int) -> None:
        if code == p.CMD_FT_ONCE:
            if self._send(self._ft_field(p.CMD_FT_ONCE)):
                self.samples_sent += 1
        elif code in self.texts:
            self._send(p.encode_text(code, self.texts[code]))

    def _ft_field(self, code: int) -> bytes:
        if self.wrench_source is not None:
            w = np.asarray(self.wrench_source(), dtype=np.float64).reshape(6)
        else:
            with self._lock:
                w = self._wrench
        with self._lock:
            overload = self._overload
        return p.encode_ft(code, w[:3], w[3:], overload)

    def _send(self, field: bytes) -> bool:
        """Send a response as its two frames; False when the bus refused one."""
        for can_id, part in zip(self.response_ids, p.split_response(field), strict=True):
            data = part[:-1] if self._take_malform() else part
            if not self.send_frame(can_id, data):
                return False
        return True
