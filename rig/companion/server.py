"""The companion's I/O: a rosbridge WebSocket server (the ``websockets`` package) in front of
the rig's micro-ROS agent on the board's UART.

Each connection gets a :class:`~rig.companion.rosbridge.RosbridgeClient` (the protocol); this
module only moves its frames, forwards the board's samples to it, and carries out its
publishes and service calls on the agent's thread pool. ``rig companion`` and ``rig emulate
--companion`` both run :class:`Companion`.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from firmware_ref.xrce.types import SERVICE_TYPES
from rig.companion.rosbridge import (
    BRIDGE_TOPICS,
    MAX_FRAME_BYTES,
    TOPIC_CLIENT_COUNT,
    TOPIC_CONNECTED_CLIENTS,
    Action,
    CallService,
    Close,
    GraphView,
    Publish,
    RosbridgeClient,
    Send,
)
from rig.errors import UserError
from rig.uros.agent import BackgroundAgent, SerialAgent, UrosError

log = logging.getLogger(__name__)

DEFAULT_PORT = 9090
MAX_CLIENTS = 16
# frames queued for one slow client before further samples and statuses to it are dropped
# (counted); service responses are still queued
MAX_OUTBOX = 256
# replies and statuses queued beyond that before a client that reads nothing is closed
MAX_REPLY_BACKLOG = 256
GRAPH_REFRESH_S = 0.25
TICK_S = 0.01


def _now_ms() -> float:
    return time.monotonic() * 1000.0


def _service_type(dds_request_type: str) -> str | None:
    for st in SERVICE_TYPES.values():
        if st.request.dds_type_name == dds_request_type:
            return st.ros_name
    return None


@dataclass
class ClientInfo:
    """One connected rosbridge client, as the console's links panel shows it."""

    peer: str
    connected_at: float
    protocol: RosbridgeClient
    # unbounded as a queue: _carry_out bounds it (samples beyond MAX_OUTBOX are dropped,
    # a client that reads not even its replies is closed)
    outbox: asyncio.Queue[str | bytes | None] = field(default_factory=asyncio.Queue)
    dropped: int = 0
    closing: bool = False
    latched: set[str] = field(default_factory=set)  # companion topics it has been given

    def to_json(self) -> dict[str, Any]:
        return {
            "peer": self.peer,
            "subscriptions": sorted(self.protocol.subscriptions),
            "advertised": sorted(self.protocol.advertised),
            "published": self.protocol.published,
            "received": self.protocol.received,
            "dropped": self.dropped,
        }


