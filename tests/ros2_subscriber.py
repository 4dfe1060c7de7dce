"""A ROS 2-style DDS subscriber in its own process, for tests/test_bridge.py.

Its types are written here by hand from the ROS 2 message definitions (common_interfaces,
and ros2/vfd_msgs/msg/*.msg), with the DDS names rmw gives them: an oracle independent of
vfd_hal. It reads the DDS config from CYCLONEDDS_URI (the test points it at
ros2/cyclonedds.xml, as a ROS 2 user would). Usage:

    python tests/ros2_subscriber.py DOMAIN CELL ESTOP_AT_S

Prints READY once every reader has matched a writer; publishes one std_msgs/Empty on
/vfd/CELL/estop when the first wrench stamped at or after ESTOP_AT_S arrives; on EOF on
stdin prints what it received as JSON and exits.
"""

# no `from __future__ import annotations`: cyclonedds resolves the field types at run time

import json
import sys
import threading
import time
from dataclasses import dataclass

import cyclonedds.idl.types as t
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Empty(IdlStruct, typename="std_msgs::msg::dds_::Empty_"):
    structure_needs_at_least_one_member: t.uint8


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: t.float64
    y: t.float64
    z: t.float64


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64
    y: t.float64
    z: t.float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64
    y: t.float64
    z: t.float64
    w: t.float64


@dataclass
class Wrench(IdlStruct, typename="geometry_msgs::msg::dds_::Wrench_"):
    force: Vector3
    torque: Vector3


@dataclass
class WrenchStamped(IdlStruct, typename="geometry_msgs::msg::dds_::WrenchStamped_"):
    header: Header
    wrench: Wrench


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header
    name: t.sequence[str]
    position: t.sequence[t.float64]
    velocity: t.sequence[t.float64]
    effort: t.sequence[t.float64]


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: t.uint32
    width: t.uint32
    encoding: str
    is_bigendian: t.uint8
    step: t.uint32
    data: t.sequence[t.uint8]


@dataclass
class GlrSample(IdlStruct, typename="vfd_msgs::msg::dds_::GlrSample_"):
    header: Header
    glr: t.float64
    jump_time: t.float64
    jump: t.sequence[t.float64]
    alarm: bool
    threshold: t.float64


@dataclass
class DetectionEvent(IdlStruct, typename="vfd_msgs::msg::dds_::DetectionEvent_"):
    header: Header
    kind: t.uint8
    t_s: t.float64
    glr: t.float64
    jump: t.sequence[t.float64]
    position: Point
    distance_px: t.float64


def ns(h: Header) -> int:
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def main() -> None:
    domain, cell, estop_at = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    dp = DomainParticipant(domain)
    qos = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)),
              Policy.History.KeepAll)  # a loaded machine: keep every sample for the test
    topics = {"wrench": ("ft/wrench", WrenchStamped), "pose": ("arm/pose", PoseStamped),
              "joints": ("arm/state", JointState), "image": ("camera/image", Image),
              "glr": ("detector/glr", GlrSample), "event": ("detector/event", DetectionEvent)}
    readers = {n: DataReader(dp, Topic(dp, f"rt/vfd/{cell}/{s}", T), qos=qos)
               for n, (s, T) in topics.items()}
    estop = DataWriter(dp, Topic(dp, f"rt/vfd/{cell}/estop", Empty), qos=qos)
    got: dict[str, list] = {n: [] for n in topics}
    sent_estop: list[int] = []
    done = threading.Event()

    def eof() -> None:
        sys.stdin.read()
        done.set()

    threading.Thread(target=eof, daemon=True).start()
    ready = False
    while not done.is_set():
        if not ready and all(r.get_matched_publications() for r in readers.values()) and (
                estop.get_matched_subscriptions()):
            ready = True
            print("READY", flush=True)
        for n, r in readers.items():
            for m in r.take(N=256):
                if n == "wrench":
                    f, tq = m.wrench.force, m.wrench.torque
                    got[n].append([ns(m.header), f.x, f.y, f.z, tq.x, tq.y, tq.z,
                                   m.header.frame_id])
                    if not sent_estop and ns(m.header) >= estop_at * 1e9:
                        estop.write(Empty(structure_needs_at_least_one_member=0))
                        sent_estop.append(ns(m.header))
                elif n == "pose":
                    p = m.pose.position
                    got[n].append([ns(m.header), p.x, p.y, p.z])
                elif n == "joints":
                    got[n].append([ns(m.header), list(m.name), list(m.position)])
                elif n == "image":
                    got[n].append([ns(m.header), m.width, m.height, m.encoding,
                                   sum(m.data) % 1_000_003])
                elif n == "glr":
                    got[n].append([ns(m.header), m.glr, m.alarm, m.threshold])
                elif n == "event":
                    got[n].append([ns(m.header), m.kind, m.t_s,
                                   [m.position.x, m.position.y, m.position.z]])
        time.sleep(0.002)
    print(json.dumps({"received": got, "estop_sent_at": sent_estop}), flush=True)


if __name__ == "__main__":
    main()
