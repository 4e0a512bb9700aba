"""The bench control API: the emulator's stand-in for the physical bench, as JSON lines.

Transport: TCP on loopback (address ``127.0.0.1:PORT`` in the ready line's ``control``).
Each request is one JSON object on one line, ``{"id": 1, "op": "estop", "args": {...}}``; each
reply is one line, ``{"id": 1, "ok": true, "result": ...}`` or ``{"id": 1, "ok": false,
"error": "..."}``. The codec is sans-I/O; the server knows nothing of the operations it
dispatches (see docs/bench-api.md for them).
"""

from __future__ import annotations

import json
import logging
import selectors
import socket
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 1
# A client that stops reading its replies is dropped after this long, not waited for.
SEND_TIMEOUT_S = 5.0
MAX_LINE_BYTES = 64 * 1024


class BenchApiError(Exception):
    """A request was malformed or an operation failed; the message goes back to the client."""


@dataclass(frozen=True)
class Request:
    id: int | str | None
    op: str
    args: dict[str, Any] = field(default_factory=dict)


def encode_request(req_id: int, op: str, args: Mapping[str, Any] | None = None) -> bytes:
    return (json.dumps({"id": req_id, "op": op, "args": dict(args or {})}) + "\n").encode()


def encode_reply(req_id: int | str | None, ok: bool, payload: Any) -> bytes:
    body: dict[str, Any] = {"id": req_id, "ok": ok}
    body["result" if ok else "error"] = payload
    return (json.dumps(body, default=str) + "\n").encode()


def parse_request(line: bytes) -> Request:
    try:
        obj = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BenchApiError(f"request is not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise BenchApiError("request must be a JSON object")
    op = obj.get("op")
    if not isinstance(op, str) or not op:
        raise BenchApiError('request needs an "op" string')
    args = obj.get("args", {})
    if not isinstance(args, dict):
        raise BenchApiError('"args" must be a JSON object')
    req_id = obj.get("id")
    if not isinstance(req_id, int | str | type(None)):
        raise BenchApiError('"id" must be a number or a string')
    return Request(req_id, op, args)


class LineBuffer:
    """Splits a byte stream into lines, refusing lines longer than ``MAX_LINE_BYTES``."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        lines: list[bytes] = []
        while (nl := self._buf.find(b"\n")) >= 0:
            lines.append(bytes(self._buf[:nl]))
            del self._buf[: nl + 1]
        if len(self._buf) > MAX_LINE_BYTES:
            self._buf.clear()
            raise BenchApiError(f"request line longer than {MAX_LINE_BYTES} bytes")
        return lines


Handler = Callable[[dict[str, Any]], Any]


class Dispatcher:
    """Maps operation names to handlers; turns every failure into an error reply."""

    def __init__(self, handlers: Mapping[str, Handler]) -> None:
        self.handlers = dict(handlers)

    def handle_line(self, line: bytes) -> bytes:
        if not line.strip():
            return b""
        try:
            req = parse_request(line)
        except BenchApiError as exc:
            return encode_reply(None, False, str(exc))
        handler = self.handlers.get(req.op)
        if handler is None:
            known = ", ".join(sorted(self.handlers))
            return encode_reply(req.id, False, f"unknown op {req.op!r}; known: {known}")
        try:
            return encode_reply(req.id, True, handler(req.args))
        except (BenchApiError, ValueError, KeyError, TypeError) as exc:
            return encode_reply(req.id, False, f"{req.op}: {exc}")
        except Exception as exc:  # the server thread must outlive any one operation
            log.exception("bench API op %s failed", req.op)
            return encode_reply(req.id, False, f"{req.op} failed: {type(exc).__name__}: {exc}")


class BenchApiServer:
    """Serves a :class:`Dispatcher` to any number of loopback clients on one thread."""

    def __init__(self, dispatcher: Dispatcher, host: str = "127.0.0.1", port: int = 0) -> None:
        self.dispatcher = dispatcher
        self._listener = socket.create_server((host, port))
        self._listener.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-api", daemon=True)

    @property
    def address(self) -> str:
        host, port = self._listener.getsockname()[:2]
        return f"{host}:{port}"

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for key in list(self._selector.get_map().values()):
            key.fileobj.close()  # type: ignore[union-attr]
        self._selector.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._selector.select(timeout=0.1):
                if key.data is None:
                    conn, _ = self._listener.accept()
                    conn.setblocking(False)
                    self._selector.register(conn, selectors.EVENT_READ, LineBuffer())
                else:
                    self._serve(key.fileobj, key.data)  # type: ignore[arg-type]

    def _serve(self, conn: socket.socket, lines: LineBuffer) -> None:
        try:
            data = conn.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._selector.unregister(conn)
            conn.close()
            return
        try:
            replies = [self.dispatcher.handle_line(line) for line in lines.feed(data)]
        except BenchApiError as exc:
            replies = [encode_reply(None, False, str(exc))]
        try:
            conn.settimeout(SEND_TIMEOUT_S)
            conn.sendall(b"".join(replies))
            conn.setblocking(False)
        except OSError:
            self._selector.unregister(conn)
            conn.close()


class BenchClient:
    """Blocking client for the bench API (the rig CLI, the pytest plugin, the console)."""

    def __init__(self, address: str, timeout_s: float = 30.0) -> None:
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise BenchApiError(f"bench control address {address!r} is not HOST:PORT")
        self.address = address
        self._sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        self._lines = LineBuffer()
        self._pending: list[bytes] = []
        self._next_id = 1
        self._lock = threading.Lock()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> BenchClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def call(self, op: str, **args: Any) -> Any:
        with self._lock:
            req_id = self._next_id
            self._next_id += 1
            self._sock.sendall(encode_request(req_id, op, args))
            while True:
                while not self._pending:
                    data = self._sock.recv(65536)
                    if not data:
                        raise BenchApiError("the emulator closed the bench control connection")
                    self._pending.extend(self._lines.feed(data))
                reply = json.loads(self._pending.pop(0))
                if reply.get("id") == req_id:
                    break
        if not reply.get("ok"):
            raise BenchApiError(str(reply.get("error")))
        return reply.get("result")
