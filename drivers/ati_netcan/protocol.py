"""ATI Net CAN OEM wire protocol: frame encoding and decoding (pure, no I/O).

Sources:

* ATI Industrial Automation, "Manual, F/T CAN Bus and Serial Bus Network Interface for OEM",
  document 9610-05-1030 (rev. 04, 2019; a public copy is in mairacanal/modern-cpp-study-group,
  challenge-1-force-sensor-read/ati-netcanoem.pdf): §7.2 table 4.2 (opcodes, payloads, unit
  codes), §7.3 table 4.3 (status bits and which are critical), §10 (start-up steps, the
  wrench formula, counts per unit only from firmware 3.7 on, 1000000 before).
* ToyotaResearchInstitute/tri_hardware_drivers, ati_netcanoem_ft_driver
  (include/ati_netcanoem_ft_driver/ati_netcanoem_ft_driver.hpp and
  src/ati_netcanoem_ft_driver/ati_netcanoem_ft_driver.cpp): the same opcodes, ID layout,
  reply frames and payload types, as a working driver.
* A candump of a real NETCANOEM (base ID 0x7F) in the same repository as the manual
  (sensor-log.txt): counts per unit `00 0F 42 40 00 0F 42 40`, unit codes `02 03`, SG status
  0x4000; the tests use some of its frames as byte vectors.

What these sources show:

* 11-bit standard IDs: ``(base_id << 4) | opcode``, base_id is 7 bits (0..0x7F). The
  sensor answers with the same base ID and the reply frame's own opcode.
* All multi-byte fields are big-endian ("network" byte order).
* Read SG data (request opcode 0x0, empty payload) -> two frames: opcode 0x0, DLC 8:
  uint16 status, int16 SG0, SG2, SG4; then opcode 0x1, DLC 6: int16 SG1, SG3, SG5.
* Read matrix row (request 0x2, payload = row index 0..5) -> three frames, opcodes 0x2,
  0x3, 0x4, DLC 8 each, two float32 per frame (columns 0-1, 2-3, 4-5).
* Read serial number (0x5) -> one frame, 8 ASCII bytes.
* Set active calibration (0x6, payload = index 0..15) -> one frame, DLC 1: the index.
* Read counts per unit (0x7) -> one frame, DLC 8: uint32 counts/force, uint32 counts/torque.
* Read unit codes (0x8) -> DLC 2: force unit code, torque unit code (``FORCE_UNITS``,
  ``TORQUE_UNITS``). 0x7 and 0x8 exist from firmware 3.7 on.
* Read firmware version (0xF) -> DLC 4: uint8 major, uint8 minor, uint16 build.
* Reset (0xC) has no reply.
* Wrench = C·(SG − bias), forces divided by counts per force, torques by counts per torque,
  in the calibration's units.
* Status word bits: see ``STATUS_BITS``; ``CRITICAL_STATUS_BITS`` are those the manual marks
  "Critical" (stop operation) plus bit 15 ("any error"). The others (watchdog reset,
  invalid configuration, CAN bus error, reserved) leave the data valid.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

OPCODE_BITS = 4
MAX_BASE_ID = 0x7F

READ_SG_A = 0x0
READ_SG_B = 0x1
READ_MATRIX_ROW_A = 0x2
READ_MATRIX_ROW_B = 0x3
READ_MATRIX_ROW_C = 0x4
READ_SERIAL_NUMBER = 0x5
SET_ACTIVE_CALIBRATION = 0x6
READ_COUNTS_PER_UNIT = 0x7
READ_UNIT_CODES = 0x8
READ_ADC_VOLTAGES = 0x9
RESET = 0xC
SET_BASE_ID = 0xD
SET_BAUD_RATE = 0xE
READ_FIRMWARE_VERSION = 0xF

OPCODE_NAMES: dict[int, str] = {
    READ_SG_A: "read SG data",
    READ_SG_B: "SG data (part B)",
    READ_MATRIX_ROW_A: "read matrix row",
    READ_MATRIX_ROW_B: "matrix row (part B)",
    READ_MATRIX_ROW_C: "matrix row (part C)",
    READ_SERIAL_NUMBER: "read serial number",
    SET_ACTIVE_CALIBRATION: "set active calibration",
    READ_COUNTS_PER_UNIT: "read counts per unit",
    READ_UNIT_CODES: "read unit codes",
    READ_ADC_VOLTAGES: "read ADC voltage",
    RESET: "reset",
    SET_BASE_ID: "set base ID",
    SET_BAUD_RATE: "set baud rate",
    READ_FIRMWARE_VERSION: "read firmware version",
}

STATUS_BITS: dict[int, str] = {
    0: "WATCHDOG_RESET",
    1: "DAC_ADC_CHECK_TOO_HIGH",
    2: "DAC_ADC_CHECK_TOO_LOW",
    3: "FAKE_GND_OUT_OF_RANGE",
    4: "SUPPLY_VOLTAGE_TOO_HIGH",
    5: "SUPPLY_VOLTAGE_TOO_LOW",
    6: "BAD_ACTIVE_CALIBRATION",
    7: "EEPROM_FAILURE",
    8: "INVALID_CONFIGURATION",
    11: "TEMP_TOO_HIGH",
    12: "TEMP_TOO_LOW",
    14: "CAN_BUS_ERROR",
    15: "ANY_ERROR",
}

# Data length of each reply frame (manual table 4.2). Only "set active calibration" has a
# request of the same shape as its reply.
REPLY_DLC: dict[int, int] = {
    READ_SG_A: 8, READ_SG_B: 6, READ_MATRIX_ROW_A: 8, READ_MATRIX_ROW_B: 8,
    READ_MATRIX_ROW_C: 8, READ_SERIAL_NUMBER: 8, SET_ACTIVE_CALIBRATION: 1,
    READ_COUNTS_PER_UNIT: 8, READ_UNIT_CODES: 2, READ_ADC_VOLTAGES: 2, READ_FIRMWARE_VERSION: 4,
}

CRITICAL_STATUS_BITS = frozenset({1, 2, 3, 4, 5, 6, 7, 11, 12, 15})

FIRMWARE_WITH_UNITS = (3, 7)  # counts per unit and unit codes exist from firmware 3.7 on
LEGACY_COUNTS_PER_UNIT = 1_000_000  # what older firmware uses for both (manual §10.1)

# Unit codes of opcode 0x8 (manual table 4.2) and their value in SI units (N, N·m).
# 1 lbf = 4.4482216152605 N (exact by definition); 1 in = 0.0254 m, 1 ft = 0.3048 m;
# 1 kgf = 9.80665 N (standard gravity).
LBF_N = 4.4482216152605
KGF_N = 9.80665
FORCE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf", LBF_N), 2: ("N", 1.0), 3: ("klbf", 1000.0 * LBF_N), 4: ("kN", 1000.0),
    5: ("kgf", KGF_N), 6: ("gf", KGF_N / 1000.0),
}
TORQUE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf-in", LBF_N * 0.0254), 2: ("lbf-ft", LBF_N * 0.3048), 3: ("N-m", 1.0),
    4: ("N-mm", 1e-3), 5: ("kgf-cm", KGF_N / 100.0), 6: ("kN-m", 1000.0),
}
FORCE_UNIT_CODES = {name: code for code, (name, _) in FORCE_UNITS.items()}
TORQUE_UNIT_CODES = {name: code for code, (name, _) in TORQUE_UNITS.items()}

# Gauge order on the wire: frame A carries SG0, SG2, SG4; frame B carries SG1, SG3, SG5.
_SG_A_INDICES = (0, 2, 4)
_SG_B_INDICES = (1, 3, 5)


class ProtocolError(ValueError):
    """A frame does not have the layout the protocol prescribes."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One classic CAN frame with an 11-bit ID."""

    arbitration_id: int
    data: bytes = b""

    @property
    def opcode(self) -> int:
        return self.arbitration_id & 0xF

    @property
    def base_id(self) -> int:
        return self.arbitration_id >> OPCODE_BITS


