"""PA-10 servo controller ARCNET packets: encode and decode (pure, no I/O).

Sources:

* The open-source PA-10 ARCNET driver `mhipa10arc` by J.D. Yamokoski (naderman/orca-robotics,
  src/hydrodrivers/hydromhipa10arcnet/, LGPL): message.h / message.cpp (header, command
  layouts and lengths, data pointer values, sequence counter, the torque field), response.h
  (reply layout), mhidefs.h (status and alarm bits), unitconverter.cpp and
  hydrointerfaces/mhipa10.cpp (scaling, rated motor torques), arcnetio.cpp (a packet
  socket on the ARCNET device that sends `Message::length()` bytes and reads up to 256),
  driver.cpp (the exchange, start-up and shut-down sequences) and doc.dox.
* Linux's ARCNET raw mode (torvalds/linux drivers/net/arcnet/arc-rawmode.c, arcnet.c,
  include/uapi/linux/if_arcnet.h): a frame handed to or from a packet socket is the 4-byte
  hard header (source, destination, offset[2]) followed by the payload. For a short packet
  (payload ≤ 253 bytes) the kernel sets offset[0] = 256 − payload length on transmit
  (prepare_tx) and computes the payload length from it on receive (arcnet_rx); offset[1]
  is not sent in a short packet and arrives as whatever the card's buffer held. The first
  payload byte selects the kernel's encapsulation (arcnet_send_packet: `soft->proto`), which
  is why the sequence number stays in 0…0x7F, below the protocol IDs of rfc1201/rfc1051.

Frame (what a packet socket carries; the UDP link carries the same bytes):

    0  source        host 0xFF → controller 0xFE; swapped in replies (on ARCNET the card
                     writes its own node ID here)
    1  destination
    2  offset[0]     256 − (payload length): 254 for S/T/E, 252 for A, 210 for C, 182 for
                     the 72-byte reply (mhipa10arc's "data pointer")
    3  offset[1]     0xB7 in commands, as mhipa10arc writes it ("no idea why"): not part of
                     a short packet on the wire; in replies undefined, never checked
    4  sequence      0x00 … 0x7F, then wraps to 0x00; a reply echoes the command's number
    5  type          ASCII: 'S' start control, 'T' brake release, 'C' motion command,
                     'E' stop control, 'A' alarm clear (data: u16 axis number 1…7)
    6… data          multi-byte fields big-endian

Sizes: 6 bytes for S/T/E, 8 for A, 50 for C; a 'C' reply is 78 bytes.

'C' data: 7 × (u16 status, i16 torque, i16 speed) in axis order S1 S2 S3 E1 E2 W1 W2, then u16
communication-CPU flags (44 bytes). Command status bits: 0x0001 brake on, 0x0002 servo power
on, 0x0004 torque mode (else speed mode), 0x0010 stop on another axis' alarm. mhipa10arc
writes the command value into both the torque and the speed field whatever the mode; so
does `motion_command` (the controller reads the field the mode bit selects).
Reply data: 7 × (u16 status, i32 angle, i16 speed, i16 torque), then u16 communication-CPU
status (72 bytes).
Scaling: angle 360/819200 ° per count (0.439453125e-3 °); speed 2e-4 rad/s per count (5000
counts per rad/s); torque 1/4096 of the axis' rated motor torque per count (rated 4.64, 4.64,
2.0, 2.0, 0.29, 0.29, 0.29 N·m for S1 … W2).
Reply status bits: 0x0001 / 0x0002 positive / negative angle limit, 0x4000 uncontrollable,
0x8000 servo power off; bits 0x0FF0 hold an alarm code (SERVO_ALARMS). Comm-CPU status:
0x0001 dead-man on, 0x0002 power-supply temperature, 0x0004 100 V output on, 0x0008 e-stop
switch open, 0x1000 teaching switch, 0x2000 limit switch open, 0x4000 uncontrollable; alarm
code in 0x0FF0 (COMM_ALARMS).

Where the sources are silent: replies to S, T, E and A are matched by their sequence number
only (as mhipa10arc does); this project's emulator gives them the same 72-byte status block
as 'C' replies and the command's type byte, and the driver does not require either.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from vfd_hal.errors import DeviceFault

HARD_HEADER = 4  # ARCNET hard header: source, destination, offset[0], offset[1]
HEADER_SIZE = 6  # hard header + sequence + type
SHORT_PAYLOAD_MAX = 253  # ARCNET short packet (MTU in arcdevice.h)
HOST_ID = 0xFF
CONTROLLER_ID = 0xFE
HOST_OFFSET1 = 0xB7  # what mhipa10arc writes into offset[1]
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
REPLY_DATA_SIZE = _REPLY.size  # 72
REPLY_SIZE = HEADER_SIZE + REPLY_DATA_SIZE  # 78
COMMAND_SIZE = HEADER_SIZE + _CMD.size  # 50


class ProtocolError(DeviceFault):
    """A packet is malformed (size, header, type, sequence)."""


@dataclass(frozen=True)
class Packet:
    """One decoded frame: hard-header fields, sequence, type and the data bytes."""

    sender: int
    receiver: int
    seq: int
    type: bytes
    data: bytes
    offset1: int = 0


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

    def implausible_angles(self, lower, upper, margin: float) -> list[str]:
        """Axes whose reported angle lies beyond a joint limit by more than `margin` rad
        (the controller stops every axis at its limit, so such a reply is corrupt)."""
        from vfd_drivers.pa10.model import JOINT_NAMES

        q = self.angles()
        bad = np.flatnonzero((q < np.asarray(lower) - margin) | (q > np.asarray(upper) + margin))
        return [f"{JOINT_NAMES[i]} (axis {i + 1}) at {np.rad2deg(q[i]):.1f}° outside "
                f"[{np.rad2deg(lower[i]):.1f}°, {np.rad2deg(upper[i]):.1f}°]" for i in bad]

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
           receiver: int = CONTROLLER_ID, offset1: int = HOST_OFFSET1) -> bytes:
    """The frame of message type `kind` with `data`: 4-byte hard header + payload."""
    if kind not in TYPES:
        raise ValueError(f"unknown PA-10 message type {kind!r}; types: "
                         + ", ".join(t.decode() for t in TYPES))
    if not 0 <= seq <= SEQ_MAX:
        raise ValueError(f"sequence number {seq} outside 0..0x7F")
    length = 2 + len(data)
    if length > SHORT_PAYLOAD_MAX:
        raise ValueError(f"data of {len(data)} bytes does not fit a short ARCNET packet")
    return bytes((sender, receiver, 256 - length, offset1, seq)) + kind + data


def decode(raw: bytes, *, check_type: bool = True) -> Packet:
    """Parse a frame; raises ProtocolError (a DeviceFault) when malformed.

    The payload length must agree with offset[0] (the kernel computes it from there). With
    `check_type=False` (replies) any type byte and sequence number are accepted: the caller
    matches replies by sequence number.
    """
    if len(raw) < HEADER_SIZE:
        raise ProtocolError(f"PA-10 frame of {len(raw)} bytes, shorter than its "
                            f"{HEADER_SIZE}-byte header")
    sender, receiver, offset0, offset1, seq = raw[:5]
    kind = bytes(raw[5:6])
    payload = len(raw) - HARD_HEADER
    expected = 256 - offset0 if offset0 else 512 - offset1
    if expected != payload:
        raise ProtocolError(f"PA-10 frame of {len(raw)} bytes: its offset byte {offset0} "
                            f"announces {expected} payload bytes, it has {payload}")
    if check_type:
        if seq > SEQ_MAX:
            raise ProtocolError(f"PA-10 packet sequence number 0x{seq:02X} > 0x7F")
        if kind not in TYPES:
            raise ProtocolError(f"PA-10 packet of unknown type {kind!r}")
    return Packet(sender, receiver, seq, kind, bytes(raw[HEADER_SIZE:]), offset1)


# -- commands --------------------------------------------------------------------------------
def speed_to_counts(qdot) -> list[int]:
    """Joint speeds (rad/s) to speed counts, saturated to int16."""
    c = np.rint(np.asarray(qdot, dtype=float) / RADS_PER_SPEED_COUNT)
    return [int(x) for x in np.clip(c, -32768, 32767)]


def motion_command(seq: int, qdot, *, brake: bool = False, power: bool = True,
                   comm: int = 0) -> bytes:
    """A 'C' packet commanding joint speeds (rad/s) on all 7 axes (speed mode).

    The torque field carries the same count as the speed field, as mhipa10arc's
    MotionCommandFactory::writeMessage writes it.
    """
    counts = speed_to_counts(qdot)
    if len(counts) != N_AXES:
        raise ValueError(f"expected {N_AXES} joint speeds, got {len(counts)}")
    status = (CMD_BRAKE_ON if brake else 0) | (CMD_POWER_ON if power else 0)
    fields: list[int] = []
    for c in counts:
        fields += [status, c, c]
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
def encode_reply(kind: bytes, seq: int, axes: list[AxisState], comm_status: int = 0, *,
                 receiver: int = HOST_ID, offset1: int = 0) -> bytes:
    """A controller reply carrying the 72-byte status block (the emulator's side)."""
    fields: list[int] = []
    for a in axes:
        fields += [a.status, a.angle, a.speed, a.torque]
    return encode(kind, seq, _REPLY.pack(*fields, comm_status), sender=CONTROLLER_ID,
                  receiver=receiver, offset1=offset1)


def decode_reply(raw: bytes, *, controller: int = CONTROLLER_ID,
                 host: int = HOST_ID) -> ArmReply | Packet:
    """Decode a controller reply: an ArmReply when it carries the status block.

    Any type byte and sequence number are accepted (matching is the caller's); a reply
    whose type is 'C' must carry the 72-byte block.
    """
    pkt = decode(raw, check_type=False)
    if pkt.sender != controller or pkt.receiver != host:
        raise ProtocolError(f"PA-10 reply from 0x{pkt.sender:02X} to 0x{pkt.receiver:02X}, "
                            f"expected 0x{controller:02X} to 0x{host:02X}")
    if len(pkt.data) < _REPLY.size:
        if pkt.type == COMMAND:
            raise ProtocolError(f"PA-10 motion reply with {len(pkt.data)} bytes of data, "
                                f"expected {_REPLY.size}")
        return pkt
    v = _REPLY.unpack(pkt.data[:_REPLY.size])
    axes = tuple(AxisState(*v[4 * i:4 * i + 4]) for i in range(N_AXES))
    return ArmReply(axes, v[-1], pkt.seq, pkt.type)
