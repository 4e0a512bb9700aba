"""XRCE message/submessage codecs against reference bytes, plus round trips and fuzzing.

Sources of the vectors:
- [FS] the fact sheet shared/reference/xrce-dds.md (observed on a pty against eProsima's
  client and agent): login frame (section 1), STATUS_AGENT / ping (section 3), the
  PARTICIPANT / TOPIC / PUBLISHER / DATAWRITER CREATE payloads and READ_DATA (sections 5, 6).
- [XT] eProsima/Micro-XRCE-DDS-Client ``src/c/core/serialization/xrce_types.c`` (field order of
  every payload), ``xrce_header.c`` / ``xrce_subheader.c`` (little-endian seq and length).
- [OID] eProsima/Micro-XRCE-DDS-Client ``test/unitary/session/ObjectId.cpp`` (raw AA AB is
  id 0xAAA kind 0xB).
- [PING] eProsima/Micro-XRCE-DDS-Client ``src/c/util/ping.c`` + ``include/uxr/client/util/
  ping.h`` (GET_INFO request id 0x000A to the agent object FFFD, INFO_ACTIVITY).
"""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from xrce_vectors import FS_DATAWRITER, FS_PARTICIPANT, FS_PUBLISHER, FS_TOPIC

from firmware_ref.xrce.cdr import CdrError
from firmware_ref.xrce.messages import (
    OBJECTID_AGENT,
    OBJECTID_CLIENT,
    OBJK_DATAWRITER,
    OBJK_PARTICIPANT,
    OBJK_PUBLISHER,
    OBJK_REPLIER,
    OBJK_SUBSCRIBER,
    OBJK_TOPIC,
    QOS_HISTORY_KEEP_LAST,
    QOS_RELIABLE,
    REPRESENTATION_AS_XML_STRING,
    REPRESENTATION_BY_REFERENCE,
    AckNack,
    AgentActivity,
    AgentRepresentation,
    Create,
    CreateClient,
    Data,
    DataReaderBinary,
    DataWriterBinary,
    Delete,
    DeliveryControl,
    EndpointQos,
    Fragment,
    GetInfo,
    GroupQos,
    Heartbeat,
    Info,
    MessageError,
    MessageHeader,
    ObjectId,
    ObjectRepresentation,
    ParticipantBinary,
    PublisherBinary,
    ReadData,
    ReplierBinary,
    RequesterBinary,
    Reset,
    Status,
    StatusAgent,
    Submessage,
    SubscriberBinary,
    Time,
    Timestamp,
    TimestampReply,
    TopicBinary,
    TransportLocator,
    WriteData,
    decode_binary_object,
    decode_message,
    encode_message,
    encode_submessage,
    iter_raw_submessages,
)

pytestmark = pytest.mark.req("NET-UROS")

H = bytes.fromhex
RELIABLE = MessageHeader(0x81, 0x80, 0)
PARTICIPANT = ObjectId(0, OBJK_PARTICIPANT)
TOPIC = ObjectId(0, OBJK_TOPIC)
PUBLISHER = ObjectId(0, OBJK_PUBLISHER)


def _payload_of(message: bytes, header_size: int = 4) -> tuple[int, int, bytes]:
    raw = next(iter_raw_submessages(message, header_size))
    return raw.submessage_id, raw.flags, raw.payload


def test_object_id_wire_form() -> None:
    assert ObjectId.from_bytes(H("AAAB")) == ObjectId(0xAAA, 0xB)  # [OID]
    assert ObjectId(0xAAA, 0xB).to_bytes() == H("AAAB")
    assert OBJECTID_AGENT.to_bytes() == H("FFFD")
    assert OBJECTID_CLIENT.to_bytes() == H("FFFE")
    assert ObjectId(1, OBJK_DATAWRITER).to_bytes() == H("0015")
    with pytest.raises(ValueError):
        ObjectId(0x1000, 1)