def can_id(base_id: int, opcode: int) -> int:
    """The 11-bit ID of `opcode` for the sensor at `base_id`."""
    if not 0 <= base_id <= MAX_BASE_ID:
        raise ValueError(f"base_id must be 0..0x7F, got {base_id:#x}")
    if not 0 <= opcode <= 0xF:
        raise ValueError(f"opcode must be 0..0xF, got {opcode:#x}")
    return (base_id << OPCODE_BITS) | opcode


def opcode_name(opcode: int) -> str:
    return OPCODE_NAMES.get(opcode, f"opcode {opcode:#x}")


def decode_status(status: int) -> list[str]:
    """Names of the bits set in a status word (unknown bits as BIT<n>)."""
    return [STATUS_BITS.get(b, f"BIT{b}") for b in range(16) if status >> b & 1]


def _expect(frame: Frame, opcode: int, dlc: int) -> None:
    if frame.opcode != opcode:
        raise ProtocolError(
            f"expected a reply with opcode {opcode:#x} ({opcode_name(opcode)}), got opcode "
            f"{frame.opcode:#x} (ID {frame.arbitration_id:#05x})"
        )
    if len(frame.data) != dlc:
        raise ProtocolError(
            f"{opcode_name(opcode)} reply (ID {frame.arbitration_id:#05x}) must carry {dlc} "
            f"bytes, got {len(frame.data)}: {frame.data.hex(' ') or '(empty)'}"
        )


