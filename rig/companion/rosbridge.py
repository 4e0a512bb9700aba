"""The rosbridge v2.0 protocol, sans-I/O: one client's JSON (or CBOR) frames in, frames and
actions for the companion out.

A :class:`RosbridgeClient` is fed the frames its WebSocket received (:meth:`receive`), the
samples the board published (:meth:`sample`), service results (:meth:`service_result`) and the
time (:meth:`tick`); it returns what to send back to that client and what to ask of the
micro-ROS agent (:class:`Publish`, :class:`CallService`). It knows nothing of sockets, threads
or the UART. A message is checked against its type in full before a :class:`Publish` leaves
here, so nothing half-decoded reaches the board. Limits are constants below (docs/companion.md).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import cbor2

from firmware_ref.xrce.types import (
    MESSAGE_TYPES,
    SERVICE_TYPES,
    TIME,
    Array,
    Field,
    FieldType,
    MessageType,
    MessageValueError,
    Sequence,
    ServiceType,
)

# Limits: a frame (or a reassembled fragment chain) above MAX_FRAME_BYTES is refused with a
# status; the robot's largest message (Odometry) is under 2 kB of JSON.
MAX_FRAME_BYTES = 256 * 1024
MAX_SUBSCRIPTIONS = 64  # topics one client may subscribe to
MAX_ADVERTISED = 16
MAX_PENDING_CALLS = 8
MAX_FRAGMENT_CHAINS = 4  # incomplete incoming fragment chains one client may have open
MAX_QUEUE_LENGTH = 100
LEVELS = ("info", "warning", "error", "none")
Level = Literal["info", "warning", "error", "none"]
ROSBRIDGE_NODE = "/rosbridge_websocket"

# The companion's own topics, as rosbridge_server publishes them (latched): who is connected.
INT32 = MessageType("std_msgs/msg/Int32", (Field("data", "int32"),))
ROSBRIDGE_CLIENT = MessageType(
    "rosbridge_msgs/msg/Client", (Field("ip_address", "string"), Field("connection_time", TIME)))
CONNECTED_CLIENTS = MessageType(
    "rosbridge_msgs/msg/ConnectedClients", (Field("clients", Sequence(ROSBRIDGE_CLIENT)),))
TOPIC_CLIENT_COUNT = "/client_count"
TOPIC_CONNECTED_CLIENTS = "/connected_clients"
BRIDGE_TOPICS: dict[str, str] = {TOPIC_CLIENT_COUNT: INT32.ros_name,
                                 TOPIC_CONNECTED_CLIENTS: CONNECTED_CLIENTS.ros_name}
# every type a client may name: the board's, and the companion's own
BRIDGE_TYPES: dict[str, MessageType] = {
    **MESSAGE_TYPES, **{t.ros_name: t for t in (INT32, ROSBRIDGE_CLIENT, CONNECTED_CLIENTS)}}
ROSAPI_NODE = "/rosapi"


class ProtocolError(Exception):
    """A client message that cannot be carried out; the text goes back in a status."""


# -- actions the companion carries out ------------------------------------------------------
@dataclass(frozen=True)
class Publish:
    """Publish ``value`` (complete, checked against ``ros_type``) on ``topic``."""

    topic: str
    ros_type: str
    value: dict[str, Any]


@dataclass(frozen=True)
class CallService:
    """Call ``service`` on the board; answer with ``service_result(token, ...)``."""

    token: int
    service: str
    args: dict[str, Any]


@dataclass(frozen=True)
class Send:
    """A frame for this client: text (JSON) or binary (CBOR). ``droppable`` frames (topic
    samples, statuses) may be dropped for a client that reads too slowly; a service
    response never is."""

    data: str | bytes
    droppable: bool = False


@dataclass(frozen=True)
class Close:
    """Close this client's connection (a failed authentication)."""

    reason: str


Action = Publish | CallService | Send | Close


@dataclass(frozen=True)
class GraphView:
    """What the board's graph looks like to rosbridge clients: ROS names -> ROS 2 types.

    ``board_topics`` are what the board publishes (a client can subscribe), ``board_inputs``
    what it subscribes to (a client can publish)."""

    board_topics: Mapping[str, str] = field(default_factory=dict)
    board_inputs: Mapping[str, str] = field(default_factory=dict)
    services: Mapping[str, str] = field(default_factory=dict)
    board_nodes: tuple[str, ...] = ()
    # what the rosbridge node itself publishes (BRIDGE_TOPICS on a companion)
    bridge_topics: Mapping[str, str] = field(default_factory=dict)

    def topics(self) -> dict[str, str]:
        return {**self.board_topics, **self.board_inputs, **self.bridge_topics}

    def readable(self) -> dict[str, str]:
        """Topics a client can subscribe to."""
        return {**self.board_topics, **self.bridge_topics}