def test_message_header_with_and_without_key() -> None:
    assert MessageHeader(0x81, 0x80, 0x1234).encode() == H("81 80 3412")  # [XT] seq LE
    with_key = MessageHeader(0x01, 0x01, 2, H("AABBCCDD"))
    assert with_key.encode() == H("01 01 0200 AABBCCDD")
    assert MessageHeader.decode(with_key.encode()) == with_key
    with pytest.raises(MessageError, match="client key"):
        MessageHeader.decode(H("01 01 0200 AA"))
    with pytest.raises(ValueError):
        MessageHeader(0x01, 0, 0)


def test_create_client_matches_observed_login() -> None:
    # [FS] section 1 frame payload: header 80 00 0000, CREATE_CLIENT 00 01 1000, payload.
    msg = encode_message(
        MessageHeader(0x80, 0, 0), [CreateClient(H("AAAABBBB"), 0x81, 508)], pad_end=True
    )
    assert msg == H("80000000 00011000 58524345 0100 010F AAAABBBB 81 00 FC01")
    header, subs = decode_message(msg)
    assert header.session_id == 0x80
    assert subs == [CreateClient(H("AAAABBBB"), 0x81, 508)]


def test_status_agent_matches_observed_reply() -> None:
    # [FS] section 3: the agent echoes the header with the client's session id, no end pad.
    msg = encode_message(MessageHeader(0x81, 0, 0), [StatusAgent()])
    assert msg == H("81000000 04010B00 0000 58524345 0100 010F 00")
    assert decode_message(msg)[1] == [StatusAgent()]


def test_ping_get_info_matches_reference() -> None:
    # [FS] section 3 and [PING].
    msg = encode_message(MessageHeader(0x80, 0, 0), [GetInfo()])
    assert msg == H("80000000 02010800 000A FFFD 02000000")


def test_participant_create_matches_observed() -> None:
    sub = Create(10, PARTICIPANT, ObjectRepresentation.binary(ParticipantBinary("esp32_node")))
    msg = encode_message(RELIABLE, [sub])
    assert _payload_of(msg) == (1, 0x07, FS_PARTICIPANT)  # flags 0x07: LE | reuse | replace
    decoded = decode_message(msg)[1][0]
    assert decoded == sub
    assert isinstance(decoded, Create)
    assert decoded.representation.decoded() == ParticipantBinary("esp32_node")


def test_topic_create_matches_observed() -> None:
    rep = ObjectRepresentation.binary(
        TopicBinary("rt/emergency_stop_state", "std_msgs::msg::dds_::Bool_"), parent=PARTICIPANT
    )
    msg = encode_message(RELIABLE, [Create(11, TOPIC, rep)])
    assert _payload_of(msg) == (1, 0x07, FS_TOPIC)


def test_publisher_create_matches_observed() -> None:
    rep = ObjectRepresentation.binary(PublisherBinary(), parent=PARTICIPANT)
    assert _payload_of(encode_message(RELIABLE, [Create(12, PUBLISHER, rep)])) == (
        1,
        0x07,
        FS_PUBLISHER,
    )


def test_datawriter_create_matches_observed() -> None:
    qos = EndpointQos(QOS_HISTORY_KEEP_LAST, history_depth=10)
    rep = ObjectRepresentation.binary(DataWriterBinary(TOPIC, qos), parent=PUBLISHER)
    msg = encode_message(RELIABLE, [Create(13, ObjectId(0, OBJK_DATAWRITER), rep)])
    assert _payload_of(msg) == (1, 0x07, FS_DATAWRITER)


