"""PA-10 servo controller ARCNET packets: encode and decode (pure, no I/O).

Source: the open-source PA-10 ARCNET driver `mhipa10arc` by J.D. Yamokoski (Orca-Robotics,
hydro driver "MhiPA10Arcnet", LGPL): message.h / message.cpp (header, command layouts, data
pointer values, sequence counter), response.h (reply layout), mhidefs.h (status and alarm
bits, unit scaling), unitconverter.cpp, driver.cpp (exchange and alarm-clear sequence), and
the component's documentation (the controller stops and brakes when commands stop coming).

Packet (always 256 bytes, ARCNET long-packet buffer; multi-byte fields big-endian):

    0  sender        0xFF host (upper controller) → 0xFE PA-10 controller; swapped in replies
    1  receiver
    2  data pointer  256 − (len(data) + 2): 254 for S/T/E, 252 for A, 210 for C
    3  0xB7          constant required by the controller
    4  sequence      0x00 … 0x7F, then wraps to 0x00; a reply echoes the command's number
    5  type          ASCII: 'S' start control, 'T' brake release, 'C' motion command,
                     'E' stop control, 'A' alarm clear (data: u16 axis number 1…7)
    6… data          zero padding up to 256 bytes

'C' data: 7 × (u16 status, i16 torque, i16 speed) in axis order S1 S2 S3 E1 E2 W1 W2, then u16
communication-CPU flags (44 bytes). Command status bits: 0x0001 brake on, 0x0002 servo power
on, 0x0004 torque mode (else speed mode), 0x0010 stop on another axis' alarm.
Reply data: 7 × (u16 status, i32 angle, i16 speed, i16 torque), then u16 communication-CPU
status (72 bytes; data pointer 182).
Scaling: angle 360/819200 ° per count (0.439453125e-3 °); speed 2e-4 rad/s per count (5000
counts per rad/s); torque 1/4096 of the axis' rated motor torque per count (rated 4.64, 4.64,
2.0, 2.0, 0.29, 0.29, 0.29 N·m for S1 … W2).
Reply status bits: 0x0001 / 0x0002 positive / negative angle limit, 0x4000 uncontrollable,
0x8000 servo power off; bits 0x0FF0 hold an alarm code (SERVO_ALARMS). Comm-CPU status:
0x0001 dead-man on, 0x0002 power-supply temperature, 0x0004 100 V output on, 0x0008 e-stop
switch open, 0x1000 teaching switch, 0x2000 limit switch open, 0x4000 uncontrollable; alarm
code in 0x0FF0 (COMM_ALARMS).

Our additions where the sources are silent: replies to S, T, E and A carry the same 72-byte
status block as 'C' replies (the driver does not require it), and a reply's type byte echoes
the command's type.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from vfd_hal.errors import DeviceFault

PACKET_SIZE = 256
HEADER_SIZE = 6
HOST_ID = 0xFF
CONTROLLER_ID = 0xFE
MAGIC = 0xB7
SEQ_MAX = 0x7F
N_AXES = 7

START, BRAKE_RELEASE, COMMAND, STOP, ALARM_CLEAR = b"S", b"T", b"C", b"E", b"A"
TYPES = {START: "start control", BRAKE_RELEASE: "brake release", COMMAND: "motion command",
         STOP: "stop control", ALARM_CLEAR: "alarm clear"}

DEG_PER_COUNT = 360.0 / 819200.0
RAD_PER_COUNT = np.deg2rad(DEG_PER_COUNT)
RADS_PER_SPEED_COUNT = 2e-4
TORQUE_COUNTS_PER_RATED = 4096.0
RATED_MOTOR_TORQUE = np.array([4.64, 4.64, 2.0, 2.0, 0.29, 0.29, 0.29])

# command status bits
CMD_BRAKE_ON = 0x0001
CMD_POWER_ON = 0x0002
CMD_TORQUE_MODE = 0x0004
CMD_OTHER_AXIS_ALARM_STOP = 0x0010
COMM_CMD_DEADMAN = 0x0008

# reply servo status bits and alarm codes
ST_POS_LIMIT = 0x0001
ST_NEG_LIMIT = 0x0002
ST_UNCONTROLLABLE = 0x4000
ST_POWER_OFF = 0x8000
ALARM_MASK = 0x0FF0
ALARM_POSITION_LIMIT = 0x0080
ALARM_COMM_TIMEOUT = 0x0FF0
SERVO_ALARMS = {
    0x0010: "shared memory anomaly", 0x0020: "EEPROM anomaly", 0x0050: "CPU anomaly",
    0x0060: "velocity deviation anomaly", 0x0070: "resolver deviation anomaly",
    0x0080: "position limit exceeded", 0x0090: "motor torque anomaly", 0x00A0: "IPM anomaly",
    0x00B0: "brake short circuit", 0x00C0: "motor-side resolver short circuit",
    0x00D0: "gear-side resolver short circuit", 0x00E0: "current limit exceeded",
    0x00F0: "velocity limit exceeded", 0x0100: "unknown CPU anomaly",
    0x0110: "e-stop switch closed", 0x0120: "dead-man switch opened",
    0x0130: "limit switch closed", 0x0FF0: "communication timeout",
}
COMM_ALARM_COMM_TIMEOUT = 0x0050
COMM_ALARMS = {
    0x0020: "EEPROM anomaly", 0x0030: "ARCNET initialisation error", 0x0040: "CPU anomaly",
    0x0050: "communication with the upper controller timed out",
    0x0060: "power-supply temperature anomaly", 0x0070: "100 V output anomaly",
    0x0100: "unknown anomaly", 0x0110: "e-stop switch closed",
    0x0120: "dead-man switch opened", 0x0130: "limit switch closed",
}

_CMD = struct.Struct(">" + "Hhh" * N_AXES + "H")
_REPLY = struct.Struct(">" + "Hihh" * N_AXES + "H")
_AXIS = struct.Struct(">H")


class ProtocolError(DeviceFault):
    """A packet is malformed (size, header, type, sequence)."""


@dataclass(frozen=True)
class Packet:
    """One decoded packet: header fields and the data bytes (data pointer applied)."""

    sender: int
    receiver: int
    seq: int
    type: bytes
    data: bytes


@dataclass(frozen=True)
class AxisCommand:
    status: int  # CMD_* bits
    torque: int  # counts
    speed: int  # counts


@dataclass(frozen=True)
class AxisState:
    status: int
    angle: int  # counts
    speed: int  # counts
    torque: int  # counts

    @property
    def alarm(self) -> int:
        return self.status & ALARM_MASK


@dataclass(frozen=True)
class ArmReply:
    """A controller reply: per-axis state and communication-CPU status."""

    axes: tuple[AxisState, ...]
    comm_status: int = 0
    seq: int = 0
    type: bytes = COMMAND

    def angles(self) -> np.ndarray:
        return np.array([a.angle for a in self.axes], dtype=float) * RAD_PER_COUNT

    def speeds(self) -> np.ndarray:
        return np.array([a.speed for a in self.axes], dtype=float) * RADS_PER_SPEED_COUNT

    def motor_torques(self) -> np.ndarray:
        counts = np.array([a.torque for a in self.axes], dtype=float)
        return counts / TORQUE_COUNTS_PER_RATED * RATED_MOTOR_TORQUE

    def alarms(self) -> list[str]:
        """Human-readable alarms of the comm CPU and of every axis (empty when healthy)."""
        from vfd_drivers.pa10.model import JOINT_NAMES

        out = []
        code = self.comm_status & ALARM_MASK
        if code:
            out.append(f"controller alarm 0x{code:04X} "
                       f"({COMM_ALARMS.get(code, 'unknown alarm code')})")
        for i, a in enumerate(self.axes):
            if a.alarm:
                out.append(f"servo {JOINT_NAMES[i]} (axis {i + 1}) alarm 0x{a.alarm:04X} "
                           f"({SERVO_ALARMS.get(a.alarm, 'unknown alarm code')})")
        return out


@dataclass
class Sequencer:
    """The packet sequence counter: 0 … 0x7F, then wraps (as the controller expects)."""

    value: int = field(default=-1)

    def next(self) -> int:
        self.value = 0 if self.value >= SEQ_MAX else self.value + 1
        return self.value


def encode(kind: bytes, seq: int, data: bytes = b"", *, sender: int = HOST_ID,
           receiver: int = CONTROLLER_ID) -> bytes:
    """A 256-byte packet of message type `kind` with `data`."""
    if kind not in TYPES:
        raise ValueError(f"unknown PA-10 message type {kind!r}; types: "
                         + ", ".join(t.decode() for t in TYPES))
    if not 0 <= seq <= SEQ_MAX:
        raise ValueError(f"sequence number {seq} outside 0..0x7F")
    if len(data) > PACKET_SIZE - HEADER_SIZE:
        raise ValueError(f"data of {len(data)} bytes does not fit a 256-byte packet")
    header = bytes((sender, receiver, PACKET_SIZE - (len(data) + 2), MAGIC, seq)) + kind
    return (header + data).ljust(PACKET_SIZE, b"\0")


def decode(raw: bytes) -> Packet:
    """Parse a packet's header; raises ProtocolError (a DeviceFault) when malformed."""
    if len(raw) != PACKET_SIZE:
        raise ProtocolError(f"PA-10 packet of {len(raw)} bytes, expected {PACKET_SIZE}")
    sender, receiver, pointer, magic, seq = raw[:5]
    kind = raw[5:6]
    if magic != MAGIC:
        raise ProtocolError(f"PA-10 packet byte 3 is 0x{magic:02X}, expected 0x{MAGIC:02X}")
    if seq > SEQ_MAX:
        raise ProtocolError(f"PA-10 packet sequence number 0x{seq:02X} > 0x7F")
    if kind not in TYPES:
        raise ProtocolError(f"PA-10 packet of unknown type {kind!r}")
    n = PACKET_SIZE - pointer - 2
    if not 0 <= n <= PACKET_SIZE - HEADER_SIZE:
        raise ProtocolError(f"PA-10 packet data pointer {pointer} is out of range")
    return Packet(sender, receiver, seq, kind, bytes(raw[HEADER_SIZE:HEADER_SIZE + n]))