def canonical_type(name: str, kind: str = "msg") -> str:
    """``geometry_msgs/Twist`` (ROS 1 style, older clients) -> ``geometry_msgs/msg/Twist``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/{kind}/{parts[1]}"
    return name


# -- message JSON <-> layouts ----------------------------------------------------------------
def fill_message(mt: MessageType, value: Any, path: str) -> dict[str, Any]:
    """A client's message as a complete value of ``mt``: missing fields take their defaults
    (as rosbridge does), unknown fields, wrong kinds and out-of-range numbers are refused."""
    if not isinstance(value, Mapping):
        raise ProtocolError(f"{path}: expected an object for {mt.ros_name}, got {_kind(value)}")
    known = {f.name for f in mt.fields}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ProtocolError(f"{path}: {mt.ros_name} has no field {', '.join(unknown)}")
    out: dict[str, Any] = {}
    for f in mt.fields:
        if f.name in value:
            out[f.name] = _fill_value(f.type, value[f.name], f"{path}.{f.name}")
        else:
            out[f.name] = mt.default()[f.name]
    # the layout's own encoder has the last word on ranges (a float32 too large, a uint8 of 300)
    try:
        mt.encode(out)
    except (MessageValueError, ValueError, OverflowError) as exc:
        raise ProtocolError(str(exc)) from None
    return out


def _fill_value(t: FieldType, v: Any, path: str) -> Any:
    if isinstance(t, MessageType):
        return fill_message(t, v, path)
    if isinstance(t, Array | Sequence):
        if not isinstance(v, list):
            raise ProtocolError(f"{path}: expected an array, got {_kind(v)}")
        return [_fill_value(t.element, item, f"{path}[{i}]") for i, item in enumerate(v)]
    if t in ("float32", "float64"):
        # JSON has no infinity: rosbridge writes non-finite floats as null, and a null coming
        # back is refused rather than guessed (a NaN speed must not reach the board)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ProtocolError(f"{path}: expected a number, got {_kind(v)}")
        if not math.isfinite(v):
            raise ProtocolError(f"{path}: {v} is not a finite number")
        return float(v)
    if t == "bool":
        if not isinstance(v, bool):
            raise ProtocolError(f"{path}: expected true/false, got {_kind(v)}")
        return v
    if t == "string":
        if not isinstance(v, str):
            raise ProtocolError(f"{path}: expected a string, got {_kind(v)}")
        return v
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(f"{path}: expected an integer, got {_kind(v)}")
    return v


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int | float):
        return f"the number {v!r}"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, Mapping):
        return "an object"
    return type(v).__name__


def json_value(value: Any) -> Any:
    """A decoded sample for JSON: non-finite floats become null, as rosbridge writes them."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_value(v) for v in value]
    return value


def auth_mac(secret: str, client: str, dest: str, rand: str, t: int, level: str, end: int) -> str:
    """The rosauth MAC: SHA-512 hex of secret, client, dest, rand, t, level, end joined."""
    text = f"{secret}{client}{dest}{rand}{t}{level}{end}"
    return hashlib.sha512(text.encode()).hexdigest()


# -- one client ------------------------------------------------------------------------------
@dataclass
class _Subscription:
    ids: set[str | None]
    ros_type: str
    throttle_ms: int
    queue: deque[dict[str, Any]]
    fragment_size: int | None
    compression: str
    last_sent_ms: float | None = None


@dataclass
class _Chain:
    total: int
    parts: dict[int, str]
    size: int = 0