def test_datareader_and_replier_blobs_follow_reference_layout() -> None:
    # [FS] section 5: datareader = datawriter QoS + time filter + content filter booleans.
    reader = DataReaderBinary(TOPIC, EndpointQos(QOS_RELIABLE | QOS_HISTORY_KEEP_LAST, 10))
    blob = ObjectRepresentation.binary(reader, parent=ObjectId(0, OBJK_SUBSCRIBER)).body
    assert blob == H("0002 01 00 0300 01 00 0A00 00 00 00 00 00")
    # [XT] uxr_serialize_OBJK_Replier_Binary: three strings, then optional topic names.
    replier = ReplierBinary(
        "/confirm_reset",
        "std_srvs::srv::dds_::Trigger_Request_",
        "std_srvs::srv::dds_::Trigger_Response_",
        "rq/confirm_resetRequest",
        "rr/confirm_resetReply",
    )
    rep = ObjectRepresentation.binary(replier, parent=PARTICIPANT)
    assert rep.kind == OBJK_REPLIER
    assert isinstance(rep.body, bytes)
    assert rep.body.startswith(H("0F000000") + b"/confirm_reset\x00" + H("00"))
    assert decode_binary_object(OBJK_REPLIER, rep.body) == replier


def test_read_data_matches_observed() -> None:
    # [FS] section 6: 08 01 10 00 | req reader | 80 | 00 | 00 | 01 | FFFF 0000 0000 0000
    msg = encode_message(MessageHeader(0x81, 0x80, 3), [ReadData(0x10, ObjectId(0, 6))])
    assert msg[4:] == H("08011000 0010 0006 80 00 00 01 FFFF 0000 0000 0000")


def test_write_data_and_data_carry_raw_cdr() -> None:
    msg = encode_message(MessageHeader(0x81, 0x01, 0), [WriteData(0x0E, ObjectId(0, 5), b"\x01")])
    assert msg == H("81010000 07010500 000E 0005 01")
    data = encode_message(MessageHeader(0x81, 0x80, 0), [Data(0x0E, ObjectId(0, 6), b"\x01")])
    assert data[4:] == H("09010500 000E 0006 01")


def test_acknack_bitmap_is_big_endian_pair() -> None:
    # [XT] uxr_serialize_ACKNACK_Payload: u16 first, octet[2] bitmap, u8 stream.
    sub = encode_submessage(AckNack(5, 0x0102, 0x80))
    assert sub == H("0A010500 0500 0102 80")
    assert encode_submessage(Heartbeat(1, 3, 0x80)) == H("0B010500 0100 0300 80")


def test_timestamp_and_reply() -> None:
    # [FS] section 7.
    assert encode_submessage(Timestamp(Time(1, 2))) == H("0E010800 01000000 02000000")
    reply = TimestampReply(Time(1, 2), Time(3, 4), Time(5, 6))
    assert encode_submessage(reply)[:4] == H("0F011800")


def test_fragment_last_flag() -> None:
    assert encode_submessage(Fragment(b"ab", last=True))[:2] == H("0D03")
    assert encode_submessage(Fragment(b"ab"))[:2] == H("0D01")


def test_big_endian_submessage() -> None:
    sub = Status(0x000A, PARTICIPANT, 0x84)
    raw = encode_submessage(sub, little_endian=False)
    assert raw[1] & 0x01 == 0
    msg = H("81800000") + raw
    assert decode_message(msg)[1] == [sub]
    hb = encode_submessage(Heartbeat(0x0102, 0x0304, 0x80), little_endian=False)
    assert hb == H("0B000500 0102 0304 80")


def test_big_endian_create_blob_follows_the_submessage_flag() -> None:
    topic = TopicBinary("rt/x", "std_msgs::msg::dds_::Bool_")
    rep = ObjectRepresentation.binary(topic, parent=PARTICIPANT, little_endian=False)
    assert isinstance(rep.body, bytes) and rep.body[:4] == H("00000005")
    msg = encode_message(RELIABLE, [Create(1, TOPIC, rep)], little_endian=False)
    (got,) = decode_message(msg)[1]
    assert isinstance(got, Create)
    assert got.representation.decoded() == topic