# -- commands --------------------------------------------------------------------------------
def speed_to_counts(qdot) -> list[int]:
    """Joint speeds (rad/s) to speed counts, saturated to int16."""
    c = np.rint(np.asarray(qdot, dtype=float) / RADS_PER_SPEED_COUNT)
    return [int(x) for x in np.clip(c, -32768, 32767)]


def motion_command(seq: int, qdot, *, brake: bool = False, power: bool = True,
                   comm: int = 0) -> bytes:
    """A 'C' packet commanding joint speeds (rad/s) on all 7 axes."""
    counts = speed_to_counts(qdot)
    if len(counts) != N_AXES:
        raise ValueError(f"expected {N_AXES} joint speeds, got {len(counts)}")
    status = (CMD_BRAKE_ON if brake else 0) | (CMD_POWER_ON if power else 0)
    fields: list[int] = []
    for c in counts:
        fields += [status, 0, c]
    return encode(COMMAND, seq, _CMD.pack(*fields, comm))


def decode_motion_command(pkt: Packet) -> tuple[list[AxisCommand], int]:
    if pkt.type != COMMAND or len(pkt.data) != _CMD.size:
        raise ProtocolError(f"not a motion command: type {pkt.type!r}, {len(pkt.data)} bytes "
                            f"of data (expected {_CMD.size})")
    v = _CMD.unpack(pkt.data)
    return [AxisCommand(*v[3 * i:3 * i + 3]) for i in range(N_AXES)], v[-1]


