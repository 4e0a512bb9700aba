"""The bench control API: the emulator's stand-in for the physical bench, as JSON lines.

Transport: TCP on loopback (address ``127.0.0.1:PORT`` in the ready line's ``control``).
Each request is one JSON object on one line, ``{"id": 1, "op": "estop", "args": {...}}``; each
reply is one line, ``{"id": 1, "ok": true, "result": ...}`` or ``{"id": 1, "ok": false,
"error": "..."}``. The codec is sans-I/O; the server knows nothing of the operations it
dispatches (see docs/bench-api.md for them).

Server threads: one selector thread owns every socket (accept, non-blocking recv and send,
one output buffer per client); each client's requests run in order on a worker pool, so a
client whose operation waits (``wait_state``, a long ``advance``) or who never reads its
replies holds up nobody else.
"""

from __future__ import annotations

import contextlib
import json
import logging
import selectors
import socket
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from rig.accept import GuardedListener

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 1
MAX_LINE_BYTES = 64 * 1024
# Connections served at once; one more gets a refusal line and is closed.
MAX_CLIENTS = 32
# Replies a client has not read yet; past this it is dropped rather than waited for.
MAX_OUTPUT_BYTES = 2 * 1024 * 1024
# Requests read ahead of the one running; past this the server stops reading that client.
MAX_QUEUED_LINES = 64
# Replies (events lists...) can be far longer than a request line.
MAX_REPLY_LINE_BYTES = 64 * 1024 * 1024
_SELECT_S = 0.1
_WORKER_LINGER_S = 2.0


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
    """The request on one line; any malformed line raises :class:`BenchApiError`, nothing else.

    ``json`` can also fail with RecursionError (deep nesting) and ValueError (an integer past
    Python's int-conversion digit limit): both are bad input like any other.
    """
    try:
        obj = json.loads(line)
    except RecursionError:
        raise BenchApiError("request is not JSON: nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise BenchApiError(f"request is not JSON: {str(exc)[:200]}") from None
    if not isinstance(obj, dict):
        raise BenchApiError("request must be a JSON object")
    op = obj.get("op")
    if not isinstance(op, str) or not op:
        raise BenchApiError('request needs an "op" string')
    args = obj.get("args", {})
    if not isinstance(args, dict):
        raise BenchApiError('"args" must be a JSON object')
    req_id = obj.get("id")
    if not isinstance(req_id, int | str | type(None)) or isinstance(req_id, bool):
        raise BenchApiError('"id" must be a number or a string')
    return Request(req_id, op, args)


class LineTooLong(BenchApiError):
    """A line passed the limit; it is discarded through its newline, never executed."""


class LineBuffer:
    """Splits a byte stream into lines. A line longer than ``limit`` is discarded whole, up
    to and including its newline however much later that comes, and stands in the output as
    one :class:`LineTooLong`; what follows the newline is read normally."""

    def __init__(self, limit: int = MAX_LINE_BYTES) -> None:
        self._buf = bytearray()
        self._limit = limit
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes | LineTooLong]:
        out: list[bytes | LineTooLong] = []
        pos, end = 0, len(data)
        while pos < end:
            nl = data.find(b"\n", pos)
            if self._discarding:
                if nl < 0:
                    return out
                self._discarding = False
                pos = nl + 1
                continue
            if nl < 0:
                if len(self._buf) + end - pos > self._limit:
                    self._buf.clear()
                    self._discarding = True
                    out.append(self._too_long())
                else:
                    self._buf += data[pos:]
                return out
            if len(self._buf) + nl - pos > self._limit:
                out.append(self._too_long())
            else:
                out.append(bytes(self._buf) + data[pos:nl])
            self._buf.clear()
            pos = nl + 1
        return out

    def _too_long(self) -> LineTooLong:
        return LineTooLong(
            f"request line longer than {self._limit} bytes: discarded through its newline"
        )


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
            return encode_reply(req.id, False, f"unknown op {req.op[:100]!r}; known: {known}")
        try:
            return encode_reply(req.id, True, handler(req.args))
        except (BenchApiError, ValueError, KeyError, TypeError) as exc:
            return encode_reply(req.id, False, f"{req.op}: {exc}")
        except Exception as exc:  # the server must outlive any one operation
            log.exception("bench API op %s failed", req.op)
            return encode_reply(req.id, False, f"{req.op} failed: {type(exc).__name__}: {exc}")


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    lines: LineBuffer = field(default_factory=LineBuffer)
    queued: deque[bytes | LineTooLong] = field(default_factory=deque)
    out: bytearray = field(default_factory=bytearray)
    busy: bool = False  # a worker thread is running this client's requests
    closed: bool = False
    eof: bool = False  # the client sent all it will: answer what it asked, then close
    events: int = selectors.EVENT_READ  # what the selector watches (0: not registered)