class RosbridgeClient:
    """The rosbridge protocol for one connected client.

    ``graph`` is called for the board's current graph; ``auth_secret`` (None: no
    authentication, the seed's default) makes every op but ``auth`` wait for a valid MAC.
    Times are milliseconds on any monotonic clock; ``wall_s`` is the UNIX time for auth.
    """

    def __init__(
        self,
        graph: Callable[[], GraphView],
        *,
        auth_secret: str | None = None,
        wall_s: Callable[[], float] | None = None,
        name: str = "client",
    ) -> None:
        self.graph = graph
        self.name = name
        self._auth_secret = auth_secret
        self._wall_s = wall_s
        self.authenticated = auth_secret is None
        self.level: Level = "error"
        self.subscriptions: dict[str, _Subscription] = {}
        self.advertised: dict[str, set[str | None]] = {}
        self._calls: dict[int, tuple[str, str | None, str]] = {}  # token -> service, id, compr
        self._next_token = 1
        self._chains: dict[str, _Chain] = {}
        self.published = 0
        self.received = 0

    # -- input -------------------------------------------------------------------------------
    def receive(self, frame: str | bytes, now_ms: float) -> list[Action]:
        """One WebSocket frame from the client."""
        if len(frame) > MAX_FRAME_BYTES:
            return self._status("error", f"frame of {len(frame)} bytes refused: the limit is "
                                f"{MAX_FRAME_BYTES}", None)
        if isinstance(frame, bytes):
            try:
                frame = frame.decode("utf-8")
            except UnicodeDecodeError:
                return self._status("error", "binary frame refused: send JSON text", None)
        try:
            message = json.loads(frame)
        except (ValueError, RecursionError) as exc:
            return self._status("error", f"malformed JSON: {str(exc)[:120]}", None)
        return self._handle(message, now_ms)

    def _handle(self, message: Any, now_ms: float) -> list[Action]:
        if not isinstance(message, dict):
            return self._status("error", "a rosbridge message is a JSON object", None)
        op = message.get("op")
        raw_id = message.get("id")
        msg_id = raw_id if isinstance(raw_id, str) else (None if raw_id is None else str(raw_id))
        if not isinstance(op, str):
            return self._status("error", "message without an op", msg_id)
        if not self.authenticated and op != "auth":
            return self._status("error", f"{op} refused: authenticate first (auth op)", msg_id)
        handler = self._OPS.get(op)
        if handler is None:
            return self._status("error", f"unknown op {op!r}", msg_id)
        try:
            return handler(self, message, msg_id, now_ms)
        except ProtocolError as exc:
            return self._status("error", f"{op}: {exc}", msg_id)

    # -- ops ---------------------------------------------------------------------------------
    def _op_auth(self, m: dict[str, Any], msg_id: str | None, now_ms: float) -> list[Action]:
        if self._auth_secret is None or self.authenticated:
            return []
        fields = {k: m.get(k) for k in ("mac", "client", "dest", "rand", "t", "level", "end")}
        if not all(isinstance(fields[k], str) for k in ("mac", "client", "dest", "rand", "level")):
            return [Close("auth: mac, client, dest, rand and level are strings")]
        t, end = fields["t"], fields["end"]
        if isinstance(t, bool) or isinstance(end, bool) or not isinstance(t, int) or not isinstance(
            end, int
        ):
            return [Close("auth: t and end are integer seconds")]
        expected = auth_mac(self._auth_secret, str(fields["client"]), str(fields["dest"]),
                            str(fields["rand"]), t, str(fields["level"]), end)
        now_s = self._wall_s() if self._wall_s is not None else None
        if not hmac.compare_digest(expected, str(fields["mac"])):
            return [Close("auth: wrong MAC")]
        if now_s is not None and not t - 60 <= now_s <= end:
            return [Close("auth: outside the MAC's validity (t..end)")]
        self.authenticated = True
        return []

    def _op_set_level(self, m: dict[str, Any], msg_id: str | None, now_ms: float) -> list[Action]:
        level = m.get("level")
        if level not in LEVELS:
            raise ProtocolError(f"level must be one of {', '.join(LEVELS)}, not {level!r}")
        self.level = level
        return []

    def _op_advertise(self, m: dict[str, Any], msg_id: str | None, now_ms: float) -> list[Action]:
        topic = _name(m, "topic")
        ros_type = self._input_type(topic, m.get("type"))
        if topic not in self.advertised and len(self.advertised) >= MAX_ADVERTISED:
            raise ProtocolError(f"at most {MAX_ADVERTISED} advertised topics per client")
        self.advertised.setdefault(topic, set()).add(msg_id)
        del ros_type
        return []

    def _op_unadvertise(
        self, m: dict[str, Any], msg_id: str | None, now_ms: float
    ) -> list[Action]:
        topic = _name(m, "topic")
        if topic not in self.advertised:
            return self._status("warning", f"unadvertise: {topic} is not advertised", msg_id)
        del self.advertised[topic]
        return []

    def _op_publish(self, m: dict[str, Any], msg_id: str | None, now_ms: float) -> list[Action]:
        topic = _name(m, "topic")
        ros_type = self._input_type(topic, None)
        if "msg" not in m:
            raise ProtocolError("no msg")
        value = fill_message(MESSAGE_TYPES[ros_type], m["msg"], "msg")
        self.published += 1
        return [Publish(topic, ros_type, value)]

    def _op_subscribe(self, m: dict[str, Any], msg_id: str | None, now_ms: float) -> list[Action]:
        topic = _name(m, "topic")
        asked = m.get("type")
        readable = self.graph().readable()
        known = readable.get(topic)
        if asked is not None and not isinstance(asked, str):
            raise ProtocolError("type must be a string")
        ros_type = canonical_type(asked) if asked else known
        if ros_type is None:
            raise ProtocolError(f"{topic} is not published by the board; give its type or pick "
                                f"one of {', '.join(sorted(readable)) or 'none'}")
        if ros_type not in BRIDGE_TYPES:
            raise ProtocolError(f"unknown type {ros_type}")
        if known is not None and known != ros_type:
            raise ProtocolError(f"{topic} is a {known}, not a {ros_type}")
        throttle = _int(m, "throttle_rate", 0, 0, 3_600_000)
        queue_length = _int(m, "queue_length", 1, 0, MAX_QUEUE_LENGTH)
        fragment_size = m.get("fragment_size")
        if fragment_size is not None:
            fragment_size = _int(m, "fragment_size", 0, 16, MAX_FRAME_BYTES)
        compression = m.get("compression", "none")
        if compression not in ("none", "cbor"):
            raise ProtocolError(f"compression {compression!r} is not offered (none, cbor)")
        sub = self.subscriptions.get(topic)
        if sub is None:
            if len(self.subscriptions) >= MAX_SUBSCRIPTIONS:
                raise ProtocolError(f"at most {MAX_SUBSCRIPTIONS} subscriptions per client")
            sub = _Subscription(set(), ros_type, throttle, deque(maxlen=max(queue_length, 1)),
                                fragment_size, compression)
            self.subscriptions[topic] = sub
        else:
            # several subscribe ops on one topic share one subscription, as in rosbridge:
            # the fastest throttle and the longest queue win
            sub.throttle_ms = min(sub.throttle_ms, throttle)
            if queue_length > (sub.queue.maxlen or 1):
                sub.queue = deque(sub.queue, maxlen=queue_length)
            sub.fragment_size = fragment_size
            sub.compression = compression
        sub.ids.add(msg_id)
        return []

    def _op_unsubscribe(
        self, m: dict[str, Any], msg_id: str | None, now_ms: float
    ) -> list[Action]:
        topic = _name(m, "topic")
        sub = self.subscriptions.get(topic)
        if sub is None:
            return self._status("warning", f"unsubscribe: not subscribed to {topic}", msg_id)
        if msg_id is None or msg_id not in sub.ids:
            sub.ids.clear()
        else:
            sub.ids.discard(msg_id)
        if not sub.ids:
            del self.subscriptions[topic]
        return []

    def _op_call_service(
        self, m: dict[str, Any], msg_id: str | None, now_ms: float
    ) -> list[Action]:
        service = _name(m, "service")
        args = m.get("args", {})
        if args is None:
            args = {}
        compression = m.get("compression", "none")
        if compression not in ("none", "cbor"):
            raise ProtocolError(f"compression {compression!r} is not offered (none, cbor)")
        if service.startswith("/rosapi/"):
            values = self._rosapi(service, args)
            return self._send({"op": "service_response", "service": service, "values": values,
                               "result": True, **_id(msg_id)}, compression)
        srv_type = self.graph().services.get(service)
        if srv_type is None:
            raise ProtocolError(f"service {service} is not offered by the board; known: "
                                f"{', '.join(sorted(self.graph().services)) or 'none'}")
        st = SERVICE_TYPES.get(srv_type)
        if st is None:
            raise ProtocolError(f"service {service} has type {srv_type}, which has no layout")
        if isinstance(args, list):
            # rosbridge also takes the request's fields in order as an array
            names = [f.name for f in _request_fields(st)]
            if len(args) > len(names):
                raise ProtocolError(f"{len(args)} arguments for {len(names)} fields")
            args = dict(zip(names, args, strict=False))
        request = fill_message(st.request, args, "args")
        if len(self._calls) >= MAX_PENDING_CALLS:
            raise ProtocolError(f"at most {MAX_PENDING_CALLS} service calls in flight per client")
        token = self._next_token
        self._next_token += 1
        self._calls[token] = (service, msg_id, compression)
        return [CallService(token, service, request)]

    def _op_fragment(self, m: dict[str, Any], msg_id: str | None, now_ms: float) -> list[Action]:
        if msg_id is None:
            raise ProtocolError("a fragment needs the id of its message")
        data = m.get("data")
        if not isinstance(data, str):
            raise ProtocolError("data must be a string")
        total = _int(m, "total", -1, 1, MAX_FRAME_BYTES)
        num = _int(m, "num", -1, 0, total - 1)
        chain = self._chains.get(msg_id)
        if chain is None:
            if len(self._chains) >= MAX_FRAGMENT_CHAINS:
                raise ProtocolError(f"at most {MAX_FRAGMENT_CHAINS} fragmented messages at once")
            chain = self._chains[msg_id] = _Chain(total, {})
        if chain.total != total:
            del self._chains[msg_id]
            raise ProtocolError(f"fragment {num} says total {total}, the first said {chain.total}")
        if num not in chain.parts:
            chain.size += len(data)
            chain.parts[num] = data
        if chain.size > MAX_FRAME_BYTES:
            del self._chains[msg_id]
            raise ProtocolError(f"fragmented message over {MAX_FRAME_BYTES} bytes dropped")
        if len(chain.parts) < total:
            return []
        del self._chains[msg_id]
        whole = "".join(chain.parts[i] for i in range(total))
        try:
            inner = json.loads(whole)
        except (ValueError, RecursionError) as exc:
            raise ProtocolError(f"reassembled message is not JSON: {str(exc)[:120]}") from None
        if isinstance(inner, dict) and inner.get("op") == "fragment":
            raise ProtocolError("a fragment inside a fragment")
        return self._handle(inner, now_ms)

    def _op_advertise_service(
        self, m: dict[str, Any], msg_id: str | None, now_ms: float
    ) -> list[Action]:
        raise ProtocolError("the board calls no services, so a client cannot offer one")

    _OPS: dict[str, Callable[[RosbridgeClient, dict[str, Any], str | None, float], list[Action]]]

    # -- from the board ----------------------------------------------------------------------
    def sample(self, topic: str, value: Mapping[str, Any], now_ms: float) -> list[Action]:
        """A sample the board published; sent now, or queued behind the throttle."""
        sub = self.subscriptions.get(topic)
        if sub is None:
            return []
        sub.queue.append(dict(value))
        return self._flush(topic, sub, now_ms)

    def tick(self, now_ms: float) -> list[Action]:
        """Send what throttled subscriptions held back and may go now."""
        out: list[Action] = []
        for topic, sub in list(self.subscriptions.items()):
            if sub.queue:
                out += self._flush(topic, sub, now_ms)
        return out

    def _flush(self, topic: str, sub: _Subscription, now_ms: float) -> list[Action]:
        if sub.last_sent_ms is not None and now_ms - sub.last_sent_ms < sub.throttle_ms:
            return []
        out: list[Action] = []
        # a throttled subscription sends one sample per period, the oldest it still holds
        batch = [sub.queue.popleft()] if sub.throttle_ms else list(sub.queue)
        if not sub.throttle_ms:
            sub.queue.clear()
        for value in batch:
            self.received += 1
            out += self._send({"op": "publish", "topic": topic, "msg": value}, sub.compression,
                              sub.fragment_size, droppable=True)
        sub.last_sent_ms = now_ms
        return out

    def service_result(self, token: int, values: Mapping[str, Any] | None,
                       error: str | None = None) -> list[Action]:
        """The board's answer to a :class:`CallService` (or why there was none)."""
        call = self._calls.pop(token, None)
        if call is None:
            return []
        service, msg_id, compression = call
        body: dict[str, Any] = {"op": "service_response", "service": service, **_id(msg_id)}
        if error is None and values is not None:
            body.update(values=dict(values), result=True)
        else:
            # rosbridge puts the failure's text where the values would be
            body.update(values=error or "no reply", result=False)
        return self._send(body, compression)

    def pending_calls(self) -> int:
        return len(self._calls)

    # -- rosapi ------------------------------------------------------------------------------
    def _rosapi(self, service: str, args: Any) -> dict[str, Any]:
        if not isinstance(args, Mapping):
            raise ProtocolError("args must be an object")
        g = self.graph()
        topics = g.topics()
        nodes = sorted({ROSBRIDGE_NODE, ROSAPI_NODE, *g.board_nodes})
        rosapi_services = sorted(ROSAPI_SERVICES)
        services = {**g.services, **ROSAPI_SERVICES}
        name = service.removeprefix("/rosapi/")
        if name == "topics":
            names = sorted(topics)
            return {"topics": names, "types": [topics[n] for n in names]}
        if name == "topics_for_type":
            want = canonical_type(_arg(args, "type"))
            return {"topics": sorted(n for n, t in topics.items() if t == want)}
        if name == "topic_type":
            return {"type": topics.get(_arg(args, "topic"), "")}
        if name == "services":
            return {"services": sorted(services)}
        if name == "services_for_type":
            want = canonical_type(_arg(args, "type"), "srv")
            return {"services": sorted(n for n, t in services.items() if t == want)}
        if name == "service_type":
            return {"type": services.get(_arg(args, "service"), "")}
        if name == "nodes":
            return {"nodes": nodes}
        if name == "node_details":
            node = _arg(args, "node")
            if node in g.board_nodes:
                return {"subscribing": sorted(g.board_inputs), "publishing": sorted(g.board_topics),
                        "services": sorted(g.services)}
            if node == ROSAPI_NODE:
                return {"subscribing": [], "publishing": [], "services": rosapi_services}
            if node == ROSBRIDGE_NODE:
                return {"subscribing": sorted(g.board_topics),
                        "publishing": sorted({*g.board_inputs, *g.bridge_topics}),
                        "services": []}
            return {"subscribing": [], "publishing": [], "services": []}
        if name == "publishers":
            topic = _arg(args, "topic")
            return {"publishers": list(g.board_nodes) if topic in g.board_topics else
                    [ROSBRIDGE_NODE] if topic in g.board_inputs or topic in g.bridge_topics
                    else []}
        if name == "subscribers":
            topic = _arg(args, "topic")
            return {"subscribers": list(g.board_nodes) if topic in g.board_inputs else
                    [ROSBRIDGE_NODE] if topic in g.board_topics else []}
        if name == "message_details":
            return {"typedefs": typedefs(canonical_type(_arg(args, "type")))}
        if name == "get_time":
            now = self._wall_s() if self._wall_s is not None else 0.0
            return {"time": {"sec": int(now), "nanosec": int((now % 1) * 1e9)}}
        raise ProtocolError(f"{service} is not offered; rosapi offers {', '.join(rosapi_services)}")

    # -- output ------------------------------------------------------------------------------
    def _status(self, level: Level, text: str, msg_id: str | None) -> list[Action]:
        if LEVELS.index(level) < LEVELS.index(self.level):
            return []
        return self._send({"op": "status", "level": level, "msg": text, **_id(msg_id)}, "none",
                          droppable=True)

    def _send(self, body: dict[str, Any], compression: str,
              fragment_size: int | None = None, *, droppable: bool = False) -> list[Action]:
        if compression == "cbor":
            return [Send(cbor2.dumps(body), droppable)]
        text = json.dumps(json_value(body), allow_nan=False, separators=(",", ":"))
        if fragment_size is None or len(text) <= fragment_size:
            return [Send(text, droppable)]
        chunks = [text[i:i + fragment_size] for i in range(0, len(text), fragment_size)]
        frag_id = f"{body.get('op')}:{body.get('topic', '')}:{self._next_token}"
        self._next_token += 1
        return [Send(json.dumps({"op": "fragment", "id": frag_id, "data": c, "num": i,
                                 "total": len(chunks)}), droppable) for i, c in enumerate(chunks)]

    # -- helpers -----------------------------------------------------------------------------
    def _input_type(self, topic: str, asked: Any) -> str:
        known = self.graph().board_inputs.get(topic)
        if known is None:
            inputs = ", ".join(sorted(self.graph().board_inputs)) or "none"
            raise ProtocolError(f"the board does not subscribe to {topic}; it reads {inputs}")
        if asked is not None:
            if not isinstance(asked, str):
                raise ProtocolError("type must be a string")
            if canonical_type(asked) != known:
                raise ProtocolError(f"{topic} is a {known}, not a {asked}")
        if known not in MESSAGE_TYPES:
            raise ProtocolError(f"{topic} has type {known}, which has no layout")
        return known


