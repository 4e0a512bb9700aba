"""What both ends of an XRCE link share: session keys and events, per-session streams, the
message header and framing out (:class:`Endpoint`), and the bytes-out/events-out surface
(:class:`SansIoEnd`).

The firmware's :class:`~firmware_ref.xrce.session.ClientSession` is built on it, and so is the
bench's agent (``rig.uros.xrce_agent``): a public, sans-I/O building block, no ports, threads,
sleeps or clocks.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from firmware_ref.xrce.cdr import CdrError
from firmware_ref.xrce.framing import FramingStats, encode_frame
from firmware_ref.xrce.messages import (
    MAX_HEADER_SIZE,
    SESSION_ID_WITHOUT_CLIENT_KEY,
    STREAM_ID_NONE,
    AckNack,
    Heartbeat,
    MessageError,
    MessageHeader,
    ObjectId,
    Submessage,
    encode_submessage,
    iter_raw_submessages,
)
from firmware_ref.xrce.streams import (
    BestEffortInputStream,
    BestEffortOutputStream,
    Delivery,
    ReliableInputStream,
    ReliableOutputStream,
    StreamFullError,
    is_best_effort_stream,
    is_reliable_stream,
)

US_PER_MS = 1_000
SAMPLE_IDENTITY_SIZE = 24


# --- events --------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionKey:
    """Who a session is: the frame's source address, the XRCE session id and client key."""

    src_addr: int
    session_id: int
    client_key: bytes


@dataclass(frozen=True)
class Event:
    peer: SessionKey


@dataclass(frozen=True)
class SessionEstablished(Event):
    pass


@dataclass(frozen=True)
class SessionRejected(Event):
    status: int


@dataclass(frozen=True)
class ConnectFailed(Event):
    attempts: int


@dataclass(frozen=True)
class SessionLost(Event):
    reason: str


@dataclass(frozen=True)
class SessionClosed(Event):
    pass


@dataclass(frozen=True)
class EntityCreated(Event):
    request_id: int
    object_id: ObjectId
    status: int


@dataclass(frozen=True)
class EntityFailed(Event):
    request_id: int
    object_id: ObjectId
    status: int  # 0xFF: no STATUS before the timeout


@dataclass(frozen=True)
class DataReceived(Event):
    """Client side: a DATA for one of our READ_DATA requests."""

    request_id: int
    object_id: ObjectId
    data: bytes
    stream_id: int


@dataclass(frozen=True)
class TimeSynced(Event):
    offset_ns: int
    round_trip_ns: int


# --- shared plumbing -------------------------------------------------------------------------


@dataclass
class LinkStats:
    messages_in: int = 0
    messages_out: int = 0
    bytes_out: int = 0
    frames_out: int = 0
    malformed_messages: int = 0
    dropped_writes: int = 0


def link_counters(stats: LinkStats, framing: FramingStats, retransmissions: int) -> dict[str, int]:
    """The numbers ``rig uros stats`` shows, for either end of the link."""
    return {
        "frames_in": framing.frames_ok,
        "bytes_in": framing.bytes_in,
        "crc_errors": framing.crc_errors,
        "bad_frames": framing.bad_frames,
        "noise_bytes": framing.bytes_discarded,
        "frames_out": stats.frames_out,
        "bytes_out": stats.bytes_out,
        "messages_in": stats.messages_in,
        "malformed_messages": stats.malformed_messages,
        "retransmissions": retransmissions,
        "dropped_writes": stats.dropped_writes,
    }


