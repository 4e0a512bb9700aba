"""The sans-I/O rosbridge core: ops, ids, limits, bad input, throttling, fragments, auth."""

from __future__ import annotations

import json
import math
from typing import Any

import cbor2
import pytest

from rig.companion.rosbridge import (
    MAX_FRAME_BYTES,
    MAX_SUBSCRIPTIONS,
    CallService,
    Close,
    GraphView,
    Publish,
    RosbridgeClient,
    Send,
    auth_mac,
)

GRAPH = GraphView(
    board_topics={
        "/ultrasonic/front": "sensor_msgs/msg/Range",
        "/emergency_stop_state": "std_msgs/msg/Bool",
        "/odom": "nav_msgs/msg/Odometry",
    },
    board_inputs={"/cmd_vel": "geometry_msgs/msg/Twist"},
    services={"/safety/reset": "std_srvs/srv/Trigger",
              "/safety/set_speed_limit": "robot_interfaces/srv/SetSpeedLimit"},
    board_nodes=("/esp32_node",),
)


def client(**kw: Any) -> RosbridgeClient:
    c = RosbridgeClient(lambda: GRAPH, **kw)
    return c


def send(c: RosbridgeClient, msg: Any, now: float = 0.0) -> list[Any]:
    return c.receive(json.dumps(msg), now)


def frames(actions: list[Any]) -> list[dict[str, Any]]:
    out = []
    for a in actions:
        assert isinstance(a, Send)
        out.append(json.loads(a.data) if isinstance(a.data, str) else cbor2.loads(a.data))
    return out


def status(actions: list[Any]) -> str:
    (f,) = frames(actions)
    assert f["op"] == "status" and f["level"] == "error"
    return str(f["msg"])


