"""A CameraLink camera's register file behind the clser interface, for tests and HIL.

It parses the byte stream the host writes (telegrams may arrive split or several at a
time), answers in the protocol of `drivers.photonfocus.registers`, and checks values the
way a camera would: ROI inside the sensor (default 752 × 582, the MV-D752's), exposure
within range and not longer than the frame time. Unknown command bytes get NAK 0x01 and the
rest of that chunk is dropped (as the Imperx manuals describe).

Fault injection (`fault`): `"silent"` (no reply), `"garbage"` (a reply that starts with
neither ACK nor NAK), `"truncated"` (a read reply cut after 2 bytes), `"nak"` (every
command refused with a receive-timeout NAK), None = healthy.
"""

from __future__ import annotations

import struct
import threading

from vfd_drivers.photonfocus.clser import InProcessPort
from vfd_drivers.photonfocus.registers import (
    ACK,
    NAK,
    NAK_INVALID_COMMAND,
    NAK_OUT_OF_RANGE,
    NAK_READ_ONLY,
    NAK_RX_TIMEOUT,
    NAK_UNKNOWN_ADDRESS,
    RegisterMap,
    Telegram,
)

FAULTS = (None, "silent", "garbage", "truncated", "nak")


class ClRegisterFileEmulator:
    """Registers of an emulated CameraLink camera. `port()` gives a host-side SerialPort."""

    def __init__(self, regmap: RegisterMap | None = None, *, sensor_width: int = 752,
                 sensor_height: int = 582, model_id: int = 0x0752,
                 telegram: Telegram | None = None, exposure_range_us=(10.0, 1_000_000.0)):
        self.regmap = regmap or RegisterMap()
        self.telegram = telegram or Telegram()
        self.sensor_width, self.sensor_height = sensor_width, sensor_height
        unit = self.regmap.time_unit_us
        self._exp_range = (round(exposure_range_us[0] / unit), round(exposure_range_us[1] / unit))
        m = self.regmap
        self.registers: dict[int, int] = {
            m.model_id: model_id,
            m.exposure: round(1000 / unit),
            m.frame_time: round(10_000 / unit),  # 100 fps, the paper's rate
            m.width: sensor_width,
            m.height: sensor_height,
            m.offset_x: 0,
            m.offset_y: 0,
        }
        self._read_only = {m.model_id}
        self._rx = bytearray()
        self._lock = threading.Lock()
        self.fault: str | None = None
        self.commands = 0  # telegrams handled, for tests

    def port(self) -> InProcessPort:
        return InProcessPort(self.feed)

    # -- the wire --------------------------------------------------------------------------
    def feed(self, data: bytes) -> bytes:
        """Bytes from the host in, reply bytes out."""
        if self.fault not in FAULTS:
            raise ValueError(f"unknown fault {self.fault!r}; choose from {FAULTS}")
        with self._lock:
            self._rx += data
            out = bytearray()
            while self._rx:
                cmd = self._rx[0]
                if cmd == self.telegram.write_cmd:
                    if len(self._rx) < 7:
                        break
                    _, addr, value = struct.unpack(">BHI", bytes(self._rx[:7]))
                    del self._rx[:7]
                    out += self._reply(self._write(addr, value), is_read=False)
                elif cmd == self.telegram.read_cmd:
                    if len(self._rx) < 3:
                        break
                    _, addr = struct.unpack(">BH", bytes(self._rx[:3]))
                    del self._rx[:3]
                    out += self._reply(self._read(addr), is_read=True)
                else:
                    self._rx.clear()
                    out += bytes([NAK, NAK_INVALID_COMMAND])
            return bytes(out)

    def _reply(self, reply: bytes, is_read: bool) -> bytes:
        self.commands += 1
        if self.fault == "silent":
            return b""
        if self.fault == "garbage":
            return b"\x3f\x00\x00"
        if self.fault == "nak":
            return bytes([NAK, NAK_RX_TIMEOUT])
        if self.fault == "truncated" and is_read:
            return reply[:2]
        return reply

    # -- the register file -----------------------------------------------------------------
    def _read(self, addr: int) -> bytes:
        if addr not in self.registers:
            return bytes([NAK, NAK_UNKNOWN_ADDRESS])
        return bytes([ACK]) + struct.pack(">I", self.registers[addr])

    def _write(self, addr: int, value: int) -> bytes:
        if addr not in self.registers:
            return bytes([NAK, NAK_UNKNOWN_ADDRESS])
        if addr in self._read_only:
            return bytes([NAK, NAK_READ_ONLY])
        if not self._valid(addr, value):
            return bytes([NAK, NAK_OUT_OF_RANGE])
        self.registers[addr] = value
        return bytes([ACK])

    def _valid(self, addr: int, value: int) -> bool:
        m, r = self.regmap, self.registers
        if addr == m.exposure:
            return self._exp_range[0] <= value <= min(self._exp_range[1], r[m.frame_time])
        if addr == m.frame_time:
            return value >= r[m.exposure]
        if addr == m.width:
            return 1 <= value and r[m.offset_x] + value <= self.sensor_width
        if addr == m.height:
            return 1 <= value and r[m.offset_y] + value <= self.sensor_height
        if addr == m.offset_x:
            return value + r[m.width] <= self.sensor_width
        if addr == m.offset_y:
            return value + r[m.height] <= self.sensor_height
        return True