class Companion:
    """The rosbridge server over a running :class:`BackgroundAgent`."""

    def __init__(
        self,
        agent: BackgroundAgent,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        auth_secret: str | None = None,
        node_names: tuple[str, ...] = ("/esp32_node",),
        max_clients: int = MAX_CLIENTS,
    ) -> None:
        self.agent = agent
        self.host = host
        self.port = port
        self.auth_secret = auth_secret
        self.node_names = node_names
        self.max_clients = max_clients
        self.clients: list[ClientInfo] = []
        self.graph = GraphView(board_nodes=node_names)
        self.refused_clients = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        # one worker: publishes reach the board in the order the clients sent them
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="companion-agent")
        self._server: Server | None = None
        self.url = ""

    # -- graph -------------------------------------------------------------------------------
    def _refresh_graph(self) -> GraphView:
        topics = self.agent.topics()
        services = {}
        for s in self.agent.services():
            st = _service_type(s.request_type)
            if st is not None:
                services[s.name] = st
        return GraphView(
            board_topics={t.name: t.type for t in topics if t.publishers},
            board_inputs={t.name: t.type for t in topics if t.subscribers},
            services=services,
            board_nodes=self.node_names,
            bridge_topics=BRIDGE_TOPICS,
        )

    def graph_view(self) -> GraphView:
        return self.graph

    # -- serving -----------------------------------------------------------------------------
    async def serve(self, stop: asyncio.Event, on_ready: Callable[[str], None]) -> None:
        self._loop = asyncio.get_running_loop()
        remove = self.agent.add_sample_listener(self._sample_from_agent_thread)
        try:
            self.graph = await self._loop.run_in_executor(self._pool, self._refresh_graph)
            async with serve(self._handle, self.host, self.port, max_size=2 * MAX_FRAME_BYTES,
                             max_queue=64) as server:
                self._server = server
                sock = next(iter(server.sockets))
                port = sock.getsockname()[1]
                host = f"[{self.host}]" if ":" in self.host else self.host
                self.url = f"ws://{host}:{port}"
                on_ready(self.url)
                tasks = [asyncio.create_task(self._graph_loop(stop)),
                         asyncio.create_task(self._tick_loop(stop))]
                await stop.wait()
                for t in tasks:
                    t.cancel()
                for info in list(self.clients):
                    info.outbox.put_nowait(None)
                server.close()
        finally:
            remove()
            self._pool.shutdown(wait=False, cancel_futures=True)

    async def _graph_loop(self, stop: asyncio.Event) -> None:
        assert self._loop is not None
        while not stop.is_set():
            with contextlib.suppress(UrosError):
                self.graph = await self._loop.run_in_executor(self._pool, self._refresh_graph)
            await asyncio.sleep(GRAPH_REFRESH_S)

    async def _tick_loop(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            now = _now_ms()
            for info in list(self.clients):
                self._carry_out(info, info.protocol.tick(now))
            await asyncio.sleep(TICK_S)

    def _sample_from_agent_thread(self, topic: str, sample: dict[str, Any]) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._sample, topic, sample)

    def _sample(self, topic: str, sample: dict[str, Any]) -> None:
        now = _now_ms()
        for info in list(self.clients):
            self._carry_out(info, info.protocol.sample(topic, sample, now))

    async def _handle(self, ws: ServerConnection) -> None:
        if len(self.clients) >= self.max_clients:
            self.refused_clients += 1
            await ws.close(1013, f"at most {self.max_clients} rosbridge clients")
            return
        peer = ws.remote_address
        name = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        protocol = RosbridgeClient(self.graph_view, auth_secret=self.auth_secret,
                                   wall_s=time.time, name=name)
        info = ClientInfo(name, time.time(), protocol)
        self.clients.append(info)
        self._clients_changed()
        writer = asyncio.create_task(self._writer(ws, info))
        try:
            async for frame in ws:
                self._carry_out(info, protocol.receive(frame, _now_ms()))
                self._latch(info)
        except ConnectionClosed:
            pass
        finally:
            self.clients.remove(info)
            writer.cancel()
            self._clients_changed()

    # -- the companion's own topics (latched, as rosbridge_server's) --------------------------
    def _bridge_samples(self) -> dict[str, dict[str, Any]]:
        clients = [{"ip_address": c.peer,
                    "connection_time": {"sec": int(c.connected_at),
                                        "nanosec": int((c.connected_at % 1) * 1e9)}}
                   for c in self.clients]
        return {TOPIC_CLIENT_COUNT: {"data": len(clients)},
                TOPIC_CONNECTED_CLIENTS: {"clients": clients}}

    def _clients_changed(self) -> None:
        now = _now_ms()
        samples = self._bridge_samples()
        for info in list(self.clients):
            for topic, value in samples.items():
                if topic in info.protocol.subscriptions:
                    info.latched.add(topic)
                    self._carry_out(info, info.protocol.sample(topic, value, now))

    def _latch(self, info: ClientInfo) -> None:
        """A new subscriber to a companion topic gets its current value at once."""
        info.latched &= set(info.protocol.subscriptions)
        fresh = [t for t in BRIDGE_TOPICS if t in info.protocol.subscriptions
                 and t not in info.latched]
        if fresh:
            samples, now = self._bridge_samples(), _now_ms()
            for topic in fresh:
                info.latched.add(topic)
                self._carry_out(info, info.protocol.sample(topic, samples[topic], now))

    async def _writer(self, ws: ServerConnection, info: ClientInfo) -> None:
        with contextlib.suppress(ConnectionClosed):
            while True:
                data = await info.outbox.get()
                if data is None:
                    await ws.close(1001, "companion stopping")
                    return
                await ws.send(data)

    def _carry_out(self, info: ClientInfo, actions: list[Action]) -> None:
        assert self._loop is not None
        for action in actions:
            if isinstance(action, Send):
                queued = info.outbox.qsize()
                if action.droppable and queued >= MAX_OUTBOX:
                    info.dropped += 1  # a slow reader loses samples, never its replies
                elif queued >= MAX_OUTBOX + MAX_REPLY_BACKLOG:
                    info.dropped += 1
                    self._close_slow(info)
                else:
                    info.outbox.put_nowait(action.data)
            elif isinstance(action, Publish):
                published = self._loop.run_in_executor(self._pool, self._publish, action)
                published.add_done_callback(functools.partial(self._published, info))
            elif isinstance(action, CallService):
                called = self._loop.run_in_executor(self._pool, self._call, action)
                called.add_done_callback(functools.partial(self._called, info, action))
            elif isinstance(action, Close):
                info.outbox.put_nowait(None)

    def _close_slow(self, info: ClientInfo) -> None:
        if not info.closing:
            info.closing = True
            log.warning("rosbridge client %s reads nothing (%d frames queued): closed",
                        info.peer, info.outbox.qsize())
            info.outbox.put_nowait(None)

    def _publish(self, action: Publish) -> str | None:
        try:
            self.agent.publish(action.topic, action.value)
        except UrosError as exc:
            return str(exc)
        return None

    def _published(self, info: ClientInfo, fut: asyncio.Future[str | None]) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        error: str | None = (f"{type(exc).__name__} in the agent" if exc is not None
                             else fut.result())
        if exc is not None:
            log.error("publish to %s failed in the agent: %s", info.peer, type(exc).__name__)
        if error is not None:
            self._carry_out(info, info.protocol._status("error", f"publish: {error}", None))

    def _call(self, action: CallService) -> tuple[dict[str, Any] | None, str | None]:
        try:
            return self.agent.call(action.service, action.args), None
        except UrosError as exc:
            return None, str(exc)

    def _called(self, info: ClientInfo, action: CallService,
                fut: asyncio.Future[tuple[dict[str, Any] | None, str | None]]) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        values: dict[str, Any] | None = None
        error: str | None = f"{type(exc).__name__} in the agent"
        if exc is not None:  # the client still gets an answer, never silence
            log.error("call of %s failed in the agent: %s", action.service, type(exc).__name__)
        else:
            values, error = fut.result()
        self._carry_out(info, info.protocol.service_result(action.token, values, error))

    def clients_json(self) -> list[dict[str, Any]]:
        return [c.to_json() for c in list(self.clients)]


class CompanionThread:
    """A :class:`Companion` on its own event loop thread, with its own agent on ``uart``:
    what ``rig emulate --companion`` and the tests run beside an emulated board."""

    def __init__(self, uart: str, baud: int, host: str = "127.0.0.1", port: int = 0,
                 *, auth_secret: str | None = None,
                 node_names: tuple[str, ...] = ("/esp32_node",)) -> None:
        self.background = BackgroundAgent(SerialAgent(uart, baud))
        self.companion = Companion(self.background, host, port, auth_secret=auth_secret,
                                   node_names=node_names)
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="companion", daemon=True)

    def start(self, timeout_s: float = 30.0) -> str:
        self.background.start()
        self._thread.start()
        if not self._ready.wait(timeout_s) or self.error is not None:
            self.stop()
            raise UserError(f"the companion did not start: {self.error or 'timed out'}")
        return self.companion.url

    def _run(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            await self.companion.serve(self._stop, lambda url: self._ready.set())

        try:
            asyncio.run(main())
        except BaseException as exc:  # reported by start() or kept for the owner
            self.error = exc
            self._ready.set()

    def stop(self) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        self._thread.join(5)
        self.background.stop()
