"""DDS-XRCE messages: message header, submessage headers and every submessage micro-ROS uses.

Pure codecs (typed dataclasses <-> bytes) following eProsima Micro-XRCE-DDS-Client
``xrce_types.c``; no streams, sessions, framing or time here.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

from firmware_ref.xrce.cdr import CdrError, CdrReader, CdrWriter

# --- submessage ids ----------------------------------------------------------------------
SUBMESSAGE_ID_CREATE_CLIENT = 0
SUBMESSAGE_ID_CREATE = 1
SUBMESSAGE_ID_GET_INFO = 2
SUBMESSAGE_ID_DELETE = 3
SUBMESSAGE_ID_STATUS_AGENT = 4
SUBMESSAGE_ID_STATUS = 5
SUBMESSAGE_ID_INFO = 6
SUBMESSAGE_ID_WRITE_DATA = 7
SUBMESSAGE_ID_READ_DATA = 8
SUBMESSAGE_ID_DATA = 9
SUBMESSAGE_ID_ACKNACK = 10
SUBMESSAGE_ID_HEARTBEAT = 11
SUBMESSAGE_ID_RESET = 12
SUBMESSAGE_ID_FRAGMENT = 13
SUBMESSAGE_ID_TIMESTAMP = 14
SUBMESSAGE_ID_TIMESTAMP_REPLY = 15

FLAG_ENDIANNESS = 0x01  # payload little endian
FLAG_REUSE = 0x02  # CREATE
FLAG_REPLACE = 0x04  # CREATE
FLAG_LAST_FRAGMENT = 0x02  # FRAGMENT

SUBHEADER_SIZE = 4
MIN_HEADER_SIZE = 4
MAX_HEADER_SIZE = 8
SESSION_ID_WITHOUT_CLIENT_KEY = 0x80
SESSION_ID_NONE_WITH_KEY = 0x00

STREAM_ID_NONE = 0x00
STREAM_ID_BEST_EFFORT = 0x01
STREAM_ID_RELIABLE = 0x80

# --- object kinds --------------------------------------------------------------------------
OBJK_INVALID = 0x00
OBJK_PARTICIPANT = 0x01
OBJK_TOPIC = 0x02
OBJK_PUBLISHER = 0x03
OBJK_SUBSCRIBER = 0x04
OBJK_DATAWRITER = 0x05
OBJK_DATAREADER = 0x06
OBJK_REQUESTER = 0x07
OBJK_REPLIER = 0x08
OBJK_TYPE = 0x0A
OBJK_QOSPROFILE = 0x0B
OBJK_APPLICATION = 0x0C
OBJK_AGENT = 0x0D
OBJK_CLIENT = 0x0E

REPRESENTATION_BY_REFERENCE = 0x01
REPRESENTATION_AS_XML_STRING = 0x02
REPRESENTATION_IN_BINARY = 0x03

# --- result status -------------------------------------------------------------------------
STATUS_OK = 0x00
STATUS_OK_MATCHED = 0x01
STATUS_ERR_DDS_ERROR = 0x80
STATUS_ERR_MISMATCH = 0x81
STATUS_ERR_ALREADY_EXISTS = 0x82
STATUS_ERR_DENIED = 0x83
STATUS_ERR_UNKNOWN_REFERENCE = 0x84
STATUS_ERR_INVALID_DATA = 0x85
STATUS_ERR_INCOMPATIBLE = 0x86
STATUS_ERR_RESOURCES = 0x87

INFO_CONFIGURATION = 0x01
INFO_ACTIVITY = 0x02

FORMAT_DATA = 0x00
FORMAT_SAMPLE = 0x02
FORMAT_DATA_SEQ = 0x08
FORMAT_SAMPLE_SEQ = 0x0A
FORMAT_PACKED_SAMPLES = 0x0E
FORMAT_MASK = 0x0E

XRCE_COOKIE = b"XRCE"
XRCE_VERSION = b"\x01\x00"
XRCE_VERSION_MAJOR = 0x01
XRCE_VENDOR_EPROSIMA = b"\x01\x0f"

# Request ids 0..9 are reserved (login 1, logout 2, ping 10 is used by ping); the client
# counts from 10.
REQUEST_ID_LOGIN = 0x0001
REQUEST_ID_LOGOUT = 0x0002
REQUEST_ID_PING = 0x000A
FIRST_REQUEST_ID = 10

# QoS flags of the binary endpoint representation (Client xrce_types.h EndpointQosFlags)
QOS_RELIABLE = 0x01
QOS_HISTORY_KEEP_LAST = 0x02
QOS_OWNERSHIP_EXCLUSIVE = 0x04
QOS_DURABILITY_TRANSIENT_LOCAL = 0x08
QOS_DURABILITY_TRANSIENT = 0x10
QOS_DURABILITY_PERSISTENT = 0x20


class MessageError(CdrError):
    """A message or submessage could not be decoded (short, malformed, unknown variant)."""


# --- identifiers ---------------------------------------------------------------------------


@dataclass(frozen=True, order=True)
class ObjectId:
    """A 12-bit object number and a 4-bit kind; on the wire ``[id >> 4, (id << 4) | kind]``."""

    id: int
    kind: int

    def __post_init__(self) -> None:
        if not 0 <= self.id <= 0xFFF:
            raise ValueError(f"object id {self.id} out of range 0..4095")
        if not 0 <= self.kind <= 0xF:
            raise ValueError(f"object kind {self.kind} out of range 0..15")

    def to_bytes(self) -> bytes:
        return bytes([self.id >> 4, ((self.id << 4) & 0xF0) | self.kind])

    @classmethod
    def from_bytes(cls, raw: bytes) -> ObjectId:
        if len(raw) != 2:
            raise MessageError(f"an ObjectId is 2 bytes, got {len(raw)}")
        return cls((raw[0] << 4) | (raw[1] >> 4), raw[1] & 0x0F)

    @classmethod
    def read(cls, r: CdrReader) -> ObjectId:
        return cls.from_bytes(r.read_raw(2))

    def __str__(self) -> str:
        return f"{self.id:03X}:{self.kind:X}"


OBJECTID_AGENT = ObjectId(0xFFF, OBJK_AGENT)
OBJECTID_CLIENT = ObjectId(0xFFF, OBJK_CLIENT)
OBJECTID_INVALID = ObjectId(0, OBJK_INVALID)


def _write_request_id(w: CdrWriter, request_id: int) -> None:
    if not 0 <= request_id <= 0xFFFF:
        raise CdrError(f"request id {request_id} out of range 0..65535")
    w.write_raw(bytes([request_id >> 8, request_id & 0xFF]))  # big endian octet pair


def _read_request_id(r: CdrReader) -> int:
    raw = r.read_raw(2)
    return (raw[0] << 8) | raw[1]


@dataclass(frozen=True)
class Time:
    """XRCE Time_t: seconds i32 and nanoseconds u32."""

    seconds: int = 0
    nanoseconds: int = 0

    def write(self, w: CdrWriter) -> None:
        w.write_i32(self.seconds)
        w.write_u32(self.nanoseconds)

    @classmethod
    def read(cls, r: CdrReader) -> Time:
        return cls(r.read_i32(), r.read_u32())

    @classmethod
    def from_ns(cls, t_ns: int) -> Time:
        return cls(t_ns // 1_000_000_000, t_ns % 1_000_000_000)

    def to_ns(self) -> int:
        return self.seconds * 1_000_000_000 + self.nanoseconds


Properties = tuple[tuple[str, str], ...]


def _write_properties(w: CdrWriter, props: Properties) -> None:
    w.write_u32(len(props))
    for name, value in props:
        w.write_string(name)
        w.write_string(value)


def _read_properties(r: CdrReader) -> Properties:
    return tuple(r.read_sequence(lambda: (r.read_string(), r.read_string()), min_item_size=8))


# --- message header ------------------------------------------------------------------------


@dataclass(frozen=True)
class MessageHeader:
    """``session_id u8 | stream_id u8 | seq u16 LE`` then a 4-byte key if session_id < 0x80."""

    session_id: int
    stream_id: int
    sequence_nr: int
    client_key: bytes | None = None

    def __post_init__(self) -> None:
        has_key = self.session_id < SESSION_ID_WITHOUT_CLIENT_KEY
        if has_key and (self.client_key is None or len(self.client_key) != 4):
            raise ValueError(f"session {self.session_id:#04x} needs a 4-byte client key")
        if not has_key and self.client_key is not None:
            raise ValueError(f"session {self.session_id:#04x} carries no client key")

    @property
    def size(self) -> int:
        return MAX_HEADER_SIZE if self.client_key is not None else MIN_HEADER_SIZE

    def write(self, w: CdrWriter) -> None:
        w.write_u8(self.session_id)
        w.write_u8(self.stream_id)
        w.write_raw(bytes([self.sequence_nr & 0xFF, (self.sequence_nr >> 8) & 0xFF]))
        if self.client_key is not None:
            w.write_raw(self.client_key)

    def encode(self) -> bytes:
        w = CdrWriter()
        self.write(w)
        return w.getvalue()

    @classmethod
    def decode(cls, data: bytes) -> MessageHeader:
        if len(data) < MIN_HEADER_SIZE:
            raise MessageError(f"message of {len(data)} bytes is shorter than its header")
        session_id, stream_id = data[0], data[1]
        seq = data[2] | (data[3] << 8)
        key = None
        if session_id < SESSION_ID_WITHOUT_CLIENT_KEY:
            if len(data) < MAX_HEADER_SIZE:
                raise MessageError("message header promises a client key the message lacks")
            key = bytes(data[4:8])
        return cls(session_id, stream_id, seq, key)


# --- object representations (CREATE) ------------------------------------------------------


@dataclass(frozen=True)
class EndpointQos:
    """OBJK_Endpoint_QosBinary: flags, optional depth / deadline / lifespan / user data."""

    flags: int = QOS_HISTORY_KEEP_LAST
    history_depth: int | None = None
    deadline_ms: int | None = None
    lifespan_ms: int | None = None
    user_data: bytes | None = None

    @property
    def reliable(self) -> bool:
        return bool(self.flags & QOS_RELIABLE)

    def write(self, w: CdrWriter) -> None:
        w.write_u16(self.flags)
        w.write_bool(self.history_depth is not None)
        if self.history_depth is not None:
            w.write_u16(self.history_depth)
        w.write_bool(self.deadline_ms is not None)
        if self.deadline_ms is not None:
            w.write_u32(self.deadline_ms)
        w.write_bool(self.lifespan_ms is not None)
        if self.lifespan_ms is not None:
            w.write_u32(self.lifespan_ms)
        w.write_bool(self.user_data is not None)
        if self.user_data is not None:
            w.write_octets(self.user_data)

    @classmethod
    def read(cls, r: CdrReader) -> EndpointQos:
        flags = r.read_u16()
        depth = r.read_u16() if r.read_bool() else None
        deadline = r.read_u32() if r.read_bool() else None
        lifespan = r.read_u32() if r.read_bool() else None
        user = r.read_octets() if r.read_bool() else None
        return cls(flags, depth, deadline, lifespan, user)


def _opt_string(w: CdrWriter, value: str | None) -> None:
    w.write_bool(value is not None)
    if value is not None:
        w.write_string(value)


def _read_opt_string(r: CdrReader) -> str | None:
    return r.read_string() if r.read_bool() else None


@dataclass(frozen=True)
class ParticipantBinary:
    """OBJK_DomainParticipant_Binary; micro-ROS puts the node name in the QoS-profile slot."""

    KIND: ClassVar[int] = OBJK_PARTICIPANT
    name: str | None = None
    domain_reference: str | None = None

    def write(self, w: CdrWriter) -> None:
        _opt_string(w, self.domain_reference)
        _opt_string(w, self.name)

    @classmethod
    def read(cls, r: CdrReader) -> ParticipantBinary:
        domain = _read_opt_string(r)
        return cls(name=_read_opt_string(r), domain_reference=domain)


@dataclass(frozen=True)
class TopicBinary:
    KIND: ClassVar[int] = OBJK_TOPIC
    topic_name: str
    type_name: str | None = None
    type_reference: str | None = None

    def write(self, w: CdrWriter) -> None:
        w.write_string(self.topic_name)
        _opt_string(w, self.type_reference)
        _opt_string(w, self.type_name)

    @classmethod
    def read(cls, r: CdrReader) -> TopicBinary:
        name = r.read_string()
        ref = _read_opt_string(r)
        return cls(name, type_name=_read_opt_string(r), type_reference=ref)


@dataclass(frozen=True)
class GroupQos:
    """Publisher / subscriber QoS: optional partitions and group data."""

    partitions: tuple[str, ...] | None = None
    group_data: bytes | None = None

    def write(self, w: CdrWriter) -> None:
        w.write_bool(self.partitions is not None)
        if self.partitions is not None:
            w.write_sequence(self.partitions, w.write_string)
        w.write_bool(self.group_data is not None)
        if self.group_data is not None:
            w.write_octets(self.group_data)

    @classmethod
    def read(cls, r: CdrReader) -> GroupQos:
        parts = tuple(r.read_sequence(r.read_string, min_item_size=4)) if r.read_bool() else None
        data = r.read_octets() if r.read_bool() else None
        return cls(parts, data)


@dataclass(frozen=True)
class PublisherBinary:
    KIND: ClassVar[int] = OBJK_PUBLISHER
    name: str | None = None
    qos: GroupQos | None = None

    def write(self, w: CdrWriter) -> None:
        _opt_string(w, self.name)
        w.write_bool(self.qos is not None)
        if self.qos is not None:
            self.qos.write(w)

    @classmethod
    def read(cls, r: CdrReader) -> PublisherBinary:
        name = _read_opt_string(r)
        return cls(name, GroupQos.read(r) if r.read_bool() else None)


@dataclass(frozen=True)
class SubscriberBinary(PublisherBinary):
    KIND: ClassVar[int] = OBJK_SUBSCRIBER

    @classmethod
    def read(cls, r: CdrReader) -> SubscriberBinary:
        name = _read_opt_string(r)
        return cls(name, GroupQos.read(r) if r.read_bool() else None)


@dataclass(frozen=True)
class DataWriterBinary:
    KIND: ClassVar[int] = OBJK_DATAWRITER
    topic_id: ObjectId
    qos: EndpointQos | None = None
    ownership_strength: int | None = None

    def write(self, w: CdrWriter) -> None:
        w.write_raw(self.topic_id.to_bytes())
        w.write_bool(self.qos is not None)
        if self.qos is not None:
            self.qos.write(w)
            w.write_bool(self.ownership_strength is not None)
            if self.ownership_strength is not None:
                w.write_u64(self.ownership_strength)

    @classmethod
    def read(cls, r: CdrReader) -> DataWriterBinary:
        topic = ObjectId.read(r)
        if not r.read_bool():
            return cls(topic)
        qos = EndpointQos.read(r)
        strength = r.read_u64() if r.read_bool() else None
        return cls(topic, qos, strength)


@dataclass(frozen=True)
class DataReaderBinary:
    KIND: ClassVar[int] = OBJK_DATAREADER
    topic_id: ObjectId
    qos: EndpointQos | None = None
    time_based_filter_ms: int | None = None
    content_filter: str | None = None

    def write(self, w: CdrWriter) -> None:
        w.write_raw(self.topic_id.to_bytes())
        w.write_bool(self.qos is not None)
        if self.qos is not None:
            self.qos.write(w)
            w.write_bool(self.time_based_filter_ms is not None)
            if self.time_based_filter_ms is not None:
                w.write_u64(self.time_based_filter_ms)
            _opt_string(w, self.content_filter)

    @classmethod
    def read(cls, r: CdrReader) -> DataReaderBinary:
        topic = ObjectId.read(r)
        if not r.read_bool():
            return cls(topic)
        qos = EndpointQos.read(r)
        tbf = r.read_u64() if r.read_bool() else None
        return cls(topic, qos, tbf, _read_opt_string(r))


@dataclass(frozen=True)
class ServiceBinary:
    """OBJK_Requester_Binary / OBJK_Replier_Binary (same layout)."""

    KIND: ClassVar[int] = OBJK_REPLIER
    service_name: str
    request_type: str
    reply_type: str
    request_topic_name: str | None = None
    reply_topic_name: str | None = None

    def write(self, w: CdrWriter) -> None:
        w.write_string(self.service_name)
        w.write_string(self.request_type)
        w.write_string(self.reply_type)
        _opt_string(w, self.request_topic_name)
        _opt_string(w, self.reply_topic_name)

    @classmethod
    def read(cls, r: CdrReader) -> ServiceBinary:
        return cls(
            r.read_string(),
            r.read_string(),
            r.read_string(),
            _read_opt_string(r),
            _read_opt_string(r),
        )


@dataclass(frozen=True)
class ReplierBinary(ServiceBinary):
    KIND: ClassVar[int] = OBJK_REPLIER


@dataclass(frozen=True)
class RequesterBinary(ServiceBinary):
    KIND: ClassVar[int] = OBJK_REQUESTER


BinaryObject = (
    ParticipantBinary
    | TopicBinary
    | PublisherBinary
    | DataWriterBinary
    | DataReaderBinary
    | ServiceBinary
)

_BINARY_BY_KIND: dict[int, type[BinaryObject]] = {
    OBJK_PARTICIPANT: ParticipantBinary,
    OBJK_TOPIC: TopicBinary,
    OBJK_PUBLISHER: PublisherBinary,
    OBJK_SUBSCRIBER: SubscriberBinary,
    OBJK_DATAWRITER: DataWriterBinary,
    OBJK_DATAREADER: DataReaderBinary,
    OBJK_REQUESTER: RequesterBinary,
    OBJK_REPLIER: ReplierBinary,
}

# which union a kind's representation is (Client xrce_types.h *_Representation)
_THREE_FORMATS = {
    OBJK_PARTICIPANT,
    OBJK_TOPIC,
    OBJK_DATAWRITER,
    OBJK_DATAREADER,
    OBJK_REQUESTER,
    OBJK_REPLIER,
}
_BIN_AND_XML = {OBJK_PUBLISHER, OBJK_SUBSCRIBER}


def encode_binary_object(obj: BinaryObject, little_endian: bool = True) -> bytes:
    """The blob inside a binary CREATE: its own CDR buffer, alignment origin at its byte 0."""
    w = CdrWriter(little_endian)
    obj.write(w)
    return w.getvalue()


def decode_binary_object(kind: int, blob: bytes, little_endian: bool = True) -> BinaryObject:
    cls = _BINARY_BY_KIND.get(kind)
    if cls is None:
        raise MessageError(f"no binary representation for object kind {kind:#x}")
    r = CdrReader(blob, little_endian)
    obj = cls.read(r)
    return obj


@dataclass(frozen=True)
class ObjectRepresentation:
    """The ObjectVariant of a CREATE for kinds 1..8.

    ``format`` is REPRESENTATION_IN_BINARY (``body`` is the blob), _AS_XML_STRING or
    _BY_REFERENCE (``body`` is text). The trailer is ``domain_id`` for a participant and
    ``parent`` (participant, publisher or subscriber) for the others.
    """

    kind: int
    format: int
    body: bytes | str
    domain_id: int = 0
    parent: ObjectId | None = None
    # The blob is serialized in the client's own byte order, which only the submessage's
    # endianness flag tells; it is a property of the encoding, not of the object.
    blob_little_endian: bool = field(default=True, compare=False)

    @classmethod
    def binary(
        cls,
        obj: BinaryObject,
        *,
        parent: ObjectId | None = None,
        domain_id: int = 0,
        little_endian: bool = True,
    ) -> ObjectRepresentation:
        blob = encode_binary_object(obj, little_endian)
        return cls(obj.KIND, REPRESENTATION_IN_BINARY, blob, domain_id, parent, little_endian)

    def decoded(self) -> BinaryObject:
        if self.format != REPRESENTATION_IN_BINARY or not isinstance(self.body, bytes):
            raise MessageError(f"representation format {self.format} is not binary")
        return decode_binary_object(self.kind, self.body, self.blob_little_endian)

    def write(self, w: CdrWriter) -> None:
        w.write_u8(self.kind)
        if self.kind not in _THREE_FORMATS and self.kind not in _BIN_AND_XML:
            raise CdrError(f"cannot create objects of kind {self.kind:#x}")
        w.write_u8(self.format)
        if self.format == REPRESENTATION_IN_BINARY:
            if not isinstance(self.body, bytes):
                raise CdrError("a binary representation needs a bytes body")
            w.write_octets(self.body)
        elif self.format in (REPRESENTATION_AS_XML_STRING, REPRESENTATION_BY_REFERENCE):
            if not isinstance(self.body, str):
                raise CdrError("an XML or reference representation needs a text body")
            if self.format == REPRESENTATION_BY_REFERENCE and self.kind in _BIN_AND_XML:
                raise CdrError("publishers and subscribers cannot be created by reference")
            w.write_string(self.body)
        else:
            raise CdrError(f"unknown representation format {self.format}")
        if self.kind == OBJK_PARTICIPANT:
            w.write_i16(self.domain_id)
        else:
            if self.parent is None:
                raise CdrError(f"object kind {self.kind:#x} needs a parent ObjectId")
            w.write_raw(self.parent.to_bytes())

    @classmethod
    def read(cls, r: CdrReader) -> ObjectRepresentation:
        kind = r.read_u8()
        if kind not in _THREE_FORMATS and kind not in _BIN_AND_XML:
            raise MessageError(f"CREATE of unsupported object kind {kind:#x}")
        fmt = r.read_u8()
        body: bytes | str
        if fmt == REPRESENTATION_IN_BINARY:
            body = r.read_octets()
        elif fmt == REPRESENTATION_AS_XML_STRING or (
            fmt == REPRESENTATION_BY_REFERENCE and kind in _THREE_FORMATS
        ):
            body = r.read_string()
        else:
            raise MessageError(f"representation format {fmt} invalid for kind {kind:#x}")
        le = r.little_endian
        if kind == OBJK_PARTICIPANT:
            return cls(kind, fmt, body, domain_id=r.read_i16(), blob_little_endian=le)
        return cls(kind, fmt, body, parent=ObjectId.read(r), blob_little_endian=le)


# --- submessages ---------------------------------------------------------------------------


class Submessage(abc.ABC):
    """Base of all submessage payload types."""

    SUBMESSAGE_ID: ClassVar[int]

    @property
    def flags(self) -> int:
        """Flags other than endianness."""
        return 0

    @abc.abstractmethod
    def write_payload(self, w: CdrWriter) -> None:
        """The payload after the submessage header, in the writer's byte order."""

    @classmethod
    @abc.abstractmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Submessage:
        """The submessage from its payload (``flags`` without the endianness bit)."""