# -- requests ----------------------------------------------------------------------------
def request(base_id: int, opcode: int, payload: bytes = b"") -> Frame:
    return Frame(can_id(base_id, opcode), bytes(payload))


def request_sg(base_id: int) -> Frame:
    return request(base_id, READ_SG_A)


def request_matrix_row(base_id: int, row: int) -> Frame:
    if not 0 <= row <= 5:
        raise ValueError(f"matrix row must be 0..5, got {row}")
    return request(base_id, READ_MATRIX_ROW_A, bytes([row]))


def request_set_calibration(base_id: int, index: int) -> Frame:
    if not 0 <= index <= 15:
        raise ValueError(f"calibration index must be 0..15, got {index}")
    return request(base_id, SET_ACTIVE_CALIBRATION, bytes([index]))


# -- replies: decode ---------------------------------------------------------------------
def decode_sg(frame_a: Frame, frame_b: Frame) -> tuple[int, np.ndarray]:
    """(status word, gauges SG0..SG5 as float64) from the two SG reply frames."""
    _expect(frame_a, READ_SG_A, 8)
    _expect(frame_b, READ_SG_B, 6)
    status, a0, a1, a2 = struct.unpack(">Hhhh", frame_a.data)
    b0, b1, b2 = struct.unpack(">hhh", frame_b.data)
    gauges = np.empty(6)
    gauges[list(_SG_A_INDICES)] = (a0, a1, a2)
    gauges[list(_SG_B_INDICES)] = (b0, b1, b2)
    return status, gauges


def decode_matrix_row(frames: list[Frame]) -> np.ndarray:
    """Six float32 coefficients of one calibration-matrix row from its three reply frames."""
    if len(frames) != 3:
        raise ProtocolError(f"a matrix row needs 3 reply frames, got {len(frames)}")
    values: list[float] = []
    for frame, opcode in zip(frames, (READ_MATRIX_ROW_A, READ_MATRIX_ROW_B, READ_MATRIX_ROW_C),
                             strict=True):
        _expect(frame, opcode, 8)
        values.extend(struct.unpack(">ff", frame.data))
    return np.array(values, dtype=np.float64)


def decode_serial(frame: Frame) -> str:
    _expect(frame, READ_SERIAL_NUMBER, 8)
    return frame.data.decode("ascii", errors="replace").rstrip("\x00 ")


def decode_active_calibration(frame: Frame) -> int:
    _expect(frame, SET_ACTIVE_CALIBRATION, 1)
    return frame.data[0]


def decode_counts(frame: Frame) -> tuple[int, int]:
    """(counts per force unit, counts per torque unit)."""
    _expect(frame, READ_COUNTS_PER_UNIT, 8)
    return struct.unpack(">II", frame.data)


def decode_units(frame: Frame) -> tuple[int, int]:
    """(force unit code, torque unit code); see `si_scale` for the codes."""
    _expect(frame, READ_UNIT_CODES, 2)
    return frame.data[0], frame.data[1]


