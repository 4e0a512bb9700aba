"""The control-channel wire format (version 1): request, reply and telemetry datagrams.

Sans-I/O codec only: bytes in, message objects out (and back); it knows nothing of sockets,
DTLS, authority or the safety core. The format is specified in docs/control-protocol.md.

Every datagram starts with the same 8-byte little-endian header::

    offset size field
    0      2    magic    b"RC"
    2      1    version  PROTOCOL_VERSION (1)
    3      1    type     MessageType
    4      4    seq      u32 request id chosen by the sender (replies echo it)

followed by a body whose size is fixed per type. The decoder is strict: wrong magic, an
unknown version or type, a body of the wrong size, undefined enum values, bad strings or
non-zero padding all raise a :class:`ControlProtocolError` subclass, and nothing else.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import ClassVar

MAGIC = b"RC"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<2sBBI")
HEADER_SIZE = HEADER.size
MAX_SEQ = 0xFFFF_FFFF
# The largest datagram any version-1 message needs; anything bigger is dropped unread.
MAX_DATAGRAM_SIZE = 256
SHORT_STRING_BYTES = 47  # capacity of a length-prefixed string field (48 bytes on the wire)


class ControlProtocolError(ValueError):
    """A datagram is not a valid control message; ``seq``/``msg_type`` are set when the header
    was readable, so a reply can still name the request."""

    def __init__(self, message: str, seq: int | None = None, msg_type: int | None = None) -> None:
        super().__init__(message)
        self.seq = seq
        self.msg_type = msg_type


class MalformedMessage(ControlProtocolError):
    """Wrong magic, size, enum value, string or padding."""


class UnsupportedVersion(ControlProtocolError):
    """The header names a protocol version this firmware does not speak."""


class UnknownMessageType(ControlProtocolError):
    """The header names a message type that version 1 does not define."""


class MessageType(enum.IntEnum):
    VELOCITY = 0x01
    RELEASE = 0x02
    SOFT_STOP = 0x03
    RECOVERY_CONFIRM = 0x04
    SET_SPEED_LIMIT = 0x05
    PING = 0x06
    RECOVERY_REQUEST = 0x07
    TEST_HOOK = 0x08  # firmware built with CONFIG_ROBOT_TEST_HOOKS only (else NOT_ENABLED)
    REPLY = 0x81
    TELEMETRY = 0x82


class ResultCode(enum.IntEnum):
    """What happened to a request; every request gets exactly one reply carrying one."""

    ACCEPTED = 0
    CLAMPED = 1  # accepted, but scaled down to the speed limit (SAFE-CLAMP)
    NOT_AUTHORITY = 2  # another session holds authority, or release by a non-holder
    NOT_OPERATOR = 3  # this identity is not on the operator allow-list (NET-ALLOWLIST)
    ESTOPPED = 4  # E-stop (button, watchdog, relay fault) is active: motors stay stopped
    NOT_NORMAL = 5  # another non-NORMAL state (recovery pending, driver/thermal fault)
    MALFORMED = 6
    UNSUPPORTED_VERSION = 7
    UNSUPPORTED_TYPE = 8
    REFUSED_ABOVE_CAP = 9  # speed limit above the 1.2 m/s hard cap: limit unchanged
    INVALID_VALUE = 10  # non-finite or non-positive value (a non-finite velocity also stops)
    REPLAYED = 11  # seq not newer than the last one seen in this session
    NOT_PENDING = 12  # recovery confirm while no recovery is pending
    REFUSED = 13  # refused for another reason (e.g. the plaintext channel is disabled)
    NOT_ENABLED = 14  # a TEST_HOOK to a firmware built without CONFIG_ROBOT_TEST_HOOKS


class WireSafetyState(enum.IntEnum):
    """The safety state as carried on the wire; names match the firmware's SAFETY_* states."""

    SAFETY_NORMAL = 0
    SAFETY_ESTOPPED = 1
    SAFETY_RECOVERY_PENDING = 2
    SAFETY_RELAY_FAULT = 3
    SAFETY_DRIVER_FAULT = 4
    SAFETY_THERMAL_SHUTDOWN = 5
    SAFETY_SELF_TEST = 6  # boot or post-service relay self-test
    SAFETY_OTHER = 255

    @classmethod
    def from_name(cls, name: str) -> WireSafetyState:
        """Map a firmware state name ("SAFETY_ESTOPPED" or "ESTOPPED") to its wire value."""
        key = name.upper()
        if not key.startswith("SAFETY_"):
            key = "SAFETY_" + key
        return cls.__members__.get(key, cls.SAFETY_OTHER)


