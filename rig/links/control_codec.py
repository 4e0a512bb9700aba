"""The rig's own codec of the control protocol (version 1, docs/control-protocol.md).

Written from the spec, not from the firmware's ``firmware_ref.net.control_proto``: the bench
must not judge the firmware with the firmware's own code. Both codecs are held to the same
byte-for-byte vectors (``tests/control_vectors.json``), so a mistake on either side fails a
test. The rig encodes what a client sends (requests) and decodes what the robot sends
(replies, telemetry); it also decodes requests and encodes replies/telemetry, which the
vector tests and fakes use. Sans-I/O: bytes in, messages out.

The message classes and enums have the same names, fields and values as the firmware's, so a
reader of either finds the other, but they are distinct types.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import ClassVar, TypeVar

MAGIC = b"RC"
PROTOCOL_VERSION = 1
HEADER_SIZE = 8
MAX_DATAGRAM_SIZE = 256
MAX_SEQ = 0xFFFF_FFFF
SHORT_STRING_BYTES = 47  # a short string field: u8 length, then 47 bytes of UTF-8, zero-padded
NO_RSSI = -128
NO_COMMAND_AGE = 0xFFFF_FFFF
TELEMETRY_BASE_BODY_SIZE = 188  # the first telemetry layout, without the Wi-Fi block
TELEMETRY_BODY_SIZE = 240


class ControlProtocolError(ValueError):
    """A datagram that is not a valid version-1 control message."""


class MessageType(enum.IntEnum):
    VELOCITY = 0x01
    RELEASE = 0x02
    SOFT_STOP = 0x03
    RECOVERY_CONFIRM = 0x04
    SET_SPEED_LIMIT = 0x05
    PING = 0x06
    RECOVERY_REQUEST = 0x07
    TEST_HOOK = 0x08  # answered NOT_ENABLED unless the firmware has CONFIG_ROBOT_TEST_HOOKS
    REPLY = 0x81
    TELEMETRY = 0x82


class ResultCode(enum.IntEnum):
    ACCEPTED = 0
    CLAMPED = 1
    NOT_AUTHORITY = 2
    NOT_OPERATOR = 3
    ESTOPPED = 4
    NOT_NORMAL = 5
    MALFORMED = 6
    UNSUPPORTED_VERSION = 7
    UNSUPPORTED_TYPE = 8
    REFUSED_ABOVE_CAP = 9
    INVALID_VALUE = 10
    REPLAYED = 11
    NOT_PENDING = 12
    REFUSED = 13
    NOT_ENABLED = 14


class WireSafetyState(enum.IntEnum):
    SAFETY_NORMAL = 0
    SAFETY_ESTOPPED = 1
    SAFETY_RECOVERY_PENDING = 2
    SAFETY_RELAY_FAULT = 3
    SAFETY_DRIVER_FAULT = 4
    SAFETY_THERMAL_SHUTDOWN = 5
    SAFETY_SELF_TEST = 6
    SAFETY_OTHER = 255


class WireWifiState(enum.IntEnum):
    WIFI_UNKNOWN = 0
    WIFI_IDLE = 1
    WIFI_CONNECTING = 2
    WIFI_RETRY_WAIT = 3
    WIFI_CONNECTED = 4
    WIFI_FAILED = 5
    WIFI_AP_MODE = 6


class ReplyFlag(enum.IntFlag):
    NONE = 0
    HOLDS_AUTHORITY = 0x01
    RESUMED = 0x02


class TelemetryFlag(enum.IntFlag):
    NONE = 0
    ESTOP_ACTIVE = 0x01
    AUTHORITY_HELD = 0x02
    PLAINTEXT_CTRL = 0x04


@dataclass(frozen=True)
class Velocity:
    seq: int
    vx_mps: float
    vy_mps: float
    wz_radps: float
    TYPE: ClassVar[MessageType] = MessageType.VELOCITY


@dataclass(frozen=True)
class Release:
    seq: int
    TYPE: ClassVar[MessageType] = MessageType.RELEASE


@dataclass(frozen=True)
class SoftStop:
    seq: int
    TYPE: ClassVar[MessageType] = MessageType.SOFT_STOP


@dataclass(frozen=True)
class RecoveryConfirm:
    seq: int
    TYPE: ClassVar[MessageType] = MessageType.RECOVERY_CONFIRM


@dataclass(frozen=True)
class RecoveryRequest:
    seq: int
    TYPE: ClassVar[MessageType] = MessageType.RECOVERY_REQUEST


@dataclass(frozen=True)
class SetSpeedLimit:
    seq: int
    speed_limit_mps: float
    TYPE: ClassVar[MessageType] = MessageType.SET_SPEED_LIMIT


@dataclass(frozen=True)
class Ping:
    seq: int
    token: int = 0
    TYPE: ClassVar[MessageType] = MessageType.PING


class TestHookKind(enum.IntEnum):
    PROBE = 0
    STALL_CONTROL_LOOP = 1


@dataclass(frozen=True)
class TestHook:
    """A fault the firmware makes in itself, for benches (test-hook builds only)."""

    __test__ = False  # not a pytest test class
    seq: int
    hook: TestHookKind
    arg: int = 0
    TYPE: ClassVar[MessageType] = MessageType.TEST_HOOK


@dataclass(frozen=True)
class Reply:
    seq: int
    request_type: int
    result: ResultCode
    flags: ReplyFlag = ReplyFlag.NONE
    state: WireSafetyState = WireSafetyState.SAFETY_OTHER
    speed_limit_mps: float = 0.0
    token: int = 0
    TYPE: ClassVar[MessageType] = MessageType.REPLY


@dataclass(frozen=True)
class Telemetry:
    seq: int
    uptime_us: int
    state: WireSafetyState
    reason: str
    flags: TelemetryFlag
    sessions: int
    speed_limit_mps: float
    motor_duty: tuple[float, float, float, float]
    wheel_radps: tuple[float, float, float, float]
    range_m: float
    temperature_c: float
    bus_voltage_v: float
    current_a: float
    heading_deg: float
    last_cmd_age_ms: int
    control_ticks: int
    cmds_accepted: int
    cmds_clamped: int
    cmds_refused: int
    datagrams_dropped: int
    authority_holder: str = ""
    wifi_state: WireWifiState = WireWifiState.WIFI_UNKNOWN
    wifi_ssid: str = ""
    wifi_rssi_dbm: int | None = None
    TYPE: ClassVar[MessageType] = MessageType.TELEMETRY


Request = (
    Velocity | Release | SoftStop | RecoveryConfirm | RecoveryRequest | SetSpeedLimit | Ping
    | TestHook
)
Message = Request | Reply | Telemetry

_EMPTY_REQUESTS: dict[MessageType, type[Release | SoftStop | RecoveryConfirm | RecoveryRequest]]
_EMPTY_REQUESTS = {
    MessageType.RELEASE: Release,
    MessageType.SOFT_STOP: SoftStop,
    MessageType.RECOVERY_CONFIRM: RecoveryConfirm,
    MessageType.RECOVERY_REQUEST: RecoveryRequest,
}


# -- little-endian field helpers (one field at a time, at the offsets of the spec) ---------


def _uint(value: int, size: int, what: str) -> bytes:
    if not 0 <= value < 1 << (8 * size):
        raise ValueError(f"{what} does not fit in {8 * size} unsigned bits: {value}")
    return value.to_bytes(size, "little")


def _f32(value: float, what: str) -> bytes:
    try:
        return struct.pack("<f", value)
    except OverflowError:
        raise ValueError(f"{what} {value!r} does not fit in a 32-bit float") from None


def _short_string(text: str) -> bytes:
    raw = text.encode("utf-8")
    while len(raw) > SHORT_STRING_BYTES:  # cut at a character boundary
        text = text[:-1]
        raw = text.encode("utf-8")
    return bytes((len(raw),)) + raw + bytes(SHORT_STRING_BYTES - len(raw))


class _Reader:
    """Reads a datagram's fields in order; every failure is a ControlProtocolError."""

    def __init__(self, data: bytes, at: int) -> None:
        self.data = data
        self.at = at

    def take(self, size: int) -> bytes:
        chunk = self.data[self.at : self.at + size]
        self.at += size
        return chunk

    def u(self, size: int) -> int:
        return int.from_bytes(self.take(size), "little")

    def i8(self) -> int:
        return int.from_bytes(self.take(1), "little", signed=True)

    def f32(self) -> float:
        value: float = struct.unpack("<f", self.take(4))[0]
        return value

    def zeros(self, size: int, what: str) -> None:
        if any(self.take(size)):
            raise ControlProtocolError(f"{what} is not zero")

    def short_string(self, what: str) -> str:
        length = self.u(1)
        body = self.take(SHORT_STRING_BYTES)
        if length > SHORT_STRING_BYTES:
            raise ControlProtocolError(f"{what} length {length} is over {SHORT_STRING_BYTES}")
        if any(body[length:]):
            raise ControlProtocolError(f"{what} padding is not zero")
        try:
            return body[:length].decode("utf-8")
        except UnicodeDecodeError:
            raise ControlProtocolError(f"{what} is not UTF-8") from None


