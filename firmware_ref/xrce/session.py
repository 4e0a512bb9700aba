"""Sans-I/O XRCE client session: the micro-ROS side ``ClientSession`` (the bench's agent is
``rig.uros.xrce_agent``; what both ends share is :mod:`firmware_ref.xrce.endpoint`).

Serial bytes in (``receive_data``), serial bytes out (``data_to_send``), events out
(``next_event``), time in (``now_us``). No ports, threads, sleeps or clocks; no ROS types.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import Enum, auto

from firmware_ref.xrce.endpoint import (
    SAMPLE_IDENTITY_SIZE,
    US_PER_MS,
    ConnectFailed,
    DataReceived,
    Endpoint,
    EntityCreated,
    EntityFailed,
    Event,
    LinkStats,
    SansIoEnd,
    SessionClosed,
    SessionEstablished,
    SessionKey,
    SessionLost,
    SessionRejected,
    TimeSynced,
    decode_deliveries,
    link_counters,
    split_sample_identity,
)
from firmware_ref.xrce.framing import AGENT_ADDRESS, FrameDecoder, FramingStats, encode_frame
from firmware_ref.xrce.messages import (
    FIRST_REQUEST_ID,
    INFO_ACTIVITY,
    OBJECTID_AGENT,
    OBJECTID_CLIENT,
    REQUEST_ID_LOGOUT,
    REQUEST_ID_PING,
    SESSION_ID_WITHOUT_CLIENT_KEY,
    STATUS_OK,
    STREAM_ID_NONE,
    STREAM_ID_RELIABLE,
    Create,
    CreateClient,
    Data,
    Delete,
    DeliveryControl,
    GetInfo,
    Info,
    MessageError,
    MessageHeader,
    ObjectId,
    ObjectRepresentation,
    ReadData,
    Status,
    StatusAgent,
    Submessage,
    Time,
    Timestamp,
    TimestampReply,
    WriteData,
    encode_submessage,
)
from firmware_ref.xrce.streams import (
    Delivery,
    discarded_chains,
)


class XrceSessionError(RuntimeError):
    """An operation needs an established session (or a known entity) and has none."""


STATUS_TIMEOUT = 0xFF


# --- client ----------------------------------------------------------------------------------


class ClientState(Enum):
    DISCONNECTED = auto()
    CONNECTING = auto()
    ESTABLISHED = auto()


@dataclass
class _Pending:
    object_id: ObjectId
    deadline_us: int


@dataclass
class ClientConfig:
    client_key: bytes = field(default=b"\x0a\x0b\x0c\x0d")
    session_id: int = 0x81
    local_addr: int = 0  # micro-ROS on ESP-IDF frames with 0 and 0
    agent_addr: int = AGENT_ADDRESS
    mtu: int = 512
    output_history: int = 4
    input_history: int = 4
    heartbeat_period_us: int = 100 * US_PER_MS
    connect_attempts: int = 10
    connect_interval_us: int = 1_000 * US_PER_MS
    entity_timeout_us: int = 1_000 * US_PER_MS
    # Silence first triggers pings (GET_INFO, answered by INFO) every ping period; only
    # after ~10 unanswered pings is the agent declared lost, so a noisy link is not mistaken
    # for a dead agent.
    ping_after_silence_us: int = 200 * US_PER_MS
    agent_timeout_us: int = 2_000 * US_PER_MS
    auto_reconnect: bool = True
    reconnect_delay_us: int = 500 * US_PER_MS


class ClientSession(SansIoEnd):
    """The micro-ROS client's XRCE session over a framed serial link."""

    def __init__(self, config: ClientConfig | None = None) -> None:
        self.config = cfg = config or ClientConfig()
        if len(cfg.client_key) != 4 or cfg.client_key == b"\x00\x00\x00\x00":
            raise ValueError("the client key must be 4 bytes and not all zero")
        self._out = bytearray()
        self.stats = LinkStats()
        self.decoder = FrameDecoder(local_addr=cfg.local_addr, max_payload=cfg.mtu)
        self.key = SessionKey(cfg.agent_addr, cfg.session_id, cfg.client_key)
        self._ep = Endpoint(
            local_addr=cfg.local_addr,
            remote_addr=cfg.agent_addr,
            session_id=cfg.session_id,
            client_key=cfg.client_key,
            mtu=cfg.mtu,
            out_history=cfg.output_history,
            in_window=cfg.input_history,
            heartbeat_period_us=cfg.heartbeat_period_us,
            out=self._out,
            stats=self.stats,
        )
        self.state = ClientState.DISCONNECTED
        self._events: deque[Event] = deque()
        self._attempts = 0
        self._next_attempt_us: int | None = None
        self._last_rx_us = 0
        self._last_ping_us = 0
        self._last_request_id = FIRST_REQUEST_ID - 1
        self._pending: dict[int, _Pending] = {}
        self._backlog: deque[tuple[int, Submessage]] = deque()
        self._time_sync_sent_ns: int | None = None
        self._logout_pending = False
        self.sessions_established = 0

    # -- public API --------------------------------------------------------------------------

    @property
    def framing_stats(self) -> FramingStats:
        return self.decoder.stats

    @property
    def established(self) -> bool:
        return self.state is ClientState.ESTABLISHED

    def connect(self, now_us: int) -> None:
        """Start (or restart) the CREATE_CLIENT / STATUS_AGENT handshake."""
        self._ep.reset_streams()
        self._pending.clear()
        self._backlog.clear()
        self.state = ClientState.CONNECTING
        self._attempts = 0
        self._next_attempt_us = now_us

    def next_request_id(self) -> int:
        self._last_request_id = (
            FIRST_REQUEST_ID if self._last_request_id >= 0xFFFF else self._last_request_id + 1
        )
        return self._last_request_id

    def create_entity(
        self,
        object_id: ObjectId,
        representation: ObjectRepresentation,
        now_us: int,
        *,
        stream_id: int = STREAM_ID_RELIABLE,
        reuse: bool = True,
        replace: bool = True,
    ) -> int:
        """CREATE on the reliable stream; an EntityCreated / EntityFailed event follows."""
        self._require_established()
        req = self.next_request_id()
        self._pending[req] = _Pending(object_id, now_us + self.config.entity_timeout_us)
        self._queue(stream_id, Create(req, object_id, representation, reuse, replace), now_us)
        return req

    def write_data(
        self,
        writer_id: ObjectId,
        data: bytes,
        now_us: int,
        stream_id: int = STREAM_ID_RELIABLE,
        *,
        wait_for_room: bool = False,
    ) -> bool:
        """WRITE_DATA of one sample; False (and counted) if the stream cannot take it now.

        With ``wait_for_room`` a sample the stream's history cannot take yet waits behind
        the requests for the client's acknowledgements instead (True; lost only with the
        session): what a service reply needs, since its request was already carried out and
        a repeated request would not be answered the same."""
        if not self.established:
            self.stats.dropped_writes += 1
            return False
        sub = WriteData(self.next_request_id(), writer_id, data)
        if wait_for_room:
            self._queue(stream_id, sub, now_us)
            return True
        ok = self._ep.send(stream_id, sub, now_us)
        self._ep.flush(now_us)
        return ok

    def waiting_for_room(self) -> int:
        """How many requests and replies wait for the output history to free a slot."""
        return len(self._backlog)

    def read_data(
        self,
        reader_id: ObjectId,
        now_us: int,
        *,
        preferred_stream_id: int = STREAM_ID_RELIABLE,
        max_samples: int = 0xFFFF,
    ) -> int:
        """READ_DATA with continuous delivery (what micro-ROS sends for subscriptions)."""
        self._require_established()
        req = self.next_request_id()
        sub = ReadData(
            req, reader_id, preferred_stream_id, delivery_control=DeliveryControl(max_samples)
        )
        self._queue(STREAM_ID_RELIABLE, sub, now_us)
        return req

    def sync_time(self, now_us: int, epoch_ns: int | None = None) -> None:
        self._require_established()
        t_ns = now_us * 1000 if epoch_ns is None else epoch_ns
        self._time_sync_sent_ns = t_ns
        self._ep.send_control([Timestamp(Time.from_ns(t_ns))])

    def disconnect(self, now_us: int) -> None:
        """Logout: DELETE of the client object; the agent answers with STATUS."""
        if self.established:
            self._ep.send_control([Delete(REQUEST_ID_LOGOUT, OBJECTID_CLIENT)])
            self._logout_pending = True
        self.state = ClientState.DISCONNECTED
        self._next_attempt_us = None

    def receive_data(self, data: bytes, now_us: int) -> None:
        for frame in self.decoder.feed(data):
            self._handle_message(frame.payload, now_us)
        if self.established:
            self._drain_backlog(now_us)  # an ACKNACK may have freed history slots
        self._ep.flush(now_us)

    def next_deadline_us(self) -> int | None:
        """When :meth:`poll` next has timed work to do (a scheduler may sleep until then;
        receiving data never needs to wait for it)."""
        cfg = self.config
        if not self.established:
            return self._next_attempt_us
        ping_due = max(self._last_rx_us, self._last_ping_us) + cfg.ping_after_silence_us
        deadlines = [self._last_rx_us + cfg.agent_timeout_us, ping_due]
        deadlines += [p.deadline_us for p in self._pending.values()]
        for stream in self._ep.streams.out_rel.values():
            hb = stream.next_deadline_us()
            if hb is not None:
                deadlines.append(hb)
        return min(deadlines)

    def poll(self, now_us: int) -> None:
        """Run timers: connect retries, entity timeouts, liveness pings, heartbeats."""
        cfg = self.config
        if self.state is not ClientState.ESTABLISHED:
            if self._next_attempt_us is not None and now_us >= self._next_attempt_us:
                if self.state is ClientState.DISCONNECTED:
                    self.connect(now_us)
                if self._attempts >= cfg.connect_attempts:
                    self._events.append(ConnectFailed(self.key, self._attempts))
                    self.state = ClientState.DISCONNECTED
                    self._next_attempt_us = (
                        now_us + cfg.reconnect_delay_us if cfg.auto_reconnect else None
                    )
                else:
                    self._attempts += 1
                    self._send_create_client()
                    self._next_attempt_us = now_us + cfg.connect_interval_us
            return
        for req, pending in list(self._pending.items()):
            if now_us >= pending.deadline_us:
                del self._pending[req]
                self._events.append(EntityFailed(self.key, req, pending.object_id, STATUS_TIMEOUT))
        silent_us = now_us - self._last_rx_us
        if silent_us >= cfg.agent_timeout_us:
            self._lose(now_us, f"no reply from the agent for {silent_us // US_PER_MS} ms")
            return
        if silent_us >= cfg.ping_after_silence_us and (
            now_us - self._last_ping_us >= cfg.ping_after_silence_us
        ):
            self._last_ping_us = now_us
            self._ep.send_control([GetInfo(REQUEST_ID_PING, OBJECTID_AGENT, INFO_ACTIVITY)])
        self._drain_backlog(now_us)
        self._ep.flush(now_us)

    def retransmissions(self) -> int:
        return self._ep.streams.retransmissions()

    def counters(self) -> dict[str, int]:
        chains = discarded_chains(self._ep.streams.in_rel.values())
        counters = link_counters(self.stats, self.decoder.stats, self.retransmissions())
        return {**counters, "discarded_chains": chains}

    # -- internals ---------------------------------------------------------------------------

    def _require_established(self) -> None:
        if not self.established:
            raise XrceSessionError("no XRCE session with the agent; wait for SessionEstablished")

    def _queue(self, stream_id: int, sub: Submessage, now_us: int) -> None:
        # Requests (CREATE, READ_DATA, DELETE) are never dropped: they wait for room.
        if self._backlog or not self._ep.send(stream_id, sub, now_us, count_drop=False):
            self._backlog.append((stream_id, sub))
        self._ep.flush(now_us)

    def _drain_backlog(self, now_us: int) -> None:
        while self._backlog:
            stream_id, sub = self._backlog[0]
            if not self._ep.send(stream_id, sub, now_us, count_drop=False):
                return
            self._backlog.popleft()

    def _send_create_client(self) -> None:
        cfg = self.config
        sub = CreateClient(cfg.client_key, cfg.session_id, cfg.mtu - 4)
        # CREATE_CLIENT travels with the session id's "no key" bit only (0x80 or 0x00).
        sid = cfg.session_id & SESSION_ID_WITHOUT_CLIENT_KEY
        key = None if sid >= SESSION_ID_WITHOUT_CLIENT_KEY else cfg.client_key
        msg = MessageHeader(sid, STREAM_ID_NONE, 0, key).encode()
        body = encode_submessage(sub, origin_offset=len(msg))
        body += bytes((-len(body)) % 4)
        frame = encode_frame(msg + body, cfg.local_addr, cfg.agent_addr)
        self._out.extend(frame)
        self.stats.messages_out += 1
        self.stats.frames_out += 1
        self.stats.bytes_out += len(frame)

    def _lose(self, now_us: int, reason: str) -> None:
        self._events.append(SessionLost(self.key, reason))
        self._ep.reset_streams()
        self._pending.clear()
        self._backlog.clear()
        self.state = ClientState.DISCONNECTED
        self._next_attempt_us = now_us if self.config.auto_reconnect else None

    def _handle_message(self, data: bytes, now_us: int) -> None:
        try:
            header = MessageHeader.decode(data)
        except (MessageError, ValueError):
            self.stats.malformed_messages += 1
            return
        cfg = self.config
        if header.session_id not in (cfg.session_id, cfg.session_id & 0x80):
            return
        if header.client_key is not None and header.client_key != cfg.client_key:
            return
        self.stats.messages_in += 1
        if self.state is not ClientState.ESTABLISHED:
            for sub in decode_deliveries([Delivery(data, header.size)], self.stats):
                if isinstance(sub, StatusAgent):
                    self._on_status_agent(sub, now_us)
                elif self._logout_pending and _is_logout_status(sub):
                    self._logout_pending = False
                    self._events.append(SessionClosed(self.key))
            return
        self._last_rx_us = now_us
        subs = decode_deliveries(self._ep.accept_message(header, data), self.stats)
        for sub in subs:
            self._dispatch(sub, header.stream_id, now_us)
            if not self.established:  # the agent said it lost us: the rest is stale
                return

    def _on_status_agent(self, sub: StatusAgent, now_us: int) -> None:
        if self.state is not ClientState.CONNECTING:
            return
        if sub.status != STATUS_OK:
            self._events.append(SessionRejected(self.key, sub.status))
            self.state = ClientState.DISCONNECTED
            self._next_attempt_us = None
            return
        self.state = ClientState.ESTABLISHED
        self._ep.reset_streams()
        self._last_rx_us = now_us
        self._last_ping_us = now_us
        self.sessions_established += 1
        self._events.append(SessionEstablished(self.key))

    def _dispatch(self, sub: Submessage, stream_id: int, now_us: int) -> None:
        if self._ep.handle_stream_control(sub):
            return
        if isinstance(sub, Status):
            pending = self._pending.pop(sub.request_id, None)
            if pending is None:
                return
            if sub.ok:
                self._events.append(
                    EntityCreated(self.key, sub.request_id, sub.object_id, sub.status)
                )
            else:
                self._events.append(
                    EntityFailed(self.key, sub.request_id, sub.object_id, sub.status)
                )
        elif isinstance(sub, Data):
            self._events.append(
                DataReceived(self.key, sub.request_id, sub.object_id, sub.data, stream_id)
            )
        elif isinstance(sub, Info) and sub.request_id == REQUEST_ID_PING:
            if sub.implementation_status == 0:
                self._lose(now_us, "the agent no longer knows this client (agent restarted)")
        elif isinstance(sub, TimestampReply) and self._time_sync_sent_ns is not None:
            t0 = sub.originate_timestamp.to_ns()
            t1 = sub.receive_timestamp.to_ns()
            t2 = sub.transmit_timestamp.to_ns()
            t3 = now_us * 1000
            self._events.append(
                TimeSynced(self.key, ((t1 - t0) + (t2 - t3)) // 2, (t3 - t0) - (t2 - t1))
            )
            self._time_sync_sent_ns = None
        elif isinstance(sub, StatusAgent):
            # A STATUS_AGENT while established: the agent restarted and answered a stale
            # CREATE_CLIENT; nothing to do, our session is the same key.
            return


def _is_logout_status(sub: Submessage) -> bool:
    return (
        isinstance(sub, Status)
        and sub.request_id == REQUEST_ID_LOGOUT
        and sub.object_id == OBJECTID_CLIENT
    )


# The events ClientSession emits are part of its API, so they are importable from here too.
__all__ = [
    "SAMPLE_IDENTITY_SIZE",
    "STATUS_TIMEOUT",
    "STREAM_ID_RELIABLE",
    "ClientConfig",
    "ClientSession",
    "ClientState",
    "ConnectFailed",
    "DataReceived",
    "EntityCreated",
    "EntityFailed",
    "Event",
    "SessionClosed",
    "SessionEstablished",
    "SessionKey",
    "SessionLost",
    "SessionRejected",
    "TimeSynced",
    "XrceSessionError",
    "split_sample_identity",
]