@dataclass(frozen=True)
class CreateClient(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_CREATE_CLIENT
    client_key: bytes = field(default=b"\x00\x00\x00\x00")
    session_id: int = 0x81
    mtu: int = 508
    properties: Properties | None = None
    cookie: bytes = XRCE_COOKIE
    version: bytes = XRCE_VERSION
    vendor_id: bytes = XRCE_VENDOR_EPROSIMA

    def write_payload(self, w: CdrWriter) -> None:
        for name, raw, size in (
            ("cookie", self.cookie, 4),
            ("version", self.version, 2),
            ("vendor", self.vendor_id, 2),
            ("client key", self.client_key, 4),
        ):
            if len(raw) != size:
                raise CdrError(f"CREATE_CLIENT {name} must be {size} bytes")
            w.write_raw(raw)
        w.write_u8(self.session_id)
        w.write_bool(self.properties is not None)
        if self.properties is not None:
            _write_properties(w, self.properties)
        w.write_u16(self.mtu)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> CreateClient:
        cookie, version, vendor, key = r.read_raw(4), r.read_raw(2), r.read_raw(2), r.read_raw(4)
        session_id = r.read_u8()
        props = _read_properties(r) if r.read_bool() else None
        mtu = r.read_u16()
        return cls(key, session_id, mtu, props, cookie, version, vendor)


@dataclass(frozen=True)
class Create(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_CREATE
    request_id: int
    object_id: ObjectId
    representation: ObjectRepresentation
    reuse: bool = True
    replace: bool = True

    @property
    def flags(self) -> int:
        return (FLAG_REUSE if self.reuse else 0) | (FLAG_REPLACE if self.replace else 0)

    def write_payload(self, w: CdrWriter) -> None:
        _write_request_id(w, self.request_id)
        w.write_raw(self.object_id.to_bytes())
        self.representation.write(w)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Create:
        req = _read_request_id(r)
        obj = ObjectId.read(r)
        rep = ObjectRepresentation.read(r)
        return cls(req, obj, rep, bool(flags & FLAG_REUSE), bool(flags & FLAG_REPLACE))


@dataclass(frozen=True)
class GetInfo(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_GET_INFO
    request_id: int = REQUEST_ID_PING
    object_id: ObjectId = OBJECTID_AGENT
    info_mask: int = INFO_ACTIVITY

    def write_payload(self, w: CdrWriter) -> None:
        _write_request_id(w, self.request_id)
        w.write_raw(self.object_id.to_bytes())
        w.write_u32(self.info_mask)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> GetInfo:
        return cls(_read_request_id(r), ObjectId.read(r), r.read_u32())


@dataclass(frozen=True)
class Delete(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_DELETE
    request_id: int
    object_id: ObjectId

    def write_payload(self, w: CdrWriter) -> None:
        _write_request_id(w, self.request_id)
        w.write_raw(self.object_id.to_bytes())

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Delete:
        return cls(_read_request_id(r), ObjectId.read(r))


@dataclass(frozen=True)
class StatusAgent(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_STATUS_AGENT
    status: int = STATUS_OK
    implementation_status: int = 0
    cookie: bytes = XRCE_COOKIE
    version: bytes = XRCE_VERSION
    vendor_id: bytes = XRCE_VENDOR_EPROSIMA
    properties: Properties | None = None

    def write_payload(self, w: CdrWriter) -> None:
        w.write_u8(self.status)
        w.write_u8(self.implementation_status)
        w.write_raw(self.cookie)
        w.write_raw(self.version)
        w.write_raw(self.vendor_id)
        w.write_bool(self.properties is not None)
        if self.properties is not None:
            _write_properties(w, self.properties)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> StatusAgent:
        status, impl = r.read_u8(), r.read_u8()
        cookie, version, vendor = r.read_raw(4), r.read_raw(2), r.read_raw(2)
        props = _read_properties(r) if r.read_bool() else None
        return cls(status, impl, cookie, version, vendor, props)


@dataclass(frozen=True)
class Status(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_STATUS
    request_id: int
    object_id: ObjectId
    status: int = STATUS_OK
    implementation_status: int = 0

    @property
    def ok(self) -> bool:
        return self.status in (STATUS_OK, STATUS_OK_MATCHED)

    def write_payload(self, w: CdrWriter) -> None:
        _write_request_id(w, self.request_id)
        w.write_raw(self.object_id.to_bytes())
        w.write_u8(self.status)
        w.write_u8(self.implementation_status)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Status:
        return cls(_read_request_id(r), ObjectId.read(r), r.read_u8(), r.read_u8())


@dataclass(frozen=True)
class TransportLocator:
    """format 0 small (2-byte address, u8 port), 1 medium (4, u16), 2 large (16, u32),
    3 string."""

    format: int
    address: bytes | str
    port: int = 0

    _SIZES: ClassVar[dict[int, int]] = {0: 2, 1: 4, 2: 16}

    def write(self, w: CdrWriter) -> None:
        w.write_u8(self.format)
        if self.format == 3:
            w.write_string(str(self.address))
            return
        size = self._SIZES.get(self.format)
        if size is None or not isinstance(self.address, bytes) or len(self.address) != size:
            raise CdrError(f"locator format {self.format} needs a {size}-byte address")
        w.write_raw(self.address)
        (w.write_u8, w.write_u16, w.write_u32)[self.format](self.port)

    @classmethod
    def read(cls, r: CdrReader) -> TransportLocator:
        fmt = r.read_u8()
        if fmt == 3:
            return cls(3, r.read_string())
        size = cls._SIZES.get(fmt)
        if size is None:
            raise MessageError(f"unknown transport locator format {fmt}")
        addr = r.read_raw(size)
        port = (r.read_u8, r.read_u16, r.read_u32)[fmt]()
        return cls(fmt, addr, port)


@dataclass(frozen=True)
class AgentRepresentation:
    """AGENT_Representation: what INFO's configuration part says about the agent."""

    cookie: bytes = XRCE_COOKIE
    version: bytes = XRCE_VERSION
    vendor_id: bytes = XRCE_VENDOR_EPROSIMA
    properties: Properties | None = None


@dataclass(frozen=True)
class AgentActivity:
    """AGENT_ActivityInfo: availability and the agent's locators (the ping reply)."""

    availability: int = 1
    locators: tuple[TransportLocator, ...] = ()


@dataclass(frozen=True)
class Info(Submessage):
    """INFO reply to GET_INFO; supports agent configuration and agent activity, as ping uses."""

    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_INFO
    request_id: int
    object_id: ObjectId
    status: int = STATUS_OK
    implementation_status: int = 0
    agent_config: AgentRepresentation | None = None
    activity: AgentActivity | None = None

    def write_payload(self, w: CdrWriter) -> None:
        _write_request_id(w, self.request_id)
        w.write_raw(self.object_id.to_bytes())
        w.write_u8(self.status)
        w.write_u8(self.implementation_status)
        w.write_bool(self.agent_config is not None)
        if self.agent_config is not None:
            w.write_u8(OBJK_AGENT)
            cfg = self.agent_config
            w.write_raw(cfg.cookie)
            w.write_raw(cfg.version)
            w.write_raw(cfg.vendor_id)
            w.write_bool(cfg.properties is not None)
            if cfg.properties is not None:
                _write_properties(w, cfg.properties)
        w.write_bool(self.activity is not None)
        if self.activity is not None:
            w.write_u8(OBJK_AGENT)
            w.write_i16(self.activity.availability)
            w.write_sequence(self.activity.locators, lambda loc: loc.write(w))

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Info:
        req, obj = _read_request_id(r), ObjectId.read(r)
        status, impl = r.read_u8(), r.read_u8()
        config = None
        if r.read_bool():
            kind = r.read_u8()
            if kind != OBJK_AGENT:
                raise MessageError(f"INFO configuration of kind {kind:#x} is not supported")
            cookie, version, vendor = r.read_raw(4), r.read_raw(2), r.read_raw(2)
            props = _read_properties(r) if r.read_bool() else None
            config = AgentRepresentation(cookie, version, vendor, props)
        activity = None
        if r.read_bool():
            kind = r.read_u8()
            if kind != OBJK_AGENT:
                raise MessageError(f"INFO activity of kind {kind:#x} is not supported")
            avail = r.read_i16()
            locs = r.read_sequence(lambda: TransportLocator.read(r), min_item_size=2)
            activity = AgentActivity(avail, tuple(locs))
        return cls(req, obj, status, impl, config, activity)


@dataclass(frozen=True)
class WriteData(Submessage):
    """WRITE_DATA in FORMAT_DATA: BaseObjectRequest then the raw CDR sample (no
    encapsulation header; the sample's alignment origin is its first byte)."""

    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_WRITE_DATA
    request_id: int
    object_id: ObjectId
    data: bytes = b""
    data_format: int = FORMAT_DATA

    @property
    def flags(self) -> int:
        return self.data_format & FORMAT_MASK

    def write_payload(self, w: CdrWriter) -> None:
        _write_request_id(w, self.request_id)
        w.write_raw(self.object_id.to_bytes())
        w.write_raw(self.data)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> WriteData:
        return cls(_read_request_id(r), ObjectId.read(r), r.read_rest(), flags & FORMAT_MASK)


@dataclass(frozen=True)
class Data(WriteData):
    """DATA from the agent, FORMAT_DATA: the READ_DATA's request id, the reader, the sample."""

    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_DATA

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Data:
        return cls(_read_request_id(r), ObjectId.read(r), r.read_rest(), flags & FORMAT_MASK)


@dataclass(frozen=True)
class DeliveryControl:
    max_samples: int = 0xFFFF  # 0xFFFF: unlimited (continuous delivery)
    max_elapsed_time: int = 0
    max_bytes_per_second: int = 0
    min_pace_period: int = 0


@dataclass(frozen=True)
class ReadData(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_READ_DATA
    request_id: int
    object_id: ObjectId
    preferred_stream_id: int = STREAM_ID_RELIABLE
    data_format: int = FORMAT_DATA
    content_filter: str | None = None
    delivery_control: DeliveryControl | None = field(default_factory=DeliveryControl)

    def write_payload(self, w: CdrWriter) -> None:
        _write_request_id(w, self.request_id)
        w.write_raw(self.object_id.to_bytes())
        w.write_u8(self.preferred_stream_id)
        w.write_u8(self.data_format)
        _opt_string(w, self.content_filter)
        w.write_bool(self.delivery_control is not None)
        if self.delivery_control is not None:
            dc = self.delivery_control
            w.write_u16(dc.max_samples)
            w.write_u16(dc.max_elapsed_time)
            w.write_u16(dc.max_bytes_per_second)
            w.write_u16(dc.min_pace_period)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> ReadData:
        req, obj = _read_request_id(r), ObjectId.read(r)
        stream, fmt = r.read_u8(), r.read_u8()
        cf = _read_opt_string(r)
        dc = None
        if r.read_bool():
            dc = DeliveryControl(r.read_u16(), r.read_u16(), r.read_u16(), r.read_u16())
        return cls(req, obj, stream, fmt, cf, dc)


@dataclass(frozen=True)
class AckNack(Submessage):
    """Bit i of ``nack_bitmap`` set: ``first_unacked + i`` is missing. Sent big endian
    (``[hi, lo]``) whatever the payload's endianness."""

    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_ACKNACK
    first_unacked_seq_num: int
    nack_bitmap: int
    stream_id: int

    def write_payload(self, w: CdrWriter) -> None:
        w.write_u16(self.first_unacked_seq_num)
        w.write_raw(bytes([(self.nack_bitmap >> 8) & 0xFF, self.nack_bitmap & 0xFF]))
        w.write_u8(self.stream_id)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> AckNack:
        first = r.read_u16()
        raw = r.read_raw(2)
        return cls(first, (raw[0] << 8) | raw[1], r.read_u8())


@dataclass(frozen=True)
class Heartbeat(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_HEARTBEAT
    first_unacked_seq_nr: int
    last_unacked_seq_nr: int
    stream_id: int

    def write_payload(self, w: CdrWriter) -> None:
        w.write_u16(self.first_unacked_seq_nr)
        w.write_u16(self.last_unacked_seq_nr)
        w.write_u8(self.stream_id)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Heartbeat:
        return cls(r.read_u16(), r.read_u16(), r.read_u8())


@dataclass(frozen=True)
class Reset(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_RESET

    def write_payload(self, w: CdrWriter) -> None:
        return None

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Reset:
        return cls()


@dataclass(frozen=True)
class Fragment(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_FRAGMENT
    data: bytes
    last: bool = False

    @property
    def flags(self) -> int:
        return FLAG_LAST_FRAGMENT if self.last else 0

    def write_payload(self, w: CdrWriter) -> None:
        w.write_raw(self.data)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Fragment:
        return cls(r.read_rest(), bool(flags & FLAG_LAST_FRAGMENT))


@dataclass(frozen=True)
class Timestamp(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_TIMESTAMP
    transmit_timestamp: Time

    def write_payload(self, w: CdrWriter) -> None:
        self.transmit_timestamp.write(w)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> Timestamp:
        return cls(Time.read(r))


@dataclass(frozen=True)
class TimestampReply(Submessage):
    SUBMESSAGE_ID: ClassVar[int] = SUBMESSAGE_ID_TIMESTAMP_REPLY
    transmit_timestamp: Time
    receive_timestamp: Time
    originate_timestamp: Time

    def write_payload(self, w: CdrWriter) -> None:
        self.transmit_timestamp.write(w)
        self.receive_timestamp.write(w)
        self.originate_timestamp.write(w)

    @classmethod
    def read_payload(cls, r: CdrReader, flags: int) -> TimestampReply:
        return cls(Time.read(r), Time.read(r), Time.read(r))


SUBMESSAGE_TYPES: dict[int, type[Submessage]] = {
    cls.SUBMESSAGE_ID: cls
    for cls in (
        CreateClient,
        Create,
        GetInfo,
        Delete,
        StatusAgent,
        Status,
        Info,
        WriteData,
        ReadData,
        Data,
        AckNack,
        Heartbeat,
        Reset,
        Fragment,
        Timestamp,
        TimestampReply,
    )
}


@dataclass(frozen=True)
class RawSubmessage:
    """A submessage as found in a message, not yet decoded (``payload`` excludes padding)."""

    submessage_id: int
    flags: int  # including the endianness bit
    payload: bytes
    payload_offset: int  # offset of the payload from the alignment origin

    @property
    def little_endian(self) -> bool:
        return bool(self.flags & FLAG_ENDIANNESS)

    def header_bytes(self) -> bytes:
        n = len(self.payload)
        return bytes([self.submessage_id, self.flags, n & 0xFF, n >> 8])

    def decode(self) -> Submessage:
        cls = SUBMESSAGE_TYPES.get(self.submessage_id)
        if cls is None:
            raise MessageError(f"unknown submessage id {self.submessage_id}")
        # Only the offset modulo the largest alignment (8) matters; a full-size pad would make
        # a message of many small submessages quadratic.
        lead = self.payload_offset % 8
        r = CdrReader(bytes(lead) + self.payload, self.little_endian, start=lead)
        flags = self.flags & ~FLAG_ENDIANNESS
        try:
            msg = cls.read_payload(r, flags)
        except CdrError as exc:
            raise MessageError(f"bad {cls.__name__} submessage: {exc}") from exc
        return msg


def iter_raw_submessages(data: bytes, start: int) -> Iterator[RawSubmessage]:
    """Walk the submessages of ``data`` from ``start`` (alignment origin is ``data[0]``).

    A trailing pad shorter than a subheader is allowed (the client pads, the agent does
    not); a submessage whose length runs past the end is an error.
    """
    pos = start
    end = len(data)
    while True:
        pos += (-pos) % 4
        if end - pos < SUBHEADER_SIZE:
            return
        sub_id, flags = data[pos], data[pos + 1]
        length = data[pos + 2] | (data[pos + 3] << 8)
        payload_start = pos + SUBHEADER_SIZE
        if payload_start + length > end:
            raise MessageError(
                f"submessage {sub_id} claims {length} bytes but only {end - payload_start} remain"
            )
        yield RawSubmessage(
            sub_id, flags, bytes(data[payload_start : payload_start + length]), payload_start
        )
        pos = payload_start + length


def write_submessage(w: CdrWriter, sub: Submessage, little_endian: bool = True) -> None:
    """Append ``sub`` (4-aligned subheader, then payload) to a message being built in ``w``."""
    w.align(4)
    body = CdrWriter(little_endian, origin_offset=w.position + SUBHEADER_SIZE)
    sub.write_payload(body)
    payload = body.getvalue()
    if len(payload) > 0xFFFF:
        raise CdrError(f"submessage payload of {len(payload)} bytes exceeds 65535")
    flags = sub.flags | (FLAG_ENDIANNESS if little_endian else 0)
    w.write_raw(bytes([sub.SUBMESSAGE_ID, flags, len(payload) & 0xFF, len(payload) >> 8]))
    w.write_raw(payload)


def encode_submessage(sub: Submessage, little_endian: bool = True, origin_offset: int = 0) -> bytes:
    """One submessage (header + payload, no trailing pad) placed at ``origin_offset``."""
    w = CdrWriter(little_endian, origin_offset)
    write_submessage(w, sub, little_endian)
    return w.getvalue()


def encode_message(
    header: MessageHeader,
    submessages: Sequence[Submessage],
    little_endian: bool = True,
    pad_end: bool = False,
) -> bytes:
    w = CdrWriter()
    header.write(w)
    for sub in submessages:
        write_submessage(w, sub, little_endian)
    if pad_end:
        w.align(4)
    return w.getvalue()


def decode_message(data: bytes) -> tuple[MessageHeader, list[Submessage]]:
    """Header and decoded submessages; raises :class:`MessageError` on anything malformed."""
    header = MessageHeader.decode(data)
    subs = [raw.decode() for raw in iter_raw_submessages(data, header.size)]
    return header, subs
