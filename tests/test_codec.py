"""CDR codec: round trips, hand-computed byte vectors, rosbags cross-check, zero-copy, errors."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from vfd_hal import codec
from vfd_hal.codec import CodecError, decode, encode
from vfd_hal.errors import VfdError
from vfd_hal.messages import (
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

RNG = np.random.default_rng(1234)


def _samples() -> list:
    """One message of every registered type, with awkward values (negative stamps, NaN)."""
    h = Header
    img = RNG.integers(0, 256, size=(5, 7), dtype=np.uint8)
    return [
        Wrench(RNG.normal(size=3), RNG.normal(size=3), h(1234.567890123, 0, "ft_sensor")),
        Twist(RNG.normal(size=3), RNG.normal(size=3), h(-0.25, 0, "tool")),
        Pose(RNG.normal(size=3), np.array([0.0, 0.0, math.sin(0.3), math.cos(0.3)]),
             h(7.000000001, 0, "base")),
        JointState([f"j{i}" for i in range(1, 8)], RNG.normal(size=7), RNG.normal(size=7),
                   RNG.normal(size=7), h(3.5, 0, "")),
        Image(img, "mono8", None, h(0.01, 0, "camera")),
        Image(RNG.integers(0, 256, size=(3, 4, 3), dtype=np.uint8), "bgr8", None, h(2.0)),
        Image(RNG.integers(0, 65535, size=(2, 3), dtype=np.uint16), "mono16", None, h(2.0)),
        CameraInfo(CameraIntrinsics(320, 240, 400.5, 401.25, 160.1, 119.9), h(9.0, 0, "cam")),
        LaserState(True, h(1.0, 0, "laser")),
        LaserCommand(False, h(1.1)),
        GlrSample(1500.25, 12.345, RNG.normal(size=3), True, 1000.0, h(12.4, 0, "ft")),
        GlrSample(0.0, float("nan"), np.zeros(0), False, 1000.0, h(0.0)),
        LineObservation(np.array([10.5, 20.25]), np.array([300.0, 200.125]), "tracked", True,
                        0.75, h(5.0, 0, "camera")),
        LineObservation(np.zeros(2), np.zeros(2), "detected", False, float("nan"), h(5.01)),
        DetectionEvent("fused", 14.2, 2000.5, RNG.normal(size=3), np.array([0.1, -0.2, 0.3]),
                       3.5, h(14.2, 0, "base")),
        DetectionEvent("force_only", 1.0, 1001.0, np.zeros(0), np.zeros(3),
                       float("nan"), h(1.0)),
        ClockTick(h(0.123, 0, "detector")),
        ClockTick(h(2.5, 0, "controller"), ["vfd/c/ft/wrench", "vfd/c/camera/image"], [2501, 251]),
        RunEvent("controller", "contact", "reached 9.8 N at the path start", "info",
                 h(0.75, 0, "")),
        RunEvent("supervisor", "node_lost", "node arm: liveliness token gone", "fatal", h(3.0)),
    ]


def _assert_same(a, b) -> None:
    """Field-wise equality: arrays exact (NaN == NaN), stamps to 1 ns."""
    assert type(a) is type(b)
    for f in type(a).__slots__:
        x, y = getattr(a, f), getattr(b, f)
        if f == "header":
            assert abs(x.stamp - y.stamp) <= 1e-9
            assert x.frame_id == y.frame_id
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y)
        else:
            assert x == y, f


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_round_trip_every_type(msg) -> None:
    payload = encode(msg)
    assert payload[:4] == b"\x00\x01\x00\x00"
    out = decode(type(msg), payload)
    _assert_same(msg, out)
    # By wire name too, and from a memoryview.
    out2 = decode(codec.type_name(type(msg)), memoryview(payload))
    _assert_same(msg, out2)


def test_registry_covers_every_sample_type_both_ways() -> None:
    names = {codec.type_name(type(m)) for m in _samples()}
    assert names == set(codec.MESSAGE_TYPES)
    for name, cls in codec.MESSAGE_TYPES.items():
        assert codec.TYPE_NAMES[cls] == name
    assert codec.MESSAGE_TYPES["geometry_msgs/msg/WrenchStamped"] is Wrench
    assert codec.MESSAGE_TYPES["sensor_msgs/msg/Image"] is Image


@pytest.mark.parametrize("stamp,sec,nsec", [
    (0.0, 0, 0), (1.5, 1, 500_000_000), (1.999999999, 1, 999_999_999),
    (1.9999999999, 2, 0),  # rounds up and carries into sec
    (-0.25, -1, 750_000_000), (1234.567890123, 1234, 567_890_123),
])
def test_stamp_split_into_sec_nanosec(stamp, sec, nsec) -> None:
    payload = encode(LaserState(True, Header(stamp)))
    assert struct.unpack_from("<iI", payload, 4) == (sec, nsec)
    assert abs(decode(LaserState, payload).header.stamp - stamp) <= 1e-9


def test_wrench_stamped_bytes_by_hand() -> None:
    msg = Wrench(np.array([1.0, -2.0, 0.5]), np.array([0.25, 0.0, -8.0]),
                 Header(1.5, 9, "ft"))
    expected = bytes.fromhex(
        "00010000"          # encapsulation CDR_LE
        "01000000"          # stamp.sec = 1                 (offset 0)
        "0065cd1d"          # stamp.nanosec = 500000000     (offset 4)
        "03000000"          # frame_id length 3 ("ft" + NUL) (offset 8)
        "667400"            # "ft\0"                        (offset 12..14)
        "00"                # pad to 8 for float64          (offset 15)
        "000000000000f03f"  # force.x = 1.0                 (offset 16)
        "00000000000000c0"  # force.y = -2.0
        "000000000000e03f"  # force.z = 0.5
        "000000000000d03f"  # torque.x = 0.25
        "0000000000000000"  # torque.y = 0.0
        "00000000000020c0"  # torque.z = -8.0
    )
    assert encode(msg) == expected
    out = decode(Wrench, expected)
    assert out.force.tolist() == [1.0, -2.0, 0.5] and out.torque.tolist() == [0.25, 0.0, -8.0]
    assert out.header.stamp == 1.5 and out.header.frame_id == "ft"


def test_joint_state_bytes_by_hand() -> None:
    msg = JointState(["j1", "j2"], np.array([0.5, -1.0]), np.array([0.0, 3.0]),
                     np.array([1.5, 2.0]), Header(2.25, 0, ""))
    expected = bytes.fromhex(
        "00010000"
        "02000000" "80b2e60e"    # stamp 2 s, 250000000 ns          (0..7)
        "01000000" "00"          # frame_id "" = length 1, NUL      (8..12)
        "000000"                 # pad to 4                         (13..15)
        "02000000"               # name count 2                     (16)
        "03000000" "6a3100" "00"  # "j1\0" + pad                    (20..27)
        "03000000" "6a3200" "00"  # "j2\0" + pad                    (28..35)
        "02000000"               # position count 2                 (36)
        "000000000000e03f" "000000000000f0bf"  # 0.5, -1.0 at 40 (8-aligned)
        "02000000" "00000000"    # velocity count 2 (56), pad to 64
        "0000000000000000" "0000000000000840"  # 0.0, 3.0
        "02000000" "00000000"    # effort count 2 (80), pad to 88
        "000000000000f83f" "0000000000000040"  # 1.5, 2.0
    )
    assert encode(msg) == expected
    _assert_same(msg, decode(JointState, expected))


def test_joint_state_empty_sequences_add_no_padding() -> None:
    # ROS 2 allows empty velocity/effort; an empty float64[] is just its count (no pad to 8).
    payload = bytes.fromhex(
        "00010000" "00000000" "00000000" "01000000" "00" "000000"
        "01000000" "02000000" "6100" "0000"   # one name "a" (16..27)
        "01000000" "000000000000f03f"  # position [1.0]: count at 28, data at 32 (no pad)
        "00000000"                             # velocity count 0 (40)
        "00000000"                             # effort count 0 (44)
    )
    out = decode(JointState, payload)
    assert out.name == ["a"] and out.position.tolist() == [1.0]
    assert np.isnan(out.velocity).all() and np.isnan(out.effort).all()


def test_decoded_image_is_a_view_on_the_payload() -> None:
    img = Image(np.arange(240 * 320, dtype=np.uint32).astype(np.uint8).reshape(240, 320))
    payload = encode(img)
    out = decode(Image, payload)
    whole = np.frombuffer(payload, dtype=np.uint8)
    assert np.shares_memory(out.data, whole)
    assert not out.data.flags.writeable
    np.testing.assert_array_equal(out.data, img.data)
    # The pixels sit at the end of the payload: the view starts len(data) bytes from the end.
    start = out.data.__array_interface__["data"][0] - whole.__array_interface__["data"][0]
    assert start == len(payload) - 240 * 320
    # Also from a memoryview of a bytearray (what a receiver may hold).
    buf = bytearray(payload)
    out2 = decode(Image, memoryview(buf))
    buf[-1] ^= 0xFF  # changing the buffer changes the decoded image: no copy was made
    assert out2.data[-1, -1] == img.data[-1, -1] ^ 0xFF


def test_image_row_padding_decodes_through_strides() -> None:
    # A 2x3 mono8 image with step 4 (one pad byte per row), built by hand.
    body = bytearray(encode(Image(np.zeros((2, 3), np.uint8))))
    # Re-write step and data for a padded layout: locate step (4 bytes before the count).
    n_off = len(body) - 6 - 4
    step_off = n_off - 4
    struct.pack_into("<I", body, step_off, 4)
    body = body[:n_off] + struct.pack("<I", 8) + bytes([1, 2, 3, 99, 4, 5, 6, 99])
    out = decode(Image, bytes(body))
    assert out.data.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert out.data.strides == (4, 1)


def test_own_layouts_are_those_of_their_msg_definitions() -> None:
    # GlrSample: header, glr, jump_time, jump[] (count + aligned data), alarm, threshold.
    msg = GlrSample(2.0, 3.0, np.array([4.0]), True, 1000.0, Header(0.0, 0, ""))
    expected = bytes.fromhex(
        "00010000" "00000000" "00000000" "01000000" "00" "000000"  # header (0..15)
        "0000000000000040"                                       # glr 2.0 (16)
        "0000000000000840"                                       # jump_time 3.0 (24)
        "01000000" "00000000" "0000000000001040"                 # jump [4.0] (32, 40)
        "01" "00000000000000"                                    # alarm (48), pad
        "0000000000408f40"                                       # threshold 1000 (56)
    )
    assert encode(msg) == expected


def _rosbags_store():
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in codec.MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _to_rosbags(store, msg):
    T = store.types
    H = T["std_msgs/msg/Header"]
    Time = T["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(round(msg.header.stamp * 1e9), 1_000_000_000)
    hdr = H(stamp=Time(sec=sec, nanosec=nsec), frame_id=msg.header.frame_id)
    V3 = T["geometry_msgs/msg/Vector3"]
    if isinstance(msg, Wrench):
        w = T["geometry_msgs/msg/Wrench"](force=V3(*msg.force), torque=V3(*msg.torque))
        return T["geometry_msgs/msg/WrenchStamped"](header=hdr, wrench=w)
    if isinstance(msg, Twist):
        tw = T["geometry_msgs/msg/Twist"](linear=V3(*msg.linear), angular=V3(*msg.angular))
        return T["geometry_msgs/msg/TwistStamped"](header=hdr, twist=tw)
    if isinstance(msg, Pose):
        p = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*msg.position),
                                        orientation=T["geometry_msgs/msg/Quaternion"](
                                            *msg.orientation))
        return T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=p)
    if isinstance(msg, JointState):
        return T["sensor_msgs/msg/JointState"](header=hdr, name=msg.name,
                                               position=msg.position, velocity=msg.velocity,
                                               effort=msg.effort)
    if isinstance(msg, Image):
        d = msg.data
        step = d.shape[1] * (d.shape[2] if d.ndim == 3 else 1) * d.itemsize
        return T["sensor_msgs/msg/Image"](header=hdr, height=d.shape[0], width=d.shape[1],
                                          encoding=msg.encoding, is_bigendian=0, step=step,
                                          data=np.frombuffer(d.tobytes(), np.uint8))
    if isinstance(msg, CameraInfo):
        k = msg.intrinsics
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
        p = [k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0]
        return T["sensor_msgs/msg/CameraInfo"](
            header=hdr, height=k.height, width=k.width, distortion_model="plumb_bob",
            d=np.zeros(5), k=k.matrix().ravel(), r=np.eye(3).ravel(),
            p=np.array(p, dtype=np.float64), binning_x=0, binning_y=0, roi=roi)
    if isinstance(msg, LaserState | LaserCommand):
        return T[codec.type_name(type(msg))](header=hdr, on=msg.on)
    if isinstance(msg, GlrSample):
        return T["vfd_msgs/msg/GlrSample"](header=hdr, glr=msg.glr, jump_time=msg.jump_time,
                                           jump=msg.jump, alarm=msg.alarm,
                                           threshold=msg.threshold)
    if isinstance(msg, LineObservation):
        return T["vfd_msgs/msg/LineObservation"](
            header=hdr, p1=msg.p1, p2=msg.p2, kind=("detected", "tracked").index(msg.kind),
            valid=msg.valid, residual_px=msg.residual_px)
    if isinstance(msg, DetectionEvent):
        return T["vfd_msgs/msg/DetectionEvent"](
            header=hdr, kind=("fused", "force_only").index(msg.kind), t_s=msg.t_s,
            glr=msg.glr, jump=msg.jump,
            position=T["geometry_msgs/msg/Point"](*msg.position),
            distance_px=msg.distance_px)
    if isinstance(msg, ClockTick):
        return T["vfd_msgs/msg/ClockTick"](header=hdr, keys=msg.keys,
                                           counts=np.array(msg.counts, dtype=np.uint32))
    if isinstance(msg, RunEvent):
        return T["vfd_msgs/msg/RunEvent"](header=hdr, source=msg.source, kind=msg.kind,
                                          detail=msg.detail,
                                          severity=("info", "warning", "fatal").index(
                                              msg.severity))
    raise AssertionError(type(msg))


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_bytes_match_rosbags_serializer(msg) -> None:
    store = _rosbags_store()
    name = codec.type_name(type(msg))
    theirs = bytes(store.serialize_cdr(_to_rosbags(store, msg), name))
    assert encode(msg) == theirs
    back = store.deserialize_cdr(encode(msg), name)
    assert back.header.frame_id == msg.header.frame_id


# ------------------------------------------------------------------ malformed payloads


def test_every_truncation_raises_codec_error() -> None:
    for msg in _samples():
        payload = encode(msg)
        for n in range(len(payload)):
            with pytest.raises(CodecError):
                decode(type(msg), payload[:n])


def test_codec_error_is_a_vfd_error() -> None:
    assert issubclass(CodecError, VfdError)


@pytest.mark.parametrize("mutate,match", [
    (lambda b: b"\x00\x00" + b[2:], "big-endian"),
    (lambda b: b"\x07\x01" + b[2:], "encapsulation"),
    (lambda b: b[:12] + struct.pack("<I", 10**9) + b[16:], "truncated"),   # frame_id length
    (lambda b: b[:19] + b"X" + b[20:], "NUL"),  # the NUL of "abc\\0" (bytes 16..19)
    (lambda b: b + bytes(8), "trailing"),
    (lambda b: b[:8] + struct.pack("<I", 2_000_000_000) + b[12:], "nanosec"),
])
def test_malformed_wrench_payloads(mutate, match) -> None:
    payload = encode(Wrench(np.ones(3), np.ones(3), Header(1.0, 0, "abc")))  # "abc\0" 16..19
    with pytest.raises(CodecError, match=match):
        decode(Wrench, mutate(payload))


def test_bad_counts_bools_and_enums() -> None:
    js = bytearray(encode(JointState(["a"], np.ones(1), np.ones(1), np.ones(1), Header())))
    struct.pack_into("<I", js, 4 + 16, 0xFFFFFFFF)  # name count
    with pytest.raises(CodecError, match="count"):
        decode(JointState, bytes(js))
    js2 = bytearray(encode(JointState(["a", "b"], np.ones(2), np.ones(2), np.ones(2))))
    # position count 1 instead of 2: lengths no longer agree (or the rest is misaligned)
    pos_count_off = 4 + 16 + 4 + 8 + 8
    assert struct.unpack_from("<I", js2, pos_count_off)[0] == 2
    struct.pack_into("<I", js2, pos_count_off, 1)
    with pytest.raises(CodecError):
        decode(JointState, bytes(js2))
    laser = bytearray(encode(LaserState(True)))
    laser[-1] = 2
    with pytest.raises(CodecError, match="bool"):
        decode(LaserState, bytes(laser))
    line = bytearray(encode(LineObservation(np.zeros(2), np.zeros(2))))
    kind_off = 4 + 16 + 32
    line[kind_off] = 7
    with pytest.raises(CodecError, match="kind 7"):
        decode(LineObservation, bytes(line))


def test_image_size_mismatch_and_unknown_encoding() -> None:
    good = encode(Image(np.zeros((4, 4), np.uint8)))
    b = bytearray(good)
    struct.pack_into("<I", b, 4 + 16, 5)  # height 5 but data for 4 rows
    with pytest.raises(CodecError, match="do not match"):
        decode(Image, bytes(b))
    with pytest.raises(CodecError, match="not supported"):
        encode(Image(np.zeros((2, 2), np.uint8), encoding="yuv422"))
    with pytest.raises(CodecError, match="does not match encoding"):
        encode(Image(np.zeros((2, 2), np.float32)))


def test_random_garbage_only_ever_raises_codec_error() -> None:
    """Corrupted payloads of every type decoded as every type: each either decodes to a
    message of the asked type or raises CodecError, never anything else; and the corpus
    really exercises both outcomes."""
    rng = np.random.default_rng(7)
    samples = [encode(m) for m in _samples()]
    outcomes = {"decoded": 0, "refused": 0}
    for cls in codec.MESSAGE_TYPES.values():
        for _ in range(200):
            base = bytearray(samples[rng.integers(len(samples))])
            for i in rng.integers(4, len(base), size=rng.integers(1, 6)):
                base[i] = int(rng.integers(256))
            try:
                msg = decode(cls, bytes(base))
            except CodecError as exc:
                assert str(exc)  # says why
                outcomes["refused"] += 1
            else:
                assert type(msg) is cls
                outcomes["decoded"] += 1
    assert outcomes["refused"] > 500 and outcomes["decoded"] > 50, outcomes


def test_encode_rejects_what_cannot_go_on_the_wire() -> None:
    with pytest.raises(CodecError, match="finite"):
        encode(Wrench(np.zeros(3), np.zeros(3), Header(float("nan"))))
    with pytest.raises(CodecError, match="does not fit"):
        encode(Wrench(np.zeros(3), np.zeros(3), Header(3e9)))
    with pytest.raises(CodecError, match="no wire format"):
        encode(object())
    with pytest.raises(CodecError, match="unknown message type"):
        decode("std_msgs/msg/String", b"\x00\x01\x00\x00")


def test_the_fast_stamped_path_matches_the_generic_cdr_writer_and_reader() -> None:
    """Wrench/Twist/Pose go through one struct each (the bus's 1 kHz path): the same bytes
    as the generic field-by-field writer, and the same messages back, for frame names of
    every length (the padding to 8 changes with it) and any stamp."""
    rng = np.random.default_rng(11)
    for _ in range(300):
        frame = "".join(rng.choice(list("abcé_/0")) for _ in range(int(rng.integers(0, 21))))
        h = Header(float(rng.uniform(-5e4, 5e4)), 0, frame)
        for cls, n in ((Wrench, 6), (Twist, 6), (Pose, 7)):
            v = rng.normal(size=n)
            msg = cls(v[:3], v[3:], h)
            w = codec._Writer()
            w.header(h)
            w.align(8)
            w.buf += struct.pack(f"<{n}d", *v)
            assert encode(msg) == w.result(), (cls, frame)
            fast = decode(cls, encode(msg))
            name, generic = codec._DECODERS[cls]
            slow = generic(codec._Reader(encode(msg), name))
            _assert_same(fast, slow)


def test_the_fast_glr_path_matches_the_generic_cdr_writer_and_reader() -> None:
    """GlrSample (the detector's 1 kHz output) in one struct: the same bytes as the generic
    writer for every frame length and jump size, the same message back, and what the fast
    reader does not take (an empty jump, a bad bool, a short or padded payload) goes to the
    generic reader, which decodes it or names the fault."""
    rng = np.random.default_rng(12)
    for _ in range(300):
        frame = "".join(rng.choice(list("abcé_/0")) for _ in range(int(rng.integers(0, 21))))
        n = int(rng.integers(0, 7))
        m = GlrSample(float(rng.exponential(500.0)), float(rng.choice([np.nan, 1.25])),
                      rng.normal(size=n), bool(rng.integers(2)), 1000.0,
                      Header(float(rng.uniform(-5e4, 5e4)), 0, frame))
        raw = encode(m)
        assert raw == codec._enc_glr_fields(m), (frame, n)
        name, generic = codec._DECODERS[GlrSample]
        _assert_same(decode(GlrSample, raw), generic(codec._Reader(raw, name)))
    m = GlrSample(5.0, 1.0, [1.0, 2.0, 3.0], True, 1000.0, Header(2.0, 0, "ft"))
    raw = bytearray(encode(m))
    alarm_at = len(raw) - 16
    assert raw[alarm_at] == 1
    raw[alarm_at] = 2
    with pytest.raises(CodecError, match="bool byte is 2"):
        decode(GlrSample, bytes(raw))
    with pytest.raises(CodecError):
        decode(GlrSample, encode(m)[:-3])
    with pytest.raises(CodecError, match="trailing"):
        decode(GlrSample, encode(m) + bytes(8))


def test_decode_checked_names_every_non_finite_field_and_nothing_else() -> None:
    """The bus's one-pass decode + finiteness check: the same message as `decode`, NaN and
    ±Inf found in whichever field holds them, and huge finite values (whose sum overflows
    to inf) not taken for Inf."""
    big = np.finfo(np.float64).max
    cases = [
        (Wrench, [0.0, 0.0, 10.0, 0.0, 0.0, 0.0], []),
        (Wrench, [0.0, float("nan"), 10.0, 0.0, 0.0, 0.0], ["force"]),
        (Wrench, [0.0, 0.0, 10.0, 0.0, 0.0, float("-inf")], ["torque"]),
        (Wrench, [float("inf"), 0.0, 0.0, float("nan"), 0.0, 0.0], ["force", "torque"]),
        (Wrench, [big, big, big, big, 0.0, 0.0], []),
        (Twist, [0.0, 0.0, 0.0, 0.0, float("inf"), float("-inf")], ["angular"]),
        (Pose, [big, -big, big, 0.0, 0.0, 0.0, 1.0], []),
        (Pose, [0.0, 0.0, 0.0, 0.0, 0.0, float("nan"), 1.0], ["orientation"]),
    ]
    for cls, v, bad in cases:
        payload = encode(cls(np.array(v[:3]), np.array(v[3:]), Header(2.5, 0, "tool")))
        msg, found = codec.decode_checked(cls, payload)
        assert found == bad, (cls.__name__, v)
        assert found == codec.nonfinite_fields(msg)
        _assert_same(msg, decode(cls, payload))
        for name in msg.__slots__[:2]:
            arr = getattr(msg, name)
            assert arr.dtype == np.float64 and arr.flags.writeable
    # a type without a fast reader goes through the generic one
    js = JointState(["j1"], np.array([np.nan]), np.array([0.0]), np.array([0.0]), Header(1.0))
    assert codec.decode_checked(JointState, encode(js))[1] == ["position"]