class WireWifiState(enum.IntEnum):
    """The Wi-Fi station's state (firmware_ref.wifi.WifiState) as carried in telemetry."""

    WIFI_UNKNOWN = 0  # a sender without the Wi-Fi block, or no Wi-Fi task
    WIFI_IDLE = 1
    WIFI_CONNECTING = 2
    WIFI_RETRY_WAIT = 3
    WIFI_CONNECTED = 4
    WIFI_FAILED = 5
    WIFI_AP_MODE = 6

    @classmethod
    def from_name(cls, name: str) -> WireWifiState:
        return cls.__members__.get("WIFI_" + name.upper(), cls.WIFI_UNKNOWN)


NO_RSSI = -128  # the wire's "no signal" (not connected)


class ReplyFlag(enum.IntFlag):
    NONE = 0
    HOLDS_AUTHORITY = 0x01  # after this request, the sender holds authority
    RESUMED = 0x02  # this DTLS session resumed an earlier control session of the same identity


class TelemetryFlag(enum.IntFlag):
    NONE = 0
    ESTOP_ACTIVE = 0x01  # /emergency_stop_state
    AUTHORITY_HELD = 0x02
    PLAINTEXT_CTRL = 0x04  # CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL is on


@dataclass(frozen=True)
class Velocity:
    """A /cmd_vel twist in the body frame (REP-103)."""

    seq: int
    vx_mps: float
    vy_mps: float
    wz_radps: float
    TYPE: ClassVar[MessageType] = MessageType.VELOCITY


@dataclass(frozen=True)
class Release:
    """Give up authority (only the holder can)."""

    seq: int
    TYPE: ClassVar[MessageType] = MessageType.RELEASE


@dataclass(frozen=True)
class SoftStop:
    """Stop the motors now (any authenticated session may; stopping never needs authority)."""

    seq: int
    TYPE: ClassVar[MessageType] = MessageType.SOFT_STOP


@dataclass(frozen=True)
class RecoveryConfirm:
    """The operator's confirmation that moves RECOVERY_PENDING to NORMAL (SAFE-RECOVERY)."""

    seq: int
    TYPE: ClassVar[MessageType] = MessageType.RECOVERY_CONFIRM


@dataclass(frozen=True)
class RecoveryRequest:
    """The operator's ``safety_reset()``: first step of the two-step recovery (SAFE-RECOVERY).

    Needed after a software stop (soft stop, watchdog, relay mismatch, driver or thermal fault,
    recovery timeout), where no button release starts recovery by itself."""

    seq: int
    TYPE: ClassVar[MessageType] = MessageType.RECOVERY_REQUEST


@dataclass(frozen=True)
class SetSpeedLimit:
    seq: int
    speed_limit_mps: float
    TYPE: ClassVar[MessageType] = MessageType.SET_SPEED_LIMIT


@dataclass(frozen=True)
class Ping:
    """Liveness check; the reply echoes ``token`` (round-trip timing, keeps the session alive)."""

    seq: int
    token: int = 0
    TYPE: ClassVar[MessageType] = MessageType.PING


class TestHookKind(enum.IntEnum):
    """What a TEST_HOOK asks the firmware to do to itself (a fault no bench makes)."""

    PROBE = 0  # nothing: ACCEPTED tells the hooks are built in
    STALL_CONTROL_LOOP = 1  # hold the control task for ``arg`` ms (the watchdog keeps counting)


# Longest stall a TEST_HOOK may ask for (ms); the watchdog trips after 1000.
MAX_TEST_HOOK_STALL_MS = 60_000


