"""The CREATE payloads a micro-ROS node sends, against the fact sheet's observed bytes.

[FS] shared/reference/xrce-dds.md section 5 (observed with eProsima's client and agent);
[BIN] eProsima/Micro-XRCE-DDS-Client ``src/c/core/session/create_entities_bin.c`` (which
optionals are set: topic type name yes, reference no; endpoint depth only if non-zero).
"""

from __future__ import annotations

import pytest
from xrce_vectors import FS_DATAWRITER, FS_PARTICIPANT, FS_PUBLISHER, FS_TOPIC

from firmware_ref.xrce.entities import BEST_EFFORT, RELIABLE, EntityFactory, Qos
from firmware_ref.xrce.messages import (
    OBJK_DATAWRITER,
    OBJK_REPLIER,
    Create,
    MessageHeader,
    ObjectId,
    ReplierBinary,
    encode_message,
    iter_raw_submessages,
)
from firmware_ref.xrce.types import BOOL, TRIGGER

pytestmark = pytest.mark.req("NET-UROS")


def _payload(sub: Create) -> bytes:
    msg = encode_message(MessageHeader(0x81, 0x80, 0), [sub])
    return next(iter_raw_submessages(msg, 4)).payload


def test_factory_reproduces_the_observed_node() -> None:
    f = EntityFactory()
    participant = f.participant("esp32_node")
    topic = f.topic(participant.object_id, "/emergency_stop_state", BOOL)
    publisher = f.publisher(participant.object_id)
    writer = f.datawriter(publisher.object_id, topic.object_id, BEST_EFFORT)
    observed = [FS_PARTICIPANT, FS_TOPIC, FS_PUBLISHER, FS_DATAWRITER]
    for req, (entity, expected) in enumerate(
        zip([participant, topic, publisher, writer], observed, strict=True), start=10
    ):
        assert _payload(Create(req, entity.object_id, entity.representation)) == expected


def test_ids_count_per_kind() -> None:
    f = EntityFactory()
    p = f.participant("n").object_id
    pub = f.publisher(p).object_id
    t1, t2 = f.topic(p, "/a", BOOL).object_id, f.topic(p, "/b", BOOL).object_id
    w1 = f.datawriter(pub, t1).object_id
    w2 = f.datawriter(pub, t2).object_id
    assert (t1.id, t2.id, w1, w2) == (0, 1, ObjectId(0, OBJK_DATAWRITER), ObjectId(1, 5))


def test_qos_flags_and_depth() -> None:
    assert RELIABLE.endpoint().flags == 0x03 and RELIABLE.endpoint().history_depth == 10
    assert BEST_EFFORT.endpoint().flags == 0x02
    assert Qos(transient_local=True).endpoint().flags == 0x0B
    assert Qos(depth=0).endpoint().history_depth is None


def test_replier_names_follow_rmw_microxrcedds() -> None:
    f = EntityFactory()
    p = f.participant("n").object_id
    srv = f.replier(p, "confirm_reset", TRIGGER)
    assert srv.object_id.kind == OBJK_REPLIER
    assert srv.representation.decoded() == ReplierBinary(
        "/confirm_reset",
        "std_srvs::srv::dds_::Trigger_Request_",
        "std_srvs::srv::dds_::Trigger_Response_",
        "rq/confirm_resetRequest",
        "rr/confirm_resetReply",
    )
