"""Camera control registers over the CameraLink serial link: exposure, frame time, ROI.

What is public and what is not:

* Photonfocus CameraLink cameras (MV-D752-160-CL-8 in the paper's cell, the MV1 series)
  are controlled over the CameraLink serial link with a *closed* binary protocol; the
  vendor's pfcam library (PFRemote) wraps it and talks through the grabber's clser library
  ("the cameras use a closed binary protocol, so all the control is done through the pfcam
  library", pyLabLib docs, AlexShkarin/pyLabLib docs/devices/PhotonFocus.rst). pfcam exposes
  named properties, among them `ExposureTime` (ms, float), `FrameTime`, `Window.W`,
  `Window.H`, `Window.X`, `Window.Y` and `Trigger.Source` (libuca, ufo-kit/libuca
  src/cameras/pf.c; pyLabLib). The telegram layout and register addresses behind those
  properties are **not public**.
* So this module speaks a binary register telegram of the common CameraLink kind, with the
  layout documented publicly for Imperx CameraLink cameras (Cheetah/Bobcat user manuals,
  "Camera Serial Protocol"): write = `0x57, addr_hi, addr_lo, d3, d2, d1, d0` answered by
  ACK `0x06`; read = `0x52, addr_hi, addr_lo` answered by `0x06, d3, d2, d1, d0`; an error
  is NAK `0x15, code` (code 0x01 invalid command, 0x02 receive timeout). The manual's
  example: writing 0x11223344 to register 0x0410 is `57 04 10 11 22 33 44` → `06`.
  Codes 0x03 (unknown address), 0x04 (value out of range) and 0x05 (read-only) are this
  project's emulator's own.
* The register addresses (`RegisterMap`) and the time unit are configurable (driver param
  `registers`), and the command bytes too (`Telegram`), because for a real Photonfocus
  camera they must come from Photonfocus (or the camera must be driven through pfcam). The
  defaults are the map of `drivers.photonfocus.emulator`, nothing more.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, fields

from vfd_drivers.photonfocus.clser import SerialPort
from vfd_hal.errors import DeviceFault, DeviceTimeout

ACK = 0x06
NAK = 0x15
NAK_INVALID_COMMAND = 0x01
NAK_RX_TIMEOUT = 0x02
NAK_UNKNOWN_ADDRESS = 0x03
NAK_OUT_OF_RANGE = 0x04
NAK_READ_ONLY = 0x05
NAK_CODES = {
    NAK_INVALID_COMMAND: "invalid command",
    NAK_RX_TIMEOUT: "camera receive timeout",
    NAK_UNKNOWN_ADDRESS: "unknown register address",
    NAK_OUT_OF_RANGE: "value out of range",
    NAK_READ_ONLY: "register is read-only",
}


@dataclass(frozen=True, slots=True)
class Telegram:
    """Command bytes of the register telegram (Imperx-style defaults, see module doc)."""

    write_cmd: int = 0x57  # 'W'
    read_cmd: int = 0x52  # 'R'


@dataclass(frozen=True, slots=True)
class RegisterMap:
    """Register addresses (16 bit) and the unit of the time registers, in µs per count."""

    model_id: int = 0x0000  # read-only identification word, read at configure
    exposure: int = 0x0100
    frame_time: int = 0x0104
    width: int = 0x0200
    height: int = 0x0204
    offset_x: int = 0x0208
    offset_y: int = 0x020C
    time_unit_us: float = 1.0

    @classmethod
    def from_params(cls, overrides: dict[str, float] | None) -> RegisterMap:
        if not overrides:
            return cls()
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown register name(s) {unknown}; known: {sorted(names)}")
        values = {k: (float(v) if k == "time_unit_us" else int(v)) for k, v in overrides.items()}
        for k, v in values.items():
            if k != "time_unit_us" and not 0 <= v <= 0xFFFF:
                raise ValueError(f"register {k}: address {v:#x} does not fit in 16 bits")
        if values.get("time_unit_us", 1.0) <= 0:
            raise ValueError("time_unit_us must be > 0")
        return cls(**values)


@dataclass(frozen=True, slots=True)
class Roi:
    width: int
    height: int
    offset_x: int = 0
    offset_y: int = 0


def encode_write(address: int, value: int, telegram: Telegram = Telegram()) -> bytes:
    """Write telegram: command, 16-bit address, 32-bit value, all big-endian."""
    _check_address(address)
    if not 0 <= value <= 0xFFFFFFFF:
        raise ValueError(f"register value {value} does not fit in 32 bits")
    return struct.pack(">BHI", telegram.write_cmd, address, value)


def encode_read(address: int, telegram: Telegram = Telegram()) -> bytes:
    _check_address(address)
    return struct.pack(">BH", telegram.read_cmd, address)


def decode_read_reply(reply: bytes) -> int:
    """`06 d3 d2 d1 d0` → value; NAK or anything else → DeviceFault."""
    _check_status(reply, "read")
    if len(reply) != 5:
        raise DeviceFault(f"read reply has {len(reply)} bytes, expected 5 ({reply.hex(' ')})")
    return struct.unpack(">I", reply[1:])[0]


def decode_write_reply(reply: bytes) -> None:
    _check_status(reply, "write")
    if len(reply) != 1:
        raise DeviceFault(f"write reply has {len(reply)} bytes, expected 1 ({reply.hex(' ')})")


def _check_address(address: int) -> None:
    if not 0 <= address <= 0xFFFF:
        raise ValueError(f"register address {address} does not fit in 16 bits")


def _check_status(reply: bytes, what: str) -> None:
    if not reply:
        raise DeviceFault(f"empty {what} reply")
    if reply[0] == NAK:
        code = reply[1] if len(reply) > 1 else None
        text = NAK_CODES.get(code, "unknown error code") if code is not None else "no code"
        raise DeviceFault(f"camera refused the {what}: NAK {code if code is None else hex(code)}"
                          f" ({text})")
    if reply[0] != ACK:
        raise DeviceFault(f"malformed {what} reply: first byte {reply[0]:#04x} is neither ACK "
                          f"nor NAK ({reply.hex(' ')})")


class RegisterClient:
    """Register access and the camera settings built on it, over one `SerialPort`."""

    def __init__(self, port: SerialPort, regmap: RegisterMap | None = None,
                 timeout_ms: int = 200, telegram: Telegram = Telegram()) -> None:
        self.port = port
        self.regmap = regmap or RegisterMap()
        self.timeout_ms = timeout_ms
        self.telegram = telegram

    # -- raw access ------------------------------------------------------------------------
    def write(self, address: int, value: int) -> None:
        where = f"register {address:#06x} := {value}"
        self._send(encode_write(address, value, self.telegram), where)
        self._decode(decode_write_reply, self._reply(1, where), where)

    def read(self, address: int) -> int:
        where = f"register {address:#06x} read"
        self._send(encode_read(address, self.telegram), where)
        reply = self._reply(5, where)
        return self._decode(decode_read_reply, reply, where)

    def _send(self, data: bytes, where: str) -> None:
        try:
            self.port.write(data, self.timeout_ms)
        except DeviceTimeout as exc:
            raise DeviceTimeout(f"CameraLink {where}: {exc}") from exc

    def _reply(self, ok_len: int, where: str) -> bytes:
        """Read the status byte, then the rest: ok_len-1 bytes after ACK, 1 code after NAK."""
        try:
            first = self.port.read(1, self.timeout_ms)
            if first[0] == ACK:
                return first + (self.port.read(ok_len - 1, self.timeout_ms) if ok_len > 1
                                else b"")
            if first[0] == NAK:
                return first + self.port.read(1, self.timeout_ms)
            return first
        except DeviceTimeout as exc:
            raise DeviceTimeout(f"CameraLink {where}: no complete reply: {exc}") from exc

    def _decode(self, fn, reply: bytes, where: str):
        try:
            return fn(reply)
        except DeviceFault as exc:
            self.port.flush()  # drop whatever else the garbled reply left in the buffer
            raise DeviceFault(f"CameraLink {where}: {exc}") from exc

    # -- settings --------------------------------------------------------------------------
    def model_id(self) -> int:
        return self.read(self.regmap.model_id)

    def _to_counts(self, us: float, name: str) -> int:
        counts = round(us / self.regmap.time_unit_us)
        if counts < 0:
            raise ValueError(f"{name} must be >= 0 µs, got {us}")
        return counts

    def exposure_us(self) -> float:
        return self.read(self.regmap.exposure) * self.regmap.time_unit_us

    def set_exposure_us(self, us: float) -> float:
        """Write the exposure and return what the camera reports back."""
        self.write(self.regmap.exposure, self._to_counts(us, "exposure"))
        return self.exposure_us()

    def frame_time_us(self) -> float:
        return self.read(self.regmap.frame_time) * self.regmap.time_unit_us

    def set_frame_time_us(self, us: float) -> float:
        self.write(self.regmap.frame_time, self._to_counts(us, "frame time"))
        return self.frame_time_us()

    def roi(self) -> Roi:
        m = self.regmap
        return Roi(self.read(m.width), self.read(m.height), self.read(m.offset_x),
                   self.read(m.offset_y))

    def set_roi(self, roi: Roi) -> Roi:
        """Offsets to 0, then the size, then the offsets: every step stays on the sensor."""
        m = self.regmap
        self.write(m.offset_x, 0)
        self.write(m.offset_y, 0)
        self.write(m.width, roi.width)
        self.write(m.height, roi.height)
        self.write(m.offset_x, roi.offset_x)
        self.write(m.offset_y, roi.offset_y)
        return self.roi()