class StreamSet:
    """One side's streams of one session; both ends of the link use the same machinery."""

    def __init__(
        self, out_history: int, out_capacity: int, in_window: int, heartbeat_period_us: int
    ) -> None:
        self.out_history = out_history
        self.out_capacity = out_capacity
        self.in_window = in_window
        self.heartbeat_period_us = heartbeat_period_us
        self.out_be: dict[int, BestEffortOutputStream] = {}
        self.out_rel: dict[int, ReliableOutputStream] = {}
        self.in_be: dict[int, BestEffortInputStream] = {}
        self.in_rel: dict[int, ReliableInputStream] = {}
        self.ack_pending: set[int] = set()

    def output_reliable(self, stream_id: int) -> ReliableOutputStream:
        stream = self.out_rel.get(stream_id)
        if stream is None:
            stream = ReliableOutputStream(
                stream_id, self.out_history, self.out_capacity, self.heartbeat_period_us
            )
            self.out_rel[stream_id] = stream
        return stream

    def output_best_effort(self, stream_id: int) -> BestEffortOutputStream:
        return self.out_be.setdefault(stream_id, BestEffortOutputStream(stream_id))

    def input_reliable(self, stream_id: int) -> ReliableInputStream:
        return self.in_rel.setdefault(stream_id, ReliableInputStream(stream_id, self.in_window))

    def input_best_effort(self, stream_id: int) -> BestEffortInputStream:
        return self.in_be.setdefault(stream_id, BestEffortInputStream(stream_id))

    def retransmissions(self) -> int:
        return sum(s.retransmissions for s in self.out_rel.values())


class Endpoint:
    """One end of one session: the message header, its :class:`StreamSet`, framing out into
    the shared ``out`` buffer. ClientSession has one; the agent has one per client.

    ``send`` queues a submessage on a stream, ``flush`` emits what is due (new and resent
    reliable messages, ACKNACKs, HEARTBEATs), ``accept_message`` admits an incoming
    message through its stream, ``handle_stream_control`` takes HEARTBEAT / ACKNACK."""

    def __init__(
        self,
        *,
        local_addr: int,
        remote_addr: int,
        session_id: int,
        client_key: bytes,
        mtu: int,
        out_history: int,
        in_window: int,
        heartbeat_period_us: int,
        out: bytearray,
        stats: LinkStats,
    ) -> None:
        self.local_addr = local_addr
        self.remote_addr = remote_addr
        self.session_id = session_id
        self.client_key = client_key
        self.mtu = mtu
        self.header_size = MAX_HEADER_SIZE if session_id < SESSION_ID_WITHOUT_CLIENT_KEY else 4
        self.streams = StreamSet(
            out_history, mtu - self.header_size, in_window, heartbeat_period_us
        )
        self._out = out
        self.stats = stats

    def header(self, stream_id: int, seq: int) -> MessageHeader:
        key = self.client_key if self.session_id < SESSION_ID_WITHOUT_CLIENT_KEY else None
        return MessageHeader(self.session_id, stream_id, seq, key)

    def emit_message(self, stream_id: int, seq: int, body: bytes) -> None:
        msg = self.header(stream_id, seq).encode() + body
        frame = encode_frame(msg, self.local_addr, self.remote_addr)
        self._out.extend(frame)
        self.stats.messages_out += 1
        self.stats.frames_out += 1
        self.stats.bytes_out += len(frame)

    def encode(self, sub: Submessage) -> bytes:
        return encode_submessage(sub, origin_offset=self.header_size)

    def send_control(self, subs: list[Submessage]) -> None:
        body = bytearray()
        for sub in subs:
            body.extend(bytes((-len(body)) % 4))
            body.extend(self.encode(sub))
        self.emit_message(STREAM_ID_NONE, 0, bytes(body))

    def send(self, stream_id: int, sub: Submessage, now_us: int, count_drop: bool = True) -> bool:
        """Queue ``sub`` on ``stream_id``; False if a reliable history is full or a best-effort
        message would exceed the MTU (the caller decides whether to retry or drop)."""
        raw = self.encode(sub)
        if stream_id == STREAM_ID_NONE:
            self.send_control([sub])
            return True
        if is_best_effort_stream(stream_id):
            if len(raw) > self.mtu - self.header_size:
                self.stats.dropped_writes += count_drop
                return False
            seq = self.streams.output_best_effort(stream_id).next_seq()
            self.emit_message(stream_id, seq, raw)
            return True
        stream = self.streams.output_reliable(stream_id)
        try:
            stream.write(raw)
        except StreamFullError:
            self.stats.dropped_writes += count_drop
            return False
        return True

    def flush(self, now_us: int) -> None:
        """Send new reliable messages, retransmissions, pending ACKNACKs and due HEARTBEATs."""
        control: list[Submessage] = []
        for stream_id in sorted(self.streams.ack_pending):
            control.append(self.streams.input_reliable(stream_id).acknack())
        self.streams.ack_pending.clear()
        for stream in self.streams.out_rel.values():
            for seq, body in stream.take_retransmissions():
                self.emit_message(stream.stream_id, seq, body)
            for seq, body in stream.take_new(now_us):
                self.emit_message(stream.stream_id, seq, body)
            hb = stream.heartbeat(now_us)
            if hb is not None:
                control.append(hb)
        if control:
            self.send_control(control)

    def accept_message(self, header: MessageHeader, data: bytes) -> list[Delivery]:
        """Stream-level admission of one message; returns what to process, in order."""
        sid = header.stream_id
        if sid == STREAM_ID_NONE:
            return [Delivery(data, header.size)]
        if is_best_effort_stream(sid):
            if self.streams.input_best_effort(sid).accept(header.sequence_nr):
                return [Delivery(data, header.size)]
            return []
        self.streams.ack_pending.add(sid)
        return self.streams.input_reliable(sid).receive(header.sequence_nr, data, header.size)

    def handle_stream_control(self, sub: Submessage) -> bool:
        """HEARTBEAT / ACKNACK: True if handled."""
        if isinstance(sub, Heartbeat):
            if is_reliable_stream(sub.stream_id):
                stream = self.streams.input_reliable(sub.stream_id)
                stream.on_heartbeat(sub.first_unacked_seq_nr, sub.last_unacked_seq_nr)
                self.streams.ack_pending.add(sub.stream_id)
            return True
        if isinstance(sub, AckNack):
            if sub.stream_id in self.streams.out_rel:
                self.streams.out_rel[sub.stream_id].on_acknack(
                    sub.first_unacked_seq_num, sub.nack_bitmap
                )
            return True
        return False

    def reset_streams(self) -> None:
        self.streams = StreamSet(
            self.streams.out_history,
            self.streams.out_capacity,
            self.streams.in_window,
            self.streams.heartbeat_period_us,
        )


