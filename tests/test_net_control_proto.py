"""The control-channel codec: exact layout, strict decoding, round trips and fuzzing."""

from __future__ import annotations

import contextlib
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.net import control_proto as cp

f32 = st.floats(width=32, allow_nan=False)
f32_any = st.floats(width=32)
u32 = st.integers(0, cp.MAX_SEQ)
u64 = st.integers(0, (1 << 64) - 1)
short_text = st.text(max_size=20).filter(lambda s: len(s.encode()) <= cp.SHORT_STRING_BYTES)
quad = st.tuples(f32, f32, f32, f32)

requests = st.one_of(
    st.builds(cp.Velocity, u32, f32, f32, f32),
    st.builds(cp.Release, u32),
    st.builds(cp.SoftStop, u32),
    st.builds(cp.RecoveryConfirm, u32),
    st.builds(cp.RecoveryRequest, u32),
    st.builds(cp.SetSpeedLimit, u32, f32),
    st.builds(cp.Ping, u32, u64),
    st.builds(cp.TestHook, u32, st.sampled_from(cp.TestHookKind), u32),
)
replies = st.builds(
    cp.Reply,
    u32,
    st.integers(0, 255),
    st.sampled_from(cp.ResultCode),
    st.sampled_from([cp.ReplyFlag(v) for v in range(4)]),
    st.sampled_from(cp.WireSafetyState),
    f32,
    u64,
)
telemetry = st.builds(
    cp.Telemetry,
    seq=u32,
    uptime_us=u64,
    state=st.sampled_from(cp.WireSafetyState),
    reason=short_text,
    flags=st.sampled_from([cp.TelemetryFlag(v) for v in range(8)]),
    sessions=st.integers(0, 255),
    speed_limit_mps=f32,
    motor_duty=quad,
    wheel_radps=quad,
    range_m=f32,
    temperature_c=f32,
    bus_voltage_v=f32,
    current_a=f32,
    heading_deg=f32,
    last_cmd_age_ms=u32,
    control_ticks=u32,
    cmds_accepted=u32,
    cmds_clamped=u32,
    cmds_refused=u32,
    datagrams_dropped=u32,
    authority_holder=short_text,
)


@given(st.one_of(requests, replies, telemetry))
@settings(max_examples=300, deadline=None)
def test_round_trip_is_exact(message: cp.Message) -> None:
    data = cp.encode(message)
    assert len(data) == cp.HEADER_SIZE + cp.BODY_SIZE[message.TYPE]
    assert len(data) <= cp.MAX_DATAGRAM_SIZE
    assert cp.decode(data) == message


@given(st.builds(cp.Velocity, u32, f32_any, f32_any, f32_any))
def test_non_finite_velocity_survives_the_wire(message: cp.Velocity) -> None:
    # the firmware, not the codec, decides that a NaN command means "stop"
    back = cp.decode(cp.encode(message))
    assert isinstance(back, cp.Velocity)
    for a, b in zip(
        (message.vx_mps, message.vy_mps, message.wz_radps),
        (back.vx_mps, back.vy_mps, back.wz_radps),
        strict=True,
    ):
        assert (math.isnan(a) and math.isnan(b)) or a == b


@given(st.binary(max_size=400))
@settings(max_examples=1500, deadline=None)
def test_decoder_raises_only_its_own_error_on_random_bytes(data: bytes) -> None:
    try:
        message = cp.decode(data)
    except cp.ControlProtocolError:
        return
    assert cp.decode(cp.encode(message)) == message  # anything accepted is canonical


@given(st.one_of(requests, replies, telemetry), st.data())
@settings(max_examples=500, deadline=None)
def test_decoder_on_mutated_valid_messages(message: cp.Message, data: st.DataObject) -> None:
    raw = bytearray(cp.encode(message))
    op = data.draw(st.sampled_from(["flip", "truncate", "extend"]))
    if op == "flip":
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
    elif op == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        raw += data.draw(st.binary(min_size=1, max_size=8))
    with contextlib.suppress(cp.ControlProtocolError):
        cp.decode(bytes(raw))
    if op != "flip":
        with pytest.raises(cp.ControlProtocolError):
            cp.decode(bytes(raw))


def test_velocity_layout_is_little_endian_and_fixed() -> None:
    data = cp.encode(cp.Velocity(0x01020304, 0.5, -0.25, 1.0))
    assert data[:2] == b"RC"
    assert data[2] == cp.PROTOCOL_VERSION
    assert data[3] == 0x01
    assert data[4:8] == bytes([4, 3, 2, 1])
    assert struct.unpack("<fff", data[8:]) == (0.5, -0.25, 1.0)
    assert len(data) == 20


def test_test_hook_layout_and_strictness() -> None:
    data = cp.encode(cp.TestHook(5, cp.TestHookKind.STALL_CONTROL_LOOP, 1500))
    assert data[3] == 0x08 and data[8] == 1 and data[9:12] == bytes(3)
    assert struct.unpack("<I", data[12:]) == (1500,)
    assert cp.decode(data) == cp.TestHook(5, cp.TestHookKind.STALL_CONTROL_LOOP, 1500)
    with pytest.raises(cp.MalformedMessage, match="reserved"):
        cp.decode(data[:9] + b"\x01" + data[10:])
    with pytest.raises(cp.MalformedMessage, match="test hook"):
        cp.decode(data[:8] + b"\x09" + data[9:])