E = TypeVar("E", bound=enum.IntEnum)
F = TypeVar("F", bound=enum.IntFlag)


def _member(cls: type[E], value: int, what: str) -> E:
    try:
        return cls(value)
    except ValueError:
        raise ControlProtocolError(f"{what} {value} is not defined") from None


def _flags(cls: type[F], value: int, what: str) -> F:
    known = 0
    for member in cls:
        known |= int(member)
    if value & ~known:
        raise ControlProtocolError(f"{what} 0x{value:02x} has undefined bits")
    return cls(value)


# -- encode ----------------------------------------------------------------------------------


def encode(message: Message) -> bytes:
    """One datagram for ``message``; ValueError for a field the wire cannot carry."""
    out = bytearray(MAGIC)
    out.append(PROTOCOL_VERSION)
    out.append(int(message.TYPE))
    out += _uint(message.seq, 4, "seq")
    match message:
        case Velocity():
            out += _f32(message.vx_mps, "vx") + _f32(message.vy_mps, "vy")
            out += _f32(message.wz_radps, "wz")
        case SetSpeedLimit():
            out += _f32(message.speed_limit_mps, "speed limit")
        case Ping():
            out += _uint(message.token, 8, "ping token")
        case TestHook():
            out += _uint(int(message.hook), 1, "test hook") + bytes(3)
            out += _uint(message.arg, 4, "test hook arg")
        case Reply():
            out += _uint(message.request_type, 1, "request type")
            out.append(int(ResultCode(message.result)))
            out.append(int(message.flags) & 0xFF)
            out.append(int(WireSafetyState(message.state)))
            out += _f32(message.speed_limit_mps, "speed limit")
            out += _uint(message.token, 8, "reply token")
        case Telemetry():
            out += _encode_telemetry(message)
        case _:  # the requests without a body
            pass
    return bytes(out)