def decode_deliveries(deliveries: list[Delivery], stats: LinkStats) -> list[Submessage]:
    subs: list[Submessage] = []
    for d in deliveries:
        try:
            for raw in iter_raw_submessages(d.data, d.start):
                subs.append(raw.decode())
        except (MessageError, CdrError, ValueError):
            stats.malformed_messages += 1
    return subs


class SansIoEnd:
    """The outbox and event queue both ends hand their caller: bytes to send and events to
    act on. A subclass fills ``_out`` (the buffer its endpoints frame into) and ``_events``."""

    _out: bytearray
    _events: deque[Event]

    def data_to_send(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def next_event(self) -> Event | None:
        return self._events.popleft() if self._events else None

    def events(self) -> list[Event]:
        out = list(self._events)
        self._events.clear()
        return out


def sample_identity(guid_prefix: bytes, seq: int, entity_id: bytes = b"\x00\x00\x01\x03") -> bytes:
    """A 24-byte SampleIdentity: GUID (12-byte prefix + 4-byte entity id), seq i32 hi, u32 lo,
    little endian as rmw_microxrcedds serializes it."""
    prefix = (guid_prefix + bytes(12))[:12]
    return (
        prefix
        + entity_id
        + (seq >> 32).to_bytes(4, "little", signed=True)
        + (seq & 0xFFFFFFFF).to_bytes(4, "little")
    )


def split_sample_identity(data: bytes) -> tuple[int, bytes]:
    """(sequence number, payload) of a service request/reply sample."""
    if len(data) < SAMPLE_IDENTITY_SIZE:
        raise MessageError(f"service sample of {len(data)} bytes lacks its 24-byte identity")
    high = int.from_bytes(data[16:20], "little", signed=True)
    low = int.from_bytes(data[20:24], "little")
    return (high << 32) | low, data[SAMPLE_IDENTITY_SIZE:]


__all__ = [
    "SAMPLE_IDENTITY_SIZE",
    "US_PER_MS",
    "ConnectFailed",
    "DataReceived",
    "Endpoint",
    "EntityCreated",
    "EntityFailed",
    "Event",
    "LinkStats",
    "SansIoEnd",
    "SessionClosed",
    "SessionEstablished",
    "SessionKey",
    "SessionLost",
    "SessionRejected",
    "StreamSet",
    "TimeSynced",
    "decode_deliveries",
    "link_counters",
    "sample_identity",
    "split_sample_identity",
]
