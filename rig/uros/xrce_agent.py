"""Sans-I/O XRCE agent core: accepts micro-ROS sessions on one framed serial link, keeps each
client's entities (:class:`AgentSession`) and routes their samples and service calls.

The bench's side of the link (``rig.uros.agent`` runs it over a port); the firmware keeps only
the client. Serial bytes in (``receive_data``), serial bytes out (``data_to_send``), events out
(``next_event``), time in (``now_us``). No ports, threads, sleeps or clocks; no ROS types.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from firmware_ref.xrce.cdr import CdrError
from firmware_ref.xrce.endpoint import (
    US_PER_MS,
    Endpoint,
    EntityCreated,
    Event,
    LinkStats,
    SansIoEnd,
    SessionClosed,
    SessionEstablished,
    SessionKey,
    SessionLost,
    decode_deliveries,
    link_counters,
    sample_identity,
)
from firmware_ref.xrce.framing import AGENT_ADDRESS, FrameDecoder, FramingStats, encode_frame
from firmware_ref.xrce.messages import (
    OBJECTID_CLIENT,
    OBJK_DATAREADER,
    OBJK_DATAWRITER,
    OBJK_PARTICIPANT,
    OBJK_PUBLISHER,
    OBJK_REPLIER,
    OBJK_REQUESTER,
    OBJK_SUBSCRIBER,
    OBJK_TOPIC,
    REPRESENTATION_IN_BINARY,
    SESSION_ID_NONE_WITH_KEY,
    SESSION_ID_WITHOUT_CLIENT_KEY,
    STATUS_ERR_ALREADY_EXISTS,
    STATUS_ERR_INCOMPATIBLE,
    STATUS_ERR_INVALID_DATA,
    STATUS_ERR_UNKNOWN_REFERENCE,
    STATUS_OK,
    STREAM_ID_NONE,
    SUBHEADER_SIZE,
    XRCE_COOKIE,
    XRCE_VERSION_MAJOR,
    AgentActivity,
    AgentRepresentation,
    BinaryObject,
    Create,
    CreateClient,
    Data,
    DataReaderBinary,
    DataWriterBinary,
    Delete,
    GetInfo,
    Info,
    MessageError,
    MessageHeader,
    ObjectId,
    ObjectRepresentation,
    ReadData,
    ServiceBinary,
    Status,
    StatusAgent,
    Submessage,
    Time,
    Timestamp,
    TimestampReply,
    TopicBinary,
    WriteData,
    encode_submessage,
    iter_raw_submessages,
)
from firmware_ref.xrce.streams import (
    ReliableOutputStream,
    discarded_chains,
    is_reliable_stream,
    seq_cmp,
)

# What a micro-ROS client's reliable input stream holds (rmw_microxrcedds
# RMW_UXRCE_STREAM_HISTORY, 4): eProsima's client reassembles a FRAGMENT chain in those slots
# and, given a longer chain, spins for ever in check_last_fragment (seen with v3.0.0).
CLIENT_INPUT_HISTORY = 4
# DATA's BaseObjectRequest (request id, reader id) before the sample
_DATA_PREFIX_SIZE = 4
AGENT_REPLY_BACKLOG = 256  # GUID 16 + sequence number (i32 high, u32 low)


@dataclass(frozen=True)
class EntityDeleted(Event):
    object_id: ObjectId


@dataclass(frozen=True)
class DataWritten(Event):
    """Agent side: a client wrote a sample to one of its datawriters (or repliers)."""

    object_id: ObjectId
    topic_name: str
    type_name: str
    data: bytes


@dataclass(frozen=True)
class ReadRequested(Event):
    request_id: int
    reader_id: ObjectId
    topic_name: str


# --- agent -----------------------------------------------------------------------------------


@dataclass
class AgentEntity:
    object_id: ObjectId
    representation: ObjectRepresentation
    parent: ObjectId | None
    binary: BinaryObject | None
    topic_name: str = ""
    type_name: str = ""


@dataclass
class _ReadRequest:
    request_id: int
    stream_id: int
    remaining: int  # 0xFFFF: unlimited


@dataclass
class TopicInfo:
    name: str
    type_name: str
    writers: list[tuple[SessionKey, ObjectId]] = field(default_factory=list)
    readers: list[tuple[SessionKey, ObjectId]] = field(default_factory=list)


class AgentSession:
    """The agent's state for one client: its streams and the entities it created."""

    def __init__(
        self, key: SessionKey, mtu: int, agent: Agent, out: bytearray, stats: LinkStats
    ) -> None:
        self.key = key
        self.agent = agent
        self.endpoint = Endpoint(
            local_addr=agent.local_addr,
            remote_addr=key.src_addr,
            session_id=key.session_id,
            client_key=key.client_key,
            mtu=mtu,
            out_history=agent.output_history,
            in_window=agent.input_window,
            heartbeat_period_us=agent.heartbeat_period_us,
            out=out,
            stats=stats,
        )
        self.entities: dict[ObjectId, AgentEntity] = {}
        self.read_requests: dict[ObjectId, _ReadRequest] = {}
        # Replies waiting for history room; bounded so a client that never acknowledges
        # cannot grow the agent without limit (the oldest replies go first).
        self.backlog: deque[tuple[int, Submessage]] = deque(maxlen=AGENT_REPLY_BACKLOG)
        self.pending_samples: dict[ObjectId, deque[bytes]] = {}
        self.last_rx_us = 0
        # Per reliable output stream, the message carrying the newest STATUS reply: until the
        # client acknowledges it, the client is still waiting on that STATUS (one CREATE at
        # a time, as rmw_microxrcedds creates), so its graph is not complete yet.
        self._reply_marks: dict[int, tuple[ReliableOutputStream, int]] = {}
        # The client's reliable streams that carried a CREATE or DELETE: only a message lost
        # on one of those can hold entity creation up (samples may share them, or not).
        self._graph_streams: set[int] = set()

    def retransmissions(self) -> int:
        return self.endpoint.streams.retransmissions()

    def _reply(self, in_stream: int, sub: Submessage, now_us: int) -> None:
        """Answer on the output stream with the id the request came in on."""
        if self.backlog or not self.endpoint.send(in_stream, sub, now_us, count_drop=False):
            if len(self.backlog) == self.backlog.maxlen:
                self.endpoint.stats.dropped_writes += 1
            self.backlog.append((in_stream, sub))
            return
        self._mark_reply(in_stream)

    def _mark_reply(self, stream_id: int) -> None:
        if is_reliable_stream(stream_id):
            stream = self.endpoint.streams.output_reliable(stream_id)
            self._reply_marks[stream_id] = (stream, stream.last_written)

    def replies_in_flight(self) -> bool:
        """True while a STATUS reply waits for history room or for the client's ACKNACK, or
        the client announced (HEARTBEAT) a reliable message on a stream it creates entities
        on that this side has not received: on a lossy link the client's entity creation is
        then still going on.

        A FRAGMENT chain half read (the rest is on the wire) is not a lost message, and
        neither is one on a stream that only carries samples: a node publishing a
        fragmented sample every 100 ms kept the graph from ever settling."""
        if self.backlog:
            return True
        streams = self.endpoint.streams
        for stream_id, (stream, seq) in self._reply_marks.items():
            # a stream replaced by a re-login no longer owes anything
            if streams.out_rel.get(stream_id) is stream and seq_cmp(stream.last_acknown, seq) < 0:
                return True
        for stream_id in self._graph_streams:
            rx = streams.in_rel.get(stream_id)
            # first_unacked is the oldest message neither handled nor stored
            if rx is not None and seq_cmp(rx.first_unacked(), rx.last_announced) <= 0:
                return True
        return False

    def drain(self, now_us: int) -> None:
        while self.backlog:
            stream_id, sub = self.backlog[0]
            if not self.endpoint.send(stream_id, sub, now_us, count_drop=False):
                break
            self.backlog.popleft()
            self._mark_reply(stream_id)
        if not self.backlog:
            self._drain_samples(now_us)
        self.endpoint.flush(now_us)

    def handle(self, sub: Submessage, in_stream: int, now_us: int) -> None:
        if self.endpoint.handle_stream_control(sub):
            return
        if isinstance(sub, Create | Delete) and is_reliable_stream(in_stream):
            self._graph_streams.add(in_stream)
        if isinstance(sub, Create):
            status = self._create(sub)
            self._reply(in_stream, Status(sub.request_id, sub.object_id, status), now_us)
            if status == STATUS_OK:
                self.agent._emit(EntityCreated(self.key, sub.request_id, sub.object_id, status))
        elif isinstance(sub, Delete):
            if sub.object_id == OBJECTID_CLIENT:
                self.endpoint.send_control([Status(sub.request_id, sub.object_id, STATUS_OK)])
                self.agent._close(self)
                return
            status = self._delete(sub.object_id)
            self._reply(in_stream, Status(sub.request_id, sub.object_id, status), now_us)
        elif isinstance(sub, GetInfo):
            self.endpoint.send_control(
                [
                    Info(
                        sub.request_id,
                        sub.object_id,
                        STATUS_OK,
                        1,
                        AgentRepresentation(),
                        AgentActivity(availability=1),
                    )
                ]
            )
        elif isinstance(sub, ReadData):
            entity = self.entities.get(sub.object_id)
            if entity is None or sub.object_id.kind not in (
                OBJK_DATAREADER,
                OBJK_REPLIER,
                OBJK_REQUESTER,
            ):
                self._reply(
                    in_stream,
                    Status(sub.request_id, sub.object_id, STATUS_ERR_UNKNOWN_REFERENCE),
                    now_us,
                )
                return
            dc = sub.delivery_control
            remaining = 1 if dc is None else (dc.max_samples or 1)
            self.read_requests[sub.object_id] = _ReadRequest(
                sub.request_id, sub.preferred_stream_id, remaining
            )
            self.agent._emit(
                ReadRequested(self.key, sub.request_id, sub.object_id, entity.topic_name)
            )
        elif isinstance(sub, WriteData):
            entity = self.entities.get(sub.object_id)
            if entity is None:
                self._reply(
                    in_stream,
                    Status(sub.request_id, sub.object_id, STATUS_ERR_UNKNOWN_REFERENCE),
                    now_us,
                )
                return
            self.agent._on_client_write(self, entity, sub.data, now_us)
        elif isinstance(sub, Timestamp):
            t_ns = self.agent.epoch_ns(now_us)
            self.endpoint.send_control(
                [TimestampReply(Time.from_ns(t_ns), Time.from_ns(t_ns), sub.transmit_timestamp)]
            )

    def _create(self, sub: Create) -> int:
        rep = sub.representation
        oid = sub.object_id
        if rep.kind != oid.kind:
            return STATUS_ERR_INVALID_DATA
        if rep.format != REPRESENTATION_IN_BINARY:
            # XML and reference representations need a DDS profile library the rig lacks.
            return STATUS_ERR_INCOMPATIBLE
        try:
            binary = rep.decoded()
        except (CdrError, ValueError):
            return STATUS_ERR_INVALID_DATA
        parent = rep.parent
        expected_parent = {
            OBJK_TOPIC: OBJK_PARTICIPANT,
            OBJK_PUBLISHER: OBJK_PARTICIPANT,
            OBJK_SUBSCRIBER: OBJK_PARTICIPANT,
            OBJK_REQUESTER: OBJK_PARTICIPANT,
            OBJK_REPLIER: OBJK_PARTICIPANT,
            OBJK_DATAWRITER: OBJK_PUBLISHER,
            OBJK_DATAREADER: OBJK_SUBSCRIBER,
        }.get(oid.kind)
        if expected_parent is not None and (
            parent is None or parent.kind != expected_parent or parent not in self.entities
        ):
            return STATUS_ERR_UNKNOWN_REFERENCE
        topic_name = type_name = ""
        if isinstance(binary, TopicBinary):
            topic_name, type_name = binary.topic_name, binary.type_name or ""
        elif isinstance(binary, DataWriterBinary | DataReaderBinary):
            topic = self.entities.get(binary.topic_id)
            if topic is None or binary.topic_id.kind != OBJK_TOPIC:
                return STATUS_ERR_UNKNOWN_REFERENCE
            topic_name, type_name = topic.topic_name, topic.type_name
        elif isinstance(binary, ServiceBinary):
            topic_name, type_name = binary.service_name, binary.request_type
        existing = self.entities.get(oid)
        if existing is not None:
            if sub.reuse and existing.representation == rep:
                return STATUS_OK
            if not sub.replace:
                return STATUS_ERR_ALREADY_EXISTS
            self._delete(oid)
        self.entities[oid] = AgentEntity(oid, rep, parent, binary, topic_name, type_name)
        return STATUS_OK

    def _delete(self, oid: ObjectId) -> int:
        if oid not in self.entities:
            return STATUS_ERR_UNKNOWN_REFERENCE
        doomed = [oid]
        while doomed:
            current = doomed.pop()
            self.entities.pop(current, None)
            self.read_requests.pop(current, None)
            self.pending_samples.pop(current, None)
            self.agent._emit(EntityDeleted(self.key, current))
            doomed.extend(
                e.object_id
                for e in self.entities.values()
                if e.parent == current
                or (
                    isinstance(e.binary, DataWriterBinary | DataReaderBinary)
                    and e.binary.topic_id == current
                )
            )
        return STATUS_OK

    def deliver(self, reader: ObjectId, data: bytes, now_us: int) -> bool:
        """DATA to ``reader`` if it has an active READ_DATA; False if it has none, or if a
        best-effort sample does not fit the client's MTU.

        On a reliable stream whose history is full the sample waits in the reader's keep-last
        queue (its QoS depth, default 10; beyond it the oldest is dropped and counted), as a
        reliable DDS writer's history would hold it, and goes out as acknowledgements free
        slots."""
        req = self.read_requests.get(reader)
        if req is None:
            return False
        largest = self.largest_sample(reader)
        if largest is not None and len(data) > largest:
            self.endpoint.stats.dropped_writes += 1
            return False
        if not is_reliable_stream(req.stream_id):
            return self._send_sample(reader, req, data, now_us)
        queue = self.pending_samples.get(reader)
        if not queue and self._send_sample(reader, req, data, now_us, count_drop=False):
            return True
        if queue is None:
            queue = self.pending_samples[reader] = deque(maxlen=self._reader_depth(reader))
        if len(queue) == queue.maxlen:
            self.endpoint.stats.dropped_writes += 1
        queue.append(data)
        return True

    def largest_sample(self, reader: ObjectId) -> int | None:
        """The largest sample (CDR bytes) ``reader`` can take as one DATA: one message on a
        best-effort stream, ``client_input_history`` fragments on a reliable one; None
        without an active READ_DATA."""
        req = self.read_requests.get(reader)
        if req is None:
            return None
        capacity = self.endpoint.mtu - self.endpoint.header_size
        if is_reliable_stream(req.stream_id):
            capacity = self.agent.client_input_history * (capacity - SUBHEADER_SIZE)
        return capacity - SUBHEADER_SIZE - _DATA_PREFIX_SIZE

    def _reader_depth(self, reader: ObjectId) -> int:
        entity = self.entities.get(reader)
        binary = entity.binary if entity is not None else None
        if isinstance(binary, DataReaderBinary) and binary.qos and binary.qos.history_depth:
            return binary.qos.history_depth
        return 10

    def _send_sample(
        self, reader: ObjectId, req: _ReadRequest, data: bytes, now_us: int, count_drop: bool = True
    ) -> bool:
        sub = Data(req.request_id, reader, data)
        if not self.endpoint.send(req.stream_id, sub, now_us, count_drop=count_drop):
            return False
        if req.remaining != 0xFFFF:
            req.remaining -= 1
            if req.remaining <= 0:
                del self.read_requests[reader]
        return True

    def _drain_samples(self, now_us: int) -> None:
        for reader, queue in list(self.pending_samples.items()):
            while queue:
                req = self.read_requests.get(reader)
                if req is None:
                    queue.clear()
                    break
                if not self._send_sample(reader, req, queue[0], now_us, count_drop=False):
                    break
                queue.popleft()
            if not queue:
                del self.pending_samples[reader]