def test_agent_pads_nothing_client_pads_to_four() -> None:
    subs: list[Submessage] = [Heartbeat(0, 0, 0x80), AckNack(0, 0, 0x80)]
    unpadded = encode_message(MessageHeader(0x81, 0, 0), subs)
    padded = encode_message(MessageHeader(0x81, 0, 0), subs, pad_end=True)
    assert len(padded) % 4 == 0 and len(unpadded) % 4 != 0
    assert decode_message(unpadded)[1] == decode_message(padded)[1] == subs
    # Pad bytes are not zeroed by eProsima: garbage in them must not matter.
    dirty = bytearray(padded)
    dirty[13:16] = b"\xaa\xbb\xcc"
    assert decode_message(bytes(dirty))[1] == subs


def test_non_binary_representations() -> None:
    xml = ObjectRepresentation(
        OBJK_PARTICIPANT, REPRESENTATION_AS_XML_STRING, "<dds/>", domain_id=3
    )
    ref = ObjectRepresentation(OBJK_TOPIC, REPRESENTATION_BY_REFERENCE, "t", parent=PARTICIPANT)
    for rep in (xml, ref):
        msg = encode_message(RELIABLE, [Create(20, ObjectId(1, rep.kind), rep)])
        assert decode_message(msg)[1][0] == Create(20, ObjectId(1, rep.kind), rep)
    bad = ObjectRepresentation(OBJK_PUBLISHER, REPRESENTATION_BY_REFERENCE, "p", parent=PARTICIPANT)
    with pytest.raises(CdrError, match="by reference"):
        encode_submessage(Create(1, PUBLISHER, bad))


def test_truncated_submessage_is_rejected() -> None:
    msg = encode_message(RELIABLE, [Status(1, PARTICIPANT)])
    with pytest.raises(MessageError, match="claims"):
        decode_message(msg[:-1])
    with pytest.raises(MessageError):
        decode_message(H("81800000 05010100 00"))  # STATUS needs 6 bytes
    with pytest.raises(MessageError, match="unknown submessage"):
        decode_message(H("81800000 63010000"))


# --- round trips -----------------------------------------------------------------------------

_u16 = st.integers(0, 0xFFFF)
_u8 = st.integers(0, 0xFF)
_oid = st.builds(ObjectId, st.integers(0, 0xFFF), st.integers(0, 0xF))
_text = st.text(max_size=20).filter(lambda s: "\x00" not in s)
_opt_text = st.none() | _text
_key = st.binary(min_size=4, max_size=4)
_time = st.builds(Time, st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1))
_props = st.none() | st.lists(st.tuples(_text, _text), max_size=3).map(tuple)
_qos = st.none() | st.builds(
    EndpointQos,
    _u16,
    st.none() | _u16,
    st.none() | st.integers(0, 2**32 - 1),
    st.none() | st.integers(0, 2**32 - 1),
    st.none() | st.binary(max_size=8),
)
_binaries = st.one_of(
    st.builds(ParticipantBinary, _opt_text, _opt_text),
    st.builds(TopicBinary, _text, _opt_text, _opt_text),
    st.builds(
        PublisherBinary,
        _opt_text,
        st.none()
        | st.builds(
            GroupQos, st.none() | st.lists(_text, max_size=3).map(tuple), st.none() | st.binary()
        ),
    ),
    st.builds(SubscriberBinary, _opt_text),
    st.builds(
        DataWriterBinary,
        _oid,
        _qos.filter(lambda q: q is not None),
        st.none() | st.integers(0, 2**64 - 1),
    ),
    st.builds(DataWriterBinary, _oid),
    st.builds(
        DataReaderBinary,
        _oid,
        _qos.filter(lambda q: q is not None),
        st.none() | st.integers(0, 2**64 - 1),
        _opt_text,
    ),
    st.builds(ReplierBinary, _text, _text, _text, _opt_text, _opt_text),
    st.builds(RequesterBinary, _text, _text, _text, _opt_text, _opt_text),
)