def alarm_clear(seq: int, axis: int) -> bytes:
    """An 'A' packet clearing the alarm of `axis` (1 … 7)."""
    if not 1 <= axis <= N_AXES:
        raise ValueError(f"axis number {axis} outside 1..7")
    return encode(ALARM_CLEAR, seq, _AXIS.pack(axis))


def decode_alarm_clear(pkt: Packet) -> int:
    if pkt.type != ALARM_CLEAR or len(pkt.data) != _AXIS.size:
        raise ProtocolError(f"not an alarm clear: type {pkt.type!r}, {len(pkt.data)} bytes")
    return _AXIS.unpack(pkt.data)[0]


# -- replies ---------------------------------------------------------------------------------
def encode_reply(kind: bytes, seq: int, axes: list[AxisState], comm_status: int = 0) -> bytes:
    fields: list[int] = []
    for a in axes:
        fields += [a.status, a.angle, a.speed, a.torque]
    return encode(kind, seq, _REPLY.pack(*fields, comm_status), sender=CONTROLLER_ID,
                  receiver=HOST_ID)


def decode_reply(raw: bytes) -> ArmReply | Packet:
    """Decode a controller reply: an ArmReply when it carries the status block."""
    pkt = decode(raw)
    if pkt.sender != CONTROLLER_ID or pkt.receiver != HOST_ID:
        raise ProtocolError(f"PA-10 reply from 0x{pkt.sender:02X} to 0x{pkt.receiver:02X}, "
                            f"expected 0x{CONTROLLER_ID:02X} to 0x{HOST_ID:02X}")
    if len(pkt.data) < _REPLY.size:
        if pkt.type == COMMAND:
            raise ProtocolError(f"PA-10 motion reply with {len(pkt.data)} bytes of data, "
                                f"expected {_REPLY.size}")
        return pkt
    v = _REPLY.unpack(pkt.data[:_REPLY.size])
    axes = tuple(AxisState(*v[4 * i:4 * i + 4]) for i in range(N_AXES))
    return ArmReply(axes, v[-1], pkt.seq, pkt.type)