def _encode_telemetry(t: Telemetry) -> bytes:
    out = bytearray(_uint(t.uptime_us, 8, "uptime"))
    out.append(int(WireSafetyState(t.state)))
    out.append(int(t.flags) & 0xFF)
    out += _uint(t.sessions, 1, "session count")
    out.append(0)
    out += _f32(t.speed_limit_mps, "speed limit")
    for value in (*t.motor_duty, *t.wheel_radps):
        out += _f32(value, "motor value")
    for value, what in (
        (t.range_m, "range"),
        (t.temperature_c, "temperature"),
        (t.bus_voltage_v, "bus voltage"),
        (t.current_a, "current"),
        (t.heading_deg, "heading"),
    ):
        out += _f32(value, what)
    for count in (
        t.last_cmd_age_ms,
        t.control_ticks,
        t.cmds_accepted,
        t.cmds_clamped,
        t.cmds_refused,
        t.datagrams_dropped,
    ):
        out += _uint(count, 4, "telemetry counter")
    out += _short_string(t.reason) + _short_string(t.authority_holder)
    rssi = NO_RSSI if t.wifi_rssi_dbm is None else t.wifi_rssi_dbm
    if t.wifi_rssi_dbm is not None and not NO_RSSI < rssi <= 127:
        raise ValueError(f"Wi-Fi RSSI must be -127..127 dBm, got {rssi}")
    out.append(int(WireWifiState(t.wifi_state)))
    out += rssi.to_bytes(1, "little", signed=True) + bytes(2)
    out += _short_string(t.wifi_ssid)
    return bytes(out)


# -- decode ----------------------------------------------------------------------------------

