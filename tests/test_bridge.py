"""`vfd bridge ros2`: the cell's streams on DDS with ROS 2 names and types, the e-stop back.

The bridge runs as the `vfd bridge ros2` command in its own process, attached over zenoh to
a running mock cell; the subscriber is a third process with hand-written ROS 2 types
(tests/ros2_subscriber.py). Values are checked against the run's own record and the bag it
recorded (what the bus carried).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.paths import ROOT
from tests.runcell import mock_cell
from vfd_hal import codec
from vfd_hal.recording import read_bag, typestore

ESTOP_AT_S = 1.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _readline(proc: subprocess.Popen, want: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    seen = ""
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        seen += line
        if want in line:
            return seen
    raise AssertionError(f"no {want!r} within {timeout} s: {seen}")


@pytest.fixture(scope="module")
def bridged(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bridge")
    domain = 100 + os.getpid() % 100
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    env = {**os.environ, "CYCLONEDDS_URI": f"file://{ROOT / 'ros2' / 'cyclonedds.xml'}"}
    sub = subprocess.Popen([sys.executable, str(ROOT / "tests" / "ros2_subscriber.py"),
                            str(domain), "cell1", str(ESTOP_AT_S)], cwd=ROOT, env=env,
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    bridge = subprocess.Popen(
        [sys.executable, "-m", "vfd_hal.cli.main", "bridge", "ros2", "--connect", endpoint,
         "--domain", str(domain), "--duration", "600"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _readline(sub, "READY", 120)  # every reader matched the bridge's writers
        cell = mock_cell(duration_s=3.0, small_camera=True, listen=[endpoint])
        cell.record_path = tmp / "bag"

        def wait_for_bridge(run) -> None:
            from vfd_hal.bridge.ros2 import wait_for_peer

            assert wait_for_peer(run.bus.session, 60), "the bridge never connected"
            time.sleep(0.5)  # its subscription travels with the connection; a margin

        cell.on_built.append(wait_for_bridge)
        summary = cell.run()
        time.sleep(1.0)  # the last samples cross DDS
        out, _ = sub.communicate("", timeout=120)
        received = json.loads(out.strip().splitlines()[-1])
    finally:
        if sub.poll() is None:
            sub.kill()
        if bridge.poll() is None:
            bridge.send_signal(signal.SIGINT)  # Ctrl-C: the bridge stops and reports
        try:
            bridge_err = bridge.communicate(timeout=60)[1]
        except subprocess.TimeoutExpired:  # say where it hangs: its threads' stacks, its mask
            status = Path(f"/proc/{bridge.pid}/status").read_text()
            bridge.send_signal(signal.SIGUSR1)
            time.sleep(2.0)
            bridge.kill()
            err = bridge.communicate()[1]
            masks = [ln for ln in status.splitlines() if ln.startswith(("SigBlk", "SigCgt"))]
            pytest.fail(f"the bridge did not stop within 60 s of Ctrl-C; {masks}; stderr:\n{err}")
    return cell, summary, received, tmp / "bag", bridge_err


def test_the_cells_streams_arrive_with_ros2_types(bridged):
    cell, _, received, _, _ = bridged
    got = received["received"]
    record = {round(w[0] * 1e9): list(w[1:]) for w in cell.recorder.wrench}
    assert len(got["wrench"]) > 900  # the ROS 2 e-stop at 1 s ends the run
    for stamp, *values, frame in got["wrench"]:
        assert values == record[stamp] and frame == "ft_sensor"
    stamps = [w[0] for w in got["wrench"]]
    assert stamps == sorted(stamps)  # reliable, in order
    poses = {round(p[0] * 1e9): list(p[1:]) for p in cell.recorder.path}
    assert len(got["pose"]) > 450
    for stamp, *xyz in got["pose"]:
        assert xyz == poses[stamp]
    glr = {round(t * 1e9): (g, a) for t, g, a in cell.recorder.glr}
    for stamp, g, alarm, threshold in got["glr"]:
        assert (g, alarm) == glr[stamp] and threshold == cell.cfg.detector.force.threshold == 500
    assert len(got["glr"]) > 900


def test_joint_states_images_and_detections_are_the_buses(bridged):
    cell, _, received, bag, _ = bridged
    got = received["received"]
    images = {m.stamp_ns: codec.decode(m.type_name, m.data) for m in read_bag(bag)
              if m.topic == "/vfd/cell1/camera/image"}
    assert len(got["image"]) > 100
    for stamp, width, height, encoding, checksum in got["image"]:
        img = images[stamp]
        assert (width, height, encoding) == (img.width, img.height, img.encoding) == (
            160, 120, "mono8")
        assert checksum == int(np.asarray(img.data, dtype=np.int64).sum()) % 1_000_003
    joints = {m.stamp_ns: codec.decode(m.type_name, m.data) for m in read_bag(bag)
              if m.topic == "/vfd/cell1/arm/state"}
    for stamp, names, position in got["joints"]:
        assert names == joints[stamp].name and position == joints[stamp].position.tolist()
    assert len(got["joints"]) > 450 and len(names) == 7
    events = [(round(e.header.stamp * 1e9), e.t_s, e.position.tolist())
              for e in cell.recorder.events]
    assert events and sorted(events) == sorted((s, t, p) for s, _, t, p in got["event"])


def test_the_estop_from_ros2_stops_the_arm(bridged):
    _, summary, received, _, bridge_err = bridged
    sent_at = received["estop_sent_at"]
    assert len(sent_at) == 1
    estops = [e for e in summary["safety"] if e["kind"] == "estop"]
    assert len(estops) == 1, summary["safety"]
    assert estops[0]["detail"] == "e-stop on vfd/cell1/estop"
    assert estops[0]["t_s"] >= sent_at[0] * 1e-9
    assert "1 e-stop(s) forwarded" in bridge_err
    # a latched e-stop ends the run at once, with its name (docs: summary.md)
    assert summary["status"] == "estop" and summary["exit_code"] == 12
    assert summary["duration_s"] < estops[0]["t_s"] + 0.05


def test_payloads_are_the_dds_bytes_of_every_type():
    """No transcoding: cyclonedds' own serialisation of each decoded message is the bus's
    payload, byte for byte (random messages of every wire type)."""
    from vfd_hal.bridge.dds_types import dds_type_name, idl_type

    rng = np.random.default_rng(3)
    store = typestore()
    for name in codec.MESSAGE_TYPES:
        T = idl_type(name)
        pkg, _, short = name.split("/")
        assert T.__idl_typename__ == dds_type_name(name) == f"{pkg}::msg::dds_::{short}_"
        for _ in range(5):
            payload = _random_payload(name, rng, store)
            assert T.deserialize(payload).serialize() == payload, name


def _random_payload(name: str, rng, store) -> bytes:
    """A random message of a wire type, serialised by rosbags (an independent CDR writer),
    then round-tripped through our codec (so it is a payload the bus can carry)."""
    Time, Header = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]

    def fill(typename: str):
        _, fields = store.fielddefs[typename]
        cls = store.types[typename]
        values = {}
        for fname, (kind, detail) in fields:
            values[fname] = value(int(kind), detail, fname)
        return cls(**values)

    def base(t: str, fname: str):
        if t == "string":
            return "abc"[: rng.integers(0, 4)]
        if t == "bool":
            return bool(rng.integers(0, 2))
        if t.startswith("float"):
            return float(rng.normal())
        if t == "uint8" and fname in ("kind", "severity"):  # enumerations: a valid value
            return int(rng.integers(0, 2))
        return int(rng.integers(0, 200))

    def value(kind: int, detail, fname: str):
        if kind == 1:
            return base(detail[0], fname)
        if kind == 2:
            if detail == "std_msgs/msg/Header":
                return Header(stamp=Time(sec=int(rng.integers(0, 100)),
                                         nanosec=int(rng.integers(0, 10**9))),
                              frame_id="f")
            return fill(detail)
        (ikind, idetail), n = detail
        count = n if kind == 3 else int(rng.integers(0, 4))
        if ikind == 1 and idetail[0] in ("float64", "uint8", "uint32"):
            dtype = {"float64": np.float64, "uint8": np.uint8, "uint32": np.uint32}[idetail[0]]
            return np.asarray([base(idetail[0], "") for _ in range(count)], dtype=dtype)
        return [value(ikind, idetail, fname) for _ in range(count)]

    if name == "sensor_msgs/msg/Image":
        w, h = int(rng.integers(1, 5)), int(rng.integers(1, 4))
        from vfd_hal.types import Header as H
        from vfd_hal.types import Image

        return codec.encode(Image(rng.integers(0, 255, (h, w), dtype=np.uint8), "mono8",
                                  None, H(float(rng.uniform(0, 10)), 0, "camera")))
    msg = fill(name)
    if name == "sensor_msgs/msg/JointState":
        n = len(msg.name)
        msg.position, msg.velocity, msg.effort = (rng.normal(size=n) for _ in range(3))
    if name == "vfd_msgs/msg/ClockTick":
        msg.counts = msg.counts[: len(msg.keys)]
        msg.keys = msg.keys[: len(msg.counts)]
    if name == "sensor_msgs/msg/CameraInfo":
        msg.distortion_model, msg.d = "plumb_bob", np.zeros(5)
        msg.roi.x_offset = msg.roi.y_offset = msg.roi.height = msg.roi.width = 0
        msg.roi.do_rectify = False
        msg.binning_x = msg.binning_y = 0
    raw = bytes(store.serialize_cdr(msg, name))
    return codec.encode(codec.decode(name, raw))


def test_the_ros2_package_is_generated_from_the_codec():
    from rosbags.typesys import get_types_from_msg

    from vfd_hal.bridge.msgs import package_files

    base = ROOT / "ros2" / "vfd_msgs"
    expected = package_files()
    on_disk = {str(p.relative_to(base)): p.read_text() for p in base.rglob("*") if p.is_file()}
    assert on_disk == expected  # regenerate: python -m vfd_hal.bridge.msgs ros2/
    for name, text in codec.MSG_DEFINITIONS.items():
        shipped = (base / "msg" / f"{name.rsplit('/', 1)[1]}.msg").read_text()
        assert get_types_from_msg(shipped, name) == get_types_from_msg(text, name)
    cmake = expected["CMakeLists.txt"]
    assert all(f'"msg/{n.rsplit("/", 1)[1]}.msg"' in cmake for n in codec.MSG_DEFINITIONS)


def test_the_shipped_dds_config_is_the_bridges_and_loopback_only():
    import xml.etree.ElementTree as ET

    from vfd_hal.bridge.ros2 import CYCLONEDDS_XML

    assert (ROOT / "ros2" / "cyclonedds.xml").read_text() == CYCLONEDDS_XML
    ns = {"c": "https://cdds.io/config"}
    root = ET.fromstring(CYCLONEDDS_XML)
    assert root.find(".//c:AllowMulticast", ns).text == "false"
    assert [i.get("address") for i in root.findall(".//c:NetworkInterface", ns)] == [
        "127.0.0.1"]
    assert [p.get("address") for p in root.findall(".//c:Peer", ns)] == ["127.0.0.1"]


def test_the_bridge_joins_no_multicast_group(tmp_path):
    """With the bridge's participant up, no DDS multicast group (239.255.0.1) is joined and
    no socket listens on the domain's multicast discovery port (7400 + 250·domain)."""
    from vfd_hal.bridge.ros2 import Ros2Bridge
    from vfd_hal.transport import open_session

    domain = 100 + (os.getpid() + 1) % 100
    session = open_session()
    bridge = Ros2Bridge(session, "cell1", domain_id=domain)
    try:
        time.sleep(0.5)
        groups = Path("/proc/net/igmp").read_text() if Path("/proc/net/igmp").exists() else ""
        assert "0100FFEF" not in groups  # 239.255.0.1, little-endian hex
        ports = set()
        for f in ("/proc/net/udp", "/proc/net/udp6"):
            if Path(f).exists():
                for line in Path(f).read_text().splitlines()[1:]:
                    ports.add(int(line.split()[1].rsplit(":", 1)[1], 16))
        assert 7400 + 250 * domain not in ports
    finally:
        bridge.close()
        session.close()


