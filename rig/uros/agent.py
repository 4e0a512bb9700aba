"""The rig's micro-ROS agent on a serial port: the XRCE Agent core over a pyserial port (the
emulator's pty or /dev/ttyUSB0 at 921600), with the topic graph, echo, publish, service calls.

It owns the port and the wall clock; the protocol lives in firmware_ref.xrce. It knows
nothing of click, the emulator's internals or the firmware.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import serial

from firmware_ref.xrce.endpoint import (
    EntityCreated,
    Event,
    SessionEstablished,
    SessionKey,
    SessionLost,
    split_sample_identity,
)
from firmware_ref.xrce.messages import OBJK_REPLIER, ObjectId, ServiceBinary
from firmware_ref.xrce.types import (
    MessageType,
    MessageValueError,
    message_type_by_dds_name,
    ros_name_from_topic,
    topic_name,
)
from rig.errors import UserError
from rig.uros.xrce_agent import CLIENT_INPUT_HISTORY, Agent, DataWritten

DEFAULT_BAUD = 921_600
BITS_PER_BYTE_8N1 = 10
# A node that lost its previous agent logs in again within about 1.5 s (ping, or the next
# CREATE_CLIENT retry), and creates its ~23 entities in well under a second at 921600.
DEFAULT_WAIT_S = 6.0
# The graph is taken as complete once no entity has been created for this long and no STATUS
# reply or announced client message is still being recovered (a lossy link).
GRAPH_SETTLE_S = 0.3
# A graph counts as settled only after a quiet this many times the longest gap seen between
# two of the client's creations (at most GRAPH_SETTLE_MAX_S): on a starved host a client that
# pauses 200 ms between CREATEs is still creating when 0.3 s pass without one.
GRAPH_GAP_FACTOR = 3.0
GRAPH_SETTLE_MAX_S = 3.0
_READ_SLICE_S = 0.005
# A lost reliable message is resent after the agent's next HEARTBEAT (200 ms) and the
# client's ACKNACK: a few rounds of that before closing gives up on the last samples.
FLUSH_TIMEOUT_S = 1.0


class UrosError(UserError):
    """A micro-ROS operation over the UART failed in a way the user can act on."""


class NoClient(UrosError):
    """No micro-ROS client logged in."""


class UnknownName(UrosError):
    """The topic or service is not in the client's graph."""


class PortLike(Protocol):
    """What the agent needs of a port (a serial.Serial, or a test double)."""

    timeout: float | None

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes, /) -> int | None: ...

    def close(self) -> None: ...


def monotonic_us() -> int:
    return time.monotonic_ns() // 1_000


@dataclass(frozen=True)
class TopicEntry:
    """One row of ``rig uros topics``: ROS names and types, with endpoint counts."""

    name: str  # /cmd_vel
    type: str  # geometry_msgs/msg/Twist, or the DDS name if the rig has no layout for it
    dds_topic: str
    dds_type: str
    publishers: int
    subscribers: int

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "type": self.type,
            "dds_topic": self.dds_topic,
            "dds_type": self.dds_type,
            "publishers": self.publishers,
            "subscribers": self.subscribers,
        }


@dataclass(frozen=True)
class ServiceEntry:
    name: str
    request_type: str
    response_type: str
    replier: ObjectId
    client: SessionKey

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "request_type": self.request_type,
            "response_type": self.response_type,
        }


@dataclass
class AgentLinkStats:
    started_us: int
    sessions: int = 0
    sessions_lost: int = 0
    entities_created: int = 0
    samples_in: dict[str, int] = field(default_factory=dict)
    # samples sent in more fragments than a client's input history (client_fragment_limit)
    oversize_samples_out: int = 0


def _ros_type_name(dds_type: str) -> str:
    mt = message_type_by_dds_name(dds_type)
    return mt.ros_name if mt is not None else dds_type