def si_scale(force_code: int, torque_code: int) -> np.ndarray:
    """Factors (6) that turn a wrench in the calibration's units into N and N·m.

    Raises ProtocolError for a code the manual does not define.
    """
    if force_code not in FORCE_UNITS:
        raise ProtocolError(f"force unit code {force_code} is not one of the manual's "
                            f"{', '.join(f'{c} ({n})' for c, (n, _) in FORCE_UNITS.items())}")
    if torque_code not in TORQUE_UNITS:
        raise ProtocolError(f"torque unit code {torque_code} is not one of the manual's "
                            f"{', '.join(f'{c} ({n})' for c, (n, _) in TORQUE_UNITS.items())}")
    return np.array([FORCE_UNITS[force_code][1]] * 3 + [TORQUE_UNITS[torque_code][1]] * 3)


def critical_status(status: int) -> int:
    """The bits of `status` that make the strain-gauge data unusable (manual table 4.3)."""
    return sum(1 << b for b in CRITICAL_STATUS_BITS if status >> b & 1)


def decode_firmware(frame: Frame) -> tuple[int, int, int]:
    """(major, minor, build)."""
    _expect(frame, READ_FIRMWARE_VERSION, 4)
    return struct.unpack(">BBH", frame.data)


# -- replies: encode (the emulator's side) -----------------------------------------------
def encode_sg(base_id: int, status: int, gauges: np.ndarray) -> list[Frame]:
    g = [int(v) for v in np.asarray(gauges).reshape(6)]
    a = struct.pack(">Hhhh", status & 0xFFFF, *(g[i] for i in _SG_A_INDICES))
    b = struct.pack(">hhh", *(g[i] for i in _SG_B_INDICES))
    return [Frame(can_id(base_id, READ_SG_A), a), Frame(can_id(base_id, READ_SG_B), b)]


def encode_matrix_row(base_id: int, row: np.ndarray) -> list[Frame]:
    r = [float(v) for v in np.asarray(row).reshape(6)]
    opcodes = (READ_MATRIX_ROW_A, READ_MATRIX_ROW_B, READ_MATRIX_ROW_C)
    return [Frame(can_id(base_id, op), struct.pack(">ff", r[2 * i], r[2 * i + 1]))
            for i, op in enumerate(opcodes)]


def encode_serial(base_id: int, serial: str) -> Frame:
    raw = serial.encode("ascii")[:8].ljust(8, b"\x00")
    return Frame(can_id(base_id, READ_SERIAL_NUMBER), raw)


def encode_active_calibration(base_id: int, index: int) -> Frame:
    return Frame(can_id(base_id, SET_ACTIVE_CALIBRATION), bytes([index]))


def encode_counts(base_id: int, counts_per_force: int, counts_per_torque: int) -> Frame:
    return Frame(can_id(base_id, READ_COUNTS_PER_UNIT),
                 struct.pack(">II", counts_per_force, counts_per_torque))


def encode_units(base_id: int, force_code: int, torque_code: int) -> Frame:
    return Frame(can_id(base_id, READ_UNIT_CODES), bytes([force_code, torque_code]))


def encode_firmware(base_id: int, major: int, minor: int, build: int) -> Frame:
    return Frame(can_id(base_id, READ_FIRMWARE_VERSION), struct.pack(">BBH", major, minor, build))


# -- calibration arithmetic --------------------------------------------------------------
def counts_vector(counts_per_force: float, counts_per_torque: float) -> np.ndarray:
    return np.array([counts_per_force] * 3 + [counts_per_torque] * 3, dtype=np.float64)


def wrench_from_gauges(matrix: np.ndarray, gauges: np.ndarray, bias: np.ndarray,
                       counts_per_force: float, counts_per_torque: float) -> np.ndarray:
    """(Fx, Fy, Fz, Tx, Ty, Tz) = C·(SG − bias) / counts, in the calibration's units."""
    return matrix @ (gauges - bias) / counts_vector(counts_per_force, counts_per_torque)


def gauges_from_wrench(matrix: np.ndarray, wrench: np.ndarray, bias: np.ndarray,
                       counts_per_force: float, counts_per_torque: float) -> np.ndarray:
    """Inverse of `wrench_from_gauges` (unrounded): C⁻¹·(wrench·counts) + bias."""
    counts = np.asarray(wrench, dtype=np.float64) * counts_vector(counts_per_force,
                                                                  counts_per_torque)
    return np.linalg.solve(matrix, counts) + bias