def test_a_closing_bridge_writes_nothing_more_to_dds():
    """Once close() has begun, samples still queued in zenoh are dropped rather than written:
    a reliable DDS write to a reader that went away blocks up to its max_blocking_time, and
    undeclaring the subscription waits for the callback (Ctrl-C hung 60 s on a loaded
    machine with a backlog)."""
    import threading

    from vfd_hal.bridge.ros2 import Ros2Bridge
    from vfd_hal.types import Header, Wrench

    class _Sample:
        key_expr = "vfd/cell1/ft/wrench"
        encoding = f"application/cdr;{codec.type_name(Wrench)}"
        payload = type("P", (), {"to_bytes": staticmethod(
            lambda: codec.encode(Wrench(np.zeros(3), np.zeros(3), Header(1.0))))})

    writes: list = []
    b = Ros2Bridge.__new__(Ros2Bridge)
    b.estop_key, b._latest_stamp, b.errors = "vfd/cell1/estop", 0.0, 0
    b.forwarded = __import__("collections").Counter()
    dds_type = type("WrenchStamped", (), {})
    b._writer = lambda k, t: (type("W", (), {"write": lambda self, s: writes.append(s)})(),
                              dds_type)
    b._stop = threading.Event()
    b._on_sample(_Sample())
    assert len(writes) == 1 and b.errors == 0  # the fake is sound: a running bridge writes
    b._stop.set()
    b._on_sample(_Sample())
    assert len(writes) == 1