class Agent(SansIoEnd):
    """The XRCE agent core: accepts sessions on one framed link and routes their samples."""

    def __init__(
        self,
        *,
        local_addr: int = AGENT_ADDRESS,
        heartbeat_period_us: int = 200 * US_PER_MS,
        input_window: int = 16,
        output_history: int = 16,
        max_frame_payload: int = 0xFFFF,
        epoch_offset_ns: int = 0,
        client_input_history: int = CLIENT_INPUT_HISTORY,
    ) -> None:
        self.local_addr = local_addr
        self.heartbeat_period_us = heartbeat_period_us
        self.input_window = input_window
        self.output_history = output_history
        self.epoch_offset_ns = epoch_offset_ns
        self.client_input_history = client_input_history
        self.decoder = FrameDecoder(local_addr=local_addr, max_payload=max_frame_payload)
        self.stats = LinkStats()
        self._out = bytearray()
        self._events: deque[Event] = deque()
        self.sessions: dict[tuple[int, int], AgentSession] = {}
        self._service_seq = 0
        # seq of a service request -> the reliable stream and message that carried it (None
        # while it waits in the replier's queue), to tell whether the client acknowledged it
        self._calls: dict[int, tuple[ReliableOutputStream, int] | None] = {}

    @property
    def framing_stats(self) -> FramingStats:
        return self.decoder.stats

    def epoch_ns(self, now_us: int) -> int:
        return self.epoch_offset_ns + now_us * 1000

    def receive_data(self, data: bytes, now_us: int) -> None:
        for frame in self.decoder.feed(data):
            self._handle_message(frame.src_addr, frame.payload, now_us)
        for session in list(self.sessions.values()):
            session.drain(now_us)

    def poll(self, now_us: int) -> None:
        for session in list(self.sessions.values()):
            session.drain(now_us)

    def next_deadline_us(self) -> int | None:
        """When :meth:`poll` next has timed work (HEARTBEATs of unacknowledged streams)."""
        deadlines = [
            d
            for session in self.sessions.values()
            for stream in session.endpoint.streams.out_rel.values()
            if (d := stream.next_deadline_us()) is not None
        ]
        return min(deadlines) if deadlines else None

    def retransmissions(self) -> int:
        return sum(s.retransmissions() for s in self.sessions.values())

    def counters(self) -> dict[str, int]:
        streams = [s.endpoint.streams for s in self.sessions.values()]
        chains = discarded_chains(rel for st in streams for rel in st.in_rel.values())
        counters = link_counters(self.stats, self.decoder.stats, self.retransmissions())
        return {**counters, "discarded_chains": chains}

    def output_acknowledged(self) -> bool:
        """True once every client has acknowledged everything the agent sent it on reliable
        streams and no reply or sample waits for history room: what a publisher that is
        about to go away waits for, since nothing resends after it."""
        for session in self.sessions.values():
            if session.backlog or any(session.pending_samples.values()):
                return False
            if not all(s.up_to_date for s in session.endpoint.streams.out_rel.values()):
                return False
        return True

    def replies_in_flight(self) -> bool:
        """True while any client's STATUS replies or announced messages are still unresolved
        (see :meth:`AgentSession.replies_in_flight`)."""
        return any(session.replies_in_flight() for session in self.sessions.values())

    def topic_graph(self) -> dict[str, TopicInfo]:
        graph: dict[str, TopicInfo] = {}
        for session in self.sessions.values():
            for ent in session.entities.values():
                if ent.object_id.kind not in (OBJK_DATAWRITER, OBJK_DATAREADER):
                    continue
                info = graph.setdefault(ent.topic_name, TopicInfo(ent.topic_name, ent.type_name))
                side = info.writers if ent.object_id.kind == OBJK_DATAWRITER else info.readers
                side.append((session.key, ent.object_id))
        return graph

    def publish(self, topic_name: str, data: bytes, now_us: int) -> int:
        """Deliver a sample to every reader of ``topic_name`` that asked for data (READ_DATA);
        returns how many took it (sent or queued behind a full reliable history). A reader
        whose client could not take a sample that large (:meth:`largest_sample`) is skipped
        and counted in ``dropped_writes``."""
        count = 0
        for session in self.sessions.values():
            for ent in list(session.entities.values()):
                if ent.object_id.kind == OBJK_DATAREADER and ent.topic_name == topic_name:
                    count += session.deliver(ent.object_id, data, now_us)
            session.endpoint.flush(now_us)
        return count

    def largest_sample(self, topic_name: str) -> int | None:
        """The largest sample every reader of ``topic_name`` with an active READ_DATA can
        take (see :meth:`AgentSession.largest_sample`); None if there is no such reader."""
        sizes = [
            size
            for session in self.sessions.values()
            for ent in session.entities.values()
            if ent.object_id.kind == OBJK_DATAREADER and ent.topic_name == topic_name
            if (size := session.largest_sample(ent.object_id)) is not None
        ]
        return min(sizes) if sizes else None

    def call_service(self, service_name: str, request: bytes, now_us: int) -> int | None:
        """Send a request to the client's replier for ``service_name``; returns the sequence
        number its reply (a DataWritten event on the replier, SampleIdentity first) carries."""
        for session in self.sessions.values():
            for ent in session.entities.values():
                if ent.object_id.kind == OBJK_REPLIER and ent.topic_name == service_name:
                    self._service_seq += 1
                    seq = self._service_seq
                    identity = sample_identity(b"rig-agent\x00\x00\x00", seq)
                    req = session.read_requests.get(ent.object_id)
                    if session.deliver(ent.object_id, identity + request, now_us):
                        self._note_call(session, ent.object_id, req, seq)
                        session.endpoint.flush(now_us)
                        return seq
                    return None
        return None

    def _note_call(
        self, session: AgentSession, replier: ObjectId, req: _ReadRequest | None, seq: int
    ) -> None:
        if len(self._calls) >= AGENT_REPLY_BACKLOG:
            self._calls.pop(next(iter(self._calls)))
        self._calls[seq] = None
        # a sample behind a full history waits at the end of the replier's queue
        sent = req is not None and not session.pending_samples.get(replier)
        if sent and req is not None and is_reliable_stream(req.stream_id):
            stream = session.endpoint.streams.output_reliable(req.stream_id)
            self._calls[seq] = (stream, stream.last_written)

    def call_acknowledged(self, seq: int) -> bool:
        """True once the client acknowledged the message carrying service request ``seq``.
        A request still unacknowledged when the client logged in again went with the old
        streams (a client that received it was live and acknowledges at the agent's next
        HEARTBEAT, long before it could give the agent up): it is to be sent again. One
        that was acknowledged may have been carried out, so it must not be repeated."""
        sent = self._calls.get(seq)
        if sent is None:
            return False
        stream, message_seq = sent
        return seq_cmp(stream.last_acknown, message_seq) >= 0

    def _emit(self, event: Event) -> None:
        self._events.append(event)

    def _close(self, session: AgentSession) -> None:
        self.sessions.pop((session.key.src_addr, session.key.session_id), None)
        self._events.append(SessionClosed(session.key))

    def _handle_message(self, src: int, data: bytes, now_us: int) -> None:
        try:
            header = MessageHeader.decode(data)
        except (MessageError, ValueError):
            self.stats.malformed_messages += 1
            return
        self.stats.messages_in += 1
        if header.stream_id == STREAM_ID_NONE:
            raws = []
            try:
                raws = list(iter_raw_submessages(data, header.size))
            except MessageError:
                self.stats.malformed_messages += 1
                return
            first_id = raws[0].submessage_id if raws else None
            if first_id in (CreateClient.SUBMESSAGE_ID, GetInfo.SUBMESSAGE_ID):
                try:
                    sub = raws[0].decode()
                except (MessageError, CdrError, ValueError):
                    self.stats.malformed_messages += 1
                    return
                if isinstance(sub, CreateClient):
                    self._create_client(src, header, sub, now_us)
                elif isinstance(sub, GetInfo):
                    self._answer_get_info(src, header, sub)
                return
        sid = header.session_id
        session = self.sessions.get((src, sid))
        if session is None:
            # Unknown session (e.g. we restarted): dropped, as eProsima's agent does, except a
            # logout, which is confirmed so the client can finish (the ping above tells a
            # client that we forgot it).
            self._answer_unknown_logout(src, header, data)
            return
        if header.client_key is not None and header.client_key != session.key.client_key:
            return
        session.last_rx_us = now_us
        deliveries = session.endpoint.accept_message(header, data)
        for sub in decode_deliveries(deliveries, self.stats):
            session.handle(sub, header.stream_id, now_us)
            if (src, sid) not in self.sessions:
                return

    def _emit_raw(self, dst: int, header: MessageHeader, sub: Submessage) -> None:
        msg = header.encode()
        frame = encode_frame(
            msg + encode_submessage(sub, origin_offset=len(msg)), self.local_addr, dst
        )
        self._out.extend(frame)
        self.stats.messages_out += 1
        self.stats.frames_out += 1
        self.stats.bytes_out += len(frame)

    def _answer_unknown_logout(self, src: int, header: MessageHeader, data: bytes) -> None:
        try:
            raw = next(iter_raw_submessages(data, header.size), None)
            sub = raw.decode() if raw is not None else None
        except (MessageError, CdrError, ValueError):
            self.stats.malformed_messages += 1
            return
        if isinstance(sub, Delete) and sub.object_id.kind == OBJECTID_CLIENT.kind:
            self._emit_raw(src, header, Status(sub.request_id, sub.object_id, STATUS_OK))

    def _answer_get_info(self, src: int, header: MessageHeader, sub: GetInfo) -> None:
        """Ping (GET_INFO) works with or without a session, as in eProsima's Processor: the
        reply echoes the header; implementation_status 1 says "I know a client at your
        address", 0 that it does not (an agent restarted under an established client)."""
        known = any(s.key.src_addr == src for s in self.sessions.values())
        reply = Info(
            sub.request_id,
            sub.object_id,
            STATUS_OK,
            1 if known else 0,
            AgentRepresentation(),
            AgentActivity(availability=1),
        )
        self._emit_raw(src, header, reply)

    def _create_client(
        self, src: int, header: MessageHeader, sub: CreateClient, now_us: int
    ) -> None:
        if header.session_id not in (SESSION_ID_NONE_WITH_KEY, SESSION_ID_WITHOUT_CLIENT_KEY):
            return  # a login travels only with the "no session" header ids 0x00 / 0x80
        status = STATUS_OK
        if sub.cookie != XRCE_COOKIE:
            status = STATUS_ERR_INVALID_DATA
        elif sub.version[0] != XRCE_VERSION_MAJOR:
            status = STATUS_ERR_INCOMPATIBLE
        elif sub.client_key == b"\x00\x00\x00\x00":
            status = STATUS_ERR_INVALID_DATA
        key = SessionKey(src, sub.session_id, sub.client_key)
        if status == STATUS_OK:
            self._login(key, sub, now_us)
        reply_key = sub.client_key if sub.session_id < SESSION_ID_WITHOUT_CLIENT_KEY else None
        self._emit_raw(
            src, MessageHeader(sub.session_id, STREAM_ID_NONE, 0, reply_key), StatusAgent(status)
        )

    def _login(self, key: SessionKey, sub: CreateClient, now_us: int) -> None:
        """eProsima's rules (Processor::process_create_client_submessage, Root::create_client):
        one client per source address; a new key from that address replaces the old client
        (the board rebooted); the same key and session id only resets the streams (a login
        retried after a lost STATUS_AGENT, or the client re-logging in after losing us)."""
        mtu = max(64, min(sub.mtu, 0xFFFF))
        for skey, old in list(self.sessions.items()):
            if old.key.src_addr != key.src_addr:
                continue
            if old.key == key:
                old.endpoint.reset_streams()
                old.endpoint.mtu = mtu
                old.read_requests.clear()
                old.backlog.clear()
                old.pending_samples.clear()
                old.last_rx_us = now_us
                self._events.append(SessionEstablished(key))
                return
            del self.sessions[skey]
            self._events.append(
                SessionLost(old.key, "replaced by a new login from the same address")
            )
        session = AgentSession(key, mtu, self, self._out, self.stats)
        session.last_rx_us = now_us
        self.sessions[(key.src_addr, key.session_id)] = session
        self._events.append(SessionEstablished(key))

    def _on_client_write(
        self, session: AgentSession, entity: AgentEntity, data: bytes, now_us: int
    ) -> None:
        self._events.append(
            DataWritten(session.key, entity.object_id, entity.topic_name, entity.type_name, data)
        )
        if entity.object_id.kind == OBJK_DATAWRITER:
            self.publish(entity.topic_name, data, now_us)


__all__ = [
    "AGENT_REPLY_BACKLOG",
    "CLIENT_INPUT_HISTORY",
    "Agent",
    "AgentEntity",
    "AgentSession",
    "DataWritten",
    "EntityDeleted",
    "ReadRequested",
    "TopicInfo",
]