def json_safe(value: Any) -> Any:
    """A decoded sample as strict JSON: non-finite floats (a Range's +inf "nothing in range",
    NaN) become null, as JSON has no spelling for them."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


class SerialAgent:
    """An XRCE agent serving one serial port, pumped synchronously by its caller.

    ``port`` is a path or pyserial URL (opened raw 8N1 at ``baud``, no flow control, as
    eProsima's agent does) or an already open port-like object with read/write/in_waiting.

    ``client_fragment_limit`` is **for hostile-input tests only**: how many fragments the
    agent lets one sample to a client take. By default it is a micro-ROS client's reliable
    input history (4), and a larger sample is refused with a message, because a client
    cannot reassemble it (eProsima's client spins in check_last_fragment; this firmware
    drops the chain and counts it in ``discarded_chains``). A higher limit sends such
    samples anyway, as any DDS participant can through eProsima's agent; each one is counted
    in :meth:`link_stats` as ``oversize_samples_out``.
    """

    def __init__(
        self,
        port: str | PortLike,
        baud: int = DEFAULT_BAUD,
        *,
        agent: Agent | None = None,
        clock: Callable[[], int] = monotonic_us,
        client_fragment_limit: int | None = None,
    ) -> None:
        if client_fragment_limit is not None and (
            agent is not None or not 1 <= client_fragment_limit <= 0xFF
        ):
            raise ValueError("client_fragment_limit is 1..255 and only for the agent built here")
        self.baud = baud
        self.clock = clock
        self.agent = agent or Agent(
            epoch_offset_ns=time.time_ns() - clock() * 1000,
            client_input_history=client_fragment_limit or CLIENT_INPUT_HISTORY,
        )
        self._owns_port = isinstance(port, str)
        self.port: PortLike = self._open(port, baud) if isinstance(port, str) else port
        self.stats = AgentLinkStats(started_us=clock())
        self._listeners: list[Callable[[Event], None]] = []
        self._last_graph_activity_us: int | None = None
        # since the client's last login; measured from the previous graph activity (a
        # creation, or a recovery the pump saw in flight, which holds the settle anyway)
        self._longest_creation_gap_us = 0
        self.closed = False

    @staticmethod
    def _open(path: str, baud: int) -> PortLike:
        try:
            port = serial.serial_for_url(path, baudrate=baud, timeout=_READ_SLICE_S)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise UrosError(
                f"cannot open the micro-ROS UART {path}: {exc}; check --port (the emulator's "
                'ready line has it as "uart")'
            ) from None
        # what the board wrote while nobody listened is stale
        port.reset_input_buffer()
        # serial_for_url's classes (Serial, socket://, loop://) all have in_waiting
        return cast(PortLike, port)

    def close(self) -> None:
        """Stop serving (and close the port if this agent opened it), after serving it until
        the client has acknowledged what this agent sent (at most FLUSH_TIMEOUT_S): nothing
        resends a lost sample afterwards."""
        if not self.closed:
            with contextlib.suppress(UrosError):  # a failed port has nothing left to flush to
                self.run_until(self.agent.output_acknowledged, FLUSH_TIMEOUT_S)
            if self._owns_port:
                self.port.close()
        self.closed = True

    def __enter__(self) -> SerialAgent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_listener(self, listener: Callable[[Event], None]) -> Callable[[], None]:
        """Call ``listener`` with every agent event; returns a function that removes it."""
        self._listeners.append(listener)
        return lambda: self._listeners.remove(listener)

    # -- pumping -----------------------------------------------------------------------------
    def pump(self, timeout_s: float = _READ_SLICE_S) -> None:
        """Read what arrives within ``timeout_s``, run the agent, write its answers."""
        timeout_s = max(0.0, timeout_s)
        if self.port.timeout != timeout_s:
            # pyserial reprograms the tty (tcsetattr) on every timeout change
            self.port.timeout = timeout_s
        try:
            data = self.port.read(max(1, self.port.in_waiting))
            if data and self.port.in_waiting:
                data += self.port.read(self.port.in_waiting)
        except (serial.SerialException, OSError) as exc:
            raise UrosError(
                f"the micro-ROS UART failed: {exc}; is the board still there?"
            ) from None
        now = self.clock()
        if data:
            self.agent.receive_data(data, now)
        self.agent.poll(now)
        self._send()
        for event in self.agent.events():
            self._note(event, now)
            for listener in list(self._listeners):
                listener(event)
        if self._last_graph_activity_us is not None and self.agent.replies_in_flight():
            # a lost STATUS or CREATE is being recovered: the client is still creating
            self._last_graph_activity_us = now

    def _send(self) -> None:
        out = self.agent.data_to_send()
        if out:
            try:
                self.port.write(out)
            except (serial.SerialException, OSError) as exc:
                raise UrosError(f"cannot write to the micro-ROS UART: {exc}") from None

    def _note(self, event: Event, now: int) -> None:
        if isinstance(event, SessionEstablished):
            self.stats.sessions += 1
            # a (re)login starts the graph over: a client that gave up on a lost STATUS,
            # logged out and in again has created nothing in this session yet
            self._last_graph_activity_us = None
            self._longest_creation_gap_us = 0
        elif isinstance(event, SessionLost):
            self.stats.sessions_lost += 1
        elif isinstance(event, EntityCreated):
            self.stats.entities_created += 1
            if self._last_graph_activity_us is not None:
                self._longest_creation_gap_us = max(
                    self._longest_creation_gap_us, now - self._last_graph_activity_us)
            self._last_graph_activity_us = now
        elif isinstance(event, DataWritten):
            seen = self.stats.samples_in
            seen[event.topic_name] = seen.get(event.topic_name, 0) + 1

    def run_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            if predicate():
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self.pump(min(_READ_SLICE_S, remaining))

    def run_for(self, duration_s: float) -> None:
        self.run_until(lambda: False, duration_s)

    # -- the graph ---------------------------------------------------------------------------
    def has_client(self) -> bool:
        return bool(self.agent.sessions)

    def wait_for_graph(
        self, timeout_s: float = DEFAULT_WAIT_S, settle_s: float = GRAPH_SETTLE_S
    ) -> bool:
        """Wait for a client and for its entity creation to go quiet. True once it has;
        False if a client is there but ``timeout_s`` ran out first (its graph may be
        incomplete)."""

        def settled() -> bool:
            if not self.agent.sessions or self._last_graph_activity_us is None:
                return False
            return self.clock() - self._last_graph_activity_us >= self.graph_quiet_us(settle_s)

        # a client whose entities all existed already creates nothing: that is settled too
        if self.run_until(settled, timeout_s):
            return True
        if not self.agent.sessions:
            raise NoClient(
                f"no micro-ROS client logged in on {self._port_name()} within {timeout_s:g} s; "
                "is the board (or `rig emulate`) running and is this its UART?"
            )
        return False

    def graph_quiet_us(self, settle_s: float = GRAPH_SETTLE_S) -> float:
        """How long the client must create nothing for its graph to count as complete:
        ``settle_s``, or longer when its creations came further apart than that allows."""
        gap_s = GRAPH_GAP_FACTOR * self._longest_creation_gap_us / 1e6
        return max(settle_s, min(gap_s, GRAPH_SETTLE_MAX_S)) * 1e6

    def _port_name(self) -> str:
        return str(getattr(self.port, "port", None) or getattr(self.port, "name", "the port"))

    def topics(self) -> list[TopicEntry]:
        entries = []
        for dds_topic, info in sorted(self.agent.topic_graph().items()):
            entries.append(
                TopicEntry(
                    name=ros_name_from_topic(dds_topic),
                    type=_ros_type_name(info.type_name),
                    dds_topic=dds_topic,
                    dds_type=info.type_name,
                    publishers=len(info.writers),
                    subscribers=len(info.readers),
                )
            )
        return entries

    def services(self) -> list[ServiceEntry]:
        found = []
        for session in self.agent.sessions.values():
            for ent in session.entities.values():
                if ent.object_id.kind == OBJK_REPLIER and isinstance(ent.binary, ServiceBinary):
                    found.append(
                        ServiceEntry(
                            name=ent.binary.service_name,
                            request_type=ent.binary.request_type,
                            response_type=ent.binary.reply_type,
                            replier=ent.object_id,
                            client=session.key,
                        )
                    )
        return sorted(found, key=lambda s: s.name)

    def _topic(self, ros_topic: str) -> tuple[str, MessageType]:
        dds = _dds_topic(ros_topic)
        info = self.agent.topic_graph().get(dds)
        if info is None:
            known = ", ".join(e.name for e in self.topics()) or "none"
            raise UnknownName(f"topic {ros_topic} is not in the client's graph; known: {known}")
        mt = message_type_by_dds_name(info.type_name)
        if mt is None:
            raise UnknownName(
                f"topic {ros_topic} has type {info.type_name}, which the rig has no layout for"
            )
        return dds, mt

    # -- data --------------------------------------------------------------------------------
    def echo(
        self, ros_topic: str, count: int | None = None, timeout_s: float | None = None
    ) -> Iterator[dict[str, Any]]:
        """Decoded samples the client writes on ``ros_topic`` as they arrive."""
        dds, mt = self._topic(ros_topic)
        inbox: list[bytes] = []

        def take(event: Event) -> None:
            if isinstance(event, DataWritten) and event.topic_name == dds:
                inbox.append(event.data)

        remove = self.add_listener(take)
        try:
            seen = 0
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while count is None or seen < count:
                if deadline is not None and time.monotonic() >= deadline:
                    raise UrosError(
                        f"only {seen} sample(s) on {ros_topic} within {timeout_s:g} s; is the "
                        "publisher running (rig uros topics)?"
                    )
                self.pump()
                while inbox and (count is None or seen < count):
                    data = inbox.pop(0)
                    try:
                        sample = mt.decode(data)
                    except (MessageValueError, ValueError):
                        continue
                    seen += 1
                    yield sample
        finally:
            remove()

    def publish(self, ros_topic: str, value: Mapping[str, Any], timeout_s: float = 1.0) -> int:
        """One sample to every reader of ``ros_topic``; returns how many took it."""
        dds, mt = self._topic(ros_topic)
        try:
            data = mt.encode(value)
        except (MessageValueError, ValueError) as exc:
            raise UrosError(f"bad {mt.ros_name} for {ros_topic}: {exc}") from None
        return self._publish(dds, mt, data, ros_topic, timeout_s)

    def publish_raw(self, ros_topic: str, data: bytes, timeout_s: float = 1.0) -> int:
        """``data`` as one sample on ``ros_topic`` exactly as given (CDR, encapsulation
        header included), not checked against the topic's type: what a foreign or hostile
        DDS participant may publish. Returns how many readers took it."""
        dds, mt = self._topic(ros_topic)
        return self._publish(dds, mt, data, ros_topic, timeout_s)

    def _largest_for_a_real_client(self, dds: str) -> int | None:
        limit = self.agent.client_input_history
        self.agent.client_input_history = CLIENT_INPUT_HISTORY
        try:
            return self.agent.largest_sample(dds)
        finally:
            self.agent.client_input_history = limit

    def _publish(
        self, dds: str, mt: MessageType, data: bytes, ros_topic: str, timeout_s: float
    ) -> int:
        largest = self.agent.largest_sample(dds)
        if largest is not None and len(data) > largest:
            raise UrosError(
                f"a {len(data)}-byte {mt.ros_name} is more than the client on {ros_topic} can "
                f"take ({largest} bytes: {self.agent.client_input_history} fragments of its MTU); "
                "send a smaller sample"
            )
        delivered = 0

        def sent() -> bool:
            nonlocal delivered
            delivered = self.agent.publish(dds, data, self.clock())
            self._send()
            return delivered > 0

        if not self.run_until(sent, timeout_s):
            raise UrosError(
                f"no reader of {ros_topic} could take a sample within {timeout_s:g} s "
                "(the link may be saturated or the reader's READ_DATA not yet arrived)"
            )
        real_largest = self._largest_for_a_real_client(dds)
        if real_largest is not None and len(data) > real_largest:
            self.stats.oversize_samples_out += 1
        return delivered

    def flush(self, timeout_s: float = FLUSH_TIMEOUT_S) -> None:
        """Keep serving until the client has acknowledged every reliable sample and reply
        (a lost one is resent after the next HEARTBEAT); closing the port earlier loses it."""
        if not self.run_until(self.agent.output_acknowledged, timeout_s):
            raise UrosError(
                f"the client did not acknowledge the last reliable sample(s) within "
                f"{timeout_s:g} s; the link may be losing frames or the client stopped reading"
            )

    def call(
        self, service: str, request: Mapping[str, Any], timeout_s: float = 3.0
    ) -> dict[str, Any]:
        """Call ``service`` on the client's replier and wait for the decoded response."""
        name = service if service.startswith("/") else "/" + service
        entry = next((s for s in self.services() if s.name == name), None)
        if entry is None:
            known = ", ".join(s.name for s in self.services()) or "none"
            raise UnknownName(f"service {name} is not offered by the client; known: {known}")
        req_t = message_type_by_dds_name(entry.request_type)
        rsp_t = message_type_by_dds_name(entry.response_type)
        if req_t is None or rsp_t is None:
            raise UnknownName(f"service {name} has types the rig has no layout for")
        try:
            body = req_t.encode(request)
        except (MessageValueError, ValueError) as exc:
            raise UrosError(f"bad {req_t.ros_name} for {name}: {exc}") from None
        replies: dict[int, bytes] = {}
        relogins = 0

        def take(event: Event) -> None:
            nonlocal relogins
            if isinstance(event, SessionEstablished) and event.peer == entry.client:
                relogins += 1
            elif isinstance(event, DataWritten) and event.object_id == entry.replier:
                try:
                    seq, payload = split_sample_identity(event.data)
                except ValueError:
                    return
                replies[seq] = payload

        remove = self.add_listener(take)
        try:
            seq: int | None = None
            sent_at_login = 0
            lost_after_delivery = False

            def answered() -> bool:
                nonlocal seq, sent_at_login, lost_after_delivery
                if seq is not None and seq in replies:
                    return True
                if seq is not None and relogins != sent_at_login:
                    # The client logged in again (it had given up on a silent agent): its
                    # streams restarted, and an unacknowledged request went with them.
                    # Asked again once the replier reads again; one the client had
                    # acknowledged may have been carried out, so it is not repeated.
                    if self.agent.call_acknowledged(seq):
                        lost_after_delivery = True
                        return True
                    seq = None
                if seq is None:
                    seq = self.agent.call_service(name, body, self.clock())
                    sent_at_login = relogins
                    self._send()
                return False

            if not self.run_until(answered, timeout_s):
                raise UrosError(f"no reply from {name} within {timeout_s:g} s")
            if lost_after_delivery:
                raise UrosError(
                    f"the client took the request to {name} but logged in again before its "
                    "reply arrived; check the service's effect before calling it again"
                )
        finally:
            remove()
        assert seq is not None
        try:
            return rsp_t.decode(replies[seq])
        except (MessageValueError, ValueError) as exc:
            raise UrosError(f"the reply from {name} is not a {rsp_t.ros_name}: {exc}") from None

    # -- stats -------------------------------------------------------------------------------
    def link_stats(self) -> dict[str, Any]:
        """Counters of this agent's end plus link utilisation per direction (8N1 wire time
        of the bytes moved over the time the agent has been listening)."""
        counters = self.agent.counters()
        elapsed_s = max(1e-9, (self.clock() - self.stats.started_us) / 1e6)
        capacity_bytes_s = self.baud / BITS_PER_BYTE_8N1
        return {
            **counters,
            "elapsed_s": round(elapsed_s, 3),
            "baud": self.baud,
            "sessions": self.stats.sessions,
            "sessions_lost": self.stats.sessions_lost,
            "entities_created": self.stats.entities_created,
            "oversize_samples_out": self.stats.oversize_samples_out,
            "utilisation_in": counters["bytes_in"] / elapsed_s / capacity_bytes_s,
            "utilisation_out": counters["bytes_out"] / elapsed_s / capacity_bytes_s,
            "samples_in": dict(sorted(self.stats.samples_in.items())),
        }


def _dds_topic(ros_topic: str) -> str:
    try:
        return topic_name(ros_topic)
    except MessageValueError as exc:
        raise UnknownName(str(exc)) from None


class BackgroundAgent:
    """A SerialAgent pumped by its own thread, for the console and the suites: the latest
    sample of every topic is kept, and publish/call are safe from any thread."""

    def __init__(self, agent: SerialAgent) -> None:
        self.agent = agent
        self._lock = threading.RLock()
        # Callers waiting for the agent: the pump thread steps aside while there are any.
        # A lock alone is not enough: CPython's locks are not fair, and a pump loop that
        # releases and re-takes the lock every 5 ms read slice can keep a waiting caller out
        # for many seconds on a busy host (a companion's service call never got in).
        self._callers = 0
        self._turns = threading.Condition(threading.Lock())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="uros-agent", daemon=True)
        self._latest: dict[str, tuple[float, dict[str, Any]]] = {}
        self._sample_listeners: list[Callable[[str, dict[str, Any]], None]] = []
        self.error: BaseException | None = None
        agent.add_listener(self._on_event)

    def start(self) -> BackgroundAgent:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._turns:
            self._turns.notify_all()
        self._thread.join(2)
        self.agent.close()

    def __enter__(self) -> BackgroundAgent:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @contextlib.contextmanager
    def _turn(self) -> Iterator[None]:
        """The agent for this caller: the pump thread lets it in at its next read slice."""
        with self._turns:
            self._callers += 1
        try:
            with self._lock:
                yield
        finally:
            with self._turns:
                self._callers -= 1
                self._turns.notify_all()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                with self._turns:
                    while self._callers and not self._stop.is_set():
                        self._turns.wait(0.05)
                with self._lock:
                    self.agent.pump()
        except BaseException as exc:  # kept for the caller; the thread ends
            self.error = exc

    def _on_event(self, event: Event) -> None:
        if not isinstance(event, DataWritten) or not event.topic_name.startswith("rt/"):
            return
        mt = message_type_by_dds_name(event.type_name)
        if mt is None:
            return
        try:
            sample = mt.decode(event.data)
        except (MessageValueError, ValueError):
            return
        name = ros_name_from_topic(event.topic_name)
        self._latest[name] = (time.monotonic(), sample)
        for listener in list(self._sample_listeners):
            listener(name, sample)

    def add_sample_listener(
        self, listener: Callable[[str, dict[str, Any]], None]
    ) -> Callable[[], None]:
        """Call ``listener(ros_topic, sample)`` on the agent's thread with every decoded
        sample the client writes (the companion forwards them); returns its remover."""
        self._sample_listeners.append(listener)
        return lambda: self._sample_listeners.remove(listener)

    def latest(self, ros_topic: str) -> tuple[float, dict[str, Any]] | None:
        """(monotonic time it arrived, decoded sample) of the newest sample, or None."""
        return self._latest.get(ros_topic)

    def wait_for(self, ros_topic: str, newer_than: float, timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self._latest.get(ros_topic)
            if got is not None and got[0] > newer_than:
                return got[1]
            if self.error is not None:
                raise UrosError(f"the micro-ROS agent stopped: {self.error}")
            time.sleep(0.002)
        raise UrosError(f"no new sample on {ros_topic} within {timeout_s:g} s")

    def wait_for_graph(self, timeout_s: float = DEFAULT_WAIT_S) -> bool:
        with self._turn():
            return self.agent.wait_for_graph(timeout_s)

    def topics(self) -> list[TopicEntry]:
        with self._turn():
            return self.agent.topics()

    def services(self) -> list[ServiceEntry]:
        with self._turn():
            return self.agent.services()

    def publish(self, ros_topic: str, value: Mapping[str, Any], timeout_s: float = 1.0) -> int:
        with self._turn():
            return self.agent.publish(ros_topic, value, timeout_s)

    def call(
        self, service: str, request: Mapping[str, Any], timeout_s: float = 3.0
    ) -> dict[str, Any]:
        with self._turn():
            return self.agent.call(service, request, timeout_s)

    def link_stats(self) -> dict[str, Any]:
        with self._turn():
            return self.agent.link_stats()
