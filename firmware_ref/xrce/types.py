"""XCDR1 layouts of the ROS 2 (Jazzy) messages and services the robot uses over micro-ROS.

Schema-driven: each type is a field list, encoded to / decoded from plain dicts, so the
firmware node, the rig's agent and the ``rig uros`` CLI share one definition. No I/O, no XRCE.

Distro: ROS 2 Jazzy. Differences that matter on the wire: ``sensor_msgs/Range`` has the
``float32 variance`` field after ``range`` (added to rolling in March 2023, ros2/
common_interfaces#181, so in Iron and Jazzy, absent from Humble).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Union

from firmware_ref.xrce.cdr import CdrError, CdrReader, CdrWriter

PRIMITIVES = (
    "bool",
    "byte",
    "char",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "float32",
    "float64",
    "string",
)

_INT_RANGES = {
    "byte": (0, 0xFF),
    "char": (0, 0xFF),
    "int8": (-(1 << 7), (1 << 7) - 1),
    "uint8": (0, 0xFF),
    "int16": (-(1 << 15), (1 << 15) - 1),
    "uint16": (0, 0xFFFF),
    "int32": (-(1 << 31), (1 << 31) - 1),
    "uint32": (0, 0xFFFFFFFF),
    "int64": (-(1 << 63), (1 << 63) - 1),
    "uint64": (0, (1 << 64) - 1),
}


class MessageValueError(ValueError):
    """A message value does not match its type (missing field, wrong kind, out of range)."""


@dataclass(frozen=True)
class Array:
    """Fixed-size array ``T[n]`` (no length on the wire)."""

    element: FieldType
    length: int


@dataclass(frozen=True)
class Sequence:
    """Unbounded or bounded sequence ``T[]`` / ``T[<=n]`` (u32 count on the wire)."""

    element: FieldType
    bound: int | None = None


FieldType = Union[str, "MessageType", Array, Sequence]


@dataclass(frozen=True)
class Field:
    name: str
    type: FieldType
    default: Any = None


@dataclass(frozen=True)
class MessageType:
    """One ROS 2 message (or service request/response) layout."""

    ros_name: str  # e.g. "std_msgs/msg/Bool"
    fields: tuple[Field, ...]
    constants: Mapping[str, int | float | str] = field(default_factory=dict)

    @property
    def dds_type_name(self) -> str:
        """The DDS type name micro-ROS creates topics with: ``std_msgs::msg::dds_::Bool_``."""
        pkg, kind, name = self.ros_name.split("/")
        return f"{pkg}::{kind}::dds_::{name}_"

    def default(self) -> dict[str, Any]:
        return {f.name: _default_of(f) for f in self.fields}

    def encode(self, value: Mapping[str, Any], little_endian: bool = True) -> bytes:
        """Raw CDR (no encapsulation header; the XRCE link carries none), origin at byte 0."""
        w = CdrWriter(little_endian)
        _write_struct(w, self, value, self.ros_name)
        return w.getvalue()

    def decode(self, data: bytes, little_endian: bool = True) -> dict[str, Any]:
        r = CdrReader(data, little_endian)
        value = _read_struct(r, self)
        if r.remaining > 3:
            # Trailing alignment padding is legal; more than that means the wrong type.
            raise CdrError(f"{r.remaining} bytes left over after a {self.ros_name}")
        return value


def _default_of(f: Field) -> Any:
    if f.default is not None:
        return f.default
    return _zero(f.type)


def _zero(t: FieldType) -> Any:
    if isinstance(t, MessageType):
        return t.default()
    if isinstance(t, Array):
        return [_zero(t.element) for _ in range(t.length)]
    if isinstance(t, Sequence):
        return []
    if t == "bool":
        return False
    if t == "string":
        return ""
    if t in ("float32", "float64"):
        return 0.0
    return 0


def _write_struct(w: CdrWriter, mt: MessageType, value: Mapping[str, Any], path: str) -> None:
    if not isinstance(value, Mapping):
        raise MessageValueError(f"{path}: expected a mapping for {mt.ros_name}")
    unknown = set(value) - {f.name for f in mt.fields}
    if unknown:
        raise MessageValueError(
            f"{path}: unknown field(s) {', '.join(sorted(unknown))} for {mt.ros_name}"
        )
    for f in mt.fields:
        _write_value(w, f.type, value.get(f.name, _default_of(f)), f"{path}.{f.name}")


def _write_value(w: CdrWriter, t: FieldType, v: Any, path: str) -> None:
    if isinstance(t, MessageType):
        _write_struct(w, t, v, path)
        return
    if isinstance(t, Array | Sequence):
        if not isinstance(v, list | tuple):
            raise MessageValueError(f"{path}: expected a list")
        if isinstance(t, Array):
            if len(v) != t.length:
                raise MessageValueError(f"{path}: expected {t.length} elements, got {len(v)}")
        else:
            if t.bound is not None and len(v) > t.bound:
                raise MessageValueError(f"{path}: at most {t.bound} elements, got {len(v)}")
            w.write_u32(len(v))
        for i, item in enumerate(v):
            _write_value(w, t.element, item, f"{path}[{i}]")
        return
    _write_primitive(w, t, v, path)


def _write_primitive(w: CdrWriter, t: str, v: Any, path: str) -> None:
    if t == "bool":
        if not isinstance(v, bool):
            raise MessageValueError(f"{path}: expected true/false, got {v!r}")
        w.write_bool(v)
    elif t == "string":
        if not isinstance(v, str):
            raise MessageValueError(f"{path}: expected a string, got {v!r}")
        w.write_string(v)
    elif t in ("float32", "float64"):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MessageValueError(f"{path}: expected a number, got {v!r}")
        if t == "float32" and math.isfinite(v) and abs(v) > 3.4028234663852886e38:
            raise MessageValueError(f"{path}: {v} does not fit a float32")
        (w.write_f32 if t == "float32" else w.write_f64)(float(v))
    elif t in _INT_RANGES:
        if isinstance(v, bool) or not isinstance(v, int):
            raise MessageValueError(f"{path}: expected an integer, got {v!r}")
        lo, hi = _INT_RANGES[t]
        if not lo <= v <= hi:
            raise MessageValueError(f"{path}: {v} out of range {lo}..{hi} for {t}")
        {
            "byte": w.write_u8,
            "char": w.write_u8,
            "int8": w.write_i8,
            "uint8": w.write_u8,
            "int16": w.write_i16,
            "uint16": w.write_u16,
            "int32": w.write_i32,
            "uint32": w.write_u32,
            "int64": w.write_i64,
            "uint64": w.write_u64,
        }[t](v)
    else:
        raise MessageValueError(f"{path}: unknown primitive type {t!r}")


def _read_struct(r: CdrReader, mt: MessageType) -> dict[str, Any]:
    return {f.name: _read_value(r, f.type) for f in mt.fields}


def _read_value(r: CdrReader, t: FieldType) -> Any:
    if isinstance(t, MessageType):
        return _read_struct(r, t)
    if isinstance(t, Array):
        return [_read_value(r, t.element) for _ in range(t.length)]
    if isinstance(t, Sequence):
        return r.read_sequence(lambda: _read_value(r, t.element), max_length=t.bound)
    readers: dict[str, Callable[[], Any]] = {
        "bool": r.read_bool,
        "string": r.read_string,
        "float32": r.read_f32,
        "float64": r.read_f64,
        "byte": r.read_u8,
        "char": r.read_u8,
        "int8": r.read_i8,
        "uint8": r.read_u8,
        "int16": r.read_i16,
        "uint16": r.read_u16,
        "int32": r.read_i32,
        "uint32": r.read_u32,
        "int64": r.read_i64,
        "uint64": r.read_u64,
    }
    reader = readers.get(t)
    if reader is None:
        raise CdrError(f"unknown primitive type {t!r}")
    return reader()


@dataclass(frozen=True)
class ServiceType:
    ros_name: str  # e.g. "std_srvs/srv/Trigger"
    request: MessageType
    response: MessageType


def _srv(ros_name: str, request: tuple[Field, ...], response: tuple[Field, ...]) -> ServiceType:
    # ROS 2 IDL gives an empty request a placeholder member so the struct is not empty.
    if not request:
        request = (Field("structure_needs_at_least_one_member", "uint8"),)
    return ServiceType(
        ros_name,
        MessageType(f"{ros_name}_Request", request),
        MessageType(f"{ros_name}_Response", response),
    )


# --- builtin / std ---------------------------------------------------------------------------
TIME = MessageType(
    "builtin_interfaces/msg/Time", (Field("sec", "int32"), Field("nanosec", "uint32"))
)
HEADER = MessageType("std_msgs/msg/Header", (Field("stamp", TIME), Field("frame_id", "string")))
BOOL = MessageType("std_msgs/msg/Bool", (Field("data", "bool"),))
UINT8 = MessageType("std_msgs/msg/UInt8", (Field("data", "uint8"),))
STRING = MessageType("std_msgs/msg/String", (Field("data", "string"),))
FLOAT32 = MessageType("std_msgs/msg/Float32", (Field("data", "float32"),))

# --- geometry ----------------------------------------------------------------------------
VECTOR3 = MessageType(
    "geometry_msgs/msg/Vector3",
    (Field("x", "float64"), Field("y", "float64"), Field("z", "float64")),
)
POINT = MessageType(
    "geometry_msgs/msg/Point", (Field("x", "float64"), Field("y", "float64"), Field("z", "float64"))
)
QUATERNION = MessageType(
    "geometry_msgs/msg/Quaternion",
    (
        Field("x", "float64"),
        Field("y", "float64"),
        Field("z", "float64"),
        Field("w", "float64", 1.0),  # Quaternion.msg: float64 w 1
    ),
)
TWIST = MessageType(
    "geometry_msgs/msg/Twist", (Field("linear", VECTOR3), Field("angular", VECTOR3))
)
POSE = MessageType(
    "geometry_msgs/msg/Pose", (Field("position", POINT), Field("orientation", QUATERNION))
)
POSE_WITH_COVARIANCE = MessageType(
    "geometry_msgs/msg/PoseWithCovariance",
    (Field("pose", POSE), Field("covariance", Array("float64", 36))),
)
TWIST_WITH_COVARIANCE = MessageType(
    "geometry_msgs/msg/TwistWithCovariance",
    (Field("twist", TWIST), Field("covariance", Array("float64", 36))),
)

# --- sensors -----------------------------------------------------------------------------
RANGE = MessageType(
    "sensor_msgs/msg/Range",
    (
        Field("header", HEADER),
        Field("radiation_type", "uint8"),
        Field("field_of_view", "float32"),
        Field("min_range", "float32"),
        Field("max_range", "float32"),
        Field("range", "float32"),
        Field("variance", "float32"),  # Jazzy (and Iron); not in Humble
    ),
    constants={"ULTRASOUND": 0, "INFRARED": 1},
)
IMU = MessageType(
    "sensor_msgs/msg/Imu",
    (
        Field("header", HEADER),
        Field("orientation", QUATERNION),
        Field("orientation_covariance", Array("float64", 9)),
        Field("angular_velocity", VECTOR3),
        Field("angular_velocity_covariance", Array("float64", 9)),
        Field("linear_acceleration", VECTOR3),
        Field("linear_acceleration_covariance", Array("float64", 9)),
    ),
)
ODOMETRY = MessageType(
    "nav_msgs/msg/Odometry",
    (
        Field("header", HEADER),
        Field("child_frame_id", "string"),
        Field("pose", POSE_WITH_COVARIANCE),
        Field("twist", TWIST_WITH_COVARIANCE),
    ),
)

# --- services ----------------------------------------------------------------------------
TRIGGER = _srv("std_srvs/srv/Trigger", (), (Field("success", "bool"), Field("message", "string")))
SET_BOOL = _srv(
    "std_srvs/srv/SetBool",
    (Field("data", "bool"),),
    (Field("success", "bool"), Field("message", "string")),
)
# robot_interfaces/srv/SetSpeedLimit.srv:
#   float64 limit_mps      # requested limit; the firmware clamps to the 1.2 m/s hard cap
#   ---
#   bool success
#   string message
SET_SPEED_LIMIT = _srv(
    "robot_interfaces/srv/SetSpeedLimit",
    (Field("limit_mps", "float64"),),
    (Field("success", "bool"), Field("message", "string")),
)
# robot_interfaces/srv/GetSpeedLimit.srv:
#   ---
#   float64 limit_mps
#   float64 hard_cap_mps
GET_SPEED_LIMIT = _srv(
    "robot_interfaces/srv/GetSpeedLimit",
    (),
    (Field("limit_mps", "float64"), Field("hard_cap_mps", "float64")),
)

MESSAGE_TYPES: dict[str, MessageType] = {
    mt.ros_name: mt
    for mt in (
        TIME,
        HEADER,
        BOOL,
        UINT8,
        STRING,
        FLOAT32,
        VECTOR3,
        POINT,
        QUATERNION,
        TWIST,
        POSE,
        POSE_WITH_COVARIANCE,
        TWIST_WITH_COVARIANCE,
        RANGE,
        IMU,
        ODOMETRY,
    )
}
SERVICE_TYPES: dict[str, ServiceType] = {
    st.ros_name: st for st in (TRIGGER, SET_BOOL, SET_SPEED_LIMIT, GET_SPEED_LIMIT)
}
_BY_DDS_NAME: dict[str, MessageType] = {mt.dds_type_name: mt for mt in MESSAGE_TYPES.values()}
for _st in SERVICE_TYPES.values():
    _BY_DDS_NAME[_st.request.dds_type_name] = _st.request
    _BY_DDS_NAME[_st.response.dds_type_name] = _st.response


def message_type_by_dds_name(dds_type_name: str) -> MessageType | None:
    """Look up ``std_msgs::msg::dds_::Bool_`` (what a topic CREATE carries)."""
    return _BY_DDS_NAME.get(dds_type_name)


def lookup_message_type(name: str) -> MessageType:
    """Accept ``std_msgs/msg/Bool``, ``std_msgs/Bool`` or the DDS name."""
    if name in MESSAGE_TYPES:
        return MESSAGE_TYPES[name]
    parts = name.split("/")
    if len(parts) == 2 and f"{parts[0]}/msg/{parts[1]}" in MESSAGE_TYPES:
        return MESSAGE_TYPES[f"{parts[0]}/msg/{parts[1]}"]
    found = _BY_DDS_NAME.get(name)
    if found is None:
        raise MessageValueError(
            f"unknown message type {name!r}; known: {', '.join(sorted(MESSAGE_TYPES))}"
        )
    return found


# --- names on the wire -------------------------------------------------------------------


def topic_name(ros_topic: str) -> str:
    """ROS topic ``/cmd_vel`` -> DDS topic ``rt/cmd_vel``."""
    return "rt" + _absolute(ros_topic)


def service_request_topic(ros_service: str) -> str:
    return "rq" + _absolute(ros_service) + "Request"


def service_reply_topic(ros_service: str) -> str:
    return "rr" + _absolute(ros_service) + "Reply"


def ros_name_from_topic(dds_topic: str) -> str:
    """``rt/cmd_vel`` -> ``/cmd_vel``; a request/reply topic -> its service name."""
    if dds_topic.startswith("rt/"):
        return dds_topic[2:]
    if dds_topic.startswith("rq/") and dds_topic.endswith("Request"):
        return dds_topic[2 : -len("Request")]
    if dds_topic.startswith("rr/") and dds_topic.endswith("Reply"):
        return dds_topic[2 : -len("Reply")]
    return dds_topic


def _absolute(name: str) -> str:
    if not name or any(c.isspace() for c in name):
        raise MessageValueError(f"invalid ROS name {name!r}")
    return name if name.startswith("/") else "/" + name