@dataclass(frozen=True)
class TestHook:
    """A test-only fault the firmware makes in itself (CONFIG_ROBOT_TEST_HOOKS=y builds)."""

    __test__ = False  # not a pytest test class
    seq: int
    hook: TestHookKind
    arg: int = 0
    TYPE: ClassVar[MessageType] = MessageType.TEST_HOOK


@dataclass(frozen=True)
class Reply:
    seq: int  # the request's seq (0 if the request's header was unreadable)
    request_type: int  # the request's type byte as received (may be unknown)
    result: ResultCode
    flags: ReplyFlag = ReplyFlag.NONE
    state: WireSafetyState = WireSafetyState.SAFETY_OTHER
    speed_limit_mps: float = 0.0
    token: int = 0
    TYPE: ClassVar[MessageType] = MessageType.REPLY


@dataclass(frozen=True)
class Telemetry:
    """One status snapshot; the same bytes go to DTLS sessions and to UDP port 9999."""

    seq: int
    uptime_us: int
    state: WireSafetyState
    reason: str
    flags: TelemetryFlag
    sessions: int
    speed_limit_mps: float
    motor_duty: tuple[float, float, float, float]  # FL, FR, RL, RR, signed -1..1
    wheel_radps: tuple[float, float, float, float]
    range_m: float  # ultrasonic, NaN when nothing in range
    temperature_c: float
    bus_voltage_v: float
    current_a: float
    heading_deg: float
    last_cmd_age_ms: int  # 0xFFFFFFFF = no command yet
    control_ticks: int
    cmds_accepted: int
    cmds_clamped: int
    cmds_refused: int
    datagrams_dropped: int
    authority_holder: str = ""  # PSK identity of the holder, "" = nobody
    # the Wi-Fi block (appended to the version-1 body; a body without it decodes to these)
    wifi_state: WireWifiState = WireWifiState.WIFI_UNKNOWN
    wifi_ssid: str = ""  # the joined/target network, or the AP's own name in AP mode
    wifi_rssi_dbm: int | None = None  # None = not connected
    TYPE: ClassVar[MessageType] = MessageType.TELEMETRY


Request = (
    Velocity | Release | SoftStop | RecoveryConfirm | RecoveryRequest | SetSpeedLimit | Ping
    | TestHook
)
Message = Request | Reply | Telemetry
REQUEST_TYPES = frozenset(
    {
        MessageType.VELOCITY,
        MessageType.RELEASE,
        MessageType.SOFT_STOP,
        MessageType.RECOVERY_CONFIRM,
        MessageType.SET_SPEED_LIMIT,
        MessageType.PING,
    }
)

NO_COMMAND_AGE = 0xFFFF_FFFF

_VELOCITY = struct.Struct("<fff")
_SPEED = struct.Struct("<f")
_PING = struct.Struct("<Q")
_TEST_HOOK = struct.Struct("<B3xI")  # hook, reserved (0), arg
_REPLY = struct.Struct("<BBBBfQ")
_STR = struct.Struct(f"<B{SHORT_STRING_BYTES}s")
_TELEMETRY = struct.Struct(
    "<Q"  # uptime_us
    "BBBB"  # state, flags, sessions, reserved (0)
    "f"  # speed_limit_mps
    "4f"  # motor duty
    "4f"  # wheel rad/s
    "5f"  # range, temperature, bus voltage, current, heading
    "6I"  # last_cmd_age_ms, ticks, accepted, clamped, refused, dropped
    f"{_STR.size}s"  # reason
    f"{_STR.size}s"  # authority holder
)
# Appended after the authority holder; a telemetry body of the first layout (without it) still
# decodes, so listeners and robots of either build interoperate.
_TELEMETRY_WIFI = struct.Struct(
    "<Bb2x"  # wifi state, rssi dBm (-128 = none), reserved
    f"{_STR.size}s"  # ssid
)
TELEMETRY_BASE_BODY_SIZE = _TELEMETRY.size

