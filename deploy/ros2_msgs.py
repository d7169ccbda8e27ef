"""ROS 2 message types as DDS IDL structs (``cyclonedds.idl``), from the ROS 2 message definitions.

``builtin_interfaces/Time``, ``std_msgs/Header``, ``sensor_msgs/PointField`` and
``sensor_msgs/PointCloud2``, with ROS 2's DDS type names ``<pkg>::msg::dds_::<Msg>_``
and the field order and types of the ``.msg`` files (``uint8[] data`` = ``sequence<uint8>``).
Imported only by :mod:`deploy.dds` (needs the ``ros2`` extra). No ``from __future__ import
annotations`` here: cyclonedds resolves the field types from the class annotations.
"""

from dataclasses import dataclass, field

import cyclonedds.idl.annotations as annotate
from cyclonedds.idl import IdlStruct
from cyclonedds.idl._machinery import PlainCdrV2SequenceOfPrimitiveMachine
from cyclonedds.idl.types import int32, sequence, uint8, uint32


@dataclass
@annotate.final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
@annotate.final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
@annotate.final
class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str = ""
    offset: uint32 = 0
    datatype: uint8 = 0
    count: uint32 = 0


@dataclass
@annotate.final
class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    fields: sequence[PointField] = field(default_factory=list)
    is_bigendian: bool = False
    point_step: uint32 = 0
    row_step: uint32 = 0
    data: sequence[uint8] = field(default_factory=bytes)
    is_dense: bool = False


class _RawUint8Sequence(PlainCdrV2SequenceOfPrimitiveMachine):
    """``sequence<uint8>`` written and read as one ``bytes`` block: the same bytes on the wire and
    the same type information, without a Python int per byte (a 2 000-point cloud is 24 kB)."""

    def __init__(self):
        super().__init__(uint8)

    def serialize(self, buffer, value, *args, **kwargs):
        buffer.align(4)
        buffer.write("I", 4, len(value))
        if len(value):
            buffer.write_bytes(value if isinstance(value, bytes) else bytes(value))

    def deserialize(self, buffer, *args, **kwargs):
        buffer.align(4)
        n = buffer.read("I", 4)
        return buffer.read_bytes(n) if n else b""


def _raw_bytes_field(cls, name: str) -> None:
    idl = cls.__idl__
    idl.populate()
    for machine in (idl.v1_machine, idl.v2_machine):
        machine.members_machines[name] = _RawUint8Sequence()


_raw_bytes_field(PointCloud2, "data")
