"""ROS 2 message types as cyclonedds IDL types, generated from the one set of definitions.

ROS 2's rmw layers map a message `pkg/msg/Type` to the DDS type `pkg::msg::dds_::Type_`
(rosidl_generator_dds_idl) and a topic `/a/b` to the DDS topic `rt/a/b` (rmw's topic
prefix for ROS topics). The fields come from the same definitions the bags use: rosbags'
typestore (common_interfaces, ROS 2 Humble) with the project's `codec.MSG_DEFINITIONS`
registered, so the DDS types, the recorded schemas and the shipped .msg files cannot drift
apart. rosidl gives a field-less message one `uint8 structure_needs_at_least_one_member`
(std_msgs/Empty), which rosbags' definitions already carry.
"""

from __future__ import annotations

import dataclasses
import functools
import types as pytypes
from typing import Any

import cyclonedds.idl.types as t
from cyclonedds.idl import IdlStruct

from vfd_hal.recording import typestore

_BASE: dict[str, Any] = {
    "bool": bool, "byte": t.uint8, "char": t.uint8, "int8": t.int8, "uint8": t.uint8,
    "int16": t.int16, "uint16": t.uint16, "int32": t.int32, "uint32": t.uint32,
    "int64": t.int64, "uint64": t.uint64, "float32": t.float32, "float64": t.float64,
    "string": str,
}
_BASE_NODE, _NAME_NODE, _ARRAY_NODE, _SEQUENCE_NODE = 1, 2, 3, 4  # rosbags' Nodetype values


def dds_type_name(ros_type: str) -> str:
    """`geometry_msgs/msg/WrenchStamped` → `geometry_msgs::msg::dds_::WrenchStamped_`."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def dds_topic(ros_topic: str) -> str:
    """`/vfd/cell1/ft/wrench` → `rt/vfd/cell1/ft/wrench` (a ROS topic's DDS name)."""
    return "rt/" + ros_topic.lstrip("/")


@functools.cache
def _store():
    return typestore()


def _field_type(node: tuple) -> Any:
    kind, detail = node
    kind = int(kind)
    if kind == _BASE_NODE:
        name, bound = detail
        if name == "string" and bound:
            return t.bounded_str[bound]
        return _BASE[name]
    if kind == _NAME_NODE:
        return idl_type(detail)
    inner, n = detail
    if kind == _ARRAY_NODE:
        return t.array[_field_type(inner), n]
    if kind == _SEQUENCE_NODE:
        return t.sequence[_field_type(inner), n] if n else t.sequence[_field_type(inner)]
    raise ValueError(f"unsupported field node {node!r}")


@functools.cache
def idl_type(ros_type: str) -> type[IdlStruct]:
    """The cyclonedds IDL struct of a ROS 2 message type (e.g. sensor_msgs/msg/Image)."""
    _, fields = _store().fielddefs[ros_type]
    annotations = {name: _field_type(node) for name, node in fields}
    pyname = ros_type.split("/")[-1] + "_"
    cls = pytypes.new_class(pyname, (IdlStruct,), {"typename": dds_type_name(ros_type)},
                            lambda ns: ns.update({"__annotations__": annotations,
                                                  "__module__": __name__}))
    return dataclasses.dataclass(cls)