BODY_SIZE: dict[MessageType, int] = {
    MessageType.VELOCITY: _VELOCITY.size,
    MessageType.RELEASE: 0,
    MessageType.SOFT_STOP: 0,
    MessageType.RECOVERY_CONFIRM: 0,
    MessageType.RECOVERY_REQUEST: 0,
    MessageType.SET_SPEED_LIMIT: _SPEED.size,
    MessageType.PING: _PING.size,
    MessageType.TEST_HOOK: _TEST_HOOK.size,
    MessageType.REPLY: _REPLY.size,
    MessageType.TELEMETRY: _TELEMETRY.size + _TELEMETRY_WIFI.size,
}


def _u32(value: int, what: str) -> int:
    if not 0 <= value <= MAX_SEQ:
        raise ValueError(f"{what} must fit in an unsigned 32-bit field, got {value}")
    return value


def _f32(value: float) -> float:
    """Round to what an f32 field carries; refuses magnitudes an f32 cannot hold."""
    try:
        out: float = struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        raise ValueError(f"{value!r} does not fit in a 32-bit float field") from None
    return out


def _pack_str(text: str) -> bytes:
    """UTF-8, cut at a character boundary to the field's capacity."""
    raw = text.encode("utf-8")
    if len(raw) > SHORT_STRING_BYTES:
        raw = raw[:SHORT_STRING_BYTES].decode("utf-8", errors="ignore").encode("utf-8")
    return _STR.pack(len(raw), raw)


def _unpack_str(blob: bytes, what: str, seq: int, msg_type: int) -> str:
    fields = _STR.unpack(blob)
    length, raw = int(fields[0]), bytes(fields[1])
    if length > SHORT_STRING_BYTES:
        raise MalformedMessage(
            f"{what} length {length} exceeds {SHORT_STRING_BYTES}", seq, msg_type
        )
    if any(raw[length:]):
        raise MalformedMessage(f"{what} padding is not zero", seq, msg_type)
    try:
        return raw[:length].decode("utf-8")
    except UnicodeDecodeError:
        raise MalformedMessage(f"{what} is not valid UTF-8", seq, msg_type) from None


def encode(message: Message) -> bytes:
    """Serialise one message; raises ValueError for a field that cannot be represented."""
    header = HEADER.pack(MAGIC, PROTOCOL_VERSION, message.TYPE, _u32(message.seq, "seq"))
    body: bytes
    match message:
        case Velocity():
            body = _VELOCITY.pack(
                _f32(message.vx_mps), _f32(message.vy_mps), _f32(message.wz_radps)
            )
        case Release() | SoftStop() | RecoveryConfirm() | RecoveryRequest():
            body = b""
        case SetSpeedLimit():
            body = _SPEED.pack(_f32(message.speed_limit_mps))
        case Ping():
            if not 0 <= message.token < 1 << 64:
                raise ValueError(f"ping token must fit in 64 bits, got {message.token}")
            body = _PING.pack(message.token)
        case TestHook():
            body = _TEST_HOOK.pack(int(message.hook), _u32(message.arg, "test hook arg"))
        case Reply():
            if not 0 <= message.request_type <= 0xFF:
                raise ValueError(f"request type must be a byte, got {message.request_type}")
            if not 0 <= message.token < 1 << 64:
                raise ValueError(f"reply token must fit in 64 bits, got {message.token}")
            body = _REPLY.pack(
                message.request_type,
                ResultCode(message.result),
                int(message.flags) & 0xFF,
                WireSafetyState(message.state),
                _f32(message.speed_limit_mps),
                message.token,
            )
        case Telemetry():
            if not 0 <= message.uptime_us < 1 << 64:
                raise ValueError(f"uptime must fit in 64 bits, got {message.uptime_us}")
            if not 0 <= message.sessions <= 0xFF:
                raise ValueError(f"session count must be a byte, got {message.sessions}")
            body = _TELEMETRY.pack(
                message.uptime_us,
                WireSafetyState(message.state),
                int(message.flags) & 0xFF,
                message.sessions,
                0,
                _f32(message.speed_limit_mps),
                *(_f32(v) for v in message.motor_duty),
                *(_f32(v) for v in message.wheel_radps),
                _f32(message.range_m),
                _f32(message.temperature_c),
                _f32(message.bus_voltage_v),
                _f32(message.current_a),
                _f32(message.heading_deg),
                _u32(message.last_cmd_age_ms, "last command age"),
                _u32(message.control_ticks, "tick counter"),
                _u32(message.cmds_accepted, "accepted counter"),
                _u32(message.cmds_clamped, "clamped counter"),
                _u32(message.cmds_refused, "refused counter"),
                _u32(message.datagrams_dropped, "drop counter"),
                _pack_str(message.reason),
                _pack_str(message.authority_holder),
            ) + _pack_wifi(message)
    return header + body