RosbridgeClient._OPS = {
    "auth": RosbridgeClient._op_auth,
    "set_level": RosbridgeClient._op_set_level,
    "advertise": RosbridgeClient._op_advertise,
    "unadvertise": RosbridgeClient._op_unadvertise,
    "publish": RosbridgeClient._op_publish,
    "subscribe": RosbridgeClient._op_subscribe,
    "unsubscribe": RosbridgeClient._op_unsubscribe,
    "call_service": RosbridgeClient._op_call_service,
    "fragment": RosbridgeClient._op_fragment,
    "advertise_service": RosbridgeClient._op_advertise_service,
    "unadvertise_service": RosbridgeClient._op_advertise_service,
    "service_response": RosbridgeClient._op_advertise_service,
}

ROSAPI_SERVICES: dict[str, str] = {
    "/rosapi/topics": "rosapi_msgs/srv/Topics",
    "/rosapi/topics_for_type": "rosapi_msgs/srv/TopicsForType",
    "/rosapi/topic_type": "rosapi_msgs/srv/TopicType",
    "/rosapi/services": "rosapi_msgs/srv/Services",
    "/rosapi/services_for_type": "rosapi_msgs/srv/ServicesForType",
    "/rosapi/service_type": "rosapi_msgs/srv/ServiceType",
    "/rosapi/nodes": "rosapi_msgs/srv/Nodes",
    "/rosapi/node_details": "rosapi_msgs/srv/NodeDetails",
    "/rosapi/publishers": "rosapi_msgs/srv/Publishers",
    "/rosapi/subscribers": "rosapi_msgs/srv/Subscribers",
    "/rosapi/message_details": "rosapi_msgs/srv/MessageDetails",
    "/rosapi/get_time": "rosapi_msgs/srv/GetTime",
}


