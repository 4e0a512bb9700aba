"""Sans-I/O end to end: ClientSession <-> Agent through framing over an in-memory lossy link.

Session behaviour follows eProsima's client (``session.c``: CREATE_CLIENT with the 0x80
"no key" header, 10 attempts 1 s apart; ``session_info.c``: request ids from 10, logout 0x0002)
and agent (``Root.cpp``: key 0 / bad cookie -> 0x85, other major version -> 0x86; STATUS for
each CREATE; reliable window 16, heartbeat 200 ms from ``config.hpp.in`` defaults).
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from xrce_link import Bench, make_bench

from firmware_ref.xrce.framing import FrameDecoder, encode_frame
from firmware_ref.xrce.messages import (
    OBJECTID_CLIENT,
    OBJK_DATAREADER,
    OBJK_DATAWRITER,
    OBJK_PARTICIPANT,
    OBJK_PUBLISHER,
    OBJK_REPLIER,
    OBJK_SUBSCRIBER,
    OBJK_TOPIC,
    QOS_HISTORY_KEEP_LAST,
    QOS_RELIABLE,
    STATUS_ERR_INCOMPATIBLE,
    STATUS_ERR_INVALID_DATA,
    STATUS_ERR_UNKNOWN_REFERENCE,
    STREAM_ID_BEST_EFFORT,
    AckNack,
    Create,
    CreateClient,
    Data,
    DataReaderBinary,
    DataWriterBinary,
    Delete,
    EndpointQos,
    Fragment,
    GetInfo,
    Heartbeat,
    Info,
    MessageHeader,
    ObjectId,
    ObjectRepresentation,
    ParticipantBinary,
    PublisherBinary,
    ReadData,
    ReplierBinary,
    Status,
    StatusAgent,
    Submessage,
    SubscriberBinary,
    Time,
    Timestamp,
    TopicBinary,
    WriteData,
    decode_message,
    encode_message,
)
from firmware_ref.xrce.session import (
    ClientConfig,
    ClientSession,
    ConnectFailed,
    DataReceived,
    EntityCreated,
    EntityFailed,
    SessionClosed,
    SessionEstablished,
    SessionLost,
    TimeSynced,
    XrceSessionError,
    split_sample_identity,
)
from firmware_ref.xrce.types import (
    STRING,
    TRIGGER,
    TWIST,
    service_reply_topic,
    service_request_topic,
    topic_name,
)
from rig.uros.xrce_agent import Agent, DataWritten

pytestmark = pytest.mark.req("NET-UROS")

P = ObjectId(0, OBJK_PARTICIPANT)
T_OUT = ObjectId(0, OBJK_TOPIC)
T_IN = ObjectId(1, OBJK_TOPIC)
PUB = ObjectId(0, OBJK_PUBLISHER)
SUB = ObjectId(0, OBJK_SUBSCRIBER)
DW = ObjectId(0, OBJK_DATAWRITER)
DR = ObjectId(0, OBJK_DATAREADER)
SRV = ObjectId(0, OBJK_REPLIER)
RELIABLE_QOS = EndpointQos(QOS_RELIABLE | QOS_HISTORY_KEEP_LAST, 10)


def _establish(b: Bench, timeout_us: int = 5_000_000) -> None:
    b.client.connect(b.now_us)
    assert b.run_until(lambda: b.client.established, timeout_us), "session never established"


NODE_ENTITIES = [
    (P, ObjectRepresentation.binary(ParticipantBinary("esp32_node"))),
    (
        T_OUT,
        ObjectRepresentation.binary(
            TopicBinary(topic_name("/chatter"), STRING.dds_type_name), parent=P
        ),
    ),
    (
        T_IN,
        ObjectRepresentation.binary(
            TopicBinary(topic_name("/cmd_vel"), TWIST.dds_type_name), parent=P
        ),
    ),
    (PUB, ObjectRepresentation.binary(PublisherBinary(), parent=P)),
    (SUB, ObjectRepresentation.binary(SubscriberBinary(), parent=P)),
    (DW, ObjectRepresentation.binary(DataWriterBinary(T_OUT, RELIABLE_QOS), parent=PUB)),
    (DR, ObjectRepresentation.binary(DataReaderBinary(T_IN, RELIABLE_QOS), parent=SUB)),
    (
        SRV,
        ObjectRepresentation.binary(
            ReplierBinary(
                "/confirm_reset",
                TRIGGER.request.dds_type_name,
                TRIGGER.response.dds_type_name,
                service_request_topic("/confirm_reset"),
                service_reply_topic("/confirm_reset"),
            ),
            parent=P,
        ),
    ),
]


def _create_node(b: Bench, timeout_us: int = 1_000_000) -> list[int]:
    """One CREATE at a time, each awaiting its STATUS, as rclc / rmw_microxrcedds do."""
    reqs = []
    for object_id, rep in NODE_ENTITIES:
        req = b.client.create_entity(object_id, rep, b.now_us)
        assert b.run_until(lambda req=req: req in _created(b), timeout_us), b.client_events
        reqs.append(req)
    return reqs


def _created(b: Bench) -> set[int]:
    return {e.request_id for e in b.client_events if isinstance(e, EntityCreated)}


def _received(b: Bench) -> list[bytes]:
    return [e.data for e in b.client_events if isinstance(e, DataReceived) and e.object_id == DR]


def _written(b: Bench) -> list[bytes]:
    return [e.data for e in b.agent_events if isinstance(e, DataWritten) and e.object_id == DW]


def test_login_wire_bytes_match_the_reference() -> None:
    client = ClientSession(ClientConfig(client_key=bytes.fromhex("AAAABBBB"), local_addr=1))
    client.connect(0)
    client.poll(0)
    # Fact sheet section 1: the observed login frame from client address 1, byte for byte.
    assert client.data_to_send() == bytes.fromhex(
        "7E 01 00 18 00 80 00 00 00 00 01 10 00 58 52 43 45 01 00 01 0F AA AA BB BB 81 00"
        " FC 01 3D 01"
    )
    agent = Agent()
    client.connect(0)
    client.poll(0)
    agent.receive_data(client.data_to_send(), 0)
    (frame,) = FrameDecoder(local_addr=1).feed(agent.data_to_send())
    # Fact sheet section 3: STATUS_AGENT reply.
    assert frame.payload == bytes.fromhex("81000000 04010B00 0000 58524345 0100 010F 00")


@pytest.mark.parametrize("session_id", [0x81, 0x01])  # 0x01: the 8-byte header with the key
def test_establish_create_and_exchange_on_a_clean_link(session_id: int) -> None:
    b = make_bench(config=ClientConfig(session_id=session_id))
    _establish(b)
    reqs = _create_node(b)
    assert reqs == list(range(10, 18))  # request ids start at 10
    graph = b.agent.topic_graph()
    assert set(graph) == {"rt/chatter", "rt/cmd_vel"}
    assert graph["rt/cmd_vel"].type_name == "geometry_msgs::msg::dds_::Twist_"
    b.client.read_data(DR, b.now_us)
    b.run(20_000)
    cmd = TWIST.encode({"linear": {"x": 0.5}, "angular": {"z": 0.1}})
    assert b.agent.publish("rt/cmd_vel", cmd, b.now_us) == 1
    b.run(20_000)
    assert _received(b) == [cmd]
    sample = STRING.encode({"data": "hello"})
    assert b.client.write_data(DW, sample, b.now_us)
    b.run(20_000)
    assert _written(b) == [sample]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_lossy_link_reliable_data_arrives_complete_and_in_order(seed: int) -> None:
    # 1 % of bytes get one bit flipped, 0.2 % of bytes vanish, in both directions.
    # At this noise a 230-byte CREATE needs ~10 tries; micro-ROS's 1 s creation timeout would
    # give up, so the node under test waits longer (docs/xrce.md, "noisy links").
    config = ClientConfig(entity_timeout_us=10_000_000)
    b = make_bench(seed=seed, bit_error_rate=0.01, drop_rate=0.002, config=config)
    _establish(b, timeout_us=20_000_000)
    _create_node(b, timeout_us=10_000_000)
    b.client.read_data(DR, b.now_us)
    b.run(500_000)
    down = [TWIST.encode({"linear": {"x": i / 100}}) for i in range(40)]
    up = [STRING.encode({"data": f"sample {i}"}) for i in range(40)]
    for i in range(40):
        # The agent queues behind a full history (keep-last 10); the client's 4-slot history
        # refuses the sample, so the publisher waits for ACKNACKs and tries again.
        assert b.agent.publish("rt/cmd_vel", down[i], b.now_us) == 1
        while not b.client.write_data(DW, up[i], b.now_us):
            b.step(1_000)
        b.step(2_000)
    assert b.run_until(lambda: len(_received(b)) >= 40 and len(_written(b)) >= 40, 30_000_000)
    assert _received(b) == down
    assert _written(b) == up
    assert b.up.corrupted > 0 and b.down.corrupted > 0
    assert b.agent.framing_stats.crc_errors + b.client.framing_stats.crc_errors > 0
    assert b.agent.retransmissions() + b.client.retransmissions() > 0
    assert not any(isinstance(e, SessionLost) for e in b.client_events)


def test_fragmented_messages_reassemble_both_ways_under_loss() -> None:
    config = ClientConfig(mtu=128, output_history=8, input_history=8, entity_timeout_us=10_000_000)
    b = make_bench(seed=7, bit_error_rate=0.005, config=config)
    # the agent may fragment a DATA over as many messages as the client's input holds
    b.agent.client_input_history = config.input_history
    _establish(b, timeout_us=20_000_000)
    _create_node(b, timeout_us=10_000_000)
    b.client.read_data(DR, b.now_us)
    b.run(300_000)
    big_down = bytes(range(256)) * 2  # 512 bytes: 5 fragments at the client's 128-byte MTU
    big_up = STRING.encode({"data": "x" * 700})
    assert b.agent.publish("rt/cmd_vel", big_down, b.now_us) == 1
    assert b.client.write_data(DW, big_up, b.now_us)
    assert b.run_until(lambda: _received(b) and _written(b), 20_000_000)
    assert _received(b) == [big_down]
    assert _written(b) == [big_up]


def test_agent_keeps_the_newest_samples_behind_a_full_history() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    b.client.read_data(DR, b.now_us)
    b.run(10_000)
    samples = [TWIST.encode({"linear": {"x": float(i)}}) for i in range(30)]
    for sample in samples:  # a burst, faster than any acknowledgement
        assert b.agent.publish("rt/cmd_vel", sample, b.now_us) == 1
    b.run(200_000)
    # 16 messages in flight (the agent's history), then keep-last 10 (the reader's depth).
    assert _received(b) == samples[:16] + samples[20:]
    assert b.agent.counters()["dropped_writes"] == 4


def test_service_call_round_trip() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    read_req = b.client.read_data(SRV, b.now_us)
    b.run(20_000)
    seq = b.agent.call_service("/confirm_reset", TRIGGER.request.encode({}), b.now_us)
    assert seq == 1
    b.run(20_000)
    (request,) = [e for e in b.client_events if isinstance(e, DataReceived) and e.object_id == SRV]
    assert request.request_id == read_req
    got_seq, body = split_sample_identity(request.data)
    assert got_seq == seq and TRIGGER.request.decode(body) == {
        "structure_needs_at_least_one_member": 0
    }
    reply = request.data[:24] + TRIGGER.response.encode({"success": True, "message": "NORMAL"})
    b.client.write_data(SRV, reply, b.now_us)
    b.run(20_000)
    (written,) = [e for e in b.agent_events if isinstance(e, DataWritten) and e.object_id == SRV]
    reply_seq, reply_body = split_sample_identity(written.data)
    assert reply_seq == seq
    assert TRIGGER.response.decode(reply_body) == {"success": True, "message": "NORMAL"}
    assert written.topic_name == "/confirm_reset"


def test_a_service_request_is_known_acknowledged_or_lost_with_a_relogin() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    b.client.read_data(SRV, b.now_us)
    b.run(20_000)
    seq = b.agent.call_service("/confirm_reset", TRIGGER.request.encode({}), b.now_us)
    assert seq is not None and not b.agent.call_acknowledged(seq)
    b.run(300_000)  # delivered, and acknowledged at the agent's next HEARTBEAT
    assert b.agent.call_acknowledged(seq)
    lost = b.agent.call_service("/confirm_reset", TRIGGER.request.encode({}), b.now_us)
    assert lost is not None
    b.client.connect(b.now_us)  # the client gives the agent up and logs in again at once
    assert b.run_until(lambda: b.client.established, 2_000_000)
    b.run(300_000)
    assert not b.agent.call_acknowledged(lost)
    requests = [e for e in b.client_events if isinstance(e, DataReceived) and e.object_id == SRV]
    assert [split_sample_identity(e.data)[0] for e in requests] == [seq]


def test_a_reply_waits_for_history_room_instead_of_being_dropped() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    b.client.read_data(SRV, b.now_us)
    b.run(20_000)
    seq = b.agent.call_service("/confirm_reset", TRIGGER.request.encode({}), b.now_us)
    assert seq is not None
    b.run(20_000)
    (request,) = [e for e in b.client_events if isinstance(e, DataReceived) and e.object_id == SRV]
    history = b.client.config.output_history
    # unacknowledged samples fill the reliable history (nothing runs, no ACKNACK comes)
    for i in range(history):
        assert b.client.write_data(DW, STRING.encode({"data": str(i)}), b.now_us)
    reply = request.data[:24] + TRIGGER.response.encode({"success": True, "message": "ok"})
    assert not b.client.write_data(SRV, reply, b.now_us)  # a topic sample is dropped ...
    assert b.client.waiting_for_room() == 0
    assert b.client.write_data(SRV, reply, b.now_us, wait_for_room=True)  # ... a reply waits
    assert b.client.waiting_for_room() == 1
    b.run(500_000)
    assert b.client.waiting_for_room() == 0
    (written,) = [e for e in b.agent_events if isinstance(e, DataWritten) and e.object_id == SRV]
    assert split_sample_identity(written.data) == (seq, reply[24:])
    assert [STRING.decode(d)["data"] for d in _written(b)] == [str(i) for i in range(history)]


def test_create_with_unknown_parent_fails_with_status() -> None:
    b = make_bench()
    _establish(b)
    rep = ObjectRepresentation.binary(PublisherBinary(), parent=ObjectId(9, OBJK_PARTICIPANT))
    req = b.client.create_entity(PUB, rep, b.now_us)
    b.run(20_000)
    fails = [e for e in b.client_events if isinstance(e, EntityFailed)]
    assert [(e.request_id, e.status) for e in fails] == [(req, STATUS_ERR_UNKNOWN_REFERENCE)]


def test_entity_times_out_when_the_agent_is_gone() -> None:
    b = make_bench()
    _establish(b)
    b.agent_alive = False
    req = b.client.create_entity(P, ObjectRepresentation.binary(ParticipantBinary("n")), b.now_us)
    b.run(1_100_000)
    fails = [e for e in b.client_events if isinstance(e, EntityFailed)]
    assert [(e.request_id, e.status) for e in fails] == [(req, 0xFF)]


def test_connect_gives_up_after_ten_attempts_one_second_apart() -> None:
    client = ClientSession(ClientConfig(auto_reconnect=False))
    client.connect(0)
    sent_at: list[int] = []
    for t in range(0, 12_000_000, 10_000):
        client.poll(t)
        if client.data_to_send():
            sent_at.append(t)
    assert sent_at == [i * 1_000_000 for i in range(10)]
    assert client.events() == [ConnectFailed(client.key, 10)]


def test_operations_need_a_session() -> None:
    client = ClientSession()
    with pytest.raises(XrceSessionError, match="SessionEstablished"):
        client.create_entity(P, ObjectRepresentation.binary(ParticipantBinary()), 0)
    assert not client.write_data(DW, b"x", 0)
    assert client.stats.dropped_writes == 1
    with pytest.raises(ValueError, match="not all zero"):
        ClientSession(ClientConfig(client_key=bytes(4)))


def _lost_and_back(b: Bench, limit_us: int) -> tuple[int, int, str]:
    """(time to SessionLost, time to re-established, reason) measured from now."""
    start = b.now_us
    lost_at = None
    reason = ""
    while b.now_us - start < limit_us:
        b.step(1_000)
        lost = [e for e in b.client_events if isinstance(e, SessionLost)]
        if lost_at is None and lost:
            lost_at, reason = b.now_us - start, lost[0].reason
        if lost_at is not None and b.client.established:
            return lost_at, b.now_us - start, reason
    raise AssertionError(f"not re-established within {limit_us} us: {b.client_events}")


def test_agent_restart_is_detected_by_ping_and_the_session_re_established() -> None:
    b = make_bench()
    _establish(b)
    b.agent = Agent()  # the agent process restarted: it knows nothing of us
    lost_us, back_us, reason = _lost_and_back(b, 5_000_000)
    # The first ping after 200 ms of silence gets INFO with implementation_status 0.
    assert lost_us <= 210_000 and back_us <= 220_000
    assert reason == "the agent no longer knows this client (agent restarted)"
    assert b.client.sessions_established == 2
    assert any(isinstance(e, SessionEstablished) for e in b.agent_events)


def test_dead_agent_is_detected_by_silence_and_logged_in_again_when_back() -> None:
    b = make_bench()
    _establish(b)
    b.agent_alive = False
    b.run(2_100_000)
    lost = [e for e in b.client_events if isinstance(e, SessionLost)]
    assert len(lost) == 1 and lost[0].reason.startswith("no reply from the agent for 2000 ms")
    b.agent = Agent()
    b.agent_alive = True
    assert b.run_until(lambda: b.client.established, 2_000_000)


def test_same_key_login_keeps_entities_and_resets_streams() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    b.client.connect(b.now_us)  # the client lost us (e.g. a timeout) and logs in again
    assert b.run_until(lambda: b.client.established, 1_000_000)
    assert not [e for e in b.agent_events if isinstance(e, SessionLost)]
    assert set(b.agent.topic_graph()) == {"rt/chatter", "rt/cmd_vel"}
    # Re-creating with reuse|replace (what the node does after a re-login) succeeds.
    before = len(_created(b))
    _create_node(b)
    assert len(_created(b)) == before + len(NODE_ENTITIES)


def test_ping_without_session_is_answered_like_eprosima() -> None:
    agent = Agent()
    ping = encode_frame(bytes.fromhex("80000000 02010800 000A FFFD 02000000"), 1, 0)
    agent.receive_data(ping, 0)
    (frame,) = FrameDecoder(local_addr=1).feed(agent.data_to_send())
    header, subs = decode_message(frame.payload)
    assert header == MessageHeader(0x80, 0, 0)  # echoed
    (info,) = subs
    assert isinstance(info, Info)
    assert (info.request_id, info.status, info.implementation_status) == (0x000A, 0, 0)
    assert info.activity is not None and info.activity.availability == 1


def test_logout_to_an_agent_that_forgot_us_is_still_confirmed() -> None:
    agent = Agent()
    logout = encode_message(MessageHeader(0x81, 0, 0), [Delete(0x0002, OBJECTID_CLIENT)])
    agent.receive_data(encode_frame(logout, 1, 0), 0)
    (frame,) = FrameDecoder(local_addr=1).feed(agent.data_to_send())
    assert decode_message(frame.payload) == (
        MessageHeader(0x81, 0, 0),
        [Status(0x0002, OBJECTID_CLIENT, 0)],
    )


def test_best_effort_streams_carry_data_and_report_their_id() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    b.client.read_data(DR, b.now_us, preferred_stream_id=STREAM_ID_BEST_EFFORT)
    b.run(10_000)
    b.agent.publish("rt/cmd_vel", TWIST.encode(TWIST.default()), b.now_us)
    assert b.client.write_data(DW, STRING.encode({"data": "be"}), b.now_us, STREAM_ID_BEST_EFFORT)
    b.run(10_000)
    (got,) = [e for e in b.client_events if isinstance(e, DataReceived)]
    assert got.stream_id == STREAM_ID_BEST_EFFORT
    assert _written(b) == [STRING.encode({"data": "be"})]
    # A best-effort sample larger than the MTU cannot be fragmented: dropped and counted.
    assert not b.client.write_data(DW, bytes(600), b.now_us, STREAM_ID_BEST_EFFORT)
    assert b.client.stats.dropped_writes == 1


def test_agent_heartbeats_every_200_ms_while_unacknowledged() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    b.client.read_data(DR, b.now_us)
    b.run(10_000)
    session = next(iter(b.agent.sessions.values()))
    stream = session.endpoint.streams.out_rel[0x80]
    start_hb = stream.heartbeats_sent
    # The client goes deaf: the agent sends, nobody acknowledges.
    b.agent.publish("rt/cmd_vel", TWIST.encode(TWIST.default()), b.now_us)
    t0 = b.now_us
    for t in range(1, 1001):
        b.agent.poll(t0 + t * 1_000)
    assert stream.heartbeats_sent - start_hb == 5  # at 200, 400, 600, 800, 1000 ms


def test_board_reboot_replaces_the_old_session_on_the_agent() -> None:
    b = make_bench()
    _establish(b)
    _create_node(b)
    assert b.agent.topic_graph()
    b.client = ClientSession(ClientConfig(client_key=b"\x01\x02\x03\x04"))  # rebooted board
    _establish(b)
    lost = [e for e in b.agent_events if isinstance(e, SessionLost)]
    assert len(lost) == 1 and lost[0].reason == "replaced by a new login from the same address"
    assert b.agent.topic_graph() == {}
    assert len(b.agent.sessions) == 1


def _raw_login(create: CreateClient) -> bytes:
    msg = encode_message(MessageHeader(0x80, 0, 0), [create], pad_end=True)
    return encode_frame(msg, 1, 0)


@pytest.mark.parametrize(
    ("create", "status"),
    [
        (CreateClient(bytes(4), 0x81, 508), STATUS_ERR_INVALID_DATA),
        (CreateClient(b"abcd", 0x81, 508, cookie=b"XRCF"), STATUS_ERR_INVALID_DATA),
        (CreateClient(b"abcd", 0x81, 508, version=b"\x02\x00"), STATUS_ERR_INCOMPATIBLE),
    ],
)
def test_agent_rejects_bad_logins(create: CreateClient, status: int) -> None:
    agent = Agent()
    agent.receive_data(_raw_login(create), 0)
    (frame,) = FrameDecoder(local_addr=1).feed(agent.data_to_send())
    assert decode_message(frame.payload)[1] == [StatusAgent(status)]
    assert agent.sessions == {}


def test_agent_keeps_clients_apart_by_source_address() -> None:
    agent = Agent()
    agent.receive_data(_raw_login(CreateClient(b"abcd", 0x81, 508)), 0)
    agent.receive_data(
        encode_frame(
            encode_message(MessageHeader(0x80, 0, 0), [CreateClient(b"abcd", 0x81, 508)]), 2, 0
        ),
        0,
    )
    assert sorted(agent.sessions) == [(1, 0x81), (2, 0x81)]


def test_logout_closes_the_session() -> None:
    b = make_bench()
    _establish(b)
    b.client.disconnect(b.now_us)
    b.run(10_000)
    assert any(isinstance(e, SessionClosed) for e in b.agent_events)
    assert [e for e in b.client_events if isinstance(e, SessionClosed)] == [
        SessionClosed(b.client.key)
    ]
    assert b.agent.sessions == {}
    assert not b.client.established


def test_time_sync() -> None:
    b = make_bench()
    b.agent.epoch_offset_ns = 5_000_000_000
    _establish(b)
    b.client.sync_time(b.now_us)
    b.run(5_000)
    (synced,) = [e for e in b.client_events if isinstance(e, TimeSynced)]
    # The agent's clock runs 5 s ahead of the client's; the in-memory link takes one step.
    assert abs(synced.offset_ns - 5_000_000_000) <= 1_000_000
    assert 0 <= synced.round_trip_ns <= 2_000_000


# --- fuzzing the sessions ------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_into_both_ends(data: bytes) -> None:
    agent = Agent()
    client = ClientSession()
    client.connect(0)
    client.poll(0)
    for now in (1, 2):
        agent.receive_data(data, now)
        client.receive_data(data, now)
        agent.poll(now)
        client.poll(now)


_FUZZ_SUBS = st.sampled_from(
    [
        CreateClient(b"abcd", 0x81, 508),
        CreateClient(b"abcd", 0x01, 40),
        *[Create(10 + i, oid, rep) for i, (oid, rep) in enumerate(NODE_ENTITIES)],
        Create(30, ObjectId(3, OBJK_DATAWRITER), NODE_ENTITIES[0][1]),
        ReadData(40, DR),
        ReadData(41, SRV, preferred_stream_id=0x01, delivery_control=None),
        WriteData(42, DW, b"\x05\x00\x00\x00abcd\x00"),
        WriteData(43, SRV, bytes(30)),
        Delete(44, PUB),
        Delete(45, OBJECTID_CLIENT),
        GetInfo(),
        Heartbeat(0, 20, 0x80),
        AckNack(3, 0xFFFF, 0x80),
        Fragment(bytes(40), last=False),
        Fragment(b"\x05\x01\x06\x00" + bytes(6), last=True),
        Timestamp(Time(1, 2)),
        Status(10, P),
        Data(40, DR, b"\x01"),
    ]
)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 3),  # source address
            st.sampled_from([0x00, 0x80, 0x81, 0x01]),  # session id
            st.sampled_from([0x00, 0x01, 0x80, 0x81]),  # stream id
            st.integers(0, 0xFFFF),  # sequence number
            st.lists(_FUZZ_SUBS, min_size=1, max_size=3),
        ),
        max_size=25,
    )
)
def test_fuzz_wellformed_but_hostile_messages_never_crash_the_agent(
    messages: list[tuple[int, int, int, int, list[Submessage]]],
) -> None:
    agent = Agent()
    now = 0
    for src, sid, stream, seq, subs in messages:
        key = b"abcd" if sid < 0x80 else None
        msg = encode_message(MessageHeader(sid, stream, seq, key), subs)
        now += 1_000
        agent.receive_data(encode_frame(msg, src, 0), now)
        agent.poll(now)
        # Every reply the agent makes is a well-formed frame a client could decode.
        for frame in FrameDecoder(local_addr=None).feed(agent.data_to_send()):
            decode_message(frame.payload)
    agent.poll(now + 1_000_000)


def test_counters_for_rig_uros_stats() -> None:
    b = make_bench(seed=4, bit_error_rate=0.01)
    _establish(b, timeout_us=20_000_000)
    b.run(1_000_000)
    agent, client = b.agent.counters(), b.client.counters()
    assert agent["frames_in"] > 0 and agent["bytes_in"] > 0
    assert agent["crc_errors"] + client["crc_errors"] > 0
    assert client["frames_out"] >= agent["frames_in"]
    assert set(agent) == set(client)


def test_driving_both_ends_by_their_deadlines_only() -> None:
    """A scheduler that wakes only at next_deadline_us (and on data) still logs in, creates,
    delivers and detects a dead agent, with few wake-ups."""
    b = make_bench()
    b.client.connect(0)
    wakeups = 0

    def run_until(pred: object, limit_us: int) -> None:
        nonlocal wakeups
        assert callable(pred)
        end = b.now_us + limit_us
        while not pred():
            agent_due = b.agent.next_deadline_us() if b.agent_alive else None
            ends = [b.client.next_deadline_us(), agent_due, end]
            due = min(d for d in ends if d is not None)
            # After a poll no end may ask to be woken in the past: that would spin.
            assert due > b.now_us or wakeups == 0, f"deadline {due} not after {b.now_us}"
            b.now_us = max(b.now_us, due)
            assert b.now_us < end, "stalled"
            wakeups += 1
            b.step(0)  # poll both, move bytes, zero time

    run_until(lambda: b.client.established, 1_000_000)
    for object_id, rep in NODE_ENTITIES:
        req = b.client.create_entity(object_id, rep, b.now_us)
        b.step(0)
        run_until(lambda req=req: req in _created(b), 1_000_000)
    start = b.now_us
    b.agent_alive = False
    run_until(lambda: any(isinstance(e, SessionLost) for e in b.client_events), 3_000_000)
    assert b.now_us - start == 2_000_000
    assert wakeups < 40


def test_a_client_that_never_acknowledges_cannot_grow_the_agent() -> None:
    agent = Agent()
    agent.receive_data(_raw_login(CreateClient(b"abcd", 0x81, 508)), 0)
    rep = ObjectRepresentation.binary(ParticipantBinary("n"))
    for i in range(1_000):
        msg = encode_message(MessageHeader(0x81, 0x80, i), [Create(10 + i, P, rep)])
        agent.receive_data(encode_frame(msg, 1, 0), i)
        agent.data_to_send()
    (session,) = agent.sessions.values()
    assert len(session.backlog) == 256
    assert agent.counters()["dropped_writes"] == 1_000 - 16 - 256