class BenchApiServer:
    """Serves a :class:`Dispatcher` to up to :data:`MAX_CLIENTS` loopback clients."""

    def __init__(self, dispatcher: Dispatcher, host: str = "127.0.0.1", port: int = 0) -> None:
        self.dispatcher = dispatcher
        sock = socket.create_server((host, port))
        sock.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._listener = GuardedListener(sock, self._selector, None, name="bench API")
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._clients: dict[socket.socket, _Client] = {}
        # guards every _Client's queued/out/busy/closed between the selector and the workers
        self._mutex = threading.Lock()
        # a worker with nothing queued waits a little for its client's next request (one
        # thread per busy client, not one per request)
        self._more = threading.Condition(self._mutex)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-api", daemon=True)
        self.refused = 0  # connections turned away over MAX_CLIENTS
        self.dropped_slow = 0  # clients dropped for not reading their replies
        self.internal_errors = 0

    @property
    def address(self) -> str:
        host, port = self._listener.sock.getsockname()[:2]
        return f"{host}:{port}"

    @property
    def client_count(self) -> int:
        return len(self._clients)

    @property
    def accept_exhausted(self) -> int:
        """accept() calls that found no file descriptor free (the listener backed off)."""
        return self._listener.exhausted

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread.is_alive():
            self._thread.join(5)
        with self._mutex:
            for client in self._clients.values():
                client.closed = True
            self._more.notify_all()
        for client in list(self._clients.values()):
            client.sock.close()
        self._clients.clear()
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        self._selector.close()

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")

    # -- the selector thread -----------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._iteration()
            except Exception:  # one bad client or a kernel hiccup must not end the API
                self.internal_errors += 1
                log.exception("bench API: internal error #%d", self.internal_errors)

    def _iteration(self) -> None:
        self._listener.tick()
        for key, mask in self._selector.select(self._listener.timeout(_SELECT_S)):
            if key.data is None:
                self._accept()
            elif key.data == "wake":
                with contextlib.suppress(OSError):
                    self._wake_r.recv(4096)
            else:
                client: _Client = key.data
                if mask & selectors.EVENT_READ:
                    self._readable(client)
        for client in list(self._clients.values()):
            self._flush(client)

    def _accept(self) -> None:
        conn = self._listener.accept()
        if conn is None:
            return
        if len(self._clients) >= MAX_CLIENTS:
            self.refused += 1
            with contextlib.suppress(OSError):
                conn.setblocking(False)
                conn.send(encode_reply(
                    None, False,
                    f"too many bench API connections (at most {MAX_CLIENTS}); close one and "
                    "retry",
                ))
            conn.close()
            return
        conn.setblocking(False)
        client = _Client(conn)
        self._clients[conn] = client
        self._selector.register(conn, selectors.EVENT_READ, client)

    def _drop(self, client: _Client) -> None:
        with self._mutex:
            client.closed = True
            client.queued.clear()
            client.out.clear()
            self._more.notify_all()
        if self._clients.pop(client.sock, None) is not None and client.events:
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(client.sock)
        client.events = 0
        client.sock.close()

    def _readable(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            with self._mutex:
                client.eof = True  # a half-close: its requests still get their replies
                self._more.notify_all()
            return
        items = client.lines.feed(data)
        if not items:
            return
        with self._mutex:
            client.queued.extend(items)
            self._more.notify_all()
        self._start_worker(client)

    def _start_worker(self, client: _Client) -> None:
        """Run the client's queued requests unless a worker already does (or its unread
        replies are over the bound: it resumes when they drain)."""
        with self._mutex:
            start = (
                not client.busy
                and not client.closed
                and bool(client.queued)
                and len(client.out) <= MAX_OUTPUT_BYTES
            )
            if start:
                client.busy = True
        if start:
            threading.Thread(target=self._work, args=(client,), name="bench-op",
                             daemon=True).start()

    def _flush(self, client: _Client) -> None:
        """Send what the socket takes now; drop a client that let too much pile up; watch
        for reading only while its backlog is short (backpressure, not buffering)."""
        if client.closed:
            return
        with self._mutex:
            pending = bytes(client.out)
            backlog = len(client.queued)
            idle = not client.busy and not backlog
        if client.eof and idle and not pending:
            self._drop(client)
            return
        sent = 0
        if pending:
            try:
                sent = client.sock.send(pending)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._drop(client)
                return
            with self._mutex:
                del client.out[:sent]
        if len(pending) - sent > MAX_OUTPUT_BYTES:
            self.dropped_slow += 1
            log.warning("bench API: dropped a client that does not read its replies")
            self._drop(client)
            return
        if sent:
            self._start_worker(client)  # it may have paused on a full output buffer
        reading = backlog < MAX_QUEUED_LINES and not client.eof
        want = (selectors.EVENT_READ if reading else 0) | (
            selectors.EVENT_WRITE if len(pending) > sent else 0
        )
        if want == client.events:
            return
        if client.events == 0:
            self._selector.register(client.sock, want, client)
        elif want == 0:
            self._selector.unregister(client.sock)
        else:
            self._selector.modify(client.sock, want, client)
        client.events = want

    # -- the workers ---------------------------------------------------------------------------
    def _deliver(self, client: _Client, reply: bytes) -> bool:
        """Queue a reply; with nothing queued before it, send at once (non-blocking, saving
        the hop through the selector thread). True if the selector must send the rest."""
        with self._mutex:
            if client.closed:
                return False
            if client.out:
                client.out += reply
                return True
            try:
                sent = client.sock.send(reply)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                return True  # the selector sees the dead socket and drops the client
            client.out += reply[sent:]
            return sent < len(reply)

    def _work(self, client: _Client) -> None:
        """Run this client's queued requests in order, until none is left (its own thread, so
        an operation that waits holds up no other client)."""
        try:
            while True:
                with self._mutex:
                    if not (client.queued or client.closed or client.eof or self._stop.is_set()):
                        self._more.wait_for(
                            lambda: bool(client.queued) or client.closed or client.eof,
                            _WORKER_LINGER_S,
                        )
                    if client.closed or not client.queued or len(client.out) > MAX_OUTPUT_BYTES:
                        client.busy = False
                        return
                    item = client.queued.popleft()
                if isinstance(item, LineTooLong):
                    reply = encode_reply(None, False, str(item))
                else:
                    try:
                        reply = self.dispatcher.handle_line(item)
                    except Exception as exc:  # handle_line catches all; belt and braces
                        reply = encode_reply(None, False, f"internal error: {type(exc).__name__}")
                if reply and self._deliver(client, reply):
                    self._wake()
        finally:
            self._wake()  # the selector re-evaluates reading and sending for this client


class BenchClient:
    """Blocking client for the bench API (the rig CLI, the pytest plugin, the console)."""

    def __init__(self, address: str, timeout_s: float = 30.0) -> None:
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise BenchApiError(f"bench control address {address!r} is not HOST:PORT")
        self.address = address
        self._sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        self._lines = LineBuffer(MAX_REPLY_LINE_BYTES)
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
                    for item in self._lines.feed(data):
                        if isinstance(item, LineTooLong):
                            raise item
                        self._pending.append(item)
                reply = json.loads(self._pending.pop(0))
                # an id-less error is the server refusing the connection (too many clients)
                if reply.get("id") == req_id or (reply.get("id") is None and not reply.get("ok")):
                    break
        if not reply.get("ok"):
            raise BenchApiError(str(reply.get("error")))
        return reply.get("result")