def typedefs(ros_type: str) -> list[dict[str, Any]]:
    """rosapi's message_details: the type and every nested type, fields in order."""
    mt = BRIDGE_TYPES.get(ros_type)
    if mt is None:
        raise ProtocolError(f"unknown type {ros_type}")
    out: list[dict[str, Any]] = []
    seen: set[str] = set()

    def visit(t: MessageType) -> None:
        if t.ros_name in seen:
            return
        seen.add(t.ros_name)
        names, types, lens = [], [], []
        for f in t.fields:
            ft = f.type
            length = -1
            if isinstance(ft, Array):
                length, ft = ft.length, ft.element
            elif isinstance(ft, Sequence):
                length, ft = 0, ft.element
            names.append(f.name)
            types.append(ft.ros_name if isinstance(ft, MessageType) else str(ft))
            lens.append(length)
        out.append({"type": t.ros_name, "fieldnames": names, "fieldtypes": types,
                    "fieldarraylen": lens, "examples": [], "constnames": list(t.constants),
                    "constvalues": [str(v) for v in t.constants.values()]})
        for f in t.fields:
            inner = f.type.element if isinstance(f.type, Array | Sequence) else f.type
            if isinstance(inner, MessageType):
                visit(inner)

    visit(mt)
    return out


def _request_fields(st: ServiceType) -> tuple[Any, ...]:
    return tuple(f for f in st.request.fields if f.name != "structure_needs_at_least_one_member")


def _name(m: Mapping[str, Any], key: str) -> str:
    v = m.get(key)
    if not isinstance(v, str) or not v or len(v) > 256 or any(c.isspace() for c in v):
        raise ProtocolError(f"{key} must be a ROS name")
    return v if v.startswith("/") else "/" + v


def _arg(args: Mapping[str, Any], key: str) -> str:
    v = args.get(key, "")
    if not isinstance(v, str):
        raise ProtocolError(f"args.{key} must be a string")
    return v


def _int(m: Mapping[str, Any], key: str, default: int, lo: int, hi: int) -> int:
    v = m.get(key, default)
    if v is None:
        v = default
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ProtocolError(f"{key} must be an integer {lo}..{hi}, not {v!r}")
    return v


def _id(msg_id: str | None) -> dict[str, str]:
    return {} if msg_id is None else {"id": msg_id}