def test_publish_fills_defaults_and_checks_the_type() -> None:
    c = client()
    (p,) = send(c, {"op": "publish", "topic": "/cmd_vel", "msg": {"linear": {"x": 3}}})
    assert isinstance(p, Publish)
    assert p.value == {"linear": {"x": 3.0, "y": 0.0, "z": 0.0},
                       "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}


@pytest.mark.parametrize(
    ("msg", "words"),
    [
        ({"linear": {"x": "fast"}}, "msg.linear.x: expected a number"),
        ({"linear": {"x": None}}, "msg.linear.x: expected a number, got null"),
        ({"linear": {"w": 1}}, "has no field w"),
        ({"linear": 5}, "expected an object"),
        ({"linear": {"x": True}}, "expected a number"),
        ({"linear": {"x": 1e400}}, "not a finite number"),
    ],
)
def test_a_message_that_does_not_fit_its_type_never_reaches_the_board(
    msg: dict[str, Any], words: str
) -> None:
    c = client()
    raw = json.dumps({"op": "publish", "id": "p1", "topic": "/cmd_vel", "msg": msg})
    actions = c.receive(raw, 0)
    assert not any(isinstance(a, Publish) for a in actions)
    assert words in status(actions)
    assert frames(actions)[0]["id"] == "p1"


@pytest.mark.parametrize(
    ("raw", "words"),
    [
        ("{not json", "malformed JSON"),
        ("[1, 2]", "a rosbridge message is a JSON object"),
        ('{"id": "x"}', "message without an op"),
        ('{"op": "teleport"}', "unknown op 'teleport'"),
        ('{"op": "publish", "topic": "/odom", "msg": {}}', "does not subscribe to /odom"),
        ('{"op": "subscribe", "topic": "/nope"}', "/nope is not published by the board"),
        ('{"op": "subscribe", "topic": "/odom", "type": "std_msgs/msg/Bool"}', "is a nav_msgs"),
        ('{"op": "subscribe", "topic": "/x", "type": "pkg/msg/Nope"}', "unknown type"),
        ('{"op": "call_service", "service": "/nope"}', "not offered by the board"),
        ('{"op": "set_level", "level": "loud"}', "level must be one of"),
        ('{"op": "subscribe", "topic": "/odom", "compression": "png"}', "is not offered"),
        ('{"op": "subscribe", "topic": "/odom", "throttle_rate": -1}', "throttle_rate"),
        ('{"op": "advertise_service", "service": "/s", "type": "std_srvs/srv/Trigger"}',
         "the board calls no services"),
        ("[" * 100_000, "malformed JSON"),
    ],
)
def test_bad_input_gets_a_status_naming_the_problem(raw: str, words: str) -> None:
    actions = client().receive(raw, 0)
    assert words in status(actions)


def test_a_huge_frame_is_refused_unread() -> None:
    pad = "x" * MAX_FRAME_BYTES
    big = json.dumps({"op": "publish", "topic": "/cmd_vel", "msg": {}, "pad": pad})
    assert "limit is" in status(client().receive(big, 0))
    assert "binary frame" in status(client().receive(b"\xff\xfe", 0))


def test_thousands_of_subscriptions_stop_at_the_limit() -> None:
    c = client()
    errors = 0
    for i in range(2000):
        actions = send(c, {"op": "subscribe", "topic": f"/t{i}", "type": "std_msgs/msg/Bool"})
        errors += bool(actions)
    assert len(c.subscriptions) == MAX_SUBSCRIPTIONS
    assert errors == 2000 - MAX_SUBSCRIPTIONS


def test_subscribe_sample_unsubscribe_with_nonfinite_as_null() -> None:
    c = client()
    assert send(c, {"op": "subscribe", "id": "s1", "topic": "/ultrasonic/front"}) == []
    (f,) = frames(c.sample("/ultrasonic/front", {"range": math.inf, "min_range": 0.02}, 0))
    assert f == {"op": "publish", "topic": "/ultrasonic/front",
                 "msg": {"range": None, "min_range": 0.02}}
    assert c.sample("/odom", {"x": 1}, 0) == []
    assert send(c, {"op": "unsubscribe", "id": "s1", "topic": "/ultrasonic/front"}) == []
    assert c.sample("/ultrasonic/front", {"range": 1.0}, 0) == []


def test_cbor_keeps_infinity() -> None:
    c = client()
    send(c, {"op": "subscribe", "topic": "/ultrasonic/front", "compression": "cbor"})
    (a,) = c.sample("/ultrasonic/front", {"range": math.inf}, 0)
    assert isinstance(a, Send) and isinstance(a.data, bytes)
    assert cbor2.loads(a.data)["msg"]["range"] == math.inf


def test_throttle_rate_sends_at_most_one_per_period_and_the_queue_keeps_the_newest() -> None:
    c = client()
    send(c, {"op": "subscribe", "topic": "/emergency_stop_state", "throttle_rate": 100,
             "queue_length": 1})
    assert len(c.sample("/emergency_stop_state", {"data": False}, 0)) == 1
    assert c.sample("/emergency_stop_state", {"data": True}, 10) == []
    assert c.sample("/emergency_stop_state", {"data": False}, 20) == []
    assert c.tick(50) == []
    (f,) = frames(c.tick(100))
    assert f["msg"] == {"data": False}  # queue_length 1: only the newest was kept
    assert c.tick(300) == []


def test_outgoing_fragments_reassemble_to_the_message() -> None:
    c = client()
    send(c, {"op": "subscribe", "topic": "/odom", "fragment_size": 50})
    sample = {"child_frame_id": "base_link", "pose": {"covariance": [0.0] * 36}}
    parts = frames(c.sample("/odom", sample, 0))
    assert len(parts) > 2 and all(p["op"] == "fragment" for p in parts)
    assert [p["num"] for p in parts] == list(range(parts[0]["total"]))
    whole = json.loads("".join(p["data"] for p in parts))
    assert whole == {"op": "publish", "topic": "/odom", "msg": sample}


def test_incoming_fragments_are_reassembled_in_any_order() -> None:
    text = json.dumps({"op": "publish", "topic": "/cmd_vel", "msg": {"angular": {"z": 0.5}}})
    chunks = [text[i:i + 10] for i in range(0, len(text), 10)]
    c = client()
    out: list[Any] = []
    for num in reversed(range(len(chunks))):
        out += send(c, {"op": "fragment", "id": "f", "data": chunks[num], "num": num,
                        "total": len(chunks)})
    (p,) = out
    assert isinstance(p, Publish) and p.value["angular"]["z"] == 0.5


def test_fragment_chains_are_bounded() -> None:
    c = client()
    for i in range(4):
        assert send(c, {"op": "fragment", "id": f"f{i}", "data": "{", "num": 0, "total": 2}) == []
    assert "fragmented messages at once" in status(
        send(c, {"op": "fragment", "id": "f9", "data": "{", "num": 0, "total": 2}))
    assert "total" in status(send(c, {"op": "fragment", "id": "f0", "data": "x", "num": 0,
                                      "total": 3}))


def test_service_call_echoes_the_id_and_reports_failure() -> None:
    c = client()
    (call,) = send(c, {"op": "call_service", "id": "c1", "service": "/safety/set_speed_limit",
                       "args": {"limit_mps": 0.5}})
    assert isinstance(call, CallService) and call.args == {"limit_mps": 0.5}
    (f,) = frames(c.service_result(call.token, {"success": True, "message": "0.5"}))
    assert f == {"op": "service_response", "service": "/safety/set_speed_limit", "id": "c1",
                 "values": {"success": True, "message": "0.5"}, "result": True}
    (call2,) = send(c, {"op": "call_service", "id": "c2", "service": "/safety/reset"})
    (f2,) = frames(c.service_result(call2.token, None, "no reply from /safety/reset"))
    assert f2["result"] is False and f2["values"] == "no reply from /safety/reset"
    assert "limit_mps: expected a number" in status(send(
        c, {"op": "call_service", "service": "/safety/set_speed_limit",
            "args": {"limit_mps": "x"}}))


def test_rosapi_answers_what_roslib_clients_ask() -> None:
    c = client()

    def rosapi(service: str, args: dict[str, Any] | None = None) -> Any:
        (f,) = frames(send(c, {"op": "call_service", "id": "r", "service": service,
                               "args": args or {}}))
        assert f["result"] is True and f["id"] == "r"
        return f["values"]

    topics = rosapi("/rosapi/topics")
    assert "/cmd_vel" in topics["topics"]
    i = topics["topics"].index("/cmd_vel")
    assert topics["types"][i] == "geometry_msgs/msg/Twist"
    assert rosapi("/rosapi/topic_type", {"topic": "/odom"}) == {"type": "nav_msgs/msg/Odometry"}
    assert "/safety/reset" in rosapi("/rosapi/services")["services"]
    assert rosapi("/rosapi/service_type", {"service": "/safety/reset"}) == {
        "type": "std_srvs/srv/Trigger"}
    assert "/esp32_node" in rosapi("/rosapi/nodes")["nodes"]
    assert rosapi("/rosapi/topics_for_type", {"type": "std_msgs/Bool"}) == {
        "topics": ["/emergency_stop_state"]}
    details = rosapi("/rosapi/message_details", {"type": "geometry_msgs/msg/Twist"})
    assert details["typedefs"][0]["fieldnames"] == ["linear", "angular"]
    assert details["typedefs"][1]["type"] == "geometry_msgs/msg/Vector3"


def test_set_level_filters_statuses() -> None:
    c = client()
    assert send(c, {"op": "unsubscribe", "topic": "/odom"}) == []  # a warning under "error"
    send(c, {"op": "set_level", "level": "warning"})
    (f,) = frames(send(c, {"op": "unsubscribe", "topic": "/odom"}))
    assert f["level"] == "warning"
    send(c, {"op": "set_level", "level": "none"})
    assert send(c, {"op": "teleport"}) == []


def authenticated(c: RosbridgeClient) -> bool:
    return c.authenticated


def test_auth_is_required_when_a_secret_is_set() -> None:
    c = client(auth_secret="s3cret", wall_s=lambda: 1000.0)
    assert "authenticate first" in status(send(c, {"op": "publish", "topic": "/cmd_vel",
                                                   "msg": {}}))
    good = {"op": "auth", "client": "10.0.0.2", "dest": "10.0.0.1", "rand": "r", "t": 990,
            "level": "user", "end": 2000}
    (closed,) = send(c, {**good, "mac": "0" * 128})
    assert isinstance(closed, Close) and "wrong MAC" in closed.reason
    assert not c.authenticated
    mac = auth_mac("s3cret", "10.0.0.2", "10.0.0.1", "r", 990, "user", 2000)
    (expired,) = send(client(auth_secret="s3cret", wall_s=lambda: 3000.0), {**good, "mac": mac})
    assert isinstance(expired, Close)
    assert send(c, {**good, "mac": mac}) == []
    assert authenticated(c)
    (p,) = send(c, {"op": "publish", "topic": "/cmd_vel", "msg": {}})
    assert isinstance(p, Publish)


def test_without_a_secret_anyone_publishes() -> None:
    (p,) = send(client(), {"op": "publish", "topic": "/cmd_vel", "msg": {}})
    assert isinstance(p, Publish)
