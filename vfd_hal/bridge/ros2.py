"""`vfd bridge ros2`: the cell's streams as ROS 2 topics over DDS, and the e-stop from ROS 2.

Every message on `vfd/<cell>/**` is written to the DDS topic a ROS 2 node sees as the key
with a leading slash (`vfd/cell1/ft/wrench` → ROS topic `/vfd/cell1/ft/wrench`, DDS topic
`rt/vfd/cell1/ft/wrench`, DDS type `geometry_msgs::msg::dds_::WrenchStamped_`), with the
payload bytes as they came off the bus: they already are CDR (XCDR1, little-endian, with
the encapsulation header) in the ROS 2 layouts (`vfd_hal.codec`), which is what ROS 2's
rmw_cyclonedds_cpp and rmw_fastrtps_cpp put on the wire. `bridge/dds_types.py` holds the
IDL types the DDS topics are declared with (`tests/test_bridge.py` checks that cyclonedds'
own serialisation of every message type gives the bus's bytes exactly).

The e-stop: a `std_msgs/msg/Empty` (or anything, the content is not read) on ROS topic
`/vfd/<cell>/estop` (`ESTOP_TOPIC`) is forwarded to the cell's e-stop key
`vfd/<cell>/<safety.estop_key>` as a `vfd_msgs/LaserCommand` (on = false), which latches the
arm's e-stop. It is the only way into the cell: ROS 2 sees everything else read-only. The
e-stop key itself is not written back to DDS (one topic, one type).

DDS: CycloneDDS (the `cyclonedds` package, RTPS), configured by `CYCLONEDDS_XML`:
the loopback interface only, multicast off, discovery by unicast to 127.0.0.1 (the same
file, ros2/cyclonedds.xml, lets ROS 2 nodes on this host find the bridge). QoS: reliable,
keep last 10, volatile (ROS 2's default profile; best-effort subscribers match too), each
writer's USER_DATA carries `typehash=RIHS01_…;` as rmw_cyclonedds_cpp (Iron and later)
publishes it.

Sources: ROS 2 design "Topic and Service name mapping to DDS" (the `rt/` prefix,
`dds_::…_` type names), rosidl_generator_dds_idl, rmw_cyclonedds_cpp (USER_DATA
`typehash=`), the CycloneDDS configuration reference (General/Interfaces,
AllowMulticast, Discovery/Peers, ParticipantIndex) and cyclonedds-python's API docs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Any

from vfd_hal import codec
from vfd_hal.errors import VfdError
from vfd_hal.recording import SKIP_KEYS, cdr_sample, typestore
from vfd_hal.transport import Bus, key
from vfd_hal.types import Header, LaserCommand

log = logging.getLogger(__name__)

ESTOP_TOPIC = "estop"  # ROS topic /vfd/<cell>/estop
ESTOP_TYPE = "std_msgs/msg/Empty"
# Loopback only, no multicast: SPDP goes by unicast to 127.0.0.1 (participant indices
# 0..MaxAutoParticipantIndex on this host). Kept identical to ros2/cyclonedds.xml (tested).
CYCLONEDDS_XML = """\
<?xml version="1.0" encoding="UTF-8"?>
<!-- vfd-hal: DDS on this host only (loopback), no multicast. For ROS 2 nodes on the same
     host: export CYCLONEDDS_URI=file://$PWD/ros2/cyclonedds.xml
     RMW_IMPLEMENTATION=rmw_cyclonedds_cpp -->
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain Id="any">
    <General>
      <Interfaces>
        <NetworkInterface address="127.0.0.1" multicast="false"/>
      </Interfaces>
      <AllowMulticast>false</AllowMulticast>
    </General>
    <Discovery>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>32</MaxAutoParticipantIndex>
      <Peers>
        <Peer address="127.0.0.1"/>
      </Peers>
    </Discovery>
  </Domain>