@st.composite
def _creates(draw: st.DrawFn) -> Create:
    obj = draw(_binaries)
    kind = obj.KIND
    if kind == OBJK_PARTICIPANT:
        rep = ObjectRepresentation.binary(obj, domain_id=draw(st.integers(-(2**15), 2**15 - 1)))
    else:
        rep = ObjectRepresentation.binary(obj, parent=draw(_oid))
    return Create(
        draw(_u16),
        ObjectId(draw(st.integers(0, 0xFFF)), kind),
        rep,
        draw(st.booleans()),
        draw(st.booleans()),
    )


_SUBMESSAGES = st.one_of(
    st.builds(CreateClient, _key, _u8, _u16, _props),
    _creates(),
    st.builds(GetInfo, _u16, _oid, st.integers(0, 2**32 - 1)),
    st.builds(Delete, _u16, _oid),
    st.builds(StatusAgent, _u8, _u8, properties=_props),
    st.builds(Status, _u16, _oid, _u8, _u8),
    st.builds(
        Info,
        _u16,
        _oid,
        _u8,
        _u8,
        st.none() | st.builds(AgentRepresentation, properties=_props),
        st.none()
        | st.builds(
            AgentActivity,
            st.integers(-(2**15), 2**15 - 1),
            st.lists(
                st.one_of(
                    st.builds(TransportLocator, st.just(0), st.binary(min_size=2, max_size=2), _u8),
                    st.builds(
                        TransportLocator, st.just(1), st.binary(min_size=4, max_size=4), _u16
                    ),
                    st.builds(
                        TransportLocator,
                        st.just(2),
                        st.binary(min_size=16, max_size=16),
                        st.integers(0, 2**32 - 1),
                    ),
                    st.builds(TransportLocator, st.just(3), _text),
                ),
                max_size=3,
            ).map(tuple),
        ),
    ),
    st.builds(WriteData, _u16, _oid, st.binary(max_size=64)),
    st.builds(
        ReadData,
        _u16,
        _oid,
        _u8,
        st.sampled_from([0, 2, 8]),
        _opt_text,
        st.none() | st.builds(DeliveryControl, _u16, _u16, _u16, _u16),
    ),
    st.builds(Data, _u16, _oid, st.binary(max_size=64)),
    st.builds(AckNack, _u16, _u16, _u8),
    st.builds(Heartbeat, _u16, _u16, _u8),
    st.just(Reset()),
    st.builds(Fragment, st.binary(max_size=64), st.booleans()),
    st.builds(Timestamp, _time),
    st.builds(TimestampReply, _time, _time, _time),
)


@settings(deadline=None, max_examples=400)
@given(
    st.lists(_SUBMESSAGES, max_size=5),
    st.booleans(),
    st.booleans(),
    st.sampled_from([MessageHeader(0x81, 0x80, 7), MessageHeader(0x05, 0x01, 65535, b"abcd")]),
)
def test_round_trip_every_submessage(
    subs: list[Submessage], little: bool, pad: bool, header: MessageHeader
) -> None:
    msg = encode_message(header, subs, little_endian=little, pad_end=pad)
    got_header, got = decode_message(msg)
    assert got_header == header
    assert got == subs


# --- fuzzing ---------------------------------------------------------------------------------


@settings(deadline=None, max_examples=500)
@given(st.binary(max_size=300))
def test_fuzz_decoder_raises_only_typed_errors(data: bytes) -> None:
    with contextlib.suppress(MessageError, CdrError):
        decode_message(data)


@settings(deadline=None, max_examples=300)
@given(st.lists(_SUBMESSAGES, min_size=1, max_size=3), st.data())
def test_fuzz_mutated_valid_messages(subs: list[Submessage], data: st.DataObject) -> None:
    msg = bytearray(encode_message(MessageHeader(0x81, 0x80, 1), subs))
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(msg) - 1))
        msg[pos] = data.draw(_u8)
    with contextlib.suppress(MessageError, CdrError):
        decode_message(bytes(msg))
