"""ROS 2 (Jazzy) message layouts in XCDR1 as micro-ROS puts them on the XRCE link.

Vectors: the fact sheet section 6 layouts (Twist 6 x f64 = 48 bytes, Bool 1 byte, Range
with variance after range in Iron+, Imu pad to 8 after the header, Trigger response bool +
pad 3 + string) and the .msg definitions of ros2/common_interfaces (jazzy) for field order.
Names: rmw_microxrcedds ``utils.c`` (``rt`` topic prefix, ``rq``/``rr`` + Request/Reply).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.xrce.cdr import CdrError
from firmware_ref.xrce.types import (
    BOOL,
    GET_SPEED_LIMIT,
    IMU,
    MESSAGE_TYPES,
    ODOMETRY,
    RANGE,
    SERVICE_TYPES,
    SET_BOOL,
    SET_SPEED_LIMIT,
    STRING,
    TRIGGER,
    TWIST,
    Array,
    FieldType,
    MessageType,
    MessageValueError,
    Sequence,
    lookup_message_type,
    message_type_by_dds_name,
    ros_name_from_topic,
    service_reply_topic,
    service_request_topic,
    topic_name,
)

pytestmark = pytest.mark.req("NET-UROS")


def test_dds_type_names() -> None:
    assert BOOL.dds_type_name == "std_msgs::msg::dds_::Bool_"  # fact sheet section 5 dump
    assert TWIST.dds_type_name == "geometry_msgs::msg::dds_::Twist_"
    assert RANGE.dds_type_name == "sensor_msgs::msg::dds_::Range_"
    assert TRIGGER.request.dds_type_name == "std_srvs::srv::dds_::Trigger_Request_"
    assert TRIGGER.response.dds_type_name == "std_srvs::srv::dds_::Trigger_Response_"
    assert (
        SET_SPEED_LIMIT.request.dds_type_name
        == "robot_interfaces::srv::dds_::SetSpeedLimit_Request_"
    )
    assert message_type_by_dds_name("sensor_msgs::msg::dds_::Imu_") is IMU
    assert lookup_message_type("geometry_msgs/Twist") is TWIST
    with pytest.raises(MessageValueError, match="unknown message type"):
        lookup_message_type("foo/Bar")


def test_topic_and_service_names() -> None:
    assert topic_name("/emergency_stop_state") == "rt/emergency_stop_state"
    assert topic_name("cmd_vel") == "rt/cmd_vel"
    assert service_request_topic("/confirm_reset") == "rq/confirm_resetRequest"
    assert service_reply_topic("/confirm_reset") == "rr/confirm_resetReply"
    assert ros_name_from_topic("rt/ultrasonic/front") == "/ultrasonic/front"
    assert ros_name_from_topic("rq/confirm_resetRequest") == "/confirm_reset"
    with pytest.raises(MessageValueError):
        topic_name("bad name")


def test_bool_and_twist_layouts() -> None:
    assert BOOL.encode({"data": True}) == b"\x01"
    data = TWIST.encode({"linear": {"x": 1.0, "y": 2.0}, "angular": {"z": -0.5}})
    assert len(data) == 48
    assert struct.unpack("<6d", data) == (1.0, 2.0, 0.0, 0.0, 0.0, -0.5)
    assert TWIST.decode(data)["angular"]["z"] == -0.5
    assert len(TWIST.encode(TWIST.default(), little_endian=False)) == 48


def test_range_layout_with_jazzy_variance() -> None:
    value = {
        "header": {"stamp": {"sec": 7, "nanosec": 9}, "frame_id": "us"},
        "radiation_type": RANGE.constants["ULTRASOUND"],
        "field_of_view": 0.5,
        "min_range": 0.02,
        "max_range": 4.0,
        "range": 1.25,
        "variance": 0.25,
    }
    data = RANGE.encode(value)
    # stamp (8) | frame_id u32 3 "us\0" (7) | radiation_type u8 at 15 | 5 x f32 from 16
    assert data[:15] == struct.pack("<iI", 7, 9) + struct.pack("<I", 3) + b"us\x00"
    assert data[15] == 0
    assert struct.unpack("<5f", data[16:]) == struct.unpack(
        "<5f", struct.pack("<5f", 0.5, 0.02, 4.0, 1.25, 0.25)
    )
    assert len(data) == 36
    assert [f.name for f in RANGE.fields][-2:] == ["range", "variance"]


def test_imu_pads_to_eight_after_the_header_and_fits_one_slot() -> None:
    value = IMU.default()
    value["header"]["frame_id"] = "imu_link"
    value["orientation"]["w"] = 1.0
    data = IMU.encode(value)
    # header: 8 + 4 + 9 = 21 bytes, orientation f64 aligned to 24
    assert data[21:24] == bytes(3)
    assert struct.unpack_from("<4d", data, 24) == (0.0, 0.0, 0.0, 1.0)
    assert len(data) == 24 + 32 + 72 + 24 + 72 + 24 + 72 == 320
    assert len(data) <= 508  # one reliable slot at the default MTU


def test_quaternion_default_is_identity() -> None:
    assert IMU.default()["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def test_services() -> None:
    # An empty request is one placeholder byte (rosidl adds structure_needs_at_least_one_member).
    assert TRIGGER.request.encode({}) == b"\x00"
    assert TRIGGER.response.encode({"success": True, "message": "ok"}) == (
        b"\x01\x00\x00\x00" + struct.pack("<I", 3) + b"ok\x00"
    )
    assert SET_BOOL.request.encode({"data": True}) == b"\x01"
    assert SET_SPEED_LIMIT.request.encode({"limit_mps": 0.8}) == struct.pack("<d", 0.8)
    assert GET_SPEED_LIMIT.response.decode(struct.pack("<2d", 1.0, 1.2)) == {
        "limit_mps": 1.0,
        "hard_cap_mps": 1.2,
    }


def test_odometry_layout_size() -> None:
    data = ODOMETRY.encode(ODOMETRY.default())
    # header 13 -> child_frame_id at 16: 5 -> 21, pose f64 at 24: 56 + 288, twist 48 + 288
    assert len(data) == 24 + 56 + 288 + 48 + 288


@pytest.mark.parametrize(
    ("mt", "value", "match"),
    [
        (BOOL, {"data": 1}, "true/false"),
        (BOOL, {"datum": True}, "unknown field"),
        (STRING, {"data": 5}, "string"),
        (TWIST, {"linear": {"x": "fast"}}, "number"),
        (RANGE, {"radiation_type": 300}, "out of range"),
        (IMU, {"orientation_covariance": [0.0] * 8}, "9 elements"),
        (TWIST, {"linear": 3}, "mapping"),
    ],
)
def test_bad_values_are_rejected_with_the_field_path(
    mt: MessageType, value: dict[str, Any], match: str
) -> None:
    with pytest.raises(MessageValueError, match=match):
        mt.encode(value)


def test_short_or_wrong_sample_is_a_cdr_error() -> None:
    with pytest.raises(CdrError):
        TWIST.decode(bytes(47))
    with pytest.raises(CdrError, match="left over"):
        BOOL.decode(bytes(8))


def _strategy(t: FieldType) -> st.SearchStrategy[Any]:
    if isinstance(t, MessageType):
        return st.fixed_dictionaries({f.name: _strategy(f.type) for f in t.fields})
    if isinstance(t, Array):
        return st.lists(_strategy(t.element), min_size=t.length, max_size=t.length)
    if isinstance(t, Sequence):
        return st.lists(_strategy(t.element), max_size=t.bound or 5)
    return {
        "bool": st.booleans(),
        "string": st.text(max_size=12).filter(lambda s: "\x00" not in s),
        "float32": st.floats(width=32, allow_nan=False),
        "float64": st.floats(allow_nan=False),
        "uint8": st.integers(0, 255),
        "int32": st.integers(-(2**31), 2**31 - 1),
        "uint32": st.integers(0, 2**32 - 1),
    }[t]


ALL_TYPES = list(MESSAGE_TYPES.values()) + [
    m for s in SERVICE_TYPES.values() for m in (s.request, s.response)
]


@pytest.mark.parametrize("mt", ALL_TYPES, ids=lambda m: m.ros_name)
def test_round_trip_every_type(mt: MessageType) -> None:
    @settings(deadline=None)
    @given(_strategy(mt), st.booleans())
    def check(value: dict[str, Any], little: bool) -> None:
        got = mt.decode(mt.encode(value, little), little)
        assert _same(got, value)

    check()


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float):
        return a == b or (math.isinf(a) and a == b)
    return bool(a == b)