def _pack_wifi(message: Telemetry) -> bytes:
    rssi = NO_RSSI if message.wifi_rssi_dbm is None else message.wifi_rssi_dbm
    if not NO_RSSI < rssi <= 127 and message.wifi_rssi_dbm is not None:
        raise ValueError(f"Wi-Fi RSSI must be -127..127 dBm, got {rssi}")
    return _TELEMETRY_WIFI.pack(
        WireWifiState(message.wifi_state), rssi, _pack_str(message.wifi_ssid)
    )


def peek_header(data: bytes) -> tuple[int, int] | None:
    """(type, seq) of a datagram whose header is readable, else None; no other checks."""
    if len(data) < HEADER_SIZE:
        return None
    magic, _version, msg_type, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        return None
    return msg_type, seq


def _enum(cls: type[enum.IntEnum], value: int, what: str, seq: int, msg_type: int) -> int:
    try:
        return int(cls(value))
    except ValueError:
        raise MalformedMessage(f"undefined {what} {value}", seq, msg_type) from None


def decode(data: bytes) -> Message:
    """Parse one datagram; raises only :class:`ControlProtocolError` subclasses."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MalformedMessage(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_DATAGRAM_SIZE:
        raise MalformedMessage(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM_SIZE}")
    if len(data) < HEADER_SIZE:
        raise MalformedMessage(f"datagram of {len(data)} bytes is shorter than the header")
    magic, version, raw_type, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MalformedMessage(f"bad magic {magic!r}")
    if version != PROTOCOL_VERSION:
        raise UnsupportedVersion(
            f"protocol version {version} is not supported (this firmware speaks "
            f"{PROTOCOL_VERSION})",
            seq,
            raw_type,
        )
    try:
        msg_type = MessageType(raw_type)
    except ValueError:
        raise UnknownMessageType(f"unknown message type 0x{raw_type:02x}", seq, raw_type) from None
    body = data[HEADER_SIZE:]
    legacy_telemetry = msg_type is MessageType.TELEMETRY and len(body) == TELEMETRY_BASE_BODY_SIZE
    if len(body) != BODY_SIZE[msg_type] and not legacy_telemetry:
        raise MalformedMessage(
            f"{msg_type.name} body is {len(body)} bytes, expected {BODY_SIZE[msg_type]}",
            seq,
            raw_type,
        )
    match msg_type:
        case MessageType.VELOCITY:
            vx, vy, wz = _VELOCITY.unpack(body)
            return Velocity(seq, vx, vy, wz)
        case MessageType.RELEASE:
            return Release(seq)
        case MessageType.SOFT_STOP:
            return SoftStop(seq)
        case MessageType.RECOVERY_CONFIRM:
            return RecoveryConfirm(seq)
        case MessageType.RECOVERY_REQUEST:
            return RecoveryRequest(seq)
        case MessageType.SET_SPEED_LIMIT:
            (limit,) = _SPEED.unpack(body)
            return SetSpeedLimit(seq, limit)
        case MessageType.PING:
            (token,) = _PING.unpack(body)
            return Ping(seq, token)
        case MessageType.TEST_HOOK:
            hook, arg = _TEST_HOOK.unpack(body)
            if body[1:4] != b"\0\0\0":
                raise MalformedMessage("TEST_HOOK reserved bytes must be zero", seq, raw_type)
            return TestHook(
                seq, TestHookKind(_enum(TestHookKind, hook, "test hook", seq, raw_type)), arg
            )
        case MessageType.REPLY:
            req_type, result, flags, state, limit, token = _REPLY.unpack(body)
            if flags & ~int(ReplyFlag.HOLDS_AUTHORITY | ReplyFlag.RESUMED):
                raise MalformedMessage(f"undefined reply flags 0x{flags:02x}", seq, raw_type)
            return Reply(
                seq,
                req_type,
                ResultCode(_enum(ResultCode, result, "result code", seq, raw_type)),
                ReplyFlag(flags),
                WireSafetyState(_enum(WireSafetyState, state, "safety state", seq, raw_type)),
                limit,
                token,
            )
        case MessageType.TELEMETRY:
            return _decode_telemetry(seq, raw_type, body)
    raise AssertionError(msg_type)  # pragma: no cover - every MessageType is matched above


def _decode_telemetry(seq: int, raw_type: int, body: bytes) -> Telemetry:
    fields = _TELEMETRY.unpack_from(body)
    uptime_us, state, flags, sessions, reserved, limit = fields[:6]
    duty = tuple(fields[6:10])
    wheels = tuple(fields[10:14])
    range_m, temp_c, bus_v, current_a, heading = fields[14:19]
    age, ticks, accepted, clamped, refused, dropped = fields[19:25]
    reason_blob, holder_blob = fields[25:27]
    if reserved != 0:
        raise MalformedMessage("telemetry reserved byte is not zero", seq, raw_type)
    wifi_state, wifi_ssid, wifi_rssi = _decode_wifi(seq, raw_type, body[TELEMETRY_BASE_BODY_SIZE:])
    known = TelemetryFlag.ESTOP_ACTIVE | TelemetryFlag.AUTHORITY_HELD | TelemetryFlag.PLAINTEXT_CTRL
    if flags & ~int(known):
        raise MalformedMessage(f"undefined telemetry flags 0x{flags:02x}", seq, raw_type)
    return Telemetry(
        seq=seq,
        uptime_us=uptime_us,
        state=WireSafetyState(_enum(WireSafetyState, state, "safety state", seq, raw_type)),
        reason=_unpack_str(reason_blob, "reason", seq, raw_type),
        flags=TelemetryFlag(flags),
        sessions=sessions,
        speed_limit_mps=limit,
        motor_duty=(duty[0], duty[1], duty[2], duty[3]),
        wheel_radps=(wheels[0], wheels[1], wheels[2], wheels[3]),
        range_m=range_m,
        temperature_c=temp_c,
        bus_voltage_v=bus_v,
        current_a=current_a,
        heading_deg=heading,
        last_cmd_age_ms=age,
        control_ticks=ticks,
        cmds_accepted=accepted,
        cmds_clamped=clamped,
        cmds_refused=refused,
        datagrams_dropped=dropped,
        authority_holder=_unpack_str(holder_blob, "authority holder", seq, raw_type),
        wifi_state=wifi_state,
        wifi_ssid=wifi_ssid,
        wifi_rssi_dbm=wifi_rssi,
    )


def _decode_wifi(seq: int, raw_type: int, block: bytes) -> tuple[WireWifiState, str, int | None]:
    if not block:
        return WireWifiState.WIFI_UNKNOWN, "", None
    state, rssi, ssid_blob = _TELEMETRY_WIFI.unpack(block)
    if block[2:4] != b"\x00\x00":
        raise MalformedMessage("telemetry Wi-Fi reserved bytes are not zero", seq, raw_type)
    return (
        WireWifiState(_enum(WireWifiState, state, "Wi-Fi state", seq, raw_type)),
        _unpack_str(ssid_blob, "Wi-Fi SSID", seq, raw_type),
        None if rssi == NO_RSSI else rssi,
    )


def decode_request(data: bytes) -> Request:
    """Like :func:`decode`, but a reply or telemetry arriving on a command port is malformed."""
    message = decode(data)
    if isinstance(message, Reply | Telemetry):
        raise MalformedMessage(
            f"{message.TYPE.name} is sent by the robot, not accepted by it",
            message.seq,
            message.TYPE,
        )
    return message
