"""The companion's WebSocket side over a fake agent: publishes and samples cross it, and it
survives too many clients, oversized frames and a flood of garbage (127.0.0.1 only)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
from collections.abc import Callable, Iterator, Mapping
from typing import Any, cast

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from rig.companion.rosbridge import MAX_FRAME_BYTES
from rig.companion.server import Companion
from rig.uros.agent import BackgroundAgent, ServiceEntry, TopicEntry

DEADLINE_S = 30.0


class FakeAgent:
    """What Companion uses of a BackgroundAgent, with a board that has /cmd_vel and /range."""

    def __init__(self) -> None:
        self.published: list[tuple[str, dict[str, Any]]] = []
        self.listeners: list[Callable[[str, dict[str, Any]], None]] = []
        self.got_one = threading.Event()

    def topics(self) -> list[TopicEntry]:
        return [TopicEntry("/cmd_vel", "geometry_msgs/msg/Twist", "rt/cmd_vel", "x", 0, 1),
                TopicEntry("/emergency_stop_state", "std_msgs/msg/Bool", "rt/e", "x", 1, 0)]

    def services(self) -> list[ServiceEntry]:
        return []

    def publish(self, topic: str, value: Mapping[str, Any], timeout_s: float = 1.0) -> int:
        self.published.append((topic, dict(value)))
        self.got_one.set()
        return 1

    def call(self, service: str, request: Mapping[str, Any],
             timeout_s: float = 3.0) -> dict[str, Any]:
        raise AssertionError("no services here")

    def add_sample_listener(
        self, listener: Callable[[str, dict[str, Any]], None]
    ) -> Callable[[], None]:
        self.listeners.append(listener)
        return lambda: self.listeners.remove(listener)


@pytest.fixture
def served() -> Iterator[tuple[str, FakeAgent, Companion]]:
    agent = FakeAgent()
    companion = Companion(cast(BackgroundAgent, agent), "127.0.0.1", 0, max_clients=4)
    ready = threading.Event()
    holder: dict[str, Any] = {}

    def run() -> None:
        async def main() -> None:
            holder["loop"] = asyncio.get_running_loop()
            holder["stop"] = asyncio.Event()
            await companion.serve(holder["stop"], lambda url: ready.set())

        asyncio.run(main())

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(DEADLINE_S)
    try:
        yield companion.url, agent, companion
    finally:
        holder["loop"].call_soon_threadsafe(holder["stop"].set)
        thread.join(DEADLINE_S)


def client(url: str) -> ClientConnection:
    return connect(url, proxy=None, open_timeout=DEADLINE_S, legacy=True)


def roundtrip(ws: ClientConnection) -> dict[str, Any]:
    ws.send(json.dumps({"op": "call_service", "id": "q", "service": "/rosapi/nodes"}))
    reply: dict[str, Any] = json.loads(ws.recv(timeout=DEADLINE_S))
    return reply


def test_publish_reaches_the_agent_and_samples_reach_the_subscriber(
    served: tuple[str, FakeAgent, Companion]
) -> None:
    url, agent, _ = served
    with client(url) as ws:
        ws.send(json.dumps({"op": "subscribe", "topic": "/emergency_stop_state"}))
        ws.send(json.dumps({"op": "publish", "topic": "/cmd_vel", "msg": {"linear": {"x": 3}}}))
        assert agent.got_one.wait(DEADLINE_S)
        assert agent.published[0][1]["linear"] == {"x": 3.0, "y": 0.0, "z": 0.0}
        roundtrip(ws)  # the subscribe was handled before this answer
        for listener in agent.listeners:
            listener("/emergency_stop_state", {"data": True})
        assert json.loads(ws.recv(timeout=DEADLINE_S)) == {
            "op": "publish", "topic": "/emergency_stop_state", "msg": {"data": True}}


def test_a_client_over_the_limit_is_closed_and_the_others_are_served(
    served: tuple[str, FakeAgent, Companion]
) -> None:
    url, _, companion = served
    clients = [client(url) for _ in range(4)]
    try:
        for ws in clients:
            assert roundtrip(ws)["result"] is True
        extra = client(url)
        with pytest.raises(ConnectionClosed) as closed:
            extra.recv(timeout=DEADLINE_S)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013
        assert companion.refused_clients == 1
        assert roundtrip(clients[0])["result"] is True
    finally:
        for ws in clients:
            ws.close()


def test_oversized_frames_and_a_garbage_flood_change_nothing(
    served: tuple[str, FakeAgent, Companion]
) -> None:
    url, agent, companion = served
    with client(url) as ws:
        ws.send(json.dumps({"op": "publish", "topic": "/cmd_vel", "msg": {},
                            "pad": "x" * MAX_FRAME_BYTES}))
        status = json.loads(ws.recv(timeout=DEADLINE_S))
        assert status["op"] == "status" and "limit is" in status["msg"]
        for i in range(2000):
            ws.send("{garbage" if i % 2 else json.dumps({"op": "publish", "topic": "/cmd_vel",
                                                          "msg": {"linear": {"x": "fast"}}}))
        errors = []
        with contextlib.suppress(TimeoutError):  # read until the server has said all it will
            while True:
                errors.append(json.loads(ws.recv(timeout=5)))
        assert roundtrip(ws)["result"] is True
        assert all(e["op"] == "status" and e["level"] == "error" for e in errors)
        # what a client that does not read cannot take is dropped and counted, not queued
        (info,) = companion.clients_json()
        assert len(errors) + info["dropped"] == 2000
        assert agent.published == []
    with client(url) as ws:
        with pytest.raises(ConnectionClosed) as closed:
            ws.send("x" * (2 * MAX_FRAME_BYTES + 1))  # over the WebSocket layer's limit
            ws.recv(timeout=DEADLINE_S)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    with client(url) as ws:
        assert roundtrip(ws)["result"] is True


def test_a_slow_reader_loses_samples_and_statuses_never_its_replies() -> None:
    from rig.companion.rosbridge import RosbridgeClient, Send
    from rig.companion.server import MAX_OUTBOX, MAX_REPLY_BACKLOG, ClientInfo

    agent = FakeAgent()
    companion = Companion(cast(BackgroundAgent, agent), "127.0.0.1", 0)
    loop = asyncio.new_event_loop()
    companion._loop = loop
    try:
        info = ClientInfo("peer", 0.0, RosbridgeClient(companion.graph_view))
        samples = [Send(f"sample {i}", droppable=True) for i in range(MAX_OUTBOX + 44)]
        companion._carry_out(info, [*samples, Send("the service response")])
        queued = [info.outbox.get_nowait() for _ in range(info.outbox.qsize())]
        assert queued[-1] == "the service response"
        assert len(queued) == MAX_OUTBOX + 1 and info.dropped == 44
        # one that reads not even its replies is closed, not queued for without end
        replies = [Send(f"reply {i}") for i in range(2 * MAX_OUTBOX + MAX_REPLY_BACKLOG)]
        companion._carry_out(info, replies)
        assert info.closing
        assert info.outbox.qsize() == MAX_OUTBOX + MAX_REPLY_BACKLOG + 1  # + the close
    finally:
        loop.close()


def _take_publish(ws: ClientConnection, topic: str) -> dict[str, Any]:
    while True:
        got: dict[str, Any] = json.loads(ws.recv(timeout=DEADLINE_S))
        if got.get("op") == "publish" and got.get("topic") == topic:
            return got["msg"]  # type: ignore[no-any-return]


def test_connected_clients_are_published_latched_as_rosbridge_server_does(
    served: tuple[str, FakeAgent, Companion]
) -> None:
    url, _, _ = served
    with client(url) as watcher:
        ws_port = watcher.socket.getsockname()[1]
        watcher.send(json.dumps({"op": "subscribe", "topic": "/connected_clients"}))
        first = _take_publish(watcher, "/connected_clients")  # latched: at once
        assert [c["ip_address"] for c in first["clients"]] == [f"127.0.0.1:{ws_port}"]
        assert set(first["clients"][0]["connection_time"]) == {"sec", "nanosec"}
        watcher.send(json.dumps({"op": "subscribe", "topic": "/client_count"}))
        assert _take_publish(watcher, "/client_count") == {"data": 1}
        with client(url) as other:
            other_port = other.socket.getsockname()[1]
            assert _take_publish(watcher, "/client_count") == {"data": 2}
            both = _take_publish(watcher, "/connected_clients")
            assert {c["ip_address"] for c in both["clients"]} == {
                f"127.0.0.1:{ws_port}", f"127.0.0.1:{other_port}"}
        assert _take_publish(watcher, "/client_count") == {"data": 1}
        watcher.send(json.dumps({"op": "call_service", "id": "t", "service": "/rosapi/topics"}))
        reply = json.loads(watcher.recv(timeout=DEADLINE_S))
        while reply.get("op") != "service_response":
            reply = json.loads(watcher.recv(timeout=DEADLINE_S))
        topics = dict(zip(reply["values"]["topics"], reply["values"]["types"], strict=True))
        assert topics["/connected_clients"] == "rosbridge_msgs/msg/ConnectedClients"
        assert topics["/client_count"] == "std_msgs/msg/Int32"


def _summary_until(watch: Any, want: Callable[[str], bool]) -> str:
    import time

    deadline = time.monotonic() + DEADLINE_S
    while not want(got := watch.summary()):
        assert time.monotonic() < deadline, f"the console's rosbridge line stayed {got!r}"
        time.sleep(0.01)
    return got


def test_the_console_lists_the_companions_rosbridge_clients(
    served: tuple[str, FakeAgent, Companion]
) -> None:
    from rich.console import Console

    from rig.console.model import LinkView, View
    from rig.console.rosbridge_watch import RosbridgeWatch
    from rig.console.widgets.panels import LinksPanel

    url, _, _ = served
    watch = RosbridgeWatch(url).start()
    try:
        line = _summary_until(watch, lambda s: s.startswith("1 client:"))
        assert line.endswith("(this console)")
        with client(url) as browser:
            port = browser.socket.getsockname()[1]
            line = _summary_until(watch, lambda s: s.startswith("2 clients:"))
            assert f"127.0.0.1:{port}" in line and "(this console)" in line
            panel = LinksPanel(id="links", title="links")
            text = panel.render_view(View(links=LinkView(rosbridge=line)))
            console = Console(width=120, record=True)
            console.print(text)
            assert "rosbr 2 clients: " in console.export_text()
        _summary_until(watch, lambda s: s.startswith("1 client:"))
    finally:
        watch.stop()
