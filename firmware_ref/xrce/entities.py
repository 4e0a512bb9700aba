"""The CREATE payloads a micro-ROS node sends, built the way rmw_microxrcedds builds them.

Per-kind object-id counters from 0, binary representations filled like eProsima's
``create_entities_bin.c``; knows ROS names and types, nothing of sessions or the link.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from firmware_ref.xrce.messages import (
    OBJK_DATAREADER,
    OBJK_DATAWRITER,
    OBJK_PARTICIPANT,
    OBJK_PUBLISHER,
    OBJK_REPLIER,
    OBJK_REQUESTER,
    OBJK_SUBSCRIBER,
    OBJK_TOPIC,
    QOS_DURABILITY_TRANSIENT_LOCAL,
    QOS_HISTORY_KEEP_LAST,
    QOS_RELIABLE,
    DataReaderBinary,
    DataWriterBinary,
    EndpointQos,
    ObjectId,
    ObjectRepresentation,
    ParticipantBinary,
    PublisherBinary,
    ReplierBinary,
    RequesterBinary,
    SubscriberBinary,
    TopicBinary,
)
from firmware_ref.xrce.types import (
    MessageType,
    ServiceType,
    service_reply_topic,
    service_request_topic,
    topic_name,
)


@dataclass(frozen=True)
class Qos:
    """The uxrQoS_t micro-ROS passes: reliability, keep-last depth, durability."""

    reliable: bool = True
    depth: int = 10  # rmw_qos_profile_default
    transient_local: bool = False

    def endpoint(self) -> EndpointQos:
        flags = QOS_HISTORY_KEEP_LAST
        if self.reliable:
            flags |= QOS_RELIABLE
        if self.transient_local:
            flags |= QOS_DURABILITY_TRANSIENT_LOCAL
        return EndpointQos(flags, self.depth if self.depth else None)


RELIABLE = Qos()
BEST_EFFORT = Qos(reliable=False)  # rclc_publisher_init_best_effort: default profile, BE


@dataclass(frozen=True)
class Entity:
    object_id: ObjectId
    representation: ObjectRepresentation


@dataclass
class EntityFactory:
    """Hands out object ids per kind (0, 1, 2, ...) and the matching representations."""

    _next: dict[int, int] = field(default_factory=dict)

    def _id(self, kind: int) -> ObjectId:
        n = self._next.get(kind, 0)
        self._next[kind] = n + 1
        return ObjectId(n, kind)

    def participant(self, node_name: str, domain_id: int = 0) -> Entity:
        rep = ObjectRepresentation.binary(ParticipantBinary(name=node_name), domain_id=domain_id)
        return Entity(self._id(OBJK_PARTICIPANT), rep)

    def topic(self, participant: ObjectId, ros_topic: str, mt: MessageType) -> Entity:
        binary = TopicBinary(topic_name(ros_topic), type_name=mt.dds_type_name)
        return Entity(self._id(OBJK_TOPIC), ObjectRepresentation.binary(binary, parent=participant))

    def publisher(self, participant: ObjectId) -> Entity:
        rep = ObjectRepresentation.binary(PublisherBinary(), parent=participant)
        return Entity(self._id(OBJK_PUBLISHER), rep)

    def subscriber(self, participant: ObjectId) -> Entity:
        rep = ObjectRepresentation.binary(SubscriberBinary(), parent=participant)
        return Entity(self._id(OBJK_SUBSCRIBER), rep)

    def datawriter(self, publisher: ObjectId, topic: ObjectId, qos: Qos = RELIABLE) -> Entity:
        binary = DataWriterBinary(topic, qos.endpoint())
        rep = ObjectRepresentation.binary(binary, parent=publisher)
        return Entity(self._id(OBJK_DATAWRITER), rep)

    def datareader(self, subscriber: ObjectId, topic: ObjectId, qos: Qos = RELIABLE) -> Entity:
        binary = DataReaderBinary(topic, qos.endpoint())
        rep = ObjectRepresentation.binary(binary, parent=subscriber)
        return Entity(self._id(OBJK_DATAREADER), rep)

    def replier(self, participant: ObjectId, ros_service: str, st: ServiceType) -> Entity:
        binary = ReplierBinary(
            _absolute(ros_service),
            st.request.dds_type_name,
            st.response.dds_type_name,
            service_request_topic(ros_service),
            service_reply_topic(ros_service),
        )
        rep = ObjectRepresentation.binary(binary, parent=participant)
        return Entity(self._id(OBJK_REPLIER), rep)

    def requester(self, participant: ObjectId, ros_service: str, st: ServiceType) -> Entity:
        binary = RequesterBinary(
            _absolute(ros_service),
            st.request.dds_type_name,
            st.response.dds_type_name,
            service_request_topic(ros_service),
            service_reply_topic(ros_service),
        )
        rep = ObjectRepresentation.binary(binary, parent=participant)
        return Entity(self._id(OBJK_REQUESTER), rep)


def _absolute(name: str) -> str:
    return name if name.startswith("/") else "/" + name