</CycloneDDS>
"""


def _cyclonedds():
    try:
        import cyclonedds  # noqa: F401
    except ImportError as exc:
        raise VfdError("vfd bridge ros2 needs the cyclonedds package "
                       "(pip install 'vfd-hal[ros2]')") from exc


def ros_topic(zenoh_key: str) -> str:
    return "/" + zenoh_key


class Ros2Bridge:
    """Writes a cell's bus to DDS (ROS 2 names and types); forwards the e-stop back."""

    def __init__(self, session, cell: str, *, domain_id: int = 0, estop_key: str = "estop",
                 bus: Bus | None = None) -> None:
        _cyclonedds()
        from cyclonedds.core import Policy, Qos
        from cyclonedds.domain import Domain, DomainParticipant
        from cyclonedds.util import duration

        from vfd_hal.cli.echo import STREAM_TYPES

        self.cell, self.domain_id = cell, domain_id
        self.prefix = f"vfd/{cell}/"
        self.estop_key = f"vfd/{cell}/{estop_key}"
        self._store = typestore()
        self._domain = Domain(domain_id, CYCLONEDDS_XML)
        self.participant = DomainParticipant(domain_id)
        self._Policy = Policy
        self._qos = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)),
                        Policy.History.KeepLast(10), Policy.Durability.Volatile,
                        Policy.DataRepresentation(use_cdrv0_representation=True))
        self._writers: dict[str, tuple[Any, type]] = {}
        self._lock = threading.Lock()
        self.forwarded: Counter[str] = Counter()
        self.estops = 0
        self.errors = 0
        self._latest_stamp = 0.0
        # the standard streams exist from the start (ROS 2 sees the topics at once)
        for stream, cls in STREAM_TYPES.items():
            self._writer(key(cell, *stream.split("/", 1)), codec.type_name(cls))
        self._own_bus = bus is None
        self.bus = bus if bus is not None else Bus(session=session, cell=cell)
        self._estop_pub = self.bus.publisher(self.estop_key, LaserCommand)
        self._estop_reader = self._reader(f"/vfd/{cell}/{ESTOP_TOPIC}", ESTOP_TYPE)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._estop_loop, name="ros2-estop", daemon=True)
        self._thread.start()
        self._sub = session.declare_subscriber(f"vfd/{cell}/**", self._on_sample)

    # -- DDS entities ----------------------------------------------------------------------
    def _topic(self, ros_topic_name: str, ros_type: str):
        from cyclonedds.topic import Topic

        from vfd_hal.bridge.dds_types import dds_topic, idl_type

        T = idl_type(ros_type)
        return Topic(self.participant, dds_topic(ros_topic_name), T, qos=self._qos), T

    def _writer(self, zenoh_key: str, ros_type: str):
        w = self._writers.get(zenoh_key)
        if w is not None:
            return w
        with self._lock:
            w = self._writers.get(zenoh_key)
            if w is None:
                from cyclonedds.core import Qos
                from cyclonedds.pub import DataWriter

                topic, T = self._topic(ros_topic(zenoh_key), ros_type)
                rihs = self._store.hash_rihs01(ros_type)
                qos = Qos(*self._qos, self._Policy.Userdata(f"typehash={rihs};".encode()))
                w = self._writers[zenoh_key] = (DataWriter(self.participant, topic, qos=qos), T)
        return w

    def _reader(self, ros_topic_name: str, ros_type: str):
        from cyclonedds.sub import DataReader

        topic, _ = self._topic(ros_topic_name, ros_type)
        return DataReader(self.participant, topic, qos=self._qos)

    @property
    def topics(self) -> list[str]:
        return sorted(ros_topic(k) for k in self._writers)

    # -- zenoh → DDS -----------------------------------------------------------------------
    def _on_sample(self, sample) -> None:
        if self._stop.is_set():
            # closing: a backlog queued behind a DDS reader that went away would block each
            # reliable write up to its max_blocking_time, and undeclaring waits for it
            return
        try:
            k = str(sample.key_expr)
            if any(s in k for s in SKIP_KEYS) or k == self.estop_key:
                return
            got = cdr_sample(sample)
            if got is None:
                return
            type_name, data, stamp = got
            self._latest_stamp = max(self._latest_stamp, stamp * 1e-9)
            writer, T = self._writer(k, type_name)
            writer.write(_serialized(T, data))
            self.forwarded[ros_topic(k)] += 1
        except Exception:  # never into zenoh
            self.errors += 1
            if self.errors == 1:
                log.exception("ros2 bridge: a sample could not be written; further ones counted")

    # -- DDS → zenoh: the e-stop -----------------------------------------------------------
    def _estop_loop(self) -> None:
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
        from cyclonedds.sub import InvalidSample
        from cyclonedds.util import duration

        cond = ReadCondition(self._estop_reader,
                             SampleState.Any | ViewState.Any | InstanceState.Any)
        ws = WaitSet(self.participant)
        ws.attach(cond)
        while not self._stop.is_set():
            ws.wait(duration(milliseconds=100))
            # data samples only: a writer that goes away delivers an InvalidSample (its
            # instance disposed / unregistered), which is no request
            samples = [s for s in self._estop_reader.take(N=64)
                       if not isinstance(s, InvalidSample)]
            if samples and not self._stop.is_set():
                self.estops += len(samples)
                log.warning("ros2 bridge: e-stop from ROS 2 (%s) → %s",
                            f"/vfd/{self.cell}/{ESTOP_TOPIC}", self.estop_key)
                self._estop_pub.put(LaserCommand(False, Header(self._latest_stamp, 0,
                                                               "ros2_bridge")))

    def close(self) -> None:
        self._stop.set()
        self._sub.undeclare()
        self._thread.join(timeout=2.0)
        if self._own_bus:
            self.bus.close()


def _serialized(T: type, payload: bytes):
    """A sample of type T whose serialisation is `payload` (already CDR in T's layout): the
    DataWriter then puts the bus's bytes on the wire, no decoding and re-encoding."""
    sample = T.__new__(T)
    sample.serialize = lambda buffer=None, endianness=None, use_version_2=None: payload
    return sample


def wait_for_peer(session, timeout_s: float) -> bool:
    """True once the zenoh session is connected to at least one peer or router."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        info = session.info
        if list(info.peers_zid()) or list(info.routers_zid()):
            return True
        time.sleep(0.05)
    return False
