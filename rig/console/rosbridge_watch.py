"""Who is connected to a companion's rosbridge, for the console's links panel.

A plain rosbridge client on its own thread: it subscribes to ``/connected_clients`` (the
companion publishes it latched, as rosbridge_server does) and keeps the newest list; it
reconnects when the companion goes away. Nothing here can move the robot: it only
subscribes."""

from __future__ import annotations

import json
import threading
from typing import Any

from websockets.exceptions import WebSocketException
from websockets.sync.client import ClientConnection, connect

RECONNECT_S = 2.0
OPEN_TIMEOUT_S = 5.0


class RosbridgeWatch:
    def __init__(self, url: str) -> None:
        self.url = url
        self._lock = threading.Lock()
        self._clients: list[str] | None = None
        self._own = ""
        self._error = "connecting"
        self._stop = threading.Event()
        self._ws: ClientConnection | None = None
        self._thread = threading.Thread(target=self._run, name="rosbridge-watch", daemon=True)

    def start(self) -> RosbridgeWatch:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        ws = self._ws
        if ws is not None:
            ws.close()
        self._thread.join(OPEN_TIMEOUT_S + 1)

    def summary(self) -> str:
        """One line: ``2 clients: 127.0.0.1:40112 (this console), 127.0.0.1:40120``."""
        with self._lock:
            if self._clients is None:
                return f"{self.url}: {self._error}"
            names = [f"{c} (this console)" if c == self._own else c for c in self._clients]
            count = len(names)
        return f"{count} client{'s' if count != 1 else ''}: {', '.join(names)}"

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with connect(self.url, open_timeout=OPEN_TIMEOUT_S, proxy=None) as ws:
                    self._ws = ws
                    host, port = ws.socket.getsockname()[:2]
                    own = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
                    with self._lock:
                        self._own = own
                    ws.send(json.dumps({"op": "subscribe", "id": "console",
                                        "topic": "/connected_clients",
                                        "type": "rosbridge_msgs/msg/ConnectedClients"}))
                    for frame in ws:
                        self._take(frame)
                    self._lost("the companion closed the connection")
            except (OSError, WebSocketException, TimeoutError) as exc:
                self._lost(f"unreachable ({type(exc).__name__})")
            finally:
                self._ws = None
            self._stop.wait(RECONNECT_S)

    def _lost(self, why: str) -> None:
        with self._lock:
            self._clients, self._error = None, why

    def _take(self, frame: str | bytes) -> None:
        try:
            msg: Any = json.loads(frame)
            if msg.get("op") != "publish" or msg.get("topic") != "/connected_clients":
                return
            clients = [str(c["ip_address"]) for c in msg["msg"]["clients"]]
        except (ValueError, KeyError, TypeError, AttributeError):
            return  # not what a companion sends: ignored, the last good list stays
        with self._lock:
            self._clients = clients