_BODY_SIZES = {
    MessageType.VELOCITY: (12,),
    MessageType.RELEASE: (0,),
    MessageType.SOFT_STOP: (0,),
    MessageType.RECOVERY_CONFIRM: (0,),
    MessageType.RECOVERY_REQUEST: (0,),
    MessageType.SET_SPEED_LIMIT: (4,),
    MessageType.PING: (8,),
    MessageType.TEST_HOOK: (8,),
    MessageType.REPLY: (16,),
    MessageType.TELEMETRY: (TELEMETRY_BASE_BODY_SIZE, TELEMETRY_BODY_SIZE),
}


def decode(data: bytes) -> Message:
    """The message in one datagram; raises only :class:`ControlProtocolError`."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ControlProtocolError(f"a datagram is bytes, not {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_DATAGRAM_SIZE:
        raise ControlProtocolError(f"{len(data)} bytes is over the {MAX_DATAGRAM_SIZE} maximum")
    if len(data) < HEADER_SIZE:
        raise ControlProtocolError(f"{len(data)} bytes is shorter than the 8-byte header")
    if data[:2] != MAGIC:
        raise ControlProtocolError(f"bad magic {data[:2]!r}")
    if data[2] != PROTOCOL_VERSION:
        raise ControlProtocolError(f"protocol version {data[2]} is not {PROTOCOL_VERSION}")
    kind = _member(MessageType, data[3], "message type")
    seq = int.from_bytes(data[4:8], "little")
    if len(data) - HEADER_SIZE not in _BODY_SIZES[kind]:
        raise ControlProtocolError(f"{kind.name} with a {len(data) - HEADER_SIZE}-byte body")
    r = _Reader(data, HEADER_SIZE)
    if kind in _EMPTY_REQUESTS:
        return _EMPTY_REQUESTS[kind](seq)
    if kind is MessageType.VELOCITY:
        return Velocity(seq, r.f32(), r.f32(), r.f32())
    if kind is MessageType.SET_SPEED_LIMIT:
        return SetSpeedLimit(seq, r.f32())
    if kind is MessageType.PING:
        return Ping(seq, r.u(8))
    if kind is MessageType.TEST_HOOK:
        hook = _member(TestHookKind, r.u(1), "test hook")
        r.zeros(3, "test hook reserved bytes")
        return TestHook(seq, hook, r.u(4))
    if kind is MessageType.REPLY:
        request_type = r.u(1)
        result = _member(ResultCode, r.u(1), "result code")
        flags = _flags(ReplyFlag, r.u(1), "reply flags")
        state = _member(WireSafetyState, r.u(1), "safety state")
        return Reply(seq, request_type, result, flags, state, r.f32(), r.u(8))
    return _decode_telemetry(seq, r, len(data) - HEADER_SIZE == TELEMETRY_BODY_SIZE)


def _decode_telemetry(seq: int, r: _Reader, has_wifi: bool) -> Telemetry:
    uptime = r.u(8)
    state = _member(WireSafetyState, r.u(1), "safety state")
    flags = _flags(TelemetryFlag, r.u(1), "telemetry flags")
    sessions = r.u(1)
    r.zeros(1, "telemetry reserved byte")
    limit = r.f32()
    duty = (r.f32(), r.f32(), r.f32(), r.f32())
    wheels = (r.f32(), r.f32(), r.f32(), r.f32())
    range_m, temperature, bus_v, current, heading = (r.f32() for _ in range(5))
    age, ticks, accepted, clamped, refused, dropped = (r.u(4) for _ in range(6))
    reason = r.short_string("reason")
    holder = r.short_string("authority holder")
    wifi_state, ssid, rssi = WireWifiState.WIFI_UNKNOWN, "", None
    if has_wifi:
        wifi_state = _member(WireWifiState, r.u(1), "Wi-Fi state")
        raw_rssi = r.i8()
        rssi = None if raw_rssi == NO_RSSI else raw_rssi
        r.zeros(2, "telemetry Wi-Fi reserved bytes")
        ssid = r.short_string("Wi-Fi SSID")
    return Telemetry(
        seq, uptime, state, reason, flags, sessions, limit, duty, wheels, range_m,
        temperature, bus_v, current, heading, age, ticks, accepted, clamped, refused, dropped,
        holder, wifi_state, ssid, rssi,
    )  # fmt: skip


def decode_telemetry(data: bytes) -> Telemetry:
    """A telemetry datagram; any other message is a ControlProtocolError here."""
    message = decode(data)
    if not isinstance(message, Telemetry):
        raise ControlProtocolError(f"{message.TYPE.name} where telemetry was expected")
    return message
