"""The rig's agent against bytes captured from eProsima's own client (interop regression).

[CAP] captured from eProsima Micro-XRCE-DDS-Client v3.0.0 (whose library sources v3.0.1 leaves
unchanged) with Micro-CDR v2.0.1, over a pty against `rig uros`: the custom transport with
framing on (addresses 0/0, as micro-ROS on ESP-IDF), uxr_create_session (key 1A2B3C4D,
session 0x81, MTU 512), uxr_buffer_create_*_bin one at a time with UXR_REPLACE | UXR_REUSE
(participant "interop_node"; topic rt/chatter std_msgs::msg::dds_::String_; publisher;
datawriter reliable, volatile, keep-last 10; topic rt/cmd_vel
geometry_msgs::msg::dds_::Twist_; subscriber; datareader), uxr_buffer_request_data
(unlimited samples, reliable stream), uxr_prepare_output_stream ("hello from eProsima N"),
uxr_prepare_output_stream_fragmented (a 1200-character String: three FRAGMENTs) and
uxr_ping_agent_session. Each entry is (ms after the login, one wire frame) client -> agent.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import pytest

from firmware_ref.xrce.endpoint import SessionKey
from firmware_ref.xrce.entities import RELIABLE, EntityFactory
from firmware_ref.xrce.framing import FrameDecoder, encode_frame
from firmware_ref.xrce.messages import (
    OBJK_TOPIC,
    AckNack,
    Create,
    Fragment,
    Heartbeat,
    Info,
    MessageHeader,
    ObjectId,
    Status,
    StatusAgent,
    decode_message,
    encode_message,
    iter_raw_submessages,
)
from firmware_ref.xrce.session import (
    EntityCreated,
    Event,
    SessionEstablished,
    split_sample_identity,
)
from firmware_ref.xrce.types import STRING, TRIGGER, TWIST
from rig.uros import agent as agent_mod
from rig.uros.agent import SerialAgent, UrosError
from rig.uros.xrce_agent import Agent, DataWritten, ReadRequested

pytestmark = pytest.mark.req("NET-UROS")

CLIENT_KEY = bytes.fromhex("1a2b3c4d")

# [CAP] uxr_create_session .. uxr_ping_agent_session, in the order the client sent them
EPROSIMA_SESSION: list[tuple[int, str]] = [
    (0, "7e000018008000000000011000585243450100010f1a2b3c4d8100fc01711f"),
    (
        1,
        "7e00002c008180000001072400000a00010103000015000000000100000d000000696e7465726f705f6e6f64"
        "6500000000c9d2",
    ),
    (2, "7e00000d00810000000a01050001000000802b4c"),
    (
        2,
        "7e00004c008180010001074300000b000202030000350000000b00000072742f636861747465720000017f00"
        "001d0000007374645f6d7367733a3a6d73673a3a6464735f3a3a537472696e675f000001002867",
    ),
    (3, "7e00000d00810000000a01050002000000806f4c"),
    (3, "7e000018008180020001071000000c00030303000002000000000000013f3b"),
    (3, "7e00000d00810000000a0105000300000080528c"),
    (
        3,
        "7e000024008180030001071c00000d0005050300000e00000000020100030001d00a00000000000003d5c1",
    ),
    (4, "7e00000d00810000000a0105000400000080e74c"),
    (
        4,
        "7e000050008180040001074700000e001202030000390000000b00000072742f636d645f76656c0000017f00"
        "002100000067656f6d657472795f6d7367733a3a6d73673a3a6464735f3a3a54776973745f00000100e47a",
    ),
    (4, "7e00000d00810000000a0105000500000080da8c"),
    (4, "7e000018008180050001071000000f0004040300000200000000000001b450"),
    (6, "7e00000d00810000000a01050006000000809e8c"),
    (
        6,
        "7e000028008180060001071d0000100006060300000f00000000120100030001d00a00000000000000040000"
        "007299",
    ),
    (7, "7e00000d00810000000a0105000700000080a34c"),
    (
        7,
        "7e00003c0081800700080110000011000680000001ffff00000000000007011e00001200051600000068656c"
        "6c6f2066726f6d206550726f73696d612030000000f4d6",
    ),
    (
        8,
        "7e0000fc01818008000d01f4010701b90400130005b10400004249473a65666768696a6b6c6d6e6f70717273"
        "7475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b"
        "6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a616263"
        "6465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475"
        "767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d"
        "6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465"
        "666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f7071727374757677"
        "78797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f"
        "707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a61626364656667"
        "68696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f70717273747576777879"
        "7a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f7071"
        "72737475767778797a6162636465666768696a6b6c6d6e6f70717273742b42",
    ),
    (
        8,
        "7e0000fc01818009000d01f40175767778797a6162636465666768696a6b6c6d6e6f70717273747576777879"
        "7a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f7071"
        "72737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a616263646566676869"
        "6a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a61"
        "62636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f70717273"
        "7475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b"
        "6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a616263"
        "6465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475"
        "767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d"
        "6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465"
        "666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f7071727374757677"
        "78797a6162636465666768696a6b6c6d6e6f707172737475767778797a64dd",
    ),
    (
        10,
        "7e0000dd0081800a000d03d5006162636465666768696a6b6c6d6e6f707172737475767778797a6162636465"
        "666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f7071727374757677"
        "78797a6162636465666768696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f"
        "707172737475767778797a6162636465666768696a6b6c6d6e6f707172737475767778797a61626364656667"
        "68696a6b6c6d6e6f707172737475767778797a6162636465666768696a6b6c6d6e6f70717273747576777879"
        "7a61626364000e9b",
    ),
    (
        212,
        "7e0000280081800b0007011e00001400051600000068656c6c6f2066726f6d206550726f73696d612031006c"
        "6c39a5",
    ),
    (
        414,
        "7e0000280081800c0007011e00001500051600000068656c6c6f2066726f6d206550726f73696d6120320073"
        "7451e7",
    ),
    (
        616,
        "7e0000280081800d0007011e00001600051600000068656c6c6f2066726f6d206550726f73696d6120330079"
        "7af6b7",
    ),
    (
        819,
        "7e0000280081800e0007011e00001700051600000068656c6c6f2066726f6d206550726f73696d6120340065"
        "66df10",
    ),
    (1020, "7e000010008100000002010800000afffd020000000e82"),
]
LOGIN, CREATE_PARTICIPANT, ACK_PARTICIPANT_STATUS, CREATE_CHATTER = range(4)
# [CAP] uxr_delete_session_retries(session, 1) after a CREATE timed out on a lossy pty
EPROSIMA_LOGOUT = bytes.fromhex("7e00000c0081000000030104000002fffecf5c")

# [CAP] what the client decoded as Twist linear (0.5, 0, 0) angular (0, 0, -0.25): the agent's
# DATA for `rig uros pub /cmd_vel '{linear: {x: 0.5}, angular: {z: -0.25}}'` after the
# session above (reliable stream 0x80, seq 7; READ_DATA request 17; datareader 0)
EPROSIMA_ACCEPTED_TWIST = bytes.fromhex(
    "7e00003c00818007000901340000110006000000000000e03f00000000000000000000000000000000000000"
    "00000000000000000000000000000000000000d0bf5830"
)


def _frame(i: int) -> bytes:
    return bytes.fromhex(EPROSIMA_SESSION[i][1])


def _replay(agent: Agent, frames: range | list[int]) -> tuple[list[Event], bytes]:
    events: list[Event] = []
    out = bytearray()
    for i in frames:
        now_us = EPROSIMA_SESSION[i][0] * 1_000
        agent.receive_data(_frame(i), now_us)
        agent.poll(now_us)
        out += agent.data_to_send()
        events += agent.events()
    return events, bytes(out)


def _messages(wire: bytes) -> list[tuple[MessageHeader, list[object]]]:
    decoder = FrameDecoder(local_addr=None)
    found: list[tuple[MessageHeader, list[object]]] = []
    for frame in decoder.feed(wire):
        header, subs = decode_message(frame.payload)
        found.append((header, list(subs)))
    assert decoder.stats.crc_errors == 0
    return found


def test_agent_serves_the_whole_captured_session() -> None:
    agent = Agent()
    events, out = _replay(agent, range(len(EPROSIMA_SESSION)))

    assert isinstance(events[0], SessionEstablished)
    assert events[0].peer.client_key == CLIENT_KEY and events[0].peer.session_id == 0x81
    created = [e for e in events if isinstance(e, EntityCreated)]
    assert [(e.request_id, e.object_id) for e in created] == [
        (10, ObjectId(0, 1)),
        (11, ObjectId(0, 2)),
        (12, ObjectId(0, 3)),
        (13, ObjectId(0, 5)),
        (14, ObjectId(1, 2)),
        (15, ObjectId(0, 4)),
        (16, ObjectId(0, 6)),
    ]
    reads = [e for e in events if isinstance(e, ReadRequested)]
    assert [(r.request_id, r.reader_id, r.topic_name) for r in reads] == [
        (17, ObjectId(0, 6), "rt/cmd_vel")
    ]
    samples = [STRING.decode(e.data)["data"] for e in events if isinstance(e, DataWritten)]
    big = "BIG:" + "".join(chr(ord("a") + i % 26) for i in range(4, 1200))
    # the fragmented sample went out between samples 0 and 1 and reassembles whole
    assert samples == ["hello from eProsima 0", big] + [
        f"hello from eProsima {n}" for n in (1, 2, 3, 4)
    ]

    graph = agent.topic_graph()
    assert graph["rt/chatter"].type_name == "std_msgs::msg::dds_::String_"
    assert len(graph["rt/chatter"].writers) == 1
    assert graph["rt/cmd_vel"].type_name == "geometry_msgs::msg::dds_::Twist_"
    assert len(graph["rt/cmd_vel"].readers) == 1

    replies = _messages(out)
    login_reply = replies[0][1][0]
    assert isinstance(login_reply, StatusAgent) and login_reply.status == 0
    statuses = [s for _, subs in replies for s in subs if isinstance(s, Status)]
    assert [(s.request_id, s.status) for s in statuses] == [(r, 0) for r in range(10, 17)]
    # uxr_ping_agent_session counts only an INFO saying "this session is known" as a pong
    info = replies[-1][1][0]
    assert isinstance(info, Info) and info.implementation_status == 1
    assert agent.counters()["malformed_messages"] == 0
    assert agent.output_acknowledged() and not agent.replies_in_flight()


def test_agent_data_is_byte_for_byte_what_eprosima_decoded() -> None:
    agent = Agent()
    _replay(agent, range(len(EPROSIMA_SESSION)))
    sample = TWIST.encode({"linear": {"x": 0.5}, "angular": {"z": -0.25}})
    assert agent.publish("rt/cmd_vel", sample, 1_100_000) == 1
    assert agent.data_to_send() == EPROSIMA_ACCEPTED_TWIST


def _create_payloads() -> list[bytes]:
    decoder = FrameDecoder(local_addr=None)
    payloads = []
    for _, hexframe in EPROSIMA_SESSION:
        for frame in decoder.feed(bytes.fromhex(hexframe)):
            header = MessageHeader.decode(frame.payload)
            for raw in iter_raw_submessages(frame.payload, header.size):
                if raw.submessage_id == 1:  # CREATE
                    payloads.append(raw.payload)
    return payloads


def _zero(payload: bytes, pads: tuple[int, ...]) -> bytes:
    out = bytearray(payload)
    for i in pads:
        out[i] = 0
    return bytes(out)


def test_node_creates_are_eprosimas_bin_payloads() -> None:
    """The firmware node's EntityFactory and uxr_buffer_create_*_bin agree on every byte but
    the alignment pads, which eProsima leaves unwritten (0x7F, 0x96 here: stack garbage)."""
    f = EntityFactory()
    node = f.participant("interop_node")
    chatter = f.topic(node.object_id, "/chatter", STRING)
    pub = f.publisher(node.object_id)
    writer = f.datawriter(pub.object_id, chatter.object_id, RELIABLE)
    cmd_vel = f.topic(node.object_id, "/cmd_vel", TWIST)
    sub = f.subscriber(node.object_id)
    reader = f.datareader(sub.object_id, cmd_vel.object_id, RELIABLE)
    # offsets of pad bytes in the CREATE payload: after a topic's has-type-name bool, after
    # an endpoint's has-depth bool
    pads: list[tuple[int, ...]] = [(), (29, 30, 31), (), (19,), (29, 30, 31), (), (19,)]
    entities = [node, chatter, pub, writer, cmd_vel, sub, reader]
    captured = _create_payloads()
    assert len(captured) == len(entities)
    for req, (entity, theirs, pad) in enumerate(zip(entities, captured, pads, strict=True), 10):
        message = encode_message(
            MessageHeader(0x81, 0x80, 0), [Create(req, entity.object_id, entity.representation)]
        )
        ours = next(iter_raw_submessages(message, 4)).payload
        assert ours == _zero(theirs, pad), f"CREATE {entity.object_id}"


def test_a_status_is_in_flight_until_the_client_acknowledges_it() -> None:
    agent = Agent()
    _replay(agent, [LOGIN, CREATE_PARTICIPANT])
    # the client waits for this STATUS before its next CREATE: the graph is still growing
    assert agent.replies_in_flight() and not agent.output_acknowledged()
    _replay(agent, [ACK_PARTICIPANT_STATUS])
    assert not agent.replies_in_flight() and agent.output_acknowledged()


def test_a_create_announced_by_a_heartbeat_but_lost_is_in_flight() -> None:
    agent = Agent()
    _replay(agent, [LOGIN, CREATE_PARTICIPANT, ACK_PARTICIPANT_STATUS])
    # the CREATE of rt/chatter (reliable seq 1) is lost; the client's HEARTBEAT names it
    agent.receive_data(_client_control(Heartbeat(1, 1, 0x80)), 100_000)
    agent.poll(100_000)
    acknack = [s for _, subs in _messages(agent.data_to_send()) for s in subs][-1]
    assert isinstance(acknack, AckNack)
    assert (acknack.first_unacked_seq_num, acknack.nack_bitmap) == (1, 1)
    assert agent.replies_in_flight()
    _replay(agent, [CREATE_CHATTER])
    assert agent.replies_in_flight()  # now its STATUS is the one in flight


def _client_control(sub: Heartbeat | AckNack) -> bytes:
    return encode_frame(encode_message(MessageHeader(0x81, 0x00, 0), [sub]), 0, 0)


class ScriptedPort:
    """A port-like double: hands the agent queued client bytes, records what it writes, and
    lets a test answer writes (the client's ACKNACKs)."""

    def __init__(self, *chunks: bytes) -> None:
        # one frame per read, as the client sent them one at a time, each after the
        # agent's answer to the one before
        self.incoming: deque[bytes] = deque(chunks)
        self.written = bytearray()
        self.timeout: float | None = None
        self.on_write: Callable[[bytes], bytes] | None = None

    @property
    def in_waiting(self) -> int:
        return len(self.incoming[0]) if self.incoming else 0

    def read(self, size: int = 1) -> bytes:
        if not self.incoming:
            time.sleep(min(self.timeout or 0.0, 0.005))
            return b""
        chunk = self.incoming.popleft()
        if len(chunk) > size:
            self.incoming.appendleft(chunk[size:])
        return chunk[:size]

    def write(self, data: bytes, /) -> int:
        self.written += data
        if self.on_write is not None:
            self.incoming.append(self.on_write(data))
        return len(data)

    def close(self) -> None:
        pass


def test_wait_for_graph_waits_while_the_first_status_is_unacknowledged() -> None:
    port = ScriptedPort(_frame(LOGIN), _frame(CREATE_PARTICIPANT))
    agent = SerialAgent(port)
    started = time.monotonic()
    agent.wait_for_graph(timeout_s=0.5, settle_s=0.05)
    # without the in-flight check it settled 0.05 s after the participant, graph empty
    assert time.monotonic() - started >= 0.45
    port.incoming.append(_frame(ACK_PARTICIPANT_STATUS))
    started = time.monotonic()
    agent.wait_for_graph(timeout_s=0.5, settle_s=0.05)
    assert time.monotonic() - started < 0.4


def test_creations_far_apart_lengthen_the_quiet_a_settled_graph_needs() -> None:
    # a starved host: the client paused 0.2 s between two CREATEs, so 0.3 s without one is no
    # sign that it is done (the settle used to be a fixed 0.3 s)
    peer = SessionKey(0, 0x81, b"\x00\x00\x00\x01")
    agent = SerialAgent(ScriptedPort())
    created = [EntityCreated(peer, n, ObjectId(n, OBJK_TOPIC), 0) for n in range(3)]
    agent._note(SessionEstablished(peer), 0)
    agent._note(created[0], 1_000)
    agent._note(created[1], 3_000)
    assert agent.graph_quiet_us(0.3) == 300_000  # 2 ms apart: the plain settle
    agent._note(created[2], 203_000)
    assert agent.graph_quiet_us(0.3) == pytest.approx(600_000)  # 3 x the 0.2 s gap
    assert agent.graph_quiet_us(1.0) == 1_000_000  # a longer settle asked for stands
    agent._note(EntityCreated(peer, 9, ObjectId(9, OBJK_TOPIC), 0), 20_203_000)
    assert agent.graph_quiet_us(0.3) == agent_mod.GRAPH_SETTLE_MAX_S * 1e6  # capped
    agent._note(SessionEstablished(peer), 20_300_000)  # a re-login starts the gaps over
    assert agent.graph_quiet_us(0.3) == 300_000


def test_a_relogin_starts_the_graph_over() -> None:
    # the client gave up on a lost STATUS (1 s), logged out and in again: nothing is created
    # in the new session yet, so the graph is not complete (it settled at once before)
    port = ScriptedPort(_frame(LOGIN), _frame(CREATE_PARTICIPANT), EPROSIMA_LOGOUT, _frame(LOGIN))
    agent = SerialAgent(port)
    started = time.monotonic()
    agent.wait_for_graph(timeout_s=0.5, settle_s=0.05)
    assert time.monotonic() - started >= 0.45
    assert agent.has_client() and agent.topics() == []


def _served_session() -> tuple[ScriptedPort, SerialAgent]:
    port = ScriptedPort(*(_frame(i) for i in range(len(EPROSIMA_SESSION))))
    agent = SerialAgent(port)
    agent.wait_for_graph(timeout_s=1.0, settle_s=0.05)
    assert agent.agent.output_acknowledged()
    return port, agent


def test_close_resends_an_unacknowledged_sample_until_the_client_acks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(agent_mod, "FLUSH_TIMEOUT_S", 0.6)
    port, agent = _served_session()
    agent.publish("/cmd_vel", {"linear": {"x": 0.5}, "angular": {"z": -0.25}})
    assert bytes(port.written).endswith(EPROSIMA_ACCEPTED_TWIST)
    port.written.clear()
    sent: list[bytes] = []

    def client(data: bytes) -> bytes:
        # the DATA was lost; the client answers the agent's HEARTBEAT with a NACK of seq 7,
        # then acknowledges the resent DATA
        sent.append(data)
        if EPROSIMA_ACCEPTED_TWIST in data:
            return _client_control(AckNack(8, 0, 0x80))
        return _client_control(AckNack(7, 0b1, 0x80))

    port.on_write = client
    started = time.monotonic()
    agent.close()
    assert time.monotonic() - started < 0.55  # done at the ack, before the flush bound
    assert any(EPROSIMA_ACCEPTED_TWIST in d for d in sent)
    assert agent.agent.output_acknowledged()


def test_close_gives_up_after_the_flush_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(agent_mod, "FLUSH_TIMEOUT_S", 0.3)
    port, agent = _served_session()
    agent.publish("/cmd_vel", {"linear": {"x": 0.1}})
    started = time.monotonic()
    agent.close()
    assert 0.25 <= time.monotonic() - started < 1.0
    assert not agent.agent.output_acknowledged()
    # the agent kept heartbeating the unacknowledged sample while it waited
    heartbeats = [
        s for _, subs in _messages(bytes(port.written)) for s in subs if isinstance(s, Heartbeat)
    ]
    assert heartbeats


def test_no_data_longer_than_the_clients_input_history() -> None:
    """eProsima's client (v3.0.0, 4-slot input stream at MTU 512) reassembled a 1992-byte
    String in 4 FRAGMENTs and spun for ever in check_last_fragment on 5 (1998 bytes): the
    agent never sends a chain longer than ``client_input_history``."""
    agent = Agent()
    _replay(agent, range(len(EPROSIMA_SESSION)))
    assert agent.largest_sample("rt/cmd_vel") == 1992
    assert agent.publish("rt/cmd_vel", bytes(1993), 1_100_000) == 0
    assert agent.counters()["dropped_writes"] == 1
    assert agent.data_to_send() == b""
    assert agent.publish("rt/cmd_vel", bytes(1992), 1_100_000) == 1
    fragments = [
        s for _, subs in _messages(agent.data_to_send()) for s in subs if isinstance(s, Fragment)
    ]
    assert len(fragments) == 4 and fragments[-1].last
    assert agent.largest_sample("rt/chatter") is None  # no reader there


def test_rig_publish_refuses_a_sample_the_client_cannot_take() -> None:
    port = ScriptedPort(*(_frame(i) for i in range(len(EPROSIMA_SESSION))))
    agent = SerialAgent(port, agent=Agent(client_input_history=0))
    agent.wait_for_graph(timeout_s=1.0, settle_s=0.05)
    with pytest.raises(UrosError, match="more than the client on /cmd_vel can take"):
        agent.publish("/cmd_vel", {"linear": {"x": 0.5}})


# [CAP] uxr_buffer_create_replier_bin(participant 0, "/safety/confirm_reset",
# "std_srvs::srv::dds_::Trigger_Request_", "std_srvs::srv::dds_::Trigger_Response_",
# "rq/safety/confirm_resetRequest", "rr/safety/confirm_resetReply", reliable keep-last 10,
# REUSE | REPLACE): the CREATE payload, request id 17
EPROSIMA_REPLIER_CREATE = bytes.fromhex(
    "0011000808030000b9000000160000002f7361666574792f636f6e6669726d5f726573657400050026000000"
    "7374645f737276733a3a7372763a3a6464735f3a3a547269676765725f526571756573745f002b0a27000000"
    "7374645f737276733a3a7372763a3a6464735f3a3a547269676765725f526573706f6e73655f00011f000000"
    "72712f7361666574792f636f6e6669726d5f72657365745265717565737400011d00000072722f7361666574"
    "792f636f6e6669726d5f72657365745265706c79000001"
)
# [CAP] uxr_buffer_reply's WRITE_DATA sample for `rig uros call /safety/confirm_reset`: the
# agent's SampleIdentity echoed, then Trigger_Response {true, pad 87 2b 0a, "accepted by ..."}
EPROSIMA_TRIGGER_REPLY = bytes.fromhex(
    "7269672d6167656e7400000000000103000000000100000001872b0a180000006163636570746564206279"
    "206550726f73696d6120233100"
)


def test_node_replier_create_is_eprosimas_bin_payload() -> None:
    f = EntityFactory()
    node = f.participant("interop_node")
    replier = f.replier(node.object_id, "/safety/confirm_reset", TRIGGER)
    message = encode_message(
        MessageHeader(0x81, 0x80, 0), [Create(17, replier.object_id, replier.representation)]
    )
    ours = next(iter_raw_submessages(message, 4)).payload
    # pads after the service name and the request type name
    assert ours == _zero(EPROSIMA_REPLIER_CREATE, (38, 39, 82, 83))


def test_eprosimas_service_reply_decodes() -> None:
    seq, body = split_sample_identity(EPROSIMA_TRIGGER_REPLY)
    assert seq == 1
    assert TRIGGER.response.decode(body) == {"success": True, "message": "accepted by eProsima #1"}