def test_sizes_documented_in_the_protocol_doc() -> None:
    # docs/control-protocol.md lists these totals; keep both in step
    totals = {t.name: cp.HEADER_SIZE + n for t, n in cp.BODY_SIZE.items()}
    assert totals == {
        "VELOCITY": 20,
        "RELEASE": 8,
        "SOFT_STOP": 8,
        "RECOVERY_CONFIRM": 8,
        "RECOVERY_REQUEST": 8,
        "SET_SPEED_LIMIT": 12,
        "PING": 16,
        "TEST_HOOK": 16,
        "REPLY": 24,
        "TELEMETRY": 248,
    }


@pytest.mark.parametrize(
    ("data", "error", "seq"),
    [
        (b"", cp.MalformedMessage, None),
        (b"RC\x01", cp.MalformedMessage, None),
        (b"XX\x01\x06" + bytes(12), cp.MalformedMessage, None),
        (b"RC\x02\x06\x07\x00\x00\x00" + bytes(8), cp.UnsupportedVersion, 7),
        (b"RC\x01\x7f\x09\x00\x00\x00", cp.UnknownMessageType, 9),
        (b"RC\x01\x01\x05\x00\x00\x00" + bytes(11), cp.MalformedMessage, 5),
        (b"RC\x01\x02\x05\x00\x00\x00\x00", cp.MalformedMessage, 5),
        (bytes(cp.MAX_DATAGRAM_SIZE + 1), cp.MalformedMessage, None),
    ],
)
def test_malformed_inputs_name_what_is_wrong(
    data: bytes, error: type[cp.ControlProtocolError], seq: int | None
) -> None:
    with pytest.raises(error) as info:
        cp.decode(data)
    assert info.value.seq == seq
    assert str(info.value)


def test_undefined_enum_values_and_bad_strings_are_malformed() -> None:
    reply = bytearray(cp.encode(cp.Reply(1, 1, cp.ResultCode.ACCEPTED)))
    reply[cp.HEADER_SIZE + 1] = 200  # result code
    with pytest.raises(cp.MalformedMessage, match="result code"):
        cp.decode(bytes(reply))
    tele = cp.Telemetry(
        1, 0, cp.WireSafetyState.SAFETY_NORMAL, "ok", cp.TelemetryFlag.NONE, 0, 1.0,
        (0.0,) * 4, (0.0,) * 4, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0,
    )  # fmt: skip
    raw = bytearray(cp.encode(tele))
    reason_at = cp.HEADER_SIZE + cp.TELEMETRY_BASE_BODY_SIZE - 2 * 48
    raw[reason_at] = 60  # length beyond the field
    with pytest.raises(cp.MalformedMessage, match="reason"):
        cp.decode(bytes(raw))
    raw = bytearray(cp.encode(tele))
    raw[reason_at + 1] = 0xFF  # invalid UTF-8 inside the declared length
    with pytest.raises(cp.MalformedMessage, match="UTF-8"):
        cp.decode(bytes(raw))
    raw = bytearray(cp.encode(tele))
    raw[reason_at + 40] = 1  # non-zero padding
    with pytest.raises(cp.MalformedMessage, match="padding"):
        cp.decode(bytes(raw))


def test_long_strings_are_cut_at_a_character_boundary() -> None:
    tele = cp.Telemetry(
        1, 0, cp.WireSafetyState.SAFETY_NORMAL, "é" * 40, cp.TelemetryFlag.NONE, 0, 1.0,
        (0.0,) * 4, (0.0,) * 4, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, "x" * 60,
    )  # fmt: skip
    back = cp.decode(cp.encode(tele))
    assert isinstance(back, cp.Telemetry)
    assert back.reason == "é" * 23
    assert back.authority_holder == "x" * cp.SHORT_STRING_BYTES


def test_unrepresentable_fields_are_refused_on_encode() -> None:
    with pytest.raises(ValueError, match="32-bit"):
        cp.encode(cp.Velocity(1, 1e300, 0.0, 0.0))
    with pytest.raises(ValueError, match="seq"):
        cp.encode(cp.Ping(-1))
    with pytest.raises(ValueError, match="seq"):
        cp.encode(cp.Ping(1 << 32))


def test_decode_request_refuses_robot_side_messages() -> None:
    with pytest.raises(cp.MalformedMessage, match="sent by the robot"):
        cp.decode_request(cp.encode(cp.Reply(3, 1, cp.ResultCode.ACCEPTED)))
    assert cp.decode_request(cp.encode(cp.Ping(3, 9))) == cp.Ping(3, 9)


def test_state_names_map_from_the_firmware() -> None:
    assert cp.WireSafetyState.from_name("SAFETY_ESTOPPED") is cp.WireSafetyState.SAFETY_ESTOPPED
    assert cp.WireSafetyState.from_name("recovery_pending") is (
        cp.WireSafetyState.SAFETY_RECOVERY_PENDING
    )
    assert cp.WireSafetyState.from_name("SOMETHING_NEW") is cp.WireSafetyState.SAFETY_OTHER


@given(st.sampled_from(list(cp.MessageType)), u32, st.data())
@settings(max_examples=800, deadline=None)
def test_decoder_on_valid_headers_with_random_bodies(
    msg_type: cp.MessageType, seq: int, data: st.DataObject
) -> None:
    size = cp.BODY_SIZE[msg_type]
    body = data.draw(st.one_of(st.binary(min_size=size, max_size=size), st.binary(max_size=220)))
    raw = cp.HEADER.pack(cp.MAGIC, cp.PROTOCOL_VERSION, msg_type, seq) + body
    try:
        message = cp.decode(raw)
    except cp.ControlProtocolError as exc:
        assert exc.seq == seq  # the header was readable, so a reply can name the request
        return
    assert message.seq == seq
    assert message.TYPE is msg_type
