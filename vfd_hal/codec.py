"""CDR codec for every payload on the bus, in the layouts of the matching ROS 2 messages.

Wire format: the 4-byte encapsulation header ``00 01 00 00`` (CDR_LE, XCDR1) followed by
the message body in plain little-endian CDR (OMG CDR / DDS-XTypes 1.3 §7.4.3 "XCDR1"):
every primitive is aligned to its own size (float64 to 8) relative to the first byte
*after* the encapsulation header; strings are ``uint32 length`` (bytes + the trailing NUL)
then the bytes and a NUL; sequences are ``uint32 count`` then the elements, aligned to the
element size only when the count is non-zero (as Fast-CDR and rosbags do: an empty
``float64[]`` adds no padding); fixed arrays ``T[n]`` have no count.
``builtin_interfaces/Time`` is ``int32 sec, uint32 nanosec``; ``std_msgs/Header`` is
``Time stamp, string frame_id`` (ROS 2 dropped ``seq``; the bus carries our sequence
number in the zenoh attachment, see `vfd_hal.transport`).

Sources: the ROS 2 message definitions (common_interfaces: geometry_msgs/WrenchStamped,
TwistStamped, PoseStamped, sensor_msgs/JointState, Image, CameraInfo,
RegionOfInterest; std_msgs/Header; builtin_interfaces/Time), the OMG DDS-XTypes 1.3
spec (XCDR1 alignment), eProsima Fast-CDR, and rosbags (Ternaris) whose serializer the
tests use to cross-check the bytes.

Images decode without copying: `Image.data` is a read-only ndarray view on the payload
buffer. The project's own messages (`vfd_msgs/msg/*`) are written as if defined by the
.msg files in `MSG_DEFINITIONS`.

Stamps: our `Header.stamp` is float seconds; it is rounded to the nearest nanosecond and
split into ``sec`` (floor) and ``nanosec`` in [0, 1e9), so negative stamps stay valid.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np

from vfd_hal.errors import VfdError
from vfd_hal.messages import (
    EVENT_KINDS,
    LINE_KINDS,
    SEVERITIES,
    CameraInfo,
    ClockTick,
    DetectionEvent,
    GlrSample,
    LineObservation,
    RunEvent,
)
from vfd_hal.types import (
    CameraIntrinsics,
    Header,
    Image,
    JointState,
    LaserCommand,
    LaserState,
    Pose,
    Twist,
    Wrench,
)

ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR_LE, options 0
_BASE = len(ENCAPSULATION)  # alignment origin: the first byte after the header

_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_V3 = struct.Struct("<3d")
_V6 = struct.Struct("<6d")
_V7 = struct.Struct("<7d")
_F64 = struct.Struct("<d")
_F64x2 = struct.Struct("<2d")
_IMG_HDR = struct.Struct("<II")
_ROI = struct.Struct("<IIIIB")

# Image encodings (sensor_msgs/image_encodings.hpp) → (dtype, channels).
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "mono8": ("u1", 1), "8UC1": ("u1", 1), "rgb8": ("u1", 3), "bgr8": ("u1", 3),
    "8UC3": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4), "8UC4": ("u1", 4),
    "mono16": ("<u2", 1), "16UC1": ("<u2", 1),
}

# The project's own messages, as .msg text (ROS 2 IDL conventions, constants first).
MSG_DEFINITIONS: dict[str, str] = {
    "vfd_msgs/msg/GlrSample": (
        "std_msgs/Header header\n"
        "float64 glr          # GLR statistic\n"
        "float64 jump_time    # estimated jump time (s, NaN if none)\n"
        "float64[] jump       # estimated jump, one entry per force component (N)\n"
        "bool alarm           # glr > threshold\n"
        "float64 threshold\n"),
    "vfd_msgs/msg/LineObservation": (
        "uint8 KIND_DETECTED=0\n"
        "uint8 KIND_TRACKED=1\n"
        "std_msgs/Header header\n"
        "float64[2] p1        # first point (u, v), pixels\n"
        "float64[2] p2        # second point (u, v), pixels\n"
        "uint8 kind\n"
        "bool valid           # false: no line in this frame\n"
        "float64 residual_px  # RMS distance of the fitted points to the line\n"),
    "vfd_msgs/msg/DetectionEvent": (
        "uint8 KIND_FUSED=0\n"
        "uint8 KIND_FORCE_ONLY=1\n"
        "std_msgs/Header header\n"
        "uint8 kind\n"
        "float64 t_s                      # time of the detection (s)\n"
        "float64 glr\n"
        "float64[] jump                   # estimated force jump (N)\n"
        "geometry_msgs/Point position     # tool position, world/base frame (m)\n"
        "float64 distance_px              # contact point to line (px, NaN if none)\n"),
    "vfd_msgs/msg/LaserState": "std_msgs/Header header\nbool on\n",
    "vfd_msgs/msg/LaserCommand": "std_msgs/Header header\nbool on\n",
    "vfd_msgs/msg/RunEvent": (
        "uint8 SEVERITY_INFO=0\n"
        "uint8 SEVERITY_WARNING=1\n"
        "uint8 SEVERITY_FATAL=2   # ends the run with the status named by kind\n"
        "std_msgs/Header header\n"
        "string source            # the reporting node\n"
        "string kind              # e.g. contact, features_lost, protective_stop, node_lost\n"
        "string detail            # a sentence for a person\n"
        "uint8 severity\n"),
    "vfd_msgs/msg/ClockTick": (
        "std_msgs/Header header  # stamp: tick time (s, < 0: stop); frame_id: the node\n"
        "string[] keys           # keys the sender has published on\n"
        "uint32[] counts         # messages put on each of them so far\n"),
}


class CodecError(VfdError):
    """A payload cannot be decoded (or a message cannot be encoded); says which and why."""


# --------------------------------------------------------------------------- writing


class _Writer:
    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION)

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - _BASE) % n
        if pad:
            self.buf += bytes(pad)

    def header(self, h: Header) -> None:
        self.buf += _TIME.pack(*_stamp_parts(h))  # offset 0: always aligned
        self.string(h.frame_id)

    def string(self, s: str) -> None:
        b = s.encode("utf-8")
        self.align(4)
        self.buf += _U32.pack(len(b) + 1)
        self.buf += b
        self.buf += b"\x00"

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += _U32.pack(v)

    def u8(self, v: int) -> None:
        self.buf.append(v)

    def f64(self, v: float) -> None:
        self.align(8)
        self.buf += _F64.pack(v)

    def f64_array(self, a: np.ndarray) -> None:
        """Fixed-size float64[n]: no count."""
        self.align(8)
        self.buf += np.ascontiguousarray(a, dtype="<f8").tobytes()

    def f64_seq(self, a: np.ndarray) -> None:
        self.u32(len(a))
        if len(a):
            self.f64_array(a)

    def bytes_seq(self, data: bytes | memoryview) -> None:
        self.u32(len(data))
        self.buf += data

    def result(self) -> bytes:
        return bytes(self.buf)


# -- the stamped fixed-size messages (WrenchStamped, TwistStamped, PoseStamped): their
# whole layout is one struct per frame_id length, packed and unpacked in one call (the bus's
# 1 kHz path); same bytes as the generic writer (tests cross-check both with rosbags)


@lru_cache(maxsize=128)
def _stamped_layout(frame_len: int, n: int) -> struct.Struct:
    """Encapsulation, Time (sec, nanosec), string length (with NUL), frame, NUL, padding to
    8 relative to the body, `n` float64."""
    pad = -(12 + frame_len + 1) % 8
    return struct.Struct(f"<4siII{frame_len}sx{pad}x{n}d")


def _stamp_parts(h: Header) -> tuple[int, int]:
    stamp = h.stamp
    if not math.isfinite(stamp):
        raise CodecError(f"header.stamp must be finite, got {stamp!r}")
    sec, nsec = divmod(round(stamp * 1e9), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise CodecError(f"header.stamp {stamp!r} s does not fit builtin_interfaces/Time")
    return sec, nsec


def _enc_stamped(h: Header, values: list[float]) -> bytes:
    sec, nsec = _stamp_parts(h)
    frame = h.frame_id.encode("utf-8")
    return _stamped_layout(len(frame), len(values)).pack(
        ENCAPSULATION, sec, nsec, len(frame) + 1, frame, *values)


def _frame_length(payload) -> int | None:
    """The header's frame_id length field (with its NUL) of a CDR little-endian payload,
    or None where the fast readers must leave it to the generic one."""
    if payload[:2] != ENCAPSULATION[:2]:
        return None
    (length,) = _U32.unpack_from(payload, 12)
    return length if 0 < length <= len(payload) else None


def _dec_stamped(payload, n: int) -> tuple[Header, tuple] | None:
    """(header, values) of a well-formed stamped message, or None: then the generic
    reader decodes it, or says exactly what is wrong."""
    try:
        length = _frame_length(payload)
        if length is None:
            return None
        st = _stamped_layout(length - 1, n)
        extra = len(payload) - st.size
        if not 0 <= extra < 8 or payload[15 + length] != 0:
            return None
        _, sec, nsec, _, frame, *values = st.unpack_from(payload)
        if nsec >= 1_000_000_000:
            return None
        return Header(stamp=sec + nsec / 1e9, frame_id=frame.decode("utf-8")), values
    except (struct.error, IndexError, UnicodeDecodeError):
        return None


@lru_cache(maxsize=128)
def _glr_layout(frame_len: int, n: int) -> struct.Struct:
    """GlrSample with `n` ≥ 1 jump components: header as above, glr, jump_time, the count,
    4 bytes to align the doubles, the jump, alarm, 7 bytes to align the threshold."""
    pad = -(12 + frame_len + 1) % 8
    return struct.Struct(f"<4siII{frame_len}sx{pad}x2dI4x{n}dB7xd")


def _dec_glr_fast(payload) -> GlrSample | None:
    """A well-formed GlrSample with a non-empty jump in one unpack, or None (then the
    generic reader decodes it or says what is wrong)."""
    try:
        length = _frame_length(payload)
        if length is None:
            return None
        at = 4 + 12 + length + (-(12 + length) % 8) + 16  # the count
        (n,) = _U32.unpack_from(payload, at)
        if not 0 < n <= (len(payload) - at) // 8:
            return None
        st = _glr_layout(length - 1, n)
        if not 0 <= len(payload) - st.size < 8 or payload[15 + length] != 0:
            return None
        _, sec, nsec, _, frame, glr, jump_time, _, *rest = st.unpack_from(payload)
        alarm, threshold = rest[n], rest[n + 1]
        if nsec >= 1_000_000_000 or alarm > 1:
            return None
        return GlrSample(glr, jump_time, np.array(rest[:n]), alarm == 1, threshold,
                         Header(stamp=sec + nsec / 1e9, frame_id=frame.decode("utf-8")))
    except (struct.error, IndexError, UnicodeDecodeError):
        return None


def _enc_wrench(m: Wrench) -> bytes:
    return _enc_stamped(m.header, m.force.tolist() + m.torque.tolist())


def _enc_twist(m: Twist) -> bytes:
    return _enc_stamped(m.header, m.linear.tolist() + m.angular.tolist())


def _enc_pose(m: Pose) -> bytes:
    return _enc_stamped(m.header, m.position.tolist() + m.orientation.tolist())


def _enc_joint_state(m: JointState) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.u32(len(m.name))
    for n in m.name:
        w.string(n)
    w.f64_seq(m.position)
    w.f64_seq(m.velocity)
    w.f64_seq(m.effort)
    return w.result()


def _enc_image(m: Image) -> bytes:
    data = m.data
    if m.encoding not in IMAGE_ENCODINGS:
        raise CodecError(f"Image.encoding {m.encoding!r} not supported "
                         f"(one of {sorted(IMAGE_ENCODINGS)})")
    dtype, channels = IMAGE_ENCODINGS[m.encoding]
    shape_ok = (data.ndim == 2 and channels == 1) or (
        data.ndim == 3 and data.shape[2] == channels)
    if not shape_ok or data.dtype != np.dtype(dtype):
        raise CodecError(f"Image.data {data.dtype}{data.shape} does not match encoding "
                         f"{m.encoding!r} ({np.dtype(dtype)}, {channels} channel(s))")
    height, width = data.shape[0], data.shape[1]
    step = width * channels * data.itemsize
    w = _Writer()
    w.header(m.header)
    w.align(4)
    w.buf += _IMG_HDR.pack(height, width)
    w.string(m.encoding)
    w.u8(0)  # is_bigendian: we always write little-endian
    w.u32(step)
    # memoryview of a C-contiguous array: appended without an intermediate bytes copy.
    w.bytes_seq(memoryview(np.ascontiguousarray(data)).cast("B"))
    return w.result()


def _enc_camera_info(m: CameraInfo) -> bytes:
    k = m.intrinsics
    w = _Writer()
    w.header(m.header)
    w.align(4)
    w.buf += _IMG_HDR.pack(k.height, k.width)
    w.string("plumb_bob")
    w.f64_seq(np.zeros(5))  # our intrinsics are distortion-free
    w.f64_array(k.matrix().ravel())
    w.f64_array(np.eye(3).ravel())
    w.f64_array(np.array([k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]))
    w.buf += _IMG_HDR.pack(0, 0)  # binning_x, binning_y (aligned: after float64s)
    w.buf += _ROI.pack(0, 0, 0, 0, 0)  # roi: full image, do_rectify false
    return w.result()


def _enc_laser(m: LaserState | LaserCommand) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.u8(1 if m.on else 0)
    return w.result()


def _enc_tick(m: ClockTick) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.u32(len(m.keys))
    for k in m.keys:
        w.string(k)
    w.u32(len(m.counts))
    for c in m.counts:
        w.u32(c)
    return w.result()


def _enc_glr(m: GlrSample) -> bytes:
    n = len(m.jump)
    if n:  # the detector's 1 kHz output: one struct call (same bytes as below, tested)
        sec, nsec = _stamp_parts(m.header)
        frame = m.header.frame_id.encode("utf-8")
        return _glr_layout(len(frame), n).pack(
            ENCAPSULATION, sec, nsec, len(frame) + 1, frame, m.glr, m.jump_time, n, *m.jump,
            1 if m.alarm else 0, m.threshold)
    return _enc_glr_fields(m)


def _enc_glr_fields(m: GlrSample) -> bytes:
    """GlrSample field by field (an empty jump; the reference of the fast path's bytes)."""
    w = _Writer()
    w.header(m.header)
    w.f64(m.glr)
    w.f64(m.jump_time)
    w.f64_seq(m.jump)
    w.u8(1 if m.alarm else 0)
    w.f64(m.threshold)
    return w.result()


def _enc_line(m: LineObservation) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.align(8)
    w.buf += _V3.pack(m.p1[0], m.p1[1], m.p2[0]) + _F64.pack(m.p2[1])
    w.u8(LINE_KINDS.index(m.kind))
    w.u8(1 if m.valid else 0)
    w.f64(m.residual_px)
    return w.result()


def _enc_event(m: DetectionEvent) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.u8(EVENT_KINDS.index(m.kind))
    w.f64(m.t_s)
    w.f64(m.glr)
    w.f64_seq(m.jump)
    w.f64_array(m.position)
    w.f64(m.distance_px)
    return w.result()


def _enc_run_event(m: RunEvent) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.string(m.source)
    w.string(m.kind)
    w.string(m.detail)
    w.u8(SEVERITIES.index(m.severity))
    return w.result()


# --------------------------------------------------------------------------- reading


class _Reader:
    __slots__ = ("mv", "pos", "end", "what")

    def __init__(self, payload: bytes | bytearray | memoryview, what: str) -> None:
        mv = memoryview(payload)
        if mv.ndim != 1 or mv.itemsize != 1:
            mv = mv.cast("B")
        self.mv, self.what, self.end = mv, what, mv.nbytes
        if self.end < _BASE:
            self.fail(f"payload of {self.end} bytes is shorter than the 4-byte CDR header")
        enc = bytes(mv[:2])
        if enc != ENCAPSULATION[:2]:
            kind = "big-endian CDR (00 00)" if enc == b"\x00\x00" else f"{enc.hex(' ')}"
            self.fail(f"unsupported encapsulation {kind}; expected CDR_LE (00 01)")
        self.pos = _BASE

    def fail(self, why: str) -> None:
        raise CodecError(f"{self.what}: {why}")

    def need(self, n: int, field: str) -> None:
        if self.pos + n > self.end:
            self.fail(f"truncated at {field}: need {n} bytes at offset {self.pos - _BASE}, "
                      f"{self.end - self.pos} left")

    def align(self, n: int) -> None:
        self.pos += -(self.pos - _BASE) % n

    def unpack(self, st: struct.Struct, align: int, field: str) -> tuple:
        self.align(align)
        self.need(st.size, field)
        v = st.unpack_from(self.mv, self.pos)
        self.pos += st.size
        return v

    def u32(self, field: str) -> int:
        return self.unpack(_U32, 4, field)[0]

    def u8(self, field: str) -> int:
        self.need(1, field)
        v = self.mv[self.pos]
        self.pos += 1
        return v

    def boolean(self, field: str) -> bool:
        v = self.u8(field)
        if v > 1:
            self.fail(f"{field}: bool byte is {v}, expected 0 or 1")
        return v == 1

    def f64(self, field: str) -> float:
        return self.unpack(_F64, 8, field)[0]

    def string(self, field: str) -> str:
        n = self.u32(f"{field} length")
        if n == 0:  # not written by ROS 2 (which always counts the NUL); accept as ""
            return ""
        self.need(n, field)
        raw = self.mv[self.pos:self.pos + n]
        if raw[n - 1] != 0:
            self.fail(f"{field}: string of length {n} is not NUL-terminated")
        self.pos += n
        try:
            return bytes(raw[:n - 1]).decode("utf-8")
        except UnicodeDecodeError as exc:
            self.fail(f"{field}: not UTF-8 ({exc.reason})")
            raise  # unreachable; keeps type checkers quiet

    def header(self) -> Header:
        sec, nsec = self.unpack(_TIME, 4, "header.stamp")
        if nsec >= 1_000_000_000:
            self.fail(f"header.stamp.nanosec {nsec} >= 1e9")
        return Header(stamp=sec + nsec / 1e9, frame_id=self.string("header.frame_id"))

    def f64_array(self, n: int, field: str) -> np.ndarray:
        self.align(8)
        self.need(8 * n, field)
        a = np.frombuffer(self.mv, dtype="<f8", count=n, offset=self.pos).astype(np.float64)
        self.pos += 8 * n
        return a  # a copy: small, and samples must own their vectors

    def f64_seq(self, field: str) -> np.ndarray:
        n = self.u32(f"{field} count")
        if n == 0:
            return np.zeros(0)
        return self.f64_array(n, field)

    def count(self, field: str, min_elem_size: int) -> int:
        n = self.u32(f"{field} count")
        # Reject absurd counts before allocating anything.
        if n * min_elem_size > self.end - self.pos:
            self.fail(f"{field}: count {n} exceeds the {self.end - self.pos} bytes left")
        return n

    def finish(self) -> None:
        # Serializers may pad the end to 4 or 8 bytes; more than that is a type mismatch.
        if self.end - self.pos >= 8:
            self.fail(f"{self.end - self.pos} unexpected trailing bytes at offset "
                      f"{self.pos - _BASE} (wrong message type?)")


_CLASS_OF: dict[Any, type] = {}  # type name or class → class, filled below (hot path)

def _trusted(cls: type, names: tuple[str, str], cut: int) -> Callable[[Header, list], Any]:
    """A builder of `cls` from a header and its unpacked floats that skips the dataclass's
    shape checks: the layout fixed the lengths, and np.array of floats is float64 already
    (on the 1 kHz path the checks cost as much as the unpack)."""
    a, b = names

    def build(h: Header, v: list) -> Any:
        m = object.__new__(cls)
        setattr(m, a, np.array(v[:cut]))
        setattr(m, b, np.array(v[cut:]))
        m.header = h
        return m

    return build


_FAST_DECODERS: dict[type, tuple[int, Callable[[Header, list], Any]]] = {
    Wrench: (6, _trusted(Wrench, ("force", "torque"), 3)),
    Twist: (6, _trusted(Twist, ("linear", "angular"), 3)),
    Pose: (7, _trusted(Pose, ("position", "orientation"), 3)),
}


def _dec_wrench(r: _Reader) -> Wrench:
    h = r.header()
    v = r.unpack(_V6, 8, "wrench")
    return Wrench(np.array(v[:3]), np.array(v[3:]), h)


def _dec_twist(r: _Reader) -> Twist:
    h = r.header()
    v = r.unpack(_V6, 8, "twist")
    return Twist(np.array(v[:3]), np.array(v[3:]), h)


def _dec_pose(r: _Reader) -> Pose:
    h = r.header()
    v = r.unpack(_V7, 8, "pose")
    return Pose(np.array(v[:3]), np.array(v[3:]), h)


def _dec_joint_state(r: _Reader) -> JointState:
    h = r.header()
    names = [r.string(f"name[{i}]") for i in range(r.count("name", 5))]
    pos, vel, eff = r.f64_seq("position"), r.f64_seq("velocity"), r.f64_seq("effort")
    n = len(names)
    # ROS allows empty velocity/effort ("not reported"); our type wants one per joint.
    vel = vel if len(vel) else np.full(n, np.nan)
    eff = eff if len(eff) else np.full(n, np.nan)
    if not len(pos) == len(vel) == len(eff) == n:
        r.fail(f"{n} names but {len(pos)} positions, {len(vel)} velocities, "
               f"{len(eff)} efforts")
    return JointState(names, pos, vel, eff, h)


def _dec_image(r: _Reader) -> Image:
    h = r.header()
    height, width = r.unpack(_IMG_HDR, 4, "height/width")
    encoding = r.string("encoding")
    big = r.boolean("is_bigendian")
    step = r.u32("step")
    n = r.count("data", 1)
    if encoding not in IMAGE_ENCODINGS:
        r.fail(f"image encoding {encoding!r} not supported")
    dtype, channels = IMAGE_ENCODINGS[encoding]
    dt = np.dtype(dtype)
    if big and dt.itemsize > 1:
        dt = dt.newbyteorder(">")
    row = width * channels * dt.itemsize
    if step < row or n < step * height:
        r.fail(f"image {width}x{height} {encoding}: step {step} (row needs {row}) and "
               f"{n} data bytes (need {step * height}) do not match")
    r.need(n, "data")
    shape: tuple[int, ...] = (height, width) if channels == 1 else (height, width, channels)
    strides = (step, dt.itemsize) if channels == 1 else (step, channels * dt.itemsize,
                                                          dt.itemsize)
    # The zero-copy view: an ndarray over the payload buffer itself (row padding via strides).
    data = np.ndarray(shape, dtype=dt, buffer=r.mv, offset=r.pos, strides=strides)
    r.pos += n
    return Image(data=data, encoding=encoding, intrinsics=None, header=h)


def _dec_camera_info(r: _Reader) -> CameraInfo:
    h = r.header()
    height, width = r.unpack(_IMG_HDR, 4, "height/width")
    r.string("distortion_model")
    r.f64_seq("d")
    k = r.f64_array(9, "k")
    r.f64_array(9, "r")
    r.f64_array(12, "p")
    r.unpack(_IMG_HDR, 4, "binning")
    r.unpack(_ROI, 4, "roi")
    intr = CameraIntrinsics(width=width, height=height, fx=float(k[0]), fy=float(k[4]),
                            cx=float(k[2]), cy=float(k[5]))
    return CameraInfo(intr, h)


def _dec_laser_state(r: _Reader) -> LaserState:
    h = r.header()
    return LaserState(r.boolean("on"), h)


def _dec_laser_command(r: _Reader) -> LaserCommand:
    h = r.header()
    return LaserCommand(r.boolean("on"), h)


def _dec_tick(r: _Reader) -> ClockTick:
    h = r.header()
    keys = [r.string("keys[]") for _ in range(r.count("keys", 4))]
    counts = [r.u32("counts[]") for _ in range(r.count("counts", 4))]
    try:
        return ClockTick(h, keys, counts)
    except ValueError as exc:
        r.fail(str(exc))
        raise


def _dec_glr(r: _Reader) -> GlrSample:
    h = r.header()
    glr, jump_time = r.f64("glr"), r.f64("jump_time")
    jump = r.f64_seq("jump")
    alarm = r.boolean("alarm")
    return GlrSample(glr, jump_time, jump, alarm, r.f64("threshold"), h)


def _dec_line(r: _Reader) -> LineObservation:
    h = r.header()
    p = r.f64_array(4, "p1/p2")
    kind = r.u8("kind")
    if kind >= len(LINE_KINDS):
        r.fail(f"kind {kind} unknown (0 detected, 1 tracked)")
    valid = r.boolean("valid")
    return LineObservation(p[:2], p[2:], LINE_KINDS[kind], valid, r.f64("residual_px"),  # type: ignore[arg-type]
                           h)


def _dec_event(r: _Reader) -> DetectionEvent:
    h = r.header()
    kind = r.u8("kind")
    if kind >= len(EVENT_KINDS):
        r.fail(f"kind {kind} unknown (0 fused, 1 force_only)")
    t_s, glr = r.f64("t_s"), r.f64("glr")
    jump = r.f64_seq("jump")
    position = r.f64_array(3, "position")
    return DetectionEvent(EVENT_KINDS[kind], t_s, glr, jump, position,  # type: ignore[arg-type]
                          r.f64("distance_px"), h)


def _dec_run_event(r: _Reader) -> RunEvent:
    h = r.header()
    source, kind, detail = r.string("source"), r.string("kind"), r.string("detail")
    sev = r.u8("severity")
    if sev >= len(SEVERITIES):
        r.fail(f"severity {sev} unknown (0 info, 1 warning, 2 fatal)")
    return RunEvent(source, kind, detail, SEVERITIES[sev], h)


# --------------------------------------------------------------------------- registry

_CODECS: dict[str, tuple[type, Callable[[Any], bytes], Callable[[_Reader], Any]]] = {
    "geometry_msgs/msg/WrenchStamped": (Wrench, _enc_wrench, _dec_wrench),
    "geometry_msgs/msg/TwistStamped": (Twist, _enc_twist, _dec_twist),
    "geometry_msgs/msg/PoseStamped": (Pose, _enc_pose, _dec_pose),
    "sensor_msgs/msg/JointState": (JointState, _enc_joint_state, _dec_joint_state),
    "sensor_msgs/msg/Image": (Image, _enc_image, _dec_image),
    "sensor_msgs/msg/CameraInfo": (CameraInfo, _enc_camera_info, _dec_camera_info),
    "vfd_msgs/msg/LaserState": (LaserState, _enc_laser, _dec_laser_state),
    "vfd_msgs/msg/LaserCommand": (LaserCommand, _enc_laser, _dec_laser_command),
    "vfd_msgs/msg/GlrSample": (GlrSample, _enc_glr, _dec_glr),
    "vfd_msgs/msg/LineObservation": (LineObservation, _enc_line, _dec_line),
    "vfd_msgs/msg/DetectionEvent": (DetectionEvent, _enc_event, _dec_event),
    "vfd_msgs/msg/ClockTick": (ClockTick, _enc_tick, _dec_tick),
    "vfd_msgs/msg/RunEvent": (RunEvent, _enc_run_event, _dec_run_event),
}

#: Wire type name ↔ Python class.
MESSAGE_TYPES: dict[str, type] = {name: c[0] for name, c in _CODECS.items()}
_CLASS_OF.update(MESSAGE_TYPES)
_CLASS_OF.update({c: c for c in MESSAGE_TYPES.values()})
TYPE_NAMES: dict[type, str] = {cls: name for name, cls in MESSAGE_TYPES.items()}
_ENCODERS: dict[type, Callable[[Any], bytes]] = {c[0]: c[1] for c in _CODECS.values()}
_DECODERS: dict[type, tuple[str, Callable[[_Reader], Any]]] = {
    c[0]: (name, c[2]) for name, c in _CODECS.items()}


def type_name(msg_type: type | str) -> str:
    """The wire type name of a message class (or a name, checked)."""
    if isinstance(msg_type, str):
        if msg_type not in MESSAGE_TYPES:
            raise CodecError(f"unknown message type {msg_type!r} "
                             f"(known: {', '.join(MESSAGE_TYPES)})")
        return msg_type
    try:
        return TYPE_NAMES[msg_type]
    except KeyError:
        raise CodecError(f"no wire format for {msg_type!r}") from None


def message_class(msg_type: type | str) -> type:
    """The Python class for a wire type name (or a class, checked)."""
    return MESSAGE_TYPES[type_name(msg_type)]


# Fields that must be finite for a message to be acted on (device streams and commands;
# the detector's own messages use NaN for "none").
_FINITE_FIELDS: dict[type, tuple[str, ...]] = {
    Wrench: ("force", "torque"), Twist: ("linear", "angular"),
    Pose: ("position", "orientation"), JointState: ("position",),
}


def nonfinite_fields(msg: Any) -> list[str]:
    """The fields of `msg` that hold NaN or Inf where a number is required."""
    bad = [f for f in _FINITE_FIELDS.get(type(msg), ())
           if not np.isfinite(getattr(msg, f)).all()]
    if isinstance(msg, CameraInfo):
        k = msg.intrinsics
        if not all(math.isfinite(v) for v in (k.fx, k.fy, k.cx, k.cy)):
            bad.append("intrinsics")
    return bad


def encode(msg: Any) -> bytes:
    """Serialize a message to CDR bytes (with the encapsulation header)."""
    enc = _ENCODERS.get(type(msg))
    if enc is None:
        raise CodecError(f"no wire format for {type(msg).__name__}")
    try:
        return enc(msg)
    except CodecError:
        raise
    except (struct.error, ValueError, TypeError, IndexError, AttributeError) as exc:
        raise CodecError(f"cannot encode {type(msg).__name__}: {exc}") from exc


def decode_checked(msg_type: type | str,
                   payload: bytes | bytearray | memoryview) -> tuple[Any, list[str]]:
    """`decode(msg_type, payload)` and `nonfinite_fields` of the result, in one pass where
    the fast readers apply: every float of a Wrench, Twist or Pose must be finite, and their
    sum is finite exactly when each term is (but for an overflow, which the exact check
    then clears)."""
    msg, values = _decode(_CLASS_OF.get(msg_type) or message_class(msg_type), payload)
    if values is not None and math.isfinite(sum(values)):
        return msg, []
    return msg, nonfinite_fields(msg)


def decode(msg_type: type | str, payload: bytes | bytearray | memoryview) -> Any:
    """Deserialize CDR bytes into a message of `msg_type` (class or wire type name).

    Raises `CodecError` (and nothing else) on a malformed payload. An `Image`'s data is a
    view on `payload`, which must therefore stay alive and unmodified while it is used.
    """
    return _decode(_CLASS_OF.get(msg_type) or message_class(msg_type), payload)[0]


def _decode(cls: type, payload) -> tuple[Any, list | None]:
    """The message, and the floats of the one-struct stamped reader where it applied (every
    float of the message: Wrench, Twist, Pose), else None."""
    fast = _FAST_DECODERS.get(cls)
    if fast is not None:
        got = _dec_stamped(payload, fast[0])
        if got is not None:
            return fast[1](*got), got[1]
    elif cls is GlrSample:
        glr = _dec_glr_fast(payload)
        if glr is not None:
            return glr, None
    name, dec = _DECODERS[cls]
    try:
        r = _Reader(payload, name)
        msg = dec(r)
        r.finish()
        return msg, None
    except CodecError:
        raise
    except (struct.error, ValueError, TypeError, IndexError, OverflowError) as exc:
        raise CodecError(f"{name}: malformed payload: {exc}") from exc
