"""Hosts a firmware NetStack on real loopback UDP sockets in one background thread.

The emulator (and the socket tests) use it to expose DTLS 5684, command 8888 and telemetry 9999
exactly as a board does. Time comes from the stack's clock (real or stepped); calls into the
stack run under the caller's lock so they serialise with the firmware's own loop. It knows
nothing of the firmware beyond NetStack.
"""

from __future__ import annotations

import logging
import math
import selectors
import socket
import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from types import TracebackType

from firmware_ref.hal import US_PER_S
from firmware_ref.net.dtls_server import Address, Datagram
from firmware_ref.net.stack import NetStack

log = logging.getLogger(__name__)

# The longest the loop sleeps: a stepped clock may jump at any moment, and stop() should be
# prompt; 5 ms keeps the 20 Hz telemetry within 10 % of its period even on a stepped clock.
MAX_WAIT_S = 0.005
RECV_BUFFER = 65536  # read whole datagrams, so oversized ones are seen (and counted) as such


class NetHostError(Exception):
    """The network host could not bind its ports or its loop failed."""


class NetHost:
    """Runs ``stack`` on UDP sockets; ``0`` for a port picks a free one (see the properties)."""

    def __init__(
        self,
        stack: NetStack,
        *,
        host: str = "127.0.0.1",
        dtls_port: int = 0,
        command_port: int = 0,
        telemetry_dest: Address | None = None,
        lock: AbstractContextManager[object] | None = None,
    ) -> None:
        self.stack = stack
        self.telemetry_dest = telemetry_dest
        self._lock: AbstractContextManager[object] = lock if lock is not None else nullcontext()
        self.error: BaseException | None = None
        self.internal_errors = 0
        self.send_errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        try:
            self._dtls = self._bind(host, dtls_port)
            self._command = self._bind(host, command_port)
        except OSError as exc:
            raise NetHostError(
                f"cannot bind UDP on {host} (dtls {dtls_port}, command {command_port}): "
                f"{exc.strerror or exc}; pick free ports or 0"
            ) from None
        # bound like the other ports: an unbound socket would send from 0.0.0.0 (every interface)
        self._telemetry = self._bind(host, 0)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._dtls, selectors.EVENT_READ, "dtls")
        self._selector.register(self._command, selectors.EVENT_READ, "command")

    @staticmethod
    def _bind(host: str, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        sock.bind((host, port))
        return sock

    @property
    def dtls_port(self) -> int:
        port: int = self._dtls.getsockname()[1]
        return port

    @property
    def command_port(self) -> int:
        port: int = self._command.getsockname()[1]
        return port

    def start(self) -> NetHost:
        if self._thread is not None:
            raise NetHostError("network host already started")
        self._thread = threading.Thread(target=self._run, name="net-host", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop, send close_notify to open sessions, close the sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            out = self.stack.close()
        self._send(self._dtls, out)
        self._selector.close()
        for sock in (self._dtls, self._command, self._telemetry):
            sock.close()

    def __enter__(self) -> NetHost:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @contextmanager
    def locked(self) -> Iterator[NetStack]:
        """The stack, under the host's lock (for reading counters from another thread)."""
        with self._lock:
            yield self.stack

    def _send(self, sock: socket.socket, datagrams: list[Datagram]) -> None:
        for addr, data in datagrams:
            if not data:
                continue  # never a zero-length datagram (openssl abandons the handshake)
            try:
                sock.sendto(data, addr)
            except OSError:
                self.send_errors += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._iteration()
            except Exception as exc:
                # a bug in the stack must not take the robot off the network: keep serving,
                # keep the first error for the caller (tests assert it stays None)
                self.internal_errors += 1
                if self.error is None:
                    self.error = exc
                if math.log10(self.internal_errors).is_integer():  # 1st, 10th, 100th, ...
                    log.exception("network host: internal error #%d", self.internal_errors)

    def _iteration(self) -> None:
        with self._lock:
            wait_s = self._wait_s()
        for key, _ in self._selector.select(wait_s):
            self._drain(key.fileobj, key.data)  # type: ignore[arg-type]
        with self._lock:
            polled = self.stack.poll()
        self._send(self._dtls, polled.dtls)
        if polled.telemetry is not None and self.telemetry_dest is not None:
            self._send(self._telemetry, [(self.telemetry_dest, polled.telemetry)])

    def next_deadline_us(self) -> int:
        """Board time at which the stack next has something to send (telemetry, a DTLS
        retransmission) or a timer of its own (authority idle timeout)."""
        with self._lock:
            return self.stack.next_deadline_us()

    def poll_now(self) -> None:
        """Run the stack's timers due now and send what they produce, from the caller's
        thread (a stepped advance stopping at :meth:`next_deadline_us`)."""
        with self._lock:
            polled = self.stack.poll()
        self._send(self._dtls, polled.dtls)
        if polled.telemetry is not None and self.telemetry_dest is not None:
            self._send(self._telemetry, [(self.telemetry_dest, polled.telemetry)])

    def _wait_s(self) -> float:
        remaining_us = self.stack.next_deadline_us() - self.stack.clock.now_us()
        return max(0.0, min(MAX_WAIT_S, remaining_us / US_PER_S))

    def _drain(self, sock: socket.socket, which: str) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(RECV_BUFFER)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # e.g. ECONNREFUSED queued by an ICMP error from an earlier send; the next
                # select picks up whatever is still queued
                return
            peer: Address = (addr[0], addr[1])
            with self._lock:
                if which == "dtls":
                    out = self.stack.dtls_datagram(peer, data)
                else:
                    out = self.stack.command_datagram(peer, data)
            self._send(sock, out)
